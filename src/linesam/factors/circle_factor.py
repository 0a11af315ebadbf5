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

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.geometry.circles import circle_residual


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
        e, Jp, Jc = circle_error(np.array([p.x(), p.y(), p.theta()]),
                                 values.atVector(keys[1]), z, mid)
        if H is not None:
            H[0] = Jp.reshape(2 * k, 3)
            H[1] = Jc.reshape(2 * k, 3)
        return e.ravel()

    return gtsam.CustomFactor(noise, keys, error)
