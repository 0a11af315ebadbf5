"""The Pose2 tangent and the map frame.

GTSAM's ``Pose2`` retracts (dx, dy) in the vehicle (body) frame, so its marginals are in the
body-frame tangent (dx, dy, dpsi); every other back-end, and every covariance the smoothers hand
out, is in the map frame (x, y, psi) [m, m, rad]. The two differ by the rotation of (dx, dy) by
the heading psi.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def _body_to_map(psi: float) -> NDArray:
    """Jacobian of the map-frame pose (x, y, psi) w.r.t. the Pose2 tangent (dx, dy, dpsi)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_marginals_map_frame(covs_body: NDArray, poses: NDArray) -> NDArray:
    """(N, 3, 3) Pose2 marginals (body-frame tangent) to the map frame, each by its heading."""
    T = np.stack([_body_to_map(p) for p in poses[:, 2]])
    out = T @ covs_body @ np.swapaxes(T, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))
