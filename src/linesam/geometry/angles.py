"""Angle wrapping: the one place in linesam where angles are brought into range.

All angles are radians. The canonical range is ``(-pi, pi]``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

TWO_PI = 2.0 * np.pi


def wrap_angle(angle: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles (radians) into ``(-pi, pi]``; vectorised, returns a float array.

    ``pi`` maps to ``pi`` and ``-pi`` maps to ``pi``. ``np.mod`` can round up to the divisor
    itself (``pi + 4.7e-16``: ``mod(-4.4e-16, 2 pi)`` is ``2 pi`` in floats), which would give
    ``-pi``; such results are moved to ``pi``, the same angle.
    """
    a = np.asarray(angle, dtype=float)
    out = np.pi - np.mod(np.pi - a, TWO_PI)
    return np.where(out <= -np.pi, out + TWO_PI, out)


def angle_diff(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Smallest signed difference ``a - b`` wrapped into ``(-pi, pi]``."""
    return wrap_angle(np.asarray(a, dtype=float) - np.asarray(b, dtype=float))


def circular_mean(angles: ArrayLike, weights: ArrayLike | None = None, axis: int = 0) -> NDArray:
    """Weighted circular mean of angles along ``axis``, wrapped into ``(-pi, pi]``."""
    a = np.asarray(angles, dtype=float)
    w = np.ones_like(a) if weights is None else np.broadcast_to(np.asarray(weights, float), a.shape)
    return wrap_angle(np.arctan2((w * np.sin(a)).sum(axis), (w * np.cos(a)).sum(axis)))
