"""A GTSAM factor for a curved wall as a circle landmark seen by a line sensor.

A circle is a ``Vector3`` value ``(cx [m], cy [m], r [m])`` in the map frame (additive retract).
Each observation is a measured vehicle-frame line ``z`` (normal form) with its segment's
midpoint ``m_v`` (vehicle frame, metres), a constant of the factor. The prediction is the
circle's tangent at the bearing of the midpoint from the centre
(:func:`linesam.geometry.circles.observe_circle`), and the error is ``h_aligned - z`` with
the same piecewise (branch aligned to the measurement) convention as the line factor
(:mod:`linesam.factors.line_factor`): the twin negates the rho row of both Jacobians. The pose
Jacobian is rotated into GTSAM's ``Pose2`` body-frame tangent.

A rotation of the vehicle about the circle's centre is not observed (the error is unchanged):
the factor says how far the vehicle is from the centre and in which direction, in its own frame,
the centre lies; not where on the circle it is.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.factors.line_factor import aligned_error
from linesam.geometry.circles import MIN_CENTRE_DISTANCE, circle_residual


def circle_error(pose: NDArray, circle: NDArray, z: NDArray, mid_vehicle: NDArray
                 ) -> tuple[NDArray, NDArray, NDArray]:
    """Errors and tangent-space Jacobians of k observations of one circle from one pose.

    ``pose`` (3,) map frame; ``circle`` (3,); ``z`` (k, 2) measured normal form;
    ``mid_vehicle`` (k, 2). Returns ``e`` (k, 2), ``J_pose`` (k, 2, 3) w.r.t. the Pose2 tangent
    and ``J_circle`` (k, 2, 3).
    """
    pose = np.asarray(pose, float)
    res, Jp, Jc = circle_residual(pose, circle, z, mid_vehicle)
    c, s = np.cos(pose[2]), np.sin(pose[2])
    Rb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return -res, Jp @ Rb, Jc


def _circle_scan_error(x: float, y: float, psi: float, cx: float, cy: float, r: float,
                       z: NDArray, mid: NDArray, k: int, want_jac: bool):
    """Scalar fast path of :func:`circle_error` (the factor callback's hot path: plain floats
    avoid numpy's per-call overhead on 2-vectors, about 10x here). Same conventions; returns
    ``e`` (2k,), ``J_pose`` (2k, 3) in the Pose2 tangent and ``J_circle`` (2k, 3), or None
    for the Jacobians."""
    e = np.empty(2 * k)
    Jp = np.zeros((2 * k, 3)) if want_jac else None
    Jc = np.zeros((2 * k, 3)) if want_jac else None
    cp, sp = math.cos(psi), math.sin(psi)
    for i in range(k):
        mx, my = float(mid[i, 0]), float(mid[i, 1])
        rx, ry = cp * mx - sp * my, sp * mx + cp * my  # R(psi) m_v
        dx, dy = x + rx - cx, y + ry - cy
        dist = math.hypot(dx, dy)
        if not dist > MIN_CENTRE_DISTANCE:
            raise ValueError("circle_tangent: a segment midpoint is at the circle's centre "
                             "(no bearing)")
        nx, ny = dx / dist, dy / dist
        phi = math.atan2(dy, dx)
        rho_m = cx * nx + cy * ny + r  # the map-frame tangent (rho_m, phi)
        # h(pose, tangent) in the signed chart, the branch aligned to the measurement
        e[2 * i], e[2 * i + 1], sign = aligned_error(rho_m - (x * nx + y * ny), phi - psi,
                                                     float(z[i, 0]), float(z[i, 1]))
        if want_jac:
            tx, ty = -ny, nx
            # d phi in the map-frame pose and in the circle
            fx, fy, fpsi = tx / dist, ty / dist, (-tx * ry + ty * rx) / dist
            # rho_v = (c - p) . n + r: d rho_v = (c - p) . t d phi - n . d p + n . d c + d r
            lever = (cx - x) * tx + (cy - y) * ty
            jr = (lever * fx - nx, lever * fy - ny, lever * fpsi)
            # map-frame pose Jacobian rotated into the Pose2 tangent
            Jp[2 * i, 0] = sign * (jr[0] * cp + jr[1] * sp)
            Jp[2 * i, 1] = sign * (-jr[0] * sp + jr[1] * cp)
            Jp[2 * i, 2] = sign * jr[2]
            Jp[2 * i + 1, 0] = fx * cp + fy * sp
            Jp[2 * i + 1, 1] = -fx * sp + fy * cp
            Jp[2 * i + 1, 2] = fpsi - 1.0
            Jc[2 * i, 0] = sign * (-lever * fx + nx)
            Jc[2 * i, 1] = sign * (-lever * fy + ny)
            Jc[2 * i, 2] = sign
            Jc[2 * i + 1, 0] = -fx
            Jc[2 * i + 1, 1] = -fy
    return e, Jp, Jc


def circle_factor(pose_key: int, circle_key: int, z: NDArray, R: NDArray,
                  mid_vehicle: NDArray) -> gtsam.CustomFactor:
    """One CustomFactor for the ``k`` observations of one circle from one pose: ``z`` (k, 2),
    their covariances ``R`` (k, 2, 2) (independent) and segment midpoints ``mid_vehicle``
    (k, 2), vehicle frame."""
    z = np.asarray(z, float).reshape(-1, 2)
    k = len(z)
    mid = np.asarray(mid_vehicle, float).reshape(-1, 2)
    R = np.asarray(R, float).reshape(-1, 2, 2)
    if k == 0 or len(mid) != k or len(R) != k:
        raise ValueError("circle_factor needs one midpoint and one covariance per measurement")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R)) and np.all(np.isfinite(mid))):
        raise ValueError("circle_factor: non-finite measurement")
    cov = np.zeros((2 * k, 2 * k))
    for i in range(k):
        cov[2 * i:2 * i + 2, 2 * i:2 * i + 2] = R[i]
    noise = gtsam.noiseModel.Gaussian.Covariance(cov)
    keys = [int(pose_key), int(circle_key)]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> NDArray:
        p = values.atPose2(keys[0])
        cx, cy, r = values.atVector(keys[1])
        e, Jp, Jc = _circle_scan_error(p.x(), p.y(), p.theta(), float(cx), float(cy),
                                       float(r), z, mid, k, H is not None)
        if H is not None:
            H[0] = Jp
            H[1] = Jc
        return e

    return gtsam.CustomFactor(noise, keys, error)
