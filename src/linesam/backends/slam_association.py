"""Data association for the SLAM back-ends (EKF, UKF, sub-maps; the smoothers reuse it).

Individual compatibility (IC): squared Mahalanobis distance of each measurement-landmark
innovation against a chi-square gate (2 dof). Then either nearest neighbour (``"gnn"``: global,
Hungarian; ``"nn"``: greedy) or joint compatibility branch and bound (``"jcbb"``, Neira and
Tardós 2001): the hypothesis with the most pairings whose stacked innovation is jointly
compatible (chi-square gate with 2k dof), ties broken by the smaller joint distance.
A measurement whose distance to every landmark exceeds the *new-landmark* gate starts a landmark.

Extent-aware association (:class:`Extents`): every landmark keeps the interval it has been seen
on along its line (the tangential coordinate ``s = p . (-sin theta, cos theta)`` of the measured
segments' end points, map frame). A measurement whose segment, taken to the map frame with the
predicted pose, does not overlap a landmark's interval widened by ``extent_tolerance`` metres
is not compatible with that landmark; if no other landmark takes it, it starts a landmark. So a
curved wall, whose tangents drift along it as the vehicle moves, becomes a few lines instead of
one line dragged along the curve; collinear walls far apart stay apart.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray

from linesam.backends.association import gate, nearest_neighbour
from linesam.config import ConfigSection, Range, check_range


@dataclass(frozen=True)
class AssociationConfig(ConfigSection):
    """``gate_probability``: IC/JC gate; ``new_landmark_probability``: beyond this gate of every
    landmark a measurement starts a landmark; ``method``: "gnn", "nn" or "jcbb";
    ``extent_tolerance`` [m]: how far beyond a landmark's observed extent along its line a
    measured segment may lie and still be associated with it (negative: no extent check);
    ``reject_ambiguous``: a measurement individually compatible with more than one landmark is
    neither associated nor a new landmark (dropped)."""

    gate_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.99
    new_landmark_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.9999
    method: Literal["gnn", "nn", "jcbb"] = "gnn"
    extent_tolerance: Annotated[float, Range(-1.0, 1e6)] = 3.0  # m; negative: no extent check
    reject_ambiguous: bool = False

    def validate(self, where: str) -> None:
        check_range(where, "new_landmark_probability", self.new_landmark_probability,
                    self.gate_probability, 1 - 1e-12)


JointDistance = Callable[[list[tuple[int, int]]], float]


#: joint-distance evaluations after which JCBB keeps the best hypothesis found so far (the search
#: visits the individually nearest pairings first; without pruning, n mutually compatible
#: lines took 11.5 s at n = 8, growing ~9x per line)
MAX_EVALUATIONS = 20_000


def jcbb(ic_ok: NDArray[np.bool_], d2_ic: NDArray, joint_d2: JointDistance,
         gate_probability: float) -> NDArray[np.int64]:
    """Joint compatibility branch and bound.

    ``ic_ok`` (M, L) individually compatible pairs; ``joint_d2(pairs)`` the squared Mahalanobis
    distance of the stacked innovation of ``pairs``. Returns, per measurement, the landmark or -1.
    """
    m, _ = ic_ok.shape
    best: list = [[], np.inf]
    limits = {k: gate(gate_probability, 2 * k) for k in range(1, m + 1)}
    evaluations = [0]
    # only measurements with an individually compatible landmark can pair; the others are a
    # star in every hypothesis, so the search runs over the candidates' rows alone and the bound
    # counts how many of them are left (exact: the same best hypothesis as over all rows)
    rows = [i for i in range(m) if ic_ok[i].any()]
    cands = [[int(j) for j in np.argsort(d2_ic[i]) if ic_ok[i, j]] for i in rows]
    n = len(rows)

    def beaten(n_max: int, d2: float) -> bool:
        """No completion of a branch with at most ``n_max`` pairs and joint distance >= ``d2``
        beats the best (the joint distance never decreases as pairs are added)."""
        return n_max < len(best[0]) or (n_max == len(best[0]) and d2 >= best[1])

    def recurse(k: int, pairs: list[tuple[int, int]], d2: float) -> None:
        if k == n:
            if len(pairs) > len(best[0]) or (len(pairs) == len(best[0]) and d2 < best[1]):
                best[0], best[1] = list(pairs), d2
            return
        used = {j for _, j in pairs}
        for j in cands[k]:
            if j in used:
                continue
            if beaten(len(pairs) + n - k, d2) or evaluations[0] >= MAX_EVALUATIONS:
                break
            cand = [*pairs, (rows[k], j)]
            evaluations[0] += 1
            dj = joint_d2(cand)
            if dj <= limits[len(cand)]:
                recurse(k + 1, cand, dj)
        if not beaten(len(pairs) + n - k - 1, d2):  # can the star branch still win?
            recurse(k + 1, pairs, d2)

    recurse(0, [], 0.0)
    out = np.full(m, -1, dtype=np.int64)
    for i, j in best[0]:
        out[i] = j
    return out


def associate(d2: NDArray, joint_d2: JointDistance, cfg: AssociationConfig,
              allowed: NDArray[np.bool_] | None = None):
    """Pairs and new-landmark flags from the IC matrix ``d2`` (M, L); ``allowed`` (M, L), if
    given, removes pairs (e.g. :meth:`Extents.allowed`) before anything else.

    Returns ``(assigned (M,), new (M,) bool)``: assigned landmark or -1, and whether an
    unassigned measurement is far enough from every landmark to start one.
    """
    m, n = d2.shape
    if allowed is not None and n:
        d2 = np.where(allowed, d2, np.inf)
    ic_gate = gate(cfg.gate_probability, 2)
    if n == 0:
        return np.full(m, -1, dtype=np.int64), np.ones(m, dtype=bool)
    if cfg.method == "jcbb":
        assigned = jcbb(d2 <= ic_gate, d2, joint_d2, cfg.gate_probability)
    else:
        assigned = nearest_neighbour(d2, ic_gate, cfg.method)
    new = (assigned < 0) & (d2.min(axis=1) > gate(cfg.new_landmark_probability, 2))
    if cfg.reject_ambiguous:
        assigned = np.where((d2 <= ic_gate).sum(axis=1) > 1, -1, assigned)
    return assigned, new


def _tangential(lines: NDArray, points: NDArray) -> NDArray:
    """``s`` of map-frame points (..., 2) along each line (L, 2): ``(M, 2, L)`` from
    points (M, 2, 2)."""
    t = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=-1)  # (L, 2)
    return np.einsum("mpi,li->mpl", points, t)


def segments_to_map(pose: NDArray, segments_vehicle: NDArray) -> NDArray:
    """Vehicle-frame segment end points (M, 2, 2) to the map frame with ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    Rm = np.array([[c, -s], [s, c]])
    return segments_vehicle @ Rm.T + np.asarray(pose[:2])


class Extents:
    """Observed extent of each landmark along its line (see the module docstring).

    ``ends`` (L, 2, 2): the two extreme measured end points of each landmark, map frame (NaN:
    not known yet). They are projected onto the landmark's current line whenever used, so the
    extent follows the estimate (and a wrapped theta changes nothing). Landmarks are indexed as
    in the estimator's state and only ever appended.
    """

    def __init__(self) -> None:
        self.ends = np.zeros((0, 2, 2))

    def __len__(self) -> int:
        return len(self.ends)

    def _interval(self, lines: NDArray) -> tuple[NDArray, NDArray]:
        t = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=-1)  # (L, 2)
        d = np.einsum("lpi,li->lp", self.ends[: len(lines)], t)  # own end points, own line
        return d.min(axis=1), d.max(axis=1)

    def allowed(self, lines: NDArray, pose: NDArray, segments_vehicle: NDArray,
                tolerance: float) -> NDArray[np.bool_] | None:
        """(M, L): the measured segment overlaps the landmark's extent widened by
        ``tolerance``; ``None`` when the check is off (``tolerance < 0``)."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        if tolerance < 0 or len(lines) == 0 or len(segments_vehicle) == 0:
            return None
        k = min(len(lines), len(self.ends))
        out = np.ones((len(segments_vehicle), len(lines)), dtype=bool)
        if k == 0:
            return out
        s = _tangential(lines[:k], segments_to_map(pose, segments_vehicle))  # (M, 2, k)
        smin, smax = s.min(axis=1), s.max(axis=1)  # (M, k)
        lo, hi = self._interval(lines[:k])
        with np.errstate(invalid="ignore"):
            ok = (smax >= lo[None] - tolerance) & (smin <= hi[None] + tolerance)
        unknown = ~np.isfinite(smin) | ~np.isfinite(lo)[None]
        out[:, :k] = ok | unknown
        return out

    def add(self, n: int = 1) -> None:
        self.ends = np.concatenate([self.ends, np.full((n, 2, 2), np.nan)])

    def extend(self, lines: NDArray, pose: NDArray, segments_vehicle: NDArray,
               pairs: list[tuple[int, int]]) -> None:
        """Widen landmark ``j``'s extent by measurement ``i``'s segment for each pair."""
        if not pairs:
            return
        lines = np.asarray(lines, float).reshape(-1, 2)
        pts = segments_to_map(pose, segments_vehicle)
        for i, j in pairs:
            cand = np.concatenate([self.ends[j], pts[i]])
            cand = cand[np.all(np.isfinite(cand), axis=1)]
            if len(cand) == 0:
                continue
            t = np.array([-np.sin(lines[j, 1]), np.cos(lines[j, 1])])
            s = cand @ t
            self.ends[j] = cand[[int(np.argmin(s)), int(np.argmax(s))]]

    def endpoints(self, lines: NDArray) -> NDArray:
        """(L, 2, 2) map-frame end points of each landmark's observed part on its current
        line (NaN if unknown)."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        k = len(lines)
        if k == 0:
            return np.zeros((0, 2, 2))
        ends = np.full((k, 2, 2), np.nan)
        m = min(k, len(self.ends))
        n = np.stack([np.cos(lines[:, 1]), np.sin(lines[:, 1])], axis=-1)
        t = np.stack([-n[:, 1], n[:, 0]], axis=-1)
        foot = lines[:, :1] * n
        if m:
            lo, hi = self._interval(lines[:m])
            ends[:m] = np.stack([foot[:m] + lo[:, None] * t[:m],
                                 foot[:m] + hi[:, None] * t[:m]], axis=1)
        return ends
