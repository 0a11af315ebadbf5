"""Clutter-aware association: each measurement's hypotheses weighed by their likelihoods, and
tentative landmarks confirmed after M detections in N looks or by their track score (the
initiator / deleter pattern).

**Hypotheses and their weights.** A scan's measurement ``z_i`` (vehicle frame, ``(rho, theta)``
[m, rad]) is either a detection of landmark ``j``, with density ``p_D,j N(nu_ij; 0, S_ij)``
[1 / (m rad)] (``nu``, ``S`` the innovation and its covariance of the
:class:`~linesam.association.hypothesiser.LineHypothesiser`), or it is unexplained by the map:
clutter, of intensity ``kappa`` per unit of ``(rho, theta)`` measurement space and per scan (the
arena's uniform clutter model: ``clutter_rate / (clutter_rho_max 2 pi)``, :mod:`linesam.
datasets.arena`), or a landmark not yet in the map, of intensity ``beta``. A landmark not paired
is a missed detection, ``1 - p_D,j``. ``p_D,j`` is field-of-view aware as in the GM-PHD
back-end: ``p_detect`` when more than ``min_visible_length`` of the landmark's observed extent
lies in the sonar's sector at the predicted pose (:func:`linesam.geometry.footprint.
lines_in_view`), ``p_detect_outside`` otherwise. The scan's assignment maximises the product of
the chosen hypotheses' weights: a global assignment (:func:`scipy.optimize.linear_sum_assignment`)
on the cost of pairing ``i`` with ``j``,

    ``c_ij = -log( p_D,j N(nu_ij; 0, S_ij) / ((1 - p_D,j) (kappa + beta)) )``,

against a cost 0 of leaving ``i`` unpaired (one "unexplained" column per measurement), so a
pair is taken only when it is likelier than clutter or a new line *and* the best one-to-one
choice overall. The chi-square individual gate stays a hard bound (an
:class:`~linesam.association.base.Assignment` never holds a pair beyond it); a landmark that is
wide (large ``S``), or out of view (small ``p_D``), loses a measurement to clutter that a gate
alone would give it.

**Tentative landmarks** (:class:`TentativeLines`, the initiator, with its :class:`MOfN` rule as
the deleter). An unpaired measurement that would start a landmark (beyond the new-landmark gate
of every landmark) starts or feeds a *tentative* line instead: a map-frame line (signed chart)
with its covariance, updated by a Kalman step per detection, held outside the estimator's state.
A tentative line is looked at in every scan in which it is in view (its observed extent, as
above) and confirmed at its ``M``-th detection within ``N`` looks: only then does the
measurement that confirmed it start a landmark in the estimator (the filters' state, the
smoother's graph, through :attr:`Assignment.new`); until then it is not in the map, corrects no
pose and adds no factor. It is dropped when ``M`` detections can no longer be reached within
``N`` looks, or after ``max_unseen`` scans without a detection. Instead of M of N, the track
score (:class:`TrackScore`, ``tentative_rule = "score"``): a sequential probability ratio test
on the log-likelihood ratio of the line's detections and misses (line against clutter), so that
a line is confirmed by how consistent its detections are, not only by their count. The
filters start the landmark from the confirming measurement alone: its earlier detections are
not used (a filter cannot apply a past measurement to a past pose); the smoothers can, and add
them as factors on the poses that made them (:attr:`~linesam.association.base.Assignment.held`,
``[backends.isam2] held_back_factors``). Each detection enters one estimator once: no
information is counted twice.

**Clutter intensity.** Fixed (``clutter_intensity`` [1 / (m rad)]) or ``"estimate"``: the
running mean per scan of the measurements known to be clutter (the detections of dropped
tentative lines, and the measured lines the sonar cannot have seen), with a prior of
``clutter_prior_rate`` lines per scan worth ``clutter_prior_scans`` scans, over the measurement
space ``rho in [0, clutter_rho_max]``, ``theta in (-pi, pi]``
(:meth:`TentativeLines.intensity`), floored at ``min_clutter_intensity``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from linesam.association.base import Associator, register
from linesam.association.hypothesiser import Hypotheses, aligned_innovations, map_d2
from linesam.geometry.angles import wrap_angle
from linesam.geometry.footprint import SensorView, lines_in_view
from linesam.geometry.transforms import g

#: the defaults of the association table's clutter fields (:class:`~linesam.association.
#: config.AssociationConfig`), also what :class:`ClutterAssociator` assumes for hypotheses that
#: carry no :class:`ClutterModel`
P_DETECT = 0.9
P_DETECT_OUTSIDE = 0.05
CLUTTER_INTENSITY = 0.02  # [1 / (m rad)]
BIRTH_INTENSITY = 1e-3  # [1 / (m rad)]
#: costs of pairs outside the gate: never chosen (each measurement has a free column of its own)
_BIG = 1e9


class ClutterModel(NamedTuple):
    """What a scan's hypotheses are weighed with: ``clutter`` ``kappa`` and ``birth``
    ``beta`` [1 / (m rad), per scan], and ``p_detect`` (L,), the detection probability of
    each landmark (column of ``Hypotheses.d2``) at this scan."""

    clutter: float
    birth: float
    p_detect: NDArray


def pair_costs(hyp: Hypotheses, model: ClutterModel) -> NDArray:
    """(M, L) ``c_ij`` of the module docstring (``+inf`` beyond the individual gate, for a
    masked pair, or a landmark with ``p_D = 0``). Without ``hyp.log_det`` the innovation
    covariances are taken as of unit determinant."""
    d2 = hyp.d2
    logdet = hyp.log_det if hyp.log_det is not None else np.zeros_like(d2)
    p = np.clip(np.asarray(model.p_detect, float), 0.0, 1.0 - 1e-9)
    with np.errstate(divide="ignore"):
        log_ratio = np.log(p) - np.log1p(-p)  # (L,)
    c = (0.5 * d2 + np.log(2.0 * np.pi) + 0.5 * logdet - log_ratio[None]
         + np.log(model.clutter + model.birth))
    ok = (d2 <= hyp.ic_gate) & np.isfinite(c)
    return np.where(ok, c, np.inf)


@register
class ClutterAssociator(Associator):
    """The clutter-aware global assignment of the module docstring: pairs of least total cost
    ``c_ij`` against an unexplained (clutter or new) hypothesis of cost 0 per measurement.
    The :class:`ClutterModel` comes with the hypotheses (``hyp.clutter``, set by the SLAM
    back-ends' association); without one, the module's defaults for every landmark."""

    name = "clutter"
    description = "clutter-aware global assignment (p_D, clutter and new-line hypotheses)"

    def assign(self, hyp: Hypotheses) -> NDArray[np.int64]:
        # imported here: the registry is imported by configuration validation (kept fast)
        from scipy.optimize import linear_sum_assignment

        m, n = hyp.d2.shape
        out = np.full(m, -1, dtype=np.int64)
        if hyp.d2.size == 0:
            return out
        model = hyp.clutter or ClutterModel(CLUTTER_INTENSITY, BIRTH_INTENSITY,
                                            np.full(n, P_DETECT))
        c = pair_costs(hyp, model)
        C = np.full((m, n + m), _BIG)
        C[:, :n] = np.where(np.isfinite(c), c, _BIG)
        C[np.arange(m), n + np.arange(m)] = 0.0
        rows, cols = linear_sum_assignment(C)
        take = cols < n
        take[take] = np.isfinite(c[rows[take], cols[take]])
        out[rows[take]] = cols[take]
        return out


def detection_probability(lines: NDArray, ends: NDArray, pose: NDArray,
                          view: SensorView | None, p_detect: float, p_outside: float,
                          min_length: float) -> NDArray:
    """(L,) ``p_D`` of map-frame lines ``lines`` (L, 2; signed chart or normal form) with
    observed extents ``ends`` (L, 2, 2; NaN: unknown) from ``pose`` (map frame): ``p_detect``
    when in view of a forward-looking ``view`` (:func:`~linesam.geometry.footprint.
    lines_in_view`, ``min_length`` [m]), ``p_outside`` otherwise; ``p_detect`` for all
    when the view is not a :class:`SensorView` (none, or a scanning sonar's)."""
    lines = np.asarray(lines, float).reshape(-1, 2)
    if not isinstance(view, SensorView) or len(lines) == 0:
        return np.full(len(lines), p_detect)
    seen = lines_in_view(lines, np.asarray(ends, float).reshape(-1, 2, 2), pose, view,
                         min_length)
    return np.where(seen, p_detect, p_outside)


def measurements_to_map(pose: NDArray, pose_cov: NDArray, z: NDArray, R: NDArray,
                        segments: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Vehicle-frame lines ``z`` (M, 2) with covariances ``R`` (M, 2, 2) and segments (M, 2, 2)
    taken to the map frame at ``pose`` (covariance ``pose_cov`` (3, 3)): the lines (signed
    chart of ``g``), their covariances ``Gx P Gx^T + Gz R Gz^T`` and the segments' end points."""
    tr = g(np.asarray(pose, float), np.asarray(z, float), signed=True)
    cov = (tr.J_pose @ pose_cov @ np.swapaxes(tr.J_pose, -1, -2)
           + tr.J_line @ R @ np.swapaxes(tr.J_line, -1, -2))
    c, s = np.cos(pose[2]), np.sin(pose[2])
    rot = np.array([[c, -s], [s, c]])
    seg = np.asarray(segments, float) @ rot.T + np.asarray(pose[:2], float)
    return tr.line, 0.5 * (cov + np.swapaxes(cov, -1, -2)), seg


@dataclass(frozen=True)
class MOfN:
    """The confirm / drop rule of a tentative line: confirmed at ``hits`` detections within
    ``looks`` looks; dropped when that can no longer happen or after ``max_unseen`` scans
    without a detection (``unseen_in_view``: counting only the scans in which the line was in
    view, :class:`TentativeLines`; a line that stays out of view is then never dropped: out of
    view is no look either). ``hits = 1``: every line is confirmed at once (no tentative
    stage). (The track score is kept by :class:`TentativeLines` for every rule; this one
    ignores it.)"""

    hits: int
    looks: int
    max_unseen: int
    unseen_in_view: bool = False

    def confirmed(self, hits: NDArray, score: NDArray | None = None) -> NDArray[np.bool_]:
        return hits >= self.hits

    def dropped(self, hits: NDArray, looks: NDArray, unseen: NDArray,
                score: NDArray | None = None, peak: NDArray | None = None
                ) -> NDArray[np.bool_]:
        return (looks - hits > self.looks - self.hits) | (unseen > self.max_unseen)


@dataclass(frozen=True)
class TrackScore:
    """The likelihood-ratio confirm / drop rule of a tentative line (a sequential probability
    ratio test on its track score, after Blackman and Popoli, *Design and Analysis of Modern
    Tracking Systems*, 1999, Sec. 6.2; the score is kept by :class:`TentativeLines`).

    The score ``L`` is the log-likelihood ratio of "a line" against "clutter" of the line's
    detections and misses: ``log(p_D beta / kappa)`` at its first detection, then per look
    ``log(p_D N(nu; 0, S) / kappa)`` for a detection (``nu``, ``S``: the map-frame innovation
    of the measurement against the tentative line and its covariance, line covariance plus
    measurement's), ``log(1 - p_D)`` for a miss in view, nothing out of view. Confirmed when
    ``L >= confirm``, ``log((1 - beta_err) / alpha)`` for a false-confirm probability
    ``alpha`` and a false-drop probability ``beta_err``; dropped when ``L`` falls ``drop`` below
    the highest score it has had (the deletion by score drop; ``drop = log((1 - alpha) /
    beta_err)``), or after ``max_unseen`` scans without a detection (``unseen_in_view``:
    counting only the scans in which the line was in view, as the score does)."""

    confirm: float
    drop: float
    max_unseen: int
    unseen_in_view: bool = False

    @classmethod
    def from_rates(cls, false_confirm: float, false_drop: float, max_unseen: int,
                   unseen_in_view: bool = False) -> TrackScore:
        """The thresholds of Wald's test for the error probabilities ``false_confirm``
        (``alpha``) and ``false_drop`` (``beta_err``)."""
        return cls(float(np.log((1.0 - false_drop) / false_confirm)),
                   float(np.log((1.0 - false_confirm) / false_drop)), max_unseen,
                   unseen_in_view)

    def confirmed(self, hits: NDArray, score: NDArray | None = None) -> NDArray[np.bool_]:
        return np.asarray(score) >= self.confirm

    def dropped(self, hits: NDArray, looks: NDArray, unseen: NDArray,
                score: NDArray | None = None, peak: NDArray | None = None
                ) -> NDArray[np.bool_]:
        return (np.asarray(score) < np.asarray(peak) - self.drop) | (unseen > self.max_unseen)


class Detection(NamedTuple):
    """A tentative line's detection as measured: the scan's ``stamp`` (the caller's, e.g. the
    smoother's pose index; -1 unknown), the measurement's ``row`` in its scan, its vehicle-frame
    line ``z`` (2,) [m, rad] and covariance ``R`` (2, 2)."""

    stamp: int
    row: int
    z: NDArray
    R: NDArray


def _extremes(points: NDArray, line: NDArray) -> NDArray:
    """The two of ``points`` (P, 2) farthest apart along ``line``'s direction."""
    t = np.array([-np.sin(line[1]), np.cos(line[1])])
    s = points @ t
    return points[[int(np.argmin(s)), int(np.argmax(s))]]


@dataclass
class TentativeLines:
    """Tentative lines of one map (module docstring), map frame: ``mean`` (T, 2) signed chart,
    ``cov`` (T, 2, 2), ``ends`` (T, 2, 2) the extreme end points of their detections' segments,
    ``hits``, ``looks`` and ``unseen`` (T,) counters, ``score`` and ``peak`` (T,) the track
    score and its highest value so far (:class:`TrackScore`), ``history`` (T lists) the
    :class:`Detection` of each line's detections; ``scans`` processed and ``clutter_hits``,
    the measurements found to be clutter (the detections of the lines dropped, and those the
    association counts in; for the clutter estimate); ``confirmed`` and
    ``dropped`` count the lines so far; ``released`` (after :meth:`process`): per measurement
    that confirmed a line, the line's earlier detections (what a smoother may add as factors
    on their poses), and ``discarded``, the detections of each line dropped (diagnostics)."""

    mean: NDArray = field(default_factory=lambda: np.zeros((0, 2)))
    cov: NDArray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    ends: NDArray = field(default_factory=lambda: np.zeros((0, 2, 2)))
    hits: NDArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    looks: NDArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    unseen: NDArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    score: NDArray = field(default_factory=lambda: np.zeros(0))
    peak: NDArray = field(default_factory=lambda: np.zeros(0))
    history: list[list[Detection]] = field(default_factory=list)
    scans: int = 0
    clutter_hits: int = 0
    confirmed: int = 0
    dropped: int = 0
    released: dict[int, list[Detection]] = field(default_factory=dict)
    discarded: list[list[Detection]] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.mean)

    def intensity(self, prior_rate: float, prior_scans: float, rho_max: float,
                  floor: float) -> float:
        """The estimated clutter intensity [1 / (m rad)] (module docstring)."""
        rate = (prior_rate * prior_scans + self.clutter_hits) / (prior_scans + self.scans)
        return max(rate / (rho_max * 2.0 * np.pi), floor)

    def _keep(self, keep: NDArray[np.bool_]) -> None:
        for name in ("mean", "cov", "ends", "hits", "looks", "unseen", "score", "peak"):
            setattr(self, name, getattr(self, name)[keep])
        self.history = [h for h, k in zip(self.history, keep, strict=True) if k]

    def process(self, z: NDArray, R: NDArray, seg: NDArray, candidates: NDArray[np.bool_],
                in_view: NDArray[np.bool_], gate2: float, rule: MOfN | TrackScore, *,
                clutter: float = CLUTTER_INTENSITY, birth: float = BIRTH_INTENSITY,
                p_detect: float = P_DETECT, stamp: int = -1,
                vehicle: tuple[NDArray, NDArray] | None = None) -> NDArray[np.bool_]:
        """One scan: map-frame measurements ``z`` (M, 2), ``R`` (M, 2, 2), segments ``seg``
        (M, 2, 2); ``candidates`` (M,) those that would start a landmark; ``in_view`` (T,)
        the tentative lines in view at this scan. Each candidate detects the tentative line
        of a global nearest-neighbour assignment within ``gate2`` (squared Mahalanobis) or
        starts one; returns the (M,) candidates whose detection confirmed a line by ``rule``
        (now removed from the tentative ones, to start a landmark), and sets :attr:`released`.
        The track score (:class:`TrackScore`) uses the scan's ``clutter`` intensity
        ``kappa`` and ``birth`` intensity ``beta`` [1 / (m rad)] and ``p_detect``; each
        detection is kept as a :class:`Detection` with ``stamp`` and, where given, the
        ``vehicle``-frame ``(z, R)`` of the scan (else the map-frame ones)."""
        from scipy.optimize import linear_sum_assignment

        m = len(z)
        out = np.zeros(m, dtype=bool)
        zv, Rv = vehicle if vehicle is not None else (z, R)
        kappa = max(float(clutter), 1e-300)
        view = np.asarray(in_view, bool)[: len(self)]
        self.released, self.discarded = {}, []
        self.scans += 1
        self.looks = self.looks + view
        # scans without a detection: every scan, or (the rule's ``unseen_in_view``) only
        # those in which the line was in view: out of view a scan is no evidence
        self.unseen = self.unseen + (view if rule.unseen_in_view else 1)
        idx = np.flatnonzero(candidates)
        hit_by = np.full(len(self), -1, dtype=np.int64)
        gain = np.where(view, np.log1p(-p_detect), 0.0)  # a miss in view, nothing out of it
        if len(self) and len(idx):
            inn = aligned_innovations(self.mean, self.cov, z[idx], R[idx])
            d2 = np.where(inn.det > 0, map_d2(inn), np.inf)
            cost = np.where(d2 <= gate2, d2, _BIG)
            rows, cols = linear_sum_assignment(cost)
            ok = cost[rows, cols] <= gate2
            for r, t in zip(rows[ok], cols[ok], strict=True):
                hit_by[t] = idx[r]
                gain[t] = (np.log(p_detect) - 0.5 * d2[r, t] - np.log(2.0 * np.pi)
                           - 0.5 * np.log(inn.det[r, t]) - np.log(kappa))
                K = self.cov[t] @ inn.S_inv[r, t]
                self.mean[t] = self.mean[t] + K @ inn.nu[r, t]
                self.mean[t, 1] = wrap_angle(self.mean[t, 1])
                IK = np.eye(2) - K
                C = IK @ self.cov[t] @ IK.T + K @ inn.R_aligned[r, t] @ K.T
                self.cov[t] = 0.5 * (C + C.T)
                self.ends[t] = _extremes(np.concatenate([self.ends[t], seg[idx[r]]]),
                                         self.mean[t])
            self.hits = self.hits + (hit_by >= 0)
            self.looks = self.looks + ((hit_by >= 0) & ~view)
            self.unseen = np.where(hit_by >= 0, 0, self.unseen)
        self.score = self.score + gain
        self.peak = np.maximum(self.peak, self.score)
        past = [list(h) for h in self.history]  # the detections before this scan
        for t in np.flatnonzero(hit_by >= 0):
            i = int(hit_by[t])
            self.history[t].append(Detection(stamp, i, zv[i].copy(), Rv[i].copy()))
        fresh = np.setdiff1d(idx, hit_by[hit_by >= 0])
        if len(fresh):
            self.mean = np.concatenate([self.mean, z[fresh]])
            self.cov = np.concatenate([self.cov, R[fresh]])
            self.ends = np.concatenate([self.ends, seg[fresh]])
            one = np.ones(len(fresh), dtype=np.int64)
            self.hits = np.concatenate([self.hits, one])
            self.looks = np.concatenate([self.looks, one])
            self.unseen = np.concatenate([self.unseen, 0 * one])
            first = np.full(len(fresh), np.log(p_detect) + np.log(max(birth, 1e-300))
                            - np.log(kappa))
            self.score = np.concatenate([self.score, first])
            self.peak = np.concatenate([self.peak, first])
            self.history += [[Detection(stamp, int(i), zv[i].copy(), Rv[i].copy())]
                             for i in fresh]
            past += [[] for _ in fresh]
            hit_by = np.concatenate([hit_by, fresh])
        done = rule.confirmed(self.hits, self.score) & (hit_by >= 0)
        out[hit_by[done]] = True
        self.released = {int(hit_by[t]): past[t] for t in np.flatnonzero(done)}
        gone = ~done & rule.dropped(self.hits, self.looks, self.unseen, self.score, self.peak)
        self.discarded = [self.history[t] for t in np.flatnonzero(gone)]
        self.clutter_hits += int(self.hits[gone].sum())
        self.confirmed += int(done.sum())
        self.dropped += int(gone.sum())
        self._keep(~(done | gone))
        return out
