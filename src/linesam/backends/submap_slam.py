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
   nearest neighbour) and impose each match as an exact constraint (EKF update with zero-noise
   innovation), then drop the local copy. Individual compatibility alone lets the several
   near-parallel tangent lines of a curved wall pair with the wrong neighbour, each pair
   plausible but not all together; the joint test rejects such sets. A local line that the
   curvature test found curved (it split off a landmark, :meth:`Extents.note_splits`) matches
   no global line and a global line made from one takes no local line: tangents of a curve
   are not one line, and an exact equality constraint between them biases the map and the
   pose (on the arena's ``slam`` condition, 50 seeds: mean NEES 4.12 -> 3.81).

A single odometry step longer than ``close_on_move`` (a relocation) first closes the local map
and applies the step to the global map's base pose, so the next local map starts there; not
at a step with a compass reading, which then corrects the relocation's heading in the local map
(the base's heading is never updated by the compass).

A compass heading, where the data has one, updates the local map as ``psi - base heading``
with the base's heading variance added to the observation's (an approximation: the
correlation of the base with the global map is ignored).

After every step :meth:`SubmapSLAM.estimate` returns the join of the global map and the open
local map (computed on a copy, not stored), so per-step evaluation sees the global result.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray

from linesam.backends.association import gate, inv2, nearest_neighbour
from linesam.backends.base import Context, Estimate, Estimator, register
from linesam.backends.line_ekf import LineEKF
from linesam.backends.motion import motion
from linesam.backends.slam_association import Extents, jcbb
from linesam.backends.slam_common import (
    SLAMConfig,
    odometry_of,
    pose_estimate,
    process_with_extents,
    vehicle_measurements,
)
from linesam.config import Range
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.lines import align_to
from linesam.geometry.transforms import g
from linesam.steps import Step

CONSTRAINT_VARIANCE = 1e-10  # numerical stand-in for an exact equality constraint


@dataclass(frozen=True)
class SubmapConfig(SLAMConfig):
    """``max_lines``, ``max_distance`` [m]: when to close a local map; ``join_gate_probability``:
    chi-square gate for matching lines shared by the global and a local map; ``join_method``:
    "jcbb" (joint compatibility branch and bound) or "gnn" (individual compatibility, global
    nearest neighbour); ``close_on_move`` [m]: a single odometry step longer than this (a
    relocation, e.g. the arena's return to the origin) first closes the local map and moves the
    global map's base pose, so the new local map starts at the relocated pose: a young local
    map with a few lines cannot resolve the relocation's heading uncertainty itself (in the
    arena a curved wall's facet lines then alias under a rotation about the wall's centre),
    the join matches all of its lines jointly instead (0: never, the default). Measured on the
    arena (``--steps 2000 --seed 0``): with the arc's lines following what is seen (the
    ``slam`` condition) 0 keeps the sub-map filter at 0.33 m ATE and 2 m makes it diverge
    (join 28, heading +35 deg); with ``arc_lines = "facets"`` it is the other way round (0:
    diverges at join 40, a young local map mis-associates facets after a return to the origin;
    2 m: 0.21 m). On ``slam_no_arc`` 2 m raises the 50-seed mean NEES from 3.40 to 3.55."""

    max_lines: Annotated[int, Range(1, 100_000)] = 10
    max_distance: Annotated[float, Range(1e-3, 1e6)] = 15.0
    join_gate_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.99
    join_method: Literal["jcbb", "gnn"] = "jcbb"
    close_on_move: Annotated[float, Range(0.0, 1e6)] = 0.0  # m; 0: never


@dataclass
class GlobalMap:
    """``x = (base pose, lines)`` in the map frame with covariance ``P``; ``ids`` per line;
    ``curved`` per line: it came from a local line with a curvature model error (``None``:
    none has)."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]
    ids: NDArray[np.int64]
    curved: NDArray[np.bool_] | None = None


def join(glob: GlobalMap, local: LineEKF, gate_probability: float, next_id: int,
         method: str = "jcbb", keep_apart: NDArray | None = None) -> tuple[GlobalMap, int]:
    """Sequential map joining of ``local`` (base = ``glob``'s pose) into ``glob``; ``method``
    "jcbb" or "gnn" matches the lines (see the module docstring). ``keep_apart`` (LL,) bool:
    curved local lines (a curvature model error, :meth:`Extents.curvature`), matched to no
    global line (they join as new lines and stay ``curved`` in the global map, which then
    takes no local line either).

    Cost O(n_global^2) plus the constraint update: the first-order transform exploits that only
    the pose and the local lines change, and the two maps are independent before joining.
    """
    nG, nL = len(glob.x), len(local.x)
    LG, LL = (nG - 3) // 2, (nL - 3) // 2
    base = glob.x[:3]
    pose, F, G = motion(base, local.x[:3])
    tr = g(base, local.x[3:].reshape(-1, 2), signed=True) if LL else None
    ny = nG + 2 * LL
    y = np.concatenate([pose, glob.x[3:], tr.line.ravel() if LL else []])
    Jx = tr.J_pose.reshape(-1, 3) if LL else np.zeros((0, 3))  # (2LL, 3) d local lines / base

    def rows(M: NDArray) -> NDArray:  # apply d y / d (global state) on the left
        out = np.empty((ny, M.shape[1]))
        out[:3] = F @ M[:3]
        out[3:nG] = M[3:nG]
        out[nG:] = Jx @ M[:3]
        return out

    P = rows(rows(glob.P).T).T  # A P_G A^T
    # B P_L B^T: the pose depends on the local pose (G), local lines on themselves (J_line)
    B = np.zeros((3 + 2 * LL, nL))
    B[:3, :3] = G
    for k in range(LL):
        B[3 + 2 * k:5 + 2 * k, 3 + 2 * k:5 + 2 * k] = tr.J_line[k]
    PL = B @ local.P @ B.T
    idx = np.r_[0:3, nG:ny]
    P[np.ix_(idx, idx)] += PL
    matched = np.full(LL, -1)
    glob_curved = np.zeros(LG, bool) if glob.curved is None else np.asarray(glob.curved, bool)
    if keep_apart is not None:
        keep_apart = np.asarray(keep_apart, bool)
    if LG and LL:
        gl = y[3:nG].reshape(-1, 2)
        ll = y[nG:].reshape(-1, 2)
        al, flip = align_to(gl[None, :, :], ll[:, None, :])  # (LL, LG, 2)
        diff = np.stack([al[..., 0] - gl[None, :, 0], angle_diff(al[..., 1], gl[None, :, 1])],
                        -1)
        Paa = np.stack([P[nG + 2 * a:nG + 2 * a + 2, nG + 2 * a:nG + 2 * a + 2]
                        for a in range(LL)])
        Pbb = np.stack([P[3 + 2 * b:5 + 2 * b, 3 + 2 * b:5 + 2 * b] for b in range(LG)])
        Pab = P[nG:, 3:nG].reshape(LL, 2, LG, 2).transpose(0, 2, 1, 3)  # (LL, LG, 2, 2)
        T = np.where(flip[..., None, None], np.diag([-1.0, 1.0]), np.eye(2))
        C = (T @ Paa[:, None] @ T + Pbb[None] - T @ Pab - np.swapaxes(Pab, -1, -2) @ T)
        C_inv, det = inv2(C)
        d2 = np.where(det > 0, np.einsum("abi,abij,abj->ab", diff, C_inv, diff), np.inf)
        if keep_apart is not None:  # a curved line pairs with no line
            d2[keep_apart] = np.inf
            d2[:, glob_curved] = np.inf
        ic_gate = gate(gate_probability, 2)
        if method == "jcbb":
            # per pair (a, b): the difference's rows of H, (T_ab on local line a, -I on global
            # line b), and the four state indices they act on
            Hab = np.concatenate([T, np.broadcast_to(-np.eye(2), T.shape)], axis=-1)
            two = np.arange(2)

            def joint_d2(cand: list[tuple[int, int]]) -> float:
                a, b = np.array(cand).T
                cols = np.concatenate([nG + 2 * a[:, None] + two, 3 + 2 * b[:, None] + two],
                                      axis=1).ravel()
                k = len(a)
                Pc = P[np.ix_(cols, cols)].reshape(k, 4, k, 4)
                H = Hab[a, b]  # (k, 2, 4)
                X = (H @ Pc.reshape(k, 4, 4 * k)).reshape(2 * k, k, 4).transpose(1, 0, 2)
                S = (X @ H.transpose(0, 2, 1)).transpose(1, 0, 2).reshape(2 * k, 2 * k)
                v = diff[a, b].ravel()
                try:
                    return float(v @ np.linalg.solve(S, v))
                except np.linalg.LinAlgError:
                    return np.inf
            matched = jcbb(d2 <= ic_gate, d2, joint_d2, gate_probability)
        else:
            matched = nearest_neighbour(d2, ic_gate, "gnn")
        pairs = [(a, int(b)) for a, b in enumerate(matched) if b >= 0]
        if pairs:
            H = np.zeros((2 * len(pairs), ny))
            v = np.zeros(2 * len(pairs))
            for r, (a, b) in enumerate(pairs):
                H[2 * r:2 * r + 2, nG + 2 * a:nG + 2 * a + 2] = T[a, b]
                H[2 * r:2 * r + 2, 3 + 2 * b:5 + 2 * b] = -np.eye(2)
                v[2 * r:2 * r + 2] = -diff[a, b]
            PHt = P @ H.T
            S = H @ PHt + CONSTRAINT_VARIANCE * np.eye(len(v))
            K = np.linalg.solve(S, PHt.T).T
            y = y + K @ v
            P = P - K @ PHt.T
            P = 0.5 * (P + P.T)
    keep = np.ones(ny, dtype=bool)
    for a, b in enumerate(matched):
        if b >= 0:
            keep[nG + 2 * a:nG + 2 * a + 2] = False
    n_new = int((matched < 0).sum())
    new_ids = np.arange(next_id, next_id + n_new, dtype=np.int64)
    next_id += n_new
    y = y[keep]
    y[2] = wrap_angle(y[2])
    y[4::2] = wrap_angle(y[4::2])
    P = P[np.ix_(keep, keep)]
    out_ids = np.concatenate([glob.ids, new_ids])
    curved = None
    if keep_apart is not None or glob.curved is not None:
        local_curved = np.zeros(LL, bool) if keep_apart is None else keep_apart
        curved = np.concatenate([glob_curved, local_curved[matched < 0]])
    return GlobalMap(y, 0.5 * (P + P.T), out_ids, curved), next_id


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
        self._new_local()
        self._next_id = 0
        self._step = -1
        self._nis = (None, 0)
        self.n_joins = 0

    def _new_local(self) -> None:
        self.local = LineEKF(np.zeros(3), np.zeros((3, 3)))
        self.extents = Extents()  # of the local map's lines, in its base frame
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
        self.glob = GlobalMap(x, 0.5 * (P + P.T), self.glob.ids, self.glob.curved)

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
                                                    c.join_method, self._curved())
                    self.n_joins += 1
                    self._new_local()
                self._predict_base(*odo)
            else:
                self.local.predict(*odo)
                self.travelled += move
        if step.heading is not None and self.config.use_heading:
            # compass in the local frame: psi - base heading; the base's heading variance is
            # added as independent noise (its correlation with the global map is ignored)
            psi, sigma = step.heading
            self.local.update_heading(float(psi - self.glob.x[2]),
                                      float(np.sqrt(sigma**2 + self.glob.P[2, 2])), step.index)
        vehicle_measurements(step)  # checked finite
        self._nis = process_with_extents(self.local, self.extents, step,
                                         self.config.association)
        if self.local.n_lines >= c.max_lines or self.travelled >= c.max_distance:
            self.glob, self._next_id = join(self.glob, self.local, c.join_gate_probability,
                                            self._next_id, c.join_method, self._curved())
            self.n_joins += 1
            self._new_local()
        self._trajectory.append(self._global_pose()[0])

    def joined(self) -> GlobalMap:
        """The global map joined with the open local map (the current global result)."""
        if self.local.n_lines == 0 and not np.any(self.local.x[:3]):
            return self.glob
        c = self.config
        gm, _ = join(self.glob, self.local, c.join_gate_probability, self._next_id,
                     c.join_method, self._curved())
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
        gm = self.joined()
        return pose_estimate(self._step, gm.x, gm.P, gm.ids, *self._nis)

    def result(self):
        r = super().result()
        r.diagnostics["local_maps_joined"] = self.n_joins
        return r
