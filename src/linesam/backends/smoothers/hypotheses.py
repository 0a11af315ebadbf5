"""Multiple hypotheses at weak heading steps for the online smoother (``hypotheses`` > 1 in
:class:`~linesam.backends.smoothers.config.SmootherConfig`; after Hsiao and Kaess, MH-iSAM2,
ICRA 2019, in its simplest form: whole hypotheses, no shared Bayes tree).

An odometry step whose heading std exceeds ``hypothesis_heading_std_deg`` barely fixes the
heading of what follows; in a scene with a near rotational symmetry (the arena: about 60 deg
about its centre) the scan then fits a rotated copy of the map about as well as the truth, and the
single association picks one for good. Here the smoother branches at such a step: besides the
prediction as is, the prediction's heading rotated (about its position) by the best minima of a
rigid score of the step's scan against the map (:func:`candidate_rotations`); each hypothesis is
a copy of the whole smoother (:meth:`~linesam.backends.smoothers.online._LineSmoother.clone`,
its own iSAM2) associated and solved at its own prediction, and every later step goes to every
live hypothesis (with ``hypothesis_mode_std_deg`` > 0 also a copy at the prediction
itself, the odometry's own mode, and every copy's predicted heading held within that std of its
rotation for the association: :meth:`~linesam.backends.smoothers.online._LineSmoother._predict`).
Score of a hypothesis (:func:`score`): twice its negative log-likelihood (``hypothesis_score``
"likelihood"), its graph's chi-square at its estimate (twice GTSAM's error; odometry, so the
prior of its rotation, compass, scans, ties) plus its scans' association terms
(:func:`association_terms`: ``log det 2 pi S`` of the pairs, ``-2 log p_D`` per pair,
``-2 log(1 - p_D)`` per line in view not measured (with ``hypothesis_detection_heading``
each ``p_D`` averaged over the predicted heading: :func:`expected_detection`), ``-2 log beta``
per line started,
``-2 log(kappa + beta)`` per measurement dropped; the clutter model of
:mod:`linesam.association.clutter`), or ("chi2") the chi-square plus ``hypothesis_new_cost`` per
measurement that started a line or was dropped; all hypotheses hold the same measurements, so
the scores compare. After each step (a sequential likelihood-ratio test) a hypothesis whose
score exceeds the best's by more than ``hypothesis_prune`` leaves, as does one that has lived
``hypothesis_steps`` poses since it and the best parted (the test's maximum age), and only the
best ``hypotheses`` are kept; at the end only the best. The
reported hypothesis is the smoother's own state (its estimate, record and so ``batch``'s
start), the others are held by :class:`Hypotheses`; while several live, another becomes the
smoother's state only when its score is lower by more than ``hypothesis_switch`` (0: the best
always), and its reported pose covariance is the second moment of the hypotheses' mixture about
its pose (:meth:`Hypotheses.pose_cov`; ``hypothesis_mixture_cov``). Chosen on the tuning seeds
100000-100059 of the ``nonlinear`` arena (scripts/diag_mh_lock.py,
linesam.evaluation.seed_roles): the likelihood score (13 of 60 seeds locked onto the alias,
against 19 with "chi2"), ``hypothesis_steps`` 20 (10, 20, 40: 13 locked each, mean NEES 148,
146, 146), ``hypothesis_mode_std_deg`` 0 (0, 5, 10: 13, 15, 14 locked),
``hypothesis_missed_weight`` 1 (0: 17 locked with either mode std; 0.5: 14, and 1: 14, with mode
std 10), ``hypothesis_detection_heading`` true (13 locked either way; mean ATE 0.575 against
0.590 m, mean NEES 137 against 146) and ``hypothesis_mixture_cov`` true (the same estimates;
mean NEES 96 against 137, median 5.0 against 42).
Angles in radians, map frame, counter-clockwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam.errors import EstimationError
from linesam.factors.line_factor import line_error
from linesam.geometry.angles import wrap_angle
from linesam.geometry.lines import align_to

if TYPE_CHECKING:  # (online imports this module)
    from linesam.backends.smoothers.config import SmootherConfig
    from linesam.backends.smoothers.online import _LineSmoother
    from linesam.steps import Step

#: The rigid score's grid of rotations [rad]: 2.5 deg steps over (-177.5, 180] deg (realign's)
GRID = np.deg2rad(2.5) * np.arange(-71, 73)


def rigid_costs(pred: NDArray, heading_var: float, pos_cov: NDArray, z: NDArray, R: NDArray,
                lines: NDArray, new_gate: float) -> NDArray:
    """(len(GRID),) the rigid score of the scan ``z`` (m, 2; vehicle frame, covariances ``R``
    (m, 2, 2)) from the predicted pose ``pred`` (x, y, psi) with its heading rotated by each of
    :data:`GRID`: per measurement the squared Mahalanobis distance to its nearest line of
    ``lines`` (n, 2; map frame), capped at ``new_gate``, summed, plus the rotation's prior cost
    ``d^2 / heading_var``. The rho variances are widened by half the trace of the predicted
    position covariance ``pos_cov`` (2, 2) (the position is not rotated)."""
    m, n, g = len(z), len(lines), len(GRID)
    Rw = np.array(R, float)
    Rw[:, 0, 0] += 0.5 * float(np.trace(pos_cov))
    poses = np.repeat(np.asarray(pred, float)[None], g, 0)
    poses[:, 2] = wrap_angle(poses[:, 2] + GRID)
    cost = GRID**2 / heading_var
    Ri = np.linalg.inv(Rw)
    for r in range(g):  # (m n) pairs per rotation: small
        e, _, _ = line_error(poses[r], np.tile(lines, (m, 1)), np.repeat(z, n, 0))
        d2 = np.einsum("ki,kij,kj->k", e, np.repeat(Ri, n, 0), e).reshape(m, n)
        cost[r] += np.minimum(d2.min(axis=1), new_gate).sum()
    return cost


def candidate_rotations(cost: NDArray, k: int, separation: float, margin: float) -> list[float]:
    """Up to ``k`` rotations [rad] of :data:`GRID` at local minima of ``cost`` (circular) other
    than no rotation, the lowest first, each at least ``separation`` [rad] from the others, and
    within ``margin`` of the least cost near no rotation (within ``separation`` / 2). A minimum
    near no rotation is kept: the prediction as is may associate with another basin."""
    near = np.abs(GRID) <= 0.5 * separation
    ref = float(cost[near].min())
    left, right = np.roll(cost, 1), np.roll(cost, -1)
    minima = np.flatnonzero((cost <= left) & (cost <= right) & (cost <= ref + margin))
    out: list[float] = []
    for i in minima[np.argsort(cost[minima], kind="stable")]:
        d = float(GRID[i])
        if d == 0.0 or any(abs(wrap_angle(d - c)) < separation for c in out):
            continue
        out.append(d)
        if len(out) == k:
            break
    return out


#: the heading offsets [in heading stds] and weights of :func:`expected_detection`: the
#: three-point Gauss-Hermite rule (exact for polynomials of degree 5 of a Gaussian heading)
_GH_OFFSETS = np.array([-np.sqrt(3.0), 0.0, np.sqrt(3.0)])
_GH_WEIGHTS = np.array([1.0, 4.0, 1.0]) / 6.0


def expected_detection(lines: NDArray, ends: NDArray, pred: NDArray, heading_var: float,
                       view, p_detect: float, p_outside: float, min_length: float) -> NDArray:
    """(n,) each line's detection probability (:func:`~linesam.association.clutter.
    detection_probability`: ``p_detect`` in the sonar's view, ``p_outside`` out of it) averaged
    over the predicted heading, Gaussian of mean ``pred[2]`` and variance ``heading_var``
    [rad^2] (three-point Gauss-Hermite rule; the position as predicted): a line at the edge of
    the view from a heading known to 20 deg is seen or not about as often as the heading puts
    it in or out. ``heading_var`` 0: the view at ``pred``."""
    from linesam.association.clutter import detection_probability

    if heading_var <= 0.0:
        return detection_probability(lines, ends, pred, view, p_detect, p_outside, min_length)
    out = np.zeros(len(lines))
    for o, w in zip(_GH_OFFSETS, _GH_WEIGHTS, strict=True):
        pose = np.array([pred[0], pred[1], wrap_angle(pred[2] + o * np.sqrt(heading_var))])
        out += w * detection_probability(lines, ends, pose, view, p_detect, p_outside,
                                         min_length)
    return out


#: the terms of :func:`association_terms`, in order
TERMS = ("log_det", "paired", "missed", "circle", "new", "dropped")
_TINY = 1e-300  # the floor of an intensity under a log


def paired_lines(line: NDArray, n: int) -> NDArray[np.bool_]:
    """(n,) which of the map's first ``n`` lines a measurement of the scan was paired with
    (``line`` per measurement: a line index, negative for none)."""
    paired = np.zeros(n, dtype=bool)
    line = np.asarray(line)
    paired[line[(line >= 0) & (line < n)]] = True
    return paired


def association_terms(line: NDArray, new: NDArray, dropped: int, circle_pairs: int,
                      log_det: float, usable: NDArray, p_detect: NDArray, p_circle: float,
                      clutter: float, birth: float) -> NDArray:
    """(6,) one scan's association cost beyond its pairs' squared Mahalanobis distances, by
    term (:data:`TERMS`), on the chi-square scale (twice a negative log-likelihood):
    ``log det(2 pi S)`` of the pairs' joint innovation covariance (``log_det``),
    ``-2 log p_D,j`` per line ``j`` paired, ``-2 log(1 - p_D,j)`` per ``usable`` line not
    paired (``p_detect`` (n,): each line's field-of-view aware detection probability at the
    predicted pose, :func:`~linesam.association.clutter.detection_probability`),
    ``-2 log p_circle`` per circle pair, ``-2 log beta`` per measurement that starts a line
    (``new`` (m,); ``birth`` beta [1 / (m rad)]) and ``-2 log(kappa + beta)`` per measurement
    ``dropped`` (unexplained: clutter ``kappa`` or a line not started). ``line`` (m,): the line
    each measurement pairs with, -1 if none. With the pairs' distances (the graph's chi-square,
    :func:`score`) the sum is the association likelihood of :mod:`linesam.association.clutter`
    over the scans: the prediction-error decomposition of the hypothesis's likelihood."""
    p = np.clip(np.asarray(p_detect, float), 1e-9, 1.0 - 1e-9)
    line = np.asarray(line)
    paired = paired_lines(line, len(p))
    missed = np.asarray(usable, bool) & ~paired
    return np.array([log_det, -2.0 * np.log(p[paired]).sum(), -2.0 * np.log1p(-p[missed]).sum(),
                     -2.0 * circle_pairs * np.log(max(p_circle, _TINY)),
                     -2.0 * int(np.count_nonzero(new)) * np.log(max(birth, _TINY)),
                     -2.0 * dropped * np.log(max(clutter + birth, _TINY))])


def duplicates_of_paired(lines: NDArray, paired: NDArray, rho_tol: float, theta_tol: float
                         ) -> NDArray:
    """(n,) the lines of ``lines`` (n, 2; map-frame rho, theta) not ``paired`` (n,) that are
    within ``rho_tol`` [m] and ``theta_tol`` [rad] of a paired one: a duplicate of a wall the
    scan measured (a wall gives one detection), not a missed detection of its own. Each line
    is compared in the parameterisation closest to the paired line's
    (:func:`~linesam.geometry.lines.align_to`), so a duplicate of a line near the map origin
    written as ``(-rho, theta + pi)`` is one too."""
    lines, paired = np.asarray(lines, float), np.asarray(paired, bool)
    out = np.zeros(len(lines), dtype=bool)
    if not paired.any() or paired.all():
        return out
    P, U = lines[paired], lines[~paired]
    A, _ = align_to(P[:, None, :], U[None, :, :])  # (n paired, n unpaired, 2)
    near = ((np.abs(A[..., 0] - P[:, None, 0]) < rho_tol)
            & (np.abs(wrap_angle(A[..., 1] - P[:, None, 1])) < theta_tol))
    out[~paired] = near.any(axis=0)
    return out


def advance_rotated(t: _LineSmoother, step: Step, rotation: float, mode_var: float = 0.0
                    ) -> bool:
    """Let the copy ``t`` take ``step`` with its predicted heading rotated by ``rotation``
    [rad] (and, ``mode_var`` [rad^2] > 0, held to that heading with that variance); False
    where its solve fails (then ``t`` is not to be used)."""
    t._rotation, t._mode_var = rotation, mode_var
    try:
        t.advance(step)
    except EstimationError:
        return False
    finally:
        t._rotation = t._mode_var = 0.0
    return True


def dropped_cost(clutter: float, birth: float) -> float:
    """``-2 log(kappa + beta)``: one dropped measurement's term of :func:`association_terms`
    (``clutter`` kappa, ``birth`` beta [1 / (m rad)])."""
    return -2.0 * float(np.log(max(clutter + birth, _TINY)))


def held_terms(cost: float, R: NDArray, p_detect: float) -> NDArray:
    """(6,) the change of :data:`TERMS` when a detection dropped at its scan (its
    :func:`dropped_cost` ``cost`` then) enters the graph as a factor of the line it confirmed
    (``held_back_factors``): it leaves the dropped term and is counted as that line's
    detection, ``log det(2 pi R)`` of its covariance ``R`` (2, 2) (the line was not in the map
    at its scan: no innovation covariance beyond the measurement's) and ``-2 log p_detect``
    (it was seen). Its squared distance is the graph's, at the estimate."""
    out = np.zeros(len(TERMS))
    out[TERMS.index("log_det")] = float(np.linalg.slogdet(2.0 * np.pi * np.asarray(R))[1])
    out[TERMS.index("paired")] = -2.0 * float(np.log(np.clip(p_detect, 1e-9, 1.0)))
    out[TERMS.index("dropped")] = -cost
    return out


def _weights(cfg: SmootherConfig) -> NDArray:
    """(6,) the weights of :data:`TERMS` in the score: 1, the missed detections'
    ``hypothesis_missed_weight``."""
    w = np.ones(len(TERMS))
    w[TERMS.index("missed")] = cfg.hypothesis_missed_weight
    return w


def score(h: _LineSmoother, cfg: SmootherConfig) -> float:
    """A hypothesis's score, twice its negative log-likelihood up to a constant all share
    (lower: likelier): with ``hypothesis_score`` "likelihood" its graph's chi-square (the
    pairs', odometry's and compass's squared distances at its estimate, so the odometry prior
    of its rotation too) plus its scans' :func:`association_terms`, summed (``h.assoc_terms``); with
    "chi2" the chi-square plus ``hypothesis_new_cost`` per measurement that started a line or
    was dropped."""
    if cfg.hypothesis_score == "likelihood":
        return h.solver.chi2() + float(h.assoc_terms @ _weights(cfg))
    return h.solver.chi2() + cfg.hypothesis_new_cost * (h.n_lines + h.dropped)


def parted(a: tuple[tuple[int, int], ...], b: tuple[tuple[int, int], ...]) -> int:
    """The pose at which two hypotheses parted, from their lineages (each a hypothesis's
    branches from the first: (pose at which the copy was made, the copy's id), the parent
    keeping its own): after their common branches, the earliest next branch of either (the
    first copy that left the other's line). Identical lineages (one hypothesis): 0."""
    n = 0
    while n < min(len(a), len(b)) and a[n] == b[n]:
        n += 1
    nxt = [x[n][0] for x in (a, b) if len(x) > n]
    return min(nxt) if nxt else 0


class Hypotheses:
    """The hypotheses besides the smoother's own state (the best), and their books."""

    def __init__(self, config: SmootherConfig) -> None:
        self.cfg = config
        self.alts: list[_LineSmoother] = []
        self.new_gate = float(chi2.ppf(config.association.new_landmark_probability, 2))
        self.new_cost = config.hypothesis_new_cost
        self.branches: list[dict[str, Any]] = []  # per branch: step, rotations [deg], kept
        self.scores: list[float] = []  # of the smoother's state and of alts, last pruning
        self.switches = 0  # steps at which another hypothesis became the best
        self.pruned = 0
        self._serial = 0  # branches made (each copy's id in its lineage)

    def _is_weak(self, host: _LineSmoother, step: Step) -> bool:
        odo = step.odometry
        return bool(host.n_poses and odo is not None and np.sqrt(odo.cov[2, 2])
                    > np.deg2rad(self.cfg.hypothesis_heading_std_deg))

    def step(self, host: _LineSmoother, step: Step) -> None:
        """``step`` to every live hypothesis (at a weak heading step each branches first), then
        the pruning."""
        weak = self._is_weak(host, step)
        parents = [host, *self.alts]
        for h in parents:  # the association terms only where the scores compare
            h._scored = weak or bool(self.alts)
        children = ([self._children(h, step) for h in parents] if weak
                    else [([], [])] * len(parents))
        alive = []
        for h, (rots, kids) in zip(parents, children, strict=True):
            try:
                h.advance(step)
            except EstimationError:
                if h is host:  # the smoother's own state: as without hypotheses
                    raise
                continue
            alive.append(h)
            kept = self._distinct(h, kids)
            alive += kept
            if weak:
                self.branches.append({"step": int(step.index), "kept": len(kept),
                                      "rotations_deg": [round(float(np.rad2deg(d)), 1)
                                                        for d in rots]})
        self.alts = alive[1:]
        if self.alts:
            self._prune(host)

    def _children(self, h: _LineSmoother, step: Step
                  ) -> tuple[list[float], list[_LineSmoother]]:
        """The candidate rotations [rad] (:func:`candidate_rotations`) of ``h``'s prediction at
        the weak step and the copies of ``h`` each at one, associated and solved (before ``h``
        takes the step itself)."""
        cfg = self.cfg
        live = np.flatnonzero(h.alive & ~h.retired)
        z = step.measurements.z_vehicle
        rots: list[float] = []
        if cfg.hypothesis_sweep_deg > 0 and len(live) and len(z):
            return self._swept(h, step)
        if len(live) and len(z):
            u, Q = step.odometry.delta, step.odometry.cov
            pred = h.pose.copy()
            c, s_ = np.cos(pred[2]), np.sin(pred[2])
            pred[:2] += [c * u[0] - s_ * u[1], s_ * u[0] + c * u[1]]
            pred[2] = wrap_angle(pred[2] + u[2])
            cost = rigid_costs(pred, float(h.pose_cov[2, 2] + Q[2, 2]),
                               h.pose_cov[:2, :2] + Q[:2, :2], z,
                               step.measurements.R_vehicle, h.lines[live], self.new_gate)
            rots = candidate_rotations(cost, cfg.hypotheses - 1,
                                       np.deg2rad(cfg.hypothesis_separation_deg),
                                       cfg.hypothesis_prune)
        modes = [0.0, *rots] if cfg.hypothesis_mode_std_deg > 0 else rots
        kids = []
        for d in modes:
            t = h.clone()
            self._serial += 1
            t._lineage = (*h._lineage, (h.n_poses, self._serial))
            if advance_rotated(t, step, d, np.deg2rad(cfg.hypothesis_mode_std_deg) ** 2):
                kids.append(t)
        return modes, kids

    def _swept(self, h: _LineSmoother, step: Step) -> tuple[list[float], list[_LineSmoother]]:
        """Copies of ``h`` at every rotation of a grid (``hypothesis_sweep_deg`` apart, within
        ``hypothesis_sweep_range_deg`` either side, none excluded), each associated and solved;
        of those that solve to one heading (within half the separation) the lowest score, the
        lowest first."""
        cfg = self.cfg
        step_deg, span = cfg.hypothesis_sweep_deg, cfg.hypothesis_sweep_range_deg
        n = int(np.floor(span / step_deg + 1e-9))
        rots = [float(np.deg2rad(step_deg * i)) for i in range(-n, n + 1) if i]
        rots = [d for d in rots if abs(d) < np.pi or d == np.pi]
        half = 0.5 * np.deg2rad(cfg.hypothesis_separation_deg)
        kids: list[tuple[float, float, _LineSmoother]] = []
        for d in rots:
            t = h.clone()
            if advance_rotated(t, step, d):
                kids.append((score(t, cfg), d, t))
        kids.sort(key=lambda e: e[0])
        out: list[tuple[float, _LineSmoother]] = []
        for _, d, t in kids:
            if all(abs(wrap_angle(t.pose[2] - o.pose[2])) >= half for _, o in out):
                out.append((d, t))
        for _, t in out:
            self._serial += 1
            t._lineage = (*h._lineage, (h.n_poses, self._serial))
        return [d for d, _ in out], [t for _, t in out]

    def _distinct(self, h: _LineSmoother, kids: list[_LineSmoother]) -> list[_LineSmoother]:
        """The copies of ``h`` whose solved heading is at least half the separation from
        ``h``'s and from each other's (the others reached the same hypothesis)."""
        half = 0.5 * np.deg2rad(self.cfg.hypothesis_separation_deg)
        kept: list[_LineSmoother] = []
        for t in kids:
            if all(abs(wrap_angle(t.pose[2] - o.pose[2])) >= half for o in [h, *kept]):
                kept.append(t)
        return kept

    def _prune(self, host: _LineSmoother) -> None:
        """Drop the hypotheses whose score exceeds the best's by more than ``hypothesis_prune``
        (a sequential likelihood-ratio test: the evidence has separated them), those that have
        lived ``hypothesis_steps`` poses since they and the best parted (:func:`parted`, from
        their lineages; the test's maximum age) and all but the best ``hypotheses``; the best
        becomes the smoother's state."""
        hyps = [host, *self.alts]
        s = np.array([score(h, self.cfg) for h in hyps])
        best = int(np.argmin(s))
        now, line_best = host.n_poses, hyps[best]._lineage
        young = [now - parted(h._lineage, line_best) <= self.cfg.hypothesis_steps
                 for h in hyps]
        keep = [int(i) for i in np.argsort(s, kind="stable")[:self.cfg.hypotheses]
                if i == best or (s[i] - s[best] <= self.cfg.hypothesis_prune and young[i])]
        if 0 in keep and s[0] - s[best] <= self.cfg.hypothesis_switch:
            best = 0  # the reported hypothesis stays until another beats it clearly
        self.pruned += len(hyps) - len(keep)
        holder = list(hyps)  # holder[i]: the object that holds hypothesis i's state
        if best != 0:
            self._swap(host, hyps[best])  # the host now holds the best, hyps[best] the old host
            holder[0], holder[best] = hyps[best], host
            self.switches += 1
        self.alts = [holder[i] for i in keep if i != best]
        self.scores = [float(s[best]), *(float(s[i]) for i in keep if i != best)]

    def pose_cov(self, host: _LineSmoother) -> NDArray:
        """(3, 3) the reported pose's covariance (map frame): while several hypotheses live, the
        second moment about the reported pose of their mixture, each weighted by its likelihood
        ``exp(-score / 2)`` (scores of the last pruning): ``sum_i w_i (P_i + d_i d_i^T)``,
        ``d_i`` the hypothesis's pose minus the reported one (heading wrapped); else the
        reported hypothesis's own. With ``hypothesis_mixture_cov`` false always its own."""
        if not (self.alts and self.cfg.hypothesis_mixture_cov):
            return host.pose_cov.copy()
        hyps = [host, *self.alts]
        sc = np.asarray(self.scores[:len(hyps)])
        w = np.exp(-0.5 * (sc - sc.min()))
        w /= w.sum()
        P = np.zeros((3, 3))
        for wi, h in zip(w, hyps, strict=True):
            d = h.pose - host.pose
            d[2] = wrap_angle(d[2])
            P += wi * (h.pose_cov + np.outer(d, d))
        return 0.5 * (P + P.T)

    def _swap(self, host: _LineSmoother, other: _LineSmoother) -> None:
        """Exchange the states of ``host`` and ``other``; the host keeps the trajectory it
        reported (its last pose now the new best's) and this manager."""
        reported = host._trajectory
        host.__dict__, other.__dict__ = other.__dict__, host.__dict__
        host._mh, other._mh = self, None
        host._trajectory, other._trajectory = reported, list(reported)  # not shared
        reported[-1] = host.pose.copy()

    def finish(self, host: _LineSmoother) -> None:
        """At the end: the best hypothesis becomes the smoother's state, the others leave."""
        if self.alts:
            hyps = [host, *self.alts]
            best = int(np.argmin([score(h, self.cfg) for h in hyps]))
            if best:
                self._swap(host, hyps[best])
                self.switches += 1
            self.pruned += len(self.alts)
            self.alts = []

    def diagnostics(self) -> dict[str, Any]:
        """``mh_*``: weak steps branched, hypotheses kept at them, switches of the best,
        hypotheses pruned, and each branch's step, rotations tried [deg] and copies kept."""
        return {"mh_branches": len(self.branches),
                "mh_hypotheses_kept": int(sum(b["kept"] for b in self.branches)),
                "mh_switches": self.switches, "mh_pruned": self.pruned,
                "mh_branch_log": self.branches}
