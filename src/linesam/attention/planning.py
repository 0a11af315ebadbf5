"""A policy that plans: the pan sequence over a few steps that most reduces the joint entropy.

``plan`` looks ``horizon`` steps ahead, or as many as the head needs to turn to the farthest
bearing and ping there (:func:`reach_steps`: 7 at 30 deg per step), if more. Its candidates
are target bearings every half field of view (or half the pan rate, if smaller) around the
vehicle; the head turns towards a target at
most the pan rate per step, so each target gives a pan sequence ``pan_1 .. pan_H`` reachable
under the rate limit. The vehicle is assumed to repeat the coming step's odometry over the
horizon (the only motion the policy knows).

Along each sequence the expected information is accumulated in information form, with the
estimate's pose covariance ``P`` (3x3, map frame) and each local-map line's covariance
``Sigma_s`` (2x2, ``(rho, theta)`` map frame), neglecting their cross-covariances (the estimate
does not carry them):

* before step ``j``'s ping, the pose covariance grows by the odometry covariance rotated into
  the map frame;
* a segment ``s`` is observed at step ``j`` with weight ``v = w_ov`` (the overlap weight of
  :func:`~linesam.attention.salience.segment_weights` at the pan ``pan_j``, in the vehicle frame
  of step ``j``: the share of a line fit's support inside the ping's view, 0..1);
* pose: ``P^-1 += sum_s v J_s^T (R + J_l Sigma_s J_l^T)^-1 J_s``; line: ``Sigma_s^-1 += v
  J_l^T (R + J_s P J_s^T)^-1 J_l``, with ``J_s``, ``J_l`` the Jacobians of the observation
  model ``h`` (:mod:`linesam.geometry.transforms`) and ``R`` the sonar's line noise;
* the gain is ``0.5 (log det P - log det P')`` plus ``map_weight`` times the same for every
  line [nats]: the D-optimal criterion of the block-diagonal joint covariance.

The sequence with the largest gain is chosen and its first pan is pinged (receding horizon).
Full scans follow the salience policy's rule (an empty local map, nothing to gain, or a sparse
local map once per :meth:`~linesam.attention.policies.SaliencePolicy.rescan_interval`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.attention.local_map import LocalMap, local_map
from linesam.attention.policies import Decision, SaliencePolicy, register_policy
from linesam.attention.salience import SensorLimits, pan_step, segment_weights
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import compose, h, transform_point_to_vehicle
from linesam.steps import Odometry


def candidate_targets(limits: SensorLimits) -> NDArray[np.float64]:
    """Target bearings [rad, vehicle frame] every ``min(fov, pan rate) / 2``, inside the pan
    limits."""
    inc = 0.5 * min(limits.fov, limits.pan_rate)
    if limits.continuous:
        n = int(np.ceil(2 * np.pi / inc - 1e-9))
        return -np.pi + 2 * np.pi * np.arange(n) / n
    n = int(np.ceil(2 * limits.pan_limit / inc - 1e-9)) + 1
    return np.linspace(-limits.pan_limit, limits.pan_limit, n)


def pan_sequences(limits: SensorLimits, current: float, targets: NDArray, horizon: int
                  ) -> NDArray[np.float64]:
    """(T, H) pans [rad]: from ``current`` towards each target by at most the pan rate per step."""
    out = np.empty((len(targets), horizon))
    pan = np.full(len(targets), float(current))
    for j in range(horizon):
        move = np.clip(pan_step(limits, pan, targets), -limits.pan_rate, limits.pan_rate)
        pan = pan + move
        pan = wrap_angle(pan) if limits.continuous else np.clip(pan, -limits.pan_limit,
                                                                  limits.pan_limit)
        out[:, j] = pan
    return out


def reach_steps(limits: SensorLimits) -> int:
    """Steps the head needs to point at the farthest bearing, plus the ping there: the
    horizon is extended to it, so that a wall behind the vehicle is worth turning to."""
    turn = np.pi if limits.continuous else 2 * limits.pan_limit
    return int(np.ceil(turn / limits.pan_rate - 1e-9)) + 1


def _inv2(A: NDArray) -> NDArray:
    """Inverses of (..., 2, 2) matrices in closed form (numpy's inv costs 10x more here)."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    return np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[..., None, None]


def _logdet2(A: NDArray) -> NDArray:
    det = A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    return np.log(np.where(det > 0, det, np.nan))


def _logdet(A: NDArray) -> NDArray:
    sign, ld = np.linalg.slogdet(A)
    return np.where(sign > 0, ld, -np.inf)


def plan_gains(lmap: LocalMap, pose_cov: NDArray, odometry: Odometry | None,
               limits: SensorLimits, current_pan: float, meas_cov: NDArray, horizon: int,
               map_weight: float = 1.0, overlap_length: float = 2.0, extend: bool = True
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Expected entropy reduction [nats] of each candidate pan sequence (see the module
    docstring) and the sequences' first pans: two (T,) arrays. ``extend``: lengthen the
    horizon to :func:`reach_steps`."""
    targets = candidate_targets(limits)
    horizon = max(horizon, reach_steps(limits)) if extend else horizon
    pans = pan_sequences(limits, current_pan, targets, horizon)
    T, N = len(targets), len(lmap)
    if N == 0:
        return np.zeros(T), pans[:, 0]
    delta = np.zeros(3) if odometry is None else np.asarray(odometry.delta, float)
    Q = np.zeros((3, 3)) if odometry is None else np.asarray(odometry.cov, float)
    R = np.asarray(meas_cov, float)
    eye2 = 1e-12 * np.eye(2)
    P = np.broadcast_to(0.5 * (pose_cov + pose_cov.T), (T, 3, 3)).copy()
    S_l = np.broadcast_to(lmap.covs + eye2, (T, N, 2, 2)).copy()
    seg_map = None
    gain = np.zeros(T)
    pose = np.asarray(lmap.pose, float)
    for j in range(horizon):
        # each step's motion: the covariance grows by the odometry noise rotated into the map
        c, s = np.cos(pose[2]), np.sin(pose[2])
        G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        P = P + G @ Q @ G.T
        if j > 0:  # the vehicle repeats the coming step's odometry
            if seg_map is None:  # the local map's segments in the map frame, once
                c0, s0 = np.cos(lmap.pose[2]), np.sin(lmap.pose[2])
                Rot0 = np.array([[c0, -s0], [s0, c0]])
                seg_map = lmap.segments @ Rot0.T + lmap.pose[:2]
            pose = compose(pose, delta)
            seg = transform_point_to_vehicle(pose, seg_map)
        else:
            seg = lmap.segments
        unit = np.stack([np.cos(pans[:, j]), np.sin(pans[:, j])], axis=1)
        _, w_ov, _ = segment_weights(unit, seg, limits, overlap_length)
        v = np.asarray(w_ov, float)  # (T, N)
        if not np.any(v > 0):
            continue
        tr = h(pose, lmap.lines_map)
        J, Jl = tr.J_pose, tr.J_line  # (N, 2, 3), (N, 2, 2)
        Jt, Jlt = np.swapaxes(J, -1, -2), np.swapaxes(Jl, -1, -2)
        # pose update (information form), each line's uncertainty as extra noise
        S_pose = R + Jl @ S_l @ Jlt  # (T, N, 2, 2)
        info = np.einsum("tn,nij,tnjk,nkl->til", v, Jt, _inv2(S_pose), J, optimize=True)
        P_new = np.linalg.inv(np.linalg.inv(P) + info)
        P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2))
        # each line's update, the pose's uncertainty as extra noise
        S_line = R + np.einsum("nij,tjk,nkl->tnil", J, P, Jt, optimize=True)
        line_info = v[..., None, None] * (Jlt @ _inv2(S_line) @ Jl)
        S_l_new = _inv2(_inv2(S_l) + line_info)
        S_l_new = 0.5 * (S_l_new + np.swapaxes(S_l_new, -1, -2))
        g_pose = 0.5 * (_logdet(P) - _logdet(P_new))
        g_line = 0.5 * np.nan_to_num(_logdet2(S_l) - _logdet2(S_l_new), nan=0.0).sum(axis=1)
        gain += np.nan_to_num(g_pose, nan=0.0, posinf=0.0, neginf=0.0) + map_weight * \
            np.nan_to_num(g_line, nan=0.0, posinf=0.0, neginf=0.0)
        P, S_l = P_new, S_l_new
    return np.maximum(gain, 0.0), pans[:, 0]


@register_policy
class PlanningPolicy(SaliencePolicy):
    name = "plan"
    description = ("the pan sequence over `horizon` steps (under the pan-rate limit) with the "
                   "largest expected reduction of the pose's and the lines' entropy")

    _odometry: Odometry | None = None

    def choose(self, odometry: Odometry | None) -> float:
        self._odometry = odometry
        return super().choose(odometry)

    def _decide(self, pose: NDArray) -> Decision:
        lmap = local_map(self.estimate, pose, self.limits.max_range)
        if self._scan_left > 0:
            self._scan_left -= 1
            return Decision(self._scan.next(self), "scan", pose, lmap)
        e = self.estimate
        if e is None or e.pose_cov is None or len(lmap) == 0:
            return self._start_scan(pose, lmap, None)
        gains, first = plan_gains(lmap, e.pose_cov, self._odometry, self.limits, self.pan,
                                  self.meas_cov, self.cfg.horizon, self.cfg.map_weight,
                                  self.cfg.overlap_length)
        best = int(np.argmax(gains))
        if self._full_scan_due(bool(gains[best] > 0), lmap):
            return self._start_scan(pose, lmap, None)
        return Decision(float(first[best]), self.name, pose, lmap)


__all__ = ["PlanningPolicy", "candidate_targets", "pan_sequences", "plan_gains", "reach_steps"]
