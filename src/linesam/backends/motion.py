"""Odometry motion model ``x' = x (+) u`` with its Jacobians (map frame, metres, radians).

``u = (dx, dy, dpsi)`` is the motion in the vehicle frame at ``x``; its covariance ``Q`` is the
odometry's. ``F = d x' / d x`` and ``G = d x' / d u``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.geometry.transforms import compose


def motion(pose: NDArray, u: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """``(x', F (3, 3), G (3, 3))`` for one pose ``(3,)`` and motion ``(3,)``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    dx, dy = u[0], u[1]
    F = np.array([[1.0, 0.0, -s * dx - c * dy], [0.0, 1.0, c * dx - s * dy], [0.0, 0.0, 1.0]])
    G = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return compose(pose, u), F, G
