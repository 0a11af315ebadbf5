"""A policy that plans: the pan sequence over a few steps that most reduces the joint entropy.

``plan`` looks ``horizon`` steps ahead, or as many as the head needs to turn to the farthest
bearing and ping there (:func:`reach_steps`: 7 at 30 deg per step), if more. Its candidates
are target bearings every half field of view (or half the pan rate, if smaller) around the
vehicle; the head turns towards a target at
most the pan rate per step, so each target gives a pan sequence ``pan_1 .. pan_H`` reachable
under the rate limit. The vehicle is assumed to repeat the coming step's odometry over the
horizon, or with ``[attention] motion = "plan"`` or "auto" to follow the commanded motion the
simulator declares (:data:`~linesam.attention.policies.PlanSource`).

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

import functools
import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from linesam.attention.local_map import LocalMap, local_map
from linesam.attention.policies import Decision, PlanSource, SaliencePolicy, register_policy
from linesam.attention.salience import SensorLimits, pan_step, segment_weights
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import h, transform_point_to_vehicle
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


@functools.lru_cache(maxsize=512)
def _candidate_sequences(limits: SensorLimits, current: float, horizon: int) -> NDArray:
    out = pan_sequences(limits, current, candidate_targets(limits), horizon)
    out.flags.writeable = False
    return out


def candidate_sequences(limits: SensorLimits, current: float, horizon: int
                        ) -> NDArray[np.float64]:
    """:func:`pan_sequences` towards every :func:`candidate_targets` bearing (T, H) [rad],
    cached per sensor, current pan and horizon (the pans a policy reaches repeat): read-only."""
    return _candidate_sequences(limits, float(current), int(horizon))


def reach_steps(limits: SensorLimits) -> int:
    """Steps the head needs to point at the farthest bearing, plus the ping there: the
    horizon is extended to it, so that a wall behind the vehicle is worth turning to."""
    turn = np.pi if limits.continuous else 2 * limits.pan_limit
    return int(np.ceil(turn / limits.pan_rate - 1e-9)) + 1


def _inv2(A: NDArray) -> tuple[NDArray, NDArray]:
    """Inverses and determinants of (..., 2, 2) matrices in closed form (numpy's inv costs
    10x more here)."""
    a, b, c, d = A[..., 0, 0], A[..., 0, 1], A[..., 1, 0], A[..., 1, 1]
    det = a * d - b * c
    r = 1.0 / det
    out = np.empty_like(A)
    out[..., 0, 0] = d * r
    out[..., 0, 1] = -b * r
    out[..., 1, 0] = -c * r
    out[..., 1, 1] = a * r
    return out, det


def _inv3(A: NDArray) -> tuple[NDArray, NDArray]:
    """Inverses and determinants of (..., 3, 3) matrices in closed form (the adjugate)."""
    a, b, c = A[..., 0, 0], A[..., 0, 1], A[..., 0, 2]
    d, e, f = A[..., 1, 0], A[..., 1, 1], A[..., 1, 2]
    g, h_, i = A[..., 2, 0], A[..., 2, 1], A[..., 2, 2]
    co = np.empty_like(A)
    co[..., 0, 0] = e * i - f * h_
    co[..., 0, 1] = c * h_ - b * i
    co[..., 0, 2] = b * f - c * e
    co[..., 1, 0] = f * g - d * i
    co[..., 1, 1] = a * i - c * g
    co[..., 1, 2] = c * d - a * f
    co[..., 2, 0] = d * h_ - e * g
    co[..., 2, 1] = b * g - a * h_
    co[..., 2, 2] = a * e - b * d
    det = a * co[..., 0, 0] + b * co[..., 1, 0] + c * co[..., 2, 0]
    return co / det[..., None, None], det


def _logdet(det: NDArray) -> NDArray:
    """``log det`` where the determinant is positive, else nan."""
    return np.log(det, out=np.full(np.shape(det), np.nan), where=det > 0)


def _sym(A: NDArray) -> NDArray:
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def plan_gains(lmap: LocalMap, pose_cov: NDArray, odometry: Odometry | None,
               limits: SensorLimits, current_pan: float, meas_cov: NDArray, horizon: int,
               map_weight: float = 1.0, overlap_length: float = 2.0, extend: bool = True,
               plan: Sequence[Odometry] | None = None
               ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Expected entropy reduction [nats] of each candidate pan sequence (see the module
    docstring) and the sequences' first pans: two (T,) arrays. ``extend``: lengthen the
    horizon to :func:`reach_steps`. ``plan``: the commanded motion of the coming steps
    (:data:`~linesam.attention.policies.PlanSource`; ``plan[0]`` the coming step's, whose
    odometry is used; past its end the last entry repeats) for the steps after the first, in
    place of the coming odometry repeated.

    Hot path (the marina's policy step): everything that does not depend on the recursion is
    computed for the whole horizon at once (the poses, the overlap weights of all ``T x H``
    pans in one :func:`segment_weights` call, the Jacobians of all ``H x N`` pose-line pairs);
    the recursion over the horizon uses batched matmuls and closed-form 2x2 / 3x3 inverses and
    determinants."""
    H = max(horizon, reach_steps(limits)) if extend else horizon
    pans = candidate_sequences(limits, current_pan, H)
    T, N = len(pans), len(lmap)
    if N == 0:
        return np.zeros(T), pans[:, 0]
    delta = np.zeros(3) if odometry is None else np.asarray(odometry.delta, float)
    Q = np.zeros((3, 3)) if odometry is None else np.asarray(odometry.cov, float)
    deltas, Qs = np.broadcast_to(delta, (H, 3)), np.broadcast_to(Q, (H, 3, 3))
    if plan is not None and len(plan) > 1:  # step j >= 1 along the commanded motion
        steps = [plan[min(j, len(plan) - 1)] for j in range(1, H)]
        deltas = np.vstack([delta, *(np.asarray(o.delta, float) for o in steps)])
        Qs = np.stack([Q, *(np.asarray(o.cov, float) for o in steps)])
    R = np.asarray(meas_cov, float)
    # the predicted poses over the horizon: the vehicle repeats the coming step's odometry,
    # or follows the plan
    poses = np.empty((H, 3))
    x, y, psi = (float(q) for q in lmap.pose)
    poses[0] = x, y, psi
    for j in range(1, H):  # compose (geometry.transforms) on floats: H - 1 tiny steps
        dx, dy, dpsi = (float(q) for q in deltas[j])
        c, s = math.cos(psi), math.sin(psi)
        x, y, psi = x + c * dx - s * dy, y + s * dx + c * dy, psi + dpsi
        poses[j] = x, y, psi
    poses[:, 2] = wrap_angle(poses[:, 2])
    # motion noise of step j rotated into the map frame (with the heading before the step)
    head = poses[np.maximum(np.arange(H) - 1, 0), 2]
    c, s = np.cos(head), np.sin(head)
    G = np.zeros((H, 3, 3))
    G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1], G[:, 2, 2] = c, -s, s, c, 1.0
    GQG = G @ Qs @ np.swapaxes(G, -1, -2)
    # the segments in each step's vehicle frame (H, N, 2, 2), the overlaps v (H, T, N)
    c0, s0 = np.cos(lmap.pose[2]), np.sin(lmap.pose[2])
    seg_map = lmap.segments @ np.array([[c0, s0], [-s0, c0]]) + lmap.pose[:2]
    seg = transform_point_to_vehicle(poses[:, None, None, :], seg_map[None])
    seg[0] = lmap.segments
    unit = np.stack([np.cos(pans.T), np.sin(pans.T)], axis=-1).reshape(H * T, 2)
    w = np.asarray(segment_weights(unit, seg.reshape(H * N, 2, 2), limits,
                                   overlap_length)[1], float).reshape(H, T, H, N)
    v_all = w[np.arange(H), :, np.arange(H), :]  # the block of each step's own segments
    tr = h(poses[:, None, :], lmap.lines_map)
    J_all, Jl_all = tr.J_pose, tr.J_line  # (H, N, 2, 3), (H, N, 2, 2)
    # the Jacobians' structure (geometry.transforms.h): J_pose = [[u0, u1, 0], [0, 0, -1]],
    # J_line = [[l0, l1], [0, 1]] (l0 = +-1); every 2x2 product below is written out on its
    # three symmetric components, each a (T, N) array
    u0, u1 = J_all[..., 0, 0], J_all[..., 0, 1]  # (H, N)
    l0, l1 = Jl_all[..., 0, 0], Jl_all[..., 0, 1]
    r00, r01, r11 = R[0, 0], 0.5 * (R[0, 1] + R[1, 0]), R[1, 1]
    P = np.broadcast_to(_sym(np.asarray(pose_cov, float)), (T, 3, 3)).copy()
    cov = lmap.covs + 1e-12 * np.eye(2)
    la = np.broadcast_to(cov[:, 0, 0], (T, N))  # each line's covariance: (rho, rho)
    lb = np.broadcast_to(0.5 * (cov[:, 0, 1] + cov[:, 1, 0]), (T, N))  # (rho, theta)
    ld = np.broadcast_to(cov[:, 1, 1], (T, N))  # (theta, theta)
    gain = np.zeros(T)
    info = np.empty((T, 3, 3))
    for j in range(H):
        P = P + GQG[j]
        v = v_all[j]  # (T, N)
        if not np.any(v > 0):
            continue
        a0, a1, b0, b1 = u0[j], u1[j], l0[j], l1[j]  # (N,)
        # pose update (information form): S = R + J_l Sigma_l J_l^T, info = sum v J^T S^-1 J
        s00 = r00 + b0 * b0 * la + 2 * b0 * b1 * lb + b1 * b1 * ld
        s01 = r01 + b0 * lb + b1 * ld
        s11 = r11 + ld
        det = s00 * s11 - s01 * s01
        A00, A01, A11 = v * s11 / det, -v * s01 / det, v * s00 / det  # v S^-1
        info[:, 0, 0] = A00 @ (a0 * a0)
        info[:, 0, 1] = info[:, 1, 0] = A00 @ (a0 * a1)
        info[:, 1, 1] = A00 @ (a1 * a1)
        info[:, 0, 2] = info[:, 2, 0] = -(A01 @ a0)
        info[:, 1, 2] = info[:, 2, 1] = -(A01 @ a1)
        info[:, 2, 2] = A11.sum(axis=1)
        P_inv, det_P = _inv3(P)
        P_new, det_info = _inv3(P_inv + info)  # det P' = 1 / det(P^-1 + info)
        P_new = _sym(P_new)
        # each line's update: S = R + J P J^T, Sigma_l^-1 += v J_l^T S^-1 J_l
        p00, p01, p11 = P[:, 0, 0, None], P[:, 0, 1, None], P[:, 1, 1, None]
        q00 = r00 + p00 * (a0 * a0) + 2 * p01 * (a0 * a1) + p11 * (a1 * a1)
        q01 = r01 - (P[:, 0, 2, None] * a0 + P[:, 1, 2, None] * a1)
        q11 = r11 + P[:, 2, 2, None]
        det = v / (q00 * q11 - q01 * q01)
        B00, B01, B11 = q11 * det, -q01 * det, q00 * det  # v S^-1
        det_l = la * ld - lb * lb
        i00 = ld / det_l + b0 * b0 * B00
        i01 = -lb / det_l + b0 * (B00 * b1 + B01)
        i11 = la / det_l + B00 * b1 * b1 + 2 * B01 * b1 + B11
        det_i = i00 * i11 - i01 * i01
        la, lb, ld = i11 / det_i, -i01 / det_i, i00 / det_i
        g_pose = 0.5 * (_logdet(det_P) + _logdet(det_info))
        g_l = _logdet(det_l) + _logdet(det_i)
        g_line = 0.5 * np.where(np.isfinite(g_l), g_l, 0.0).sum(axis=1)
        gain += np.where(np.isfinite(g_pose), g_pose, 0.0) + map_weight * \
            np.where(np.isfinite(g_line), g_line, 0.0)
        P = P_new
    return np.maximum(gain, 0.0), pans[:, 0]


@register_policy
class PlanningPolicy(SaliencePolicy):
    name = "plan"
    description = ("the pan sequence over `horizon` steps (under the pan-rate limit) with the "
                   "largest expected reduction of the pose's and the lines' entropy")

    _odometry: Odometry | None = None

    def choose(self, odometry: Odometry | None, plan: PlanSource | None = None) -> float:
        self._odometry = odometry
        return super().choose(odometry, plan)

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
                                  self.cfg.overlap_length,
                                  plan=self.planned_motion(max(self.cfg.horizon,
                                                               reach_steps(self.limits))))
        best = int(np.argmax(gains))
        if self._full_scan_due(bool(gains[best] > 0), lmap):
            return self._start_scan(pose, lmap, None)
        return Decision(float(first[best]), self.name, pose, lmap)


__all__ = ["PlanningPolicy", "candidate_sequences", "candidate_targets", "pan_sequences",
           "plan_gains", "reach_steps"]
