"""``submap``: EKF sub-map SLAM with sequential map joining (Tardós et al., 2002).

A local map is an EKF-SLAM (:class:`~linesam.backends.line_ekf.LineEKF`) started at the current
vehicle pose, which is its base frame: the local vehicle pose starts at the origin with zero
uncertainty, and the local lines are in the base frame. A local map is closed when it holds
``max_lines`` lines or the vehicle has travelled ``max_distance`` metres in it; it is then joined
into the global map, whose state is ``(base pose in the map frame, global lines)``:

1. stack the global and the local state (independent: block-diagonal covariance);
2. take the local lines to the map frame through ``g`` at the base pose and the vehicle pose
   through ``base (+) local pose`` (first-order covariance transform);
3. match the transformed local lines to global lines (individual compatibility of their
   difference, on the manifold, gated at ``join_gate_probability``; then ``join_method``:
   joint compatibility branch and bound over the stacked differences, the default, or global
   nearest neighbour, or any registered associator) and impose each match as an exact
   constraint (EKF update with zero-noise innovation), then drop the local copy. Individual
   compatibility alone lets the several near-parallel tangent lines of a curved wall pair with
   the wrong neighbour, each pair plausible but not all together; the joint test rejects such
   sets. A local line that the curvature test found curved (it split off a landmark,
   :meth:`Extents.record_splits`) matches
   no global line and a global line made from one takes no local line: tangents of a curve
   are not one line, and an exact equality constraint between them biases the map and the
   pose (on the arena's ``slam`` condition, 50 seeds: mean NEES 4.12 -> 3.81).

Extents: the local map keeps its lines' observed extents in its base frame
(:class:`~linesam.backends.slam_association.Extents`, for its extent-aware association); a join
takes them to the map frame with the base pose's estimate, and a matched global line's extent
takes the extremes of both, so the global map reports every line's observed extent.

A single odometry step longer than ``close_on_move`` (a relocation) first closes the local map
and applies the step to the global map's base pose, so the next local map starts there; not
at a step with a compass reading, which then corrects the relocation's heading in the local map
(the base's heading is never updated by the compass).

A compass heading, where the data has one, updates the local map as ``psi - base heading``
with the base's heading variance added to the observation's (an approximation: the
correlation of the base with the global map is ignored).

After every step :meth:`SubmapSLAM.estimate` returns the join of the global map and the open
local map (computed on a copy, not stored), so per-step evaluation sees the global result. It
needs only the joined state, the pose block and the lines' diagonal blocks, so it forms a few
columns of the stacked covariance (:class:`_Stacked`) and never the whole joined covariance:
O(global lines) per step plus the matching, the same numbers as the full join to 1e-11
(tested). ``benchmarks/bench_slam.py`` corridor, 800 steps, 390 lines at the end (CPU, loaded
machine): 36 s -> 15 s with JCBB, 20 s -> 6.6 s with GNN.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.association import Hypotheses, JointModel, associator, inv2
from linesam.association.config import Method
from linesam.backends.base import Context, Estimate, Estimator, register
from linesam.backends.line_ekf import LineEKF
from linesam.backends.motion import motion
from linesam.backends.slam_association import Extents, segments_to_map
from linesam.backends.slam_common import (
    OnlineMerge,
    SLAMConfig,
    map_estimate,
    odometry_of,
    pose_estimate,
    process_with_extents,
    vehicle_measurements,
)
from linesam.config import Range, Tunable
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.footprint import merge_extent
from linesam.geometry.lines import align_to
from linesam.geometry.transforms import g
from linesam.steps import Step

CONSTRAINT_VARIANCE = 1e-10  # numerical stand-in for an exact equality constraint


@dataclass(frozen=True)
class SubmapConfig(SLAMConfig):
    """``max_lines``, ``max_distance`` [m]: when to close a local map; ``join_gate_probability``:
    chi-square gate for matching lines shared by the global and a local map; ``join_method``:
    the associator that matches them, a registered name ("jcbb", joint compatibility branch and
    bound, the default; "gnn", individual compatibility and global nearest neighbour; "nn");
    ``close_on_move`` [m]: a single odometry step longer than this (a
    relocation, e.g. the arena's return to the origin) first closes the local map and moves the
    global map's base pose, so the new local map starts at the relocated pose: a young local
    map with a few lines cannot resolve the relocation's heading uncertainty itself (in the
    arena a curved wall's facet lines then alias under a rotation about the wall's centre),
    the join matches all of its lines jointly instead (0: never, the default, chosen in-sample:
    linesam.evaluation.seed_roles). Measured on the
    arena (``--steps 2000 --seed 0``): with the arc's lines following what is seen (the
    ``slam`` condition) 0 keeps the sub-map filter at 0.33 m ATE and 2 m makes it diverge
    (join 28, heading +35 deg); with ``arc_lines = "facets"`` it is the other way round (0:
    diverges at join 40, a young local map mis-associates facets after a return to the origin;
    2 m: 0.21 m). On ``slam_no_arc`` 2 m raises the 50-seed mean NEES from 3.40 to 3.55."""

    max_lines: Annotated[int, Range(1, 100_000), Tunable(4, 30)] = 10
    max_distance: Annotated[float, Range(1e-3, 1e6), Tunable(5.0, 40.0, "log")] = 15.0
    join_gate_probability: Annotated[float, Range(0.5, 1 - 1e-12),
                                     Tunable(0.9, 0.9999, "log1m")] = 0.99
    join_method: Method = "jcbb"
    close_on_move: Annotated[float, Range(0.0, 1e6)] = 0.0  # m; 0: never


@dataclass
class GlobalMap:
    """``x = (base pose, lines)`` in the map frame with covariance ``P``; ``ids`` per line;
    ``curved`` per line: it came from a local line with a curvature model error (``None``:
    none has); ``ends`` (K, 2, 2) per line the measured end points of its observed part, map
    frame (NaN: unknown; ``None``: none known), the extremes of its local lines' extents."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]
    ids: NDArray[np.int64]
    curved: NDArray[np.bool_] | None = None
    ends: NDArray[np.float64] | None = None

    def end_points(self) -> NDArray[np.float64]:
        """(K, 2, 2) :attr:`ends`, NaN where unknown."""
        k = (len(self.x) - 3) // 2
        return np.full((k, 2, 2), np.nan) if self.ends is None else self.ends


class _Stacked:
    """The stacked state ``y = (vehicle pose, global lines, local lines in the map frame)`` of a
    join and its covariance ``P = A P_G A^T + E P_L' E^T``, kept implicit: ``A`` (ny, nG) takes
    the global state (base pose, lines) to ``y`` (pose through ``F``, global lines unchanged,
    local lines through ``J_x`` of ``g``), ``P_L'`` is the local map's covariance taken through
    ``G`` and ``g``'s line Jacobians, ``E`` places it on the pose and local-line rows. Columns
    of ``P`` cost O(ny) each, so a join that needs only a few of them and the diagonal blocks
    (the per-step estimate) is O(ny), not O(ny^2)."""

    def __init__(self, glob: GlobalMap, local: LineEKF) -> None:
        self.nG, nL = len(glob.x), len(local.x)
        self.LG, self.LL = (self.nG - 3) // 2, (nL - 3) // 2
        base = glob.x[:3]
        pose, self.F, G = motion(base, local.x[:3])
        tr = g(base, local.x[3:].reshape(-1, 2), signed=True) if self.LL else None
        self.ny = self.nG + 2 * self.LL
        self.y = np.concatenate([pose, glob.x[3:], tr.line.ravel() if self.LL else []])
        self.Jx = tr.J_pose.reshape(-1, 3) if self.LL else np.zeros((0, 3))
        self.PG = glob.P
        # P_L' = B P_L B^T: the pose depends on the local pose (G), local lines on themselves
        B = np.zeros((3 + 2 * self.LL, nL))
        B[:3, :3] = G
        for k in range(self.LL):
            B[3 + 2 * k:5 + 2 * k, 3 + 2 * k:5 + 2 * k] = tr.J_line[k]
        self.PL = B @ local.P @ B.T
        self.idx = np.r_[0:3, self.nG:self.ny]  # rows of y that P_L' lives on
        self._at = np.full(self.ny, -1)
        self._at[self.idx] = np.arange(len(self.idx))

    def rows(self, M: NDArray) -> NDArray:
        """``A M`` for ``M`` (nG, k)."""
        out = np.empty((self.ny, M.shape[1]))
        out[:3] = self.F @ M[:3]
        out[3:self.nG] = M[3:self.nG]
        out[self.nG:] = self.Jx @ M[:3]
        return out

    def full(self) -> NDArray:
        P = self.rows(self.rows(self.PG).T).T
        P[np.ix_(self.idx, self.idx)] += self.PL
        return P

    def cols(self, C: NDArray) -> NDArray:
        """``P[:, C]`` (ny, len(C))."""
        C = np.asarray(C, dtype=np.int64)
        # P_G A[C]^T column by column: rows C of A touch the base pose (F, J_x) or one line
        M = np.empty((self.nG, len(C)))
        pose, glob, loc = C < 3, (C >= 3) & (C < self.nG), C >= self.nG
        M[:, pose] = self.PG[:, :3] @ self.F[C[pose]].T
        M[:, glob] = self.PG[:, C[glob]]
        M[:, loc] = self.PG[:, :3] @ self.Jx[C[loc] - self.nG].T
        out = self.rows(M)
        k = self._at[C]
        has = k >= 0
        if has.any():
            out[np.ix_(self.idx, np.flatnonzero(has))] += self.PL[:, k[has]]
        return out

    def diag_blocks(self) -> tuple[NDArray, NDArray]:
        """The pose block (3, 3) and every line's (L, 2, 2) diagonal block of ``P``."""
        PG, F = self.PG, self.F
        Ppose = F @ PG[:3, :3] @ F.T + self.PL[:3, :3]
        gl = np.stack([PG[3 + 2 * b:5 + 2 * b, 3 + 2 * b:5 + 2 * b] for b in range(self.LG)]) \
            if self.LG else np.zeros((0, 2, 2))
        if self.LL:
            J = self.Jx.reshape(-1, 2, 3)
            lo = J @ PG[:3, :3] @ np.swapaxes(J, -1, -2)
            lo = lo + np.stack([self.PL[3 + 2 * a:5 + 2 * a, 3 + 2 * a:5 + 2 * a]
                                for a in range(self.LL)])
        else:
            lo = np.zeros((0, 2, 2))
        return Ppose, np.concatenate([gl, lo])


def _match(st: _Stacked, gate_probability: float, method: str,
           keep_apart: NDArray | None = None, glob_curved: NDArray | None = None):
    """Matches of the local lines to global lines: ``(matched (LL,), diff, T)`` with
    ``diff`` (LL, LG, 2) the differences on the manifold and ``T`` (LL, LG, 2, 2) the chart
    flips of the local lines. ``keep_apart`` (LL,) / ``glob_curved`` (LG,): lines that pair
    with no line (see :func:`join`)."""
    nG, LG, LL = st.nG, st.LG, st.LL
    matched = np.full(LL, -1)
    if not (LG and LL):
        return matched, None, None
    y = st.y
    gl = y[3:nG].reshape(-1, 2)
    ll = y[nG:].reshape(-1, 2)
    al, flip = align_to(gl[None, :, :], ll[:, None, :])  # (LL, LG, 2)
    diff = np.stack([al[..., 0] - gl[None, :, 0], angle_diff(al[..., 1], gl[None, :, 1])], -1)
    _, blocks = st.diag_blocks()
    Pbb, Paa = blocks[:LG], blocks[LG:]
    # cross blocks local line a - global line b: only through the base pose
    Pab = (st.Jx @ st.PG[:3, 3:nG]).reshape(LL, 2, LG, 2).transpose(0, 2, 1, 3)
    T = np.where(flip[..., None, None], np.diag([-1.0, 1.0]), np.eye(2))
    C = (T @ Paa[:, None] @ T + Pbb[None] - T @ Pab - np.swapaxes(Pab, -1, -2) @ T)
    C_inv, det = inv2(C)
    d2 = np.where(det > 0, np.einsum("abi,abij,abj->ab", diff, C_inv, diff), np.inf)
    if keep_apart is not None:  # a curved line pairs with no line
        d2[keep_apart] = np.inf
        if glob_curved is not None:
            d2[:, glob_curved] = np.inf
    def joint_model(pairs: NDArray) -> JointModel:
        """The differences of every candidate pair ``(a, b)`` and their covariance, from the
        covariance among the lines that can pair at all (local lines with a candidate and
        their candidates): the rows of ``H`` are ``T_ab`` on local line ``a`` and ``-I`` on
        global line ``b``."""
        pa, pb = pairs[:, 0], pairs[:, 1]
        la, gb = np.unique(pa), np.unique(pb)
        U = np.concatenate([(nG + 2 * la[:, None] + np.arange(2)).ravel(),
                            (3 + 2 * gb[:, None] + np.arange(2)).ravel()])
        PU = st.cols(U)[U]
        pos = np.full(st.ny, -1)
        pos[U] = np.arange(len(U))
        two = np.arange(2)
        H = np.zeros((2 * len(pa), len(U)))
        r2 = 2 * np.arange(len(pa))[:, None] + two  # (Np, 2) rows of each pair
        ca, cb = pos[nG + 2 * pa[:, None] + two], pos[3 + 2 * pb[:, None] + two]  # (Np, 2)
        for i in range(2):
            for j in range(2):
                H[r2[:, i], ca[:, j]] = T[pa, pb, i, j]
            H[r2[:, i], cb[:, i]] = -1.0
        return JointModel(pairs, diff[pa, pb].ravel(), H @ PU @ H.T)

    hyp = Hypotheses(d2, d2, gate_probability, gate_probability, joint_model)
    return associator(method).assign(hyp), diff, T


def join(glob: GlobalMap, local: LineEKF, gate_probability: float, next_id: int,
         method: str = "jcbb", keep_apart: NDArray | None = None, full: bool = True,
         local_ends: NDArray | None = None):
    """Sequential map joining of ``local`` (base = ``glob``'s pose) into ``glob``; ``method``
    "jcbb" or "gnn" matches the lines (see the module docstring). ``keep_apart`` (LL,) bool:
    curved local lines (a curvature model error, :meth:`Extents.curvature`), matched to no
    global line (they join as new lines and stay ``curved`` in the global map, which then
    takes no local line either). ``local_ends`` (LL, 2, 2): the local lines' measured end
    points in the base frame (:attr:`Extents.ends`; ``None``: unknown), taken to the map frame
    with the base pose's estimate; a matched global line's extent takes the extremes of both
    (:func:`_joined_ends`).

    ``full``: returns ``(GlobalMap, next_id)``, the joined state with its whole covariance
    (O(n_global^2)). Otherwise ``(x, pose block, line blocks, ids, ends)`` of the joined
    state, all equal to the full join's, from a few columns of the stacked covariance
    (O(n_global) plus the matching): what the per-step estimate needs.
    """
    st = _Stacked(glob, local)
    nG, ny = st.nG, st.ny
    glob_curved = np.zeros(st.LG, bool) if glob.curved is None else np.asarray(glob.curved, bool)
    if keep_apart is not None:
        keep_apart = np.asarray(keep_apart, bool)
    matched, diff, T = _match(st, gate_probability, method, keep_apart, glob_curved)
    pairs = [(a, int(b)) for a, b in enumerate(matched) if b >= 0]
    y = st.y
    P = st.full() if full else None
    Ppose, blocks = (None, None) if full else st.diag_blocks()
    if pairs:
        Hc = np.zeros((2 * len(pairs), 4 * len(pairs)))  # H on its own columns Cp
        Cp = np.zeros(4 * len(pairs), dtype=np.int64)
        v = np.zeros(2 * len(pairs))
        for r, (a, b) in enumerate(pairs):
            Cp[4 * r:4 * r + 4] = [nG + 2 * a, nG + 2 * a + 1, 3 + 2 * b, 4 + 2 * b]
            Hc[2 * r:2 * r + 2, 4 * r:4 * r + 2] = T[a, b]
            Hc[2 * r:2 * r + 2, 4 * r + 2:4 * r + 4] = -np.eye(2)
            v[2 * r:2 * r + 2] = -diff[a, b]
        PC = P[:, Cp] if full else st.cols(Cp)
        PHt = PC @ Hc.T
        S = Hc @ PHt[Cp] + CONSTRAINT_VARIANCE * np.eye(len(v))
        K = np.linalg.solve(S, PHt.T).T
        y = y + K @ v
        if full:
            P = P - K @ PHt.T
            P = 0.5 * (P + P.T)
        else:
            Kp, Hp = K[:3], PHt[:3]
            Ppose = Ppose - Kp @ Hp.T
            Kl, Hl = K[3:].reshape(-1, 2, K.shape[1]), PHt[3:].reshape(-1, 2, K.shape[1])
            blocks = blocks - Kl @ np.swapaxes(Hl, -1, -2)
    keep = np.ones(ny, dtype=bool)
    for a, b in enumerate(matched):
        if b >= 0:
            keep[nG + 2 * a:nG + 2 * a + 2] = False
    n_new = int((matched < 0).sum())
    new_ids = np.arange(next_id, next_id + n_new, dtype=np.int64)
    y = y[keep]
    y[2] = wrap_angle(y[2])
    y[4::2] = wrap_angle(y[4::2])
    out_ids = np.concatenate([glob.ids, new_ids])
    ends_in_map = segments_to_map(glob.x[:3], np.full((st.LL, 2, 2), np.nan)
                                  if local_ends is None else np.asarray(local_ends, float))
    ends = _joined_ends(y[3:].reshape(-1, 2), glob.end_points(), ends_in_map, matched)
    if not full:
        keep_lines = keep[3::2]
        blocks = blocks[keep_lines]
        return (y, 0.5 * (Ppose + Ppose.T), 0.5 * (blocks + np.swapaxes(blocks, -1, -2)),
                out_ids, ends)
    P = P[np.ix_(keep, keep)]
    curved = None
    if keep_apart is not None or glob.curved is not None:
        local_curved = np.zeros(st.LL, bool) if keep_apart is None else keep_apart
        curved = np.concatenate([glob_curved, local_curved[matched < 0]])
    return GlobalMap(y, 0.5 * (P + P.T), out_ids, curved, ends), next_id + n_new


def _joined_ends(lines: NDArray, glob_ends: NDArray, local_ends: NDArray, matched: NDArray
                 ) -> NDArray:
    """(K, 2, 2) extents of the joined map's ``lines`` (K, 2; the global lines, then the
    unmatched local ones): each global line's ``glob_ends`` (LG, 2, 2) and the ``local_ends``
    (LL, 2, 2) of the local line ``matched`` to it, or an unmatched local line's own, all map
    frame; the extremes of those points projected onto the line (NaN: none known)."""
    lg = len(glob_ends)
    pts = np.full((len(lines), 4, 2), np.nan)
    pts[:lg, :2] = glob_ends
    pts[lg:, :2] = local_ends[matched < 0]
    for a in np.flatnonzero(matched >= 0):  # one local line per global line (an assignment)
        pts[matched[a], 2:] = local_ends[a]
    return merge_extent(lines, pts)


@register
class SubmapSLAM(Estimator):
    name = "submap"
    description = "EKF sub-map SLAM with sequential map joining"
    Config = SubmapConfig

    def __init__(self, config: SubmapConfig, context: Context) -> None:
        super().__init__(config, context)
        self.glob = GlobalMap(np.asarray(context.initial_pose, float).copy(),
                              np.asarray(context.initial_pose_cov, float).copy(),
                              np.zeros(0, dtype=np.int64))
        self.merge = OnlineMerge(config)
        self._new_local()
        self._next_id = 0
        self._step = -1
        self._nis = (None, 0)
        self.n_joins = 0

    def _new_local(self) -> None:
        self.local = LineEKF(np.zeros(3), np.zeros((3, 3)))
        self.extents = Extents()  # of the local map's lines, in its base frame
        self.merge.reset()  # merges happen inside the local map
        self.travelled = 0.0

    def _predict_base(self, u: NDArray, Q: NDArray) -> None:
        """Odometry ``u`` (vehicle frame) of covariance ``Q`` applied to the global map's base
        pose (the vehicle, once the local map is joined): ``P <- A P A^T + G Q G^T`` with
        ``A = diag(F, I)``."""
        x, P = self.glob.x.copy(), self.glob.P.copy()
        x[:3], F, G = motion(x[:3], u)
        x[2] = wrap_angle(x[2])
        P[:3] = F @ P[:3]
        P[:, :3] = P[:, :3] @ F.T
        P[:3, :3] += G @ Q @ G.T
        self.glob = GlobalMap(x, 0.5 * (P + P.T), self.glob.ids, self.glob.curved,
                              self.glob.ends)

    def _global_pose(self) -> tuple[NDArray, NDArray]:
        pose, F, G = motion(self.glob.x[:3], self.local.x[:3])
        P = F @ self.glob.P[:3, :3] @ F.T + G @ self.local.P[:3, :3] @ G.T
        return pose, 0.5 * (P + P.T)

    def step(self, step: Step) -> None:
        self._step = step.index
        odo = odometry_of(step)
        c = self.config
        if odo is not None:
            move = float(np.hypot(*odo[0][:2]))
            compass = step.heading is not None and c.use_heading
            if 0 < c.close_on_move < move and not compass:  # a compass fixes it locally
                if self.local.n_lines or np.any(self.local.x[:3]):
                    self.glob, self._next_id = join(self.glob, self.local,
                                                    c.join_gate_probability, self._next_id,
                                                    c.join_method, self._curved(),
                                                    local_ends=self.extents.ends)
                    self.n_joins += 1
                    self._new_local()
                self._predict_base(*odo)
            else:
                self.local.predict(*odo)
                self.travelled += move
        # the predicted heading variance (local frame), before the compass
        self.merge.apply(self.local, self.extents, float(self.local.P[2, 2]), step.index)
        if step.heading is not None and self.config.use_heading:
            # compass in the local frame: psi - base heading; the base's heading variance is
            # added as independent noise (its correlation with the global map is ignored)
            psi, sigma = step.heading
            self.local.update_heading(float(psi - self.glob.x[2]),
                                      float(np.sqrt(sigma**2 + self.glob.P[2, 2])), step.index)
        vehicle_measurements(step)  # checked finite
        n_before = self.local.n_lines
        nis, dof, asg = process_with_extents(self.local, self.extents, step,
                                             self.config.association)
        self._nis = (nis, dof)
        self.merge.observe(asg, n_before, self.local.n_lines)
        if self.local.n_lines >= c.max_lines or self.travelled >= c.max_distance:
            self.glob, self._next_id = join(self.glob, self.local, c.join_gate_probability,
                                            self._next_id, c.join_method, self._curved(),
                                            local_ends=self.extents.ends)
            self.n_joins += 1
            self._new_local()
        self._trajectory.append(self._global_pose()[0])

    def joined(self) -> GlobalMap:
        """The global map joined with the open local map (the current global result)."""
        if self.local.n_lines == 0 and not np.any(self.local.x[:3]):
            return self.glob
        c = self.config
        gm, _ = join(self.glob, self.local, c.join_gate_probability, self._next_id,
                     c.join_method, self._curved(), local_ends=self.extents.ends)
        return gm

    def _curved(self) -> NDArray | None:
        """(LL,) the local lines with a curvature model error (:meth:`Extents.curvature`)."""
        test = self.config.association.curvature_test()
        if test is None or test.inflation < 0 or self.local.n_lines == 0:
            return None
        lines = self.local.x[3:].reshape(-1, 2)
        k = min(len(lines), len(self.extents))
        out = np.zeros(len(lines), dtype=bool)
        out[:k] = self.extents.kappa[:k] > 0
        return out

    def estimate(self) -> Estimate:
        """The join of the global map and the open local map, formed from a few columns of the
        stacked covariance (O(global map), the same numbers as :meth:`joined`)."""
        if self.local.n_lines == 0 and not np.any(self.local.x[:3]):
            return pose_estimate(self._step, self.glob.x, self.glob.P, self.glob.ids,
                                 self.glob.end_points(), *self._nis)
        c = self.config
        x, Ppose, blocks, ids, ends = join(self.glob, self.local, c.join_gate_probability,
                                           self._next_id, c.join_method, self._curved(),
                                           full=False, local_ends=self.extents.ends)
        return Estimate(self._step, map_estimate(x[3:], blocks, ids, ends), x[:3].copy(), Ppose,
                        *self._nis)

    def result(self):
        r = super().result()
        r.diagnostics["local_maps_joined"] = self.n_joins
        r.diagnostics["online_merges"] = len(self.merge.merged)  # inside local maps
        return r
