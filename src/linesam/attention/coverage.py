"""Where the sonar has looked: a map-frame grid of the step at which each cell was last
inside a ping's rays, for ``joint``'s exploration value with ``[attention] explore =
"coverage"`` (:mod:`linesam.attention.joint`).

Unlike the bearing bins (``explore = "bearings"``), a cell is keyed by where it is, not by
the direction it was seen in from wherever the vehicle was then: a ping along a bearing whose
wall was beyond the range covers only the cells within the range, so the wall's cells stay
unexplored when the vehicle comes closer. A ray covers the cells of its samples up to the
first known segment it hits (or the range): :func:`ray_samples`.

Units: metres, map frame; steps are the policy's decision counter.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

#: samples per ray (evenly spaced over the range: the cell size is ``range / SAMPLES``)
SAMPLES = 16
#: offset of the integer cell coordinates in :meth:`CoverageGrid.keys` (cells within
#: 2**20 cells of the origin)
_OFF = 1 << 20


def ray_samples(origins: NDArray, bearing: NDArray, first_hit: NDArray, max_range: float,
                samples: int = SAMPLES) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """The sample points (..., S, 2) of rays from ``origins`` (..., 2) along map-frame
    ``bearing`` [rad] (...), at ``(i + 1/2) max_range / S``, and which of them the ray
    reaches (before ``first_hit`` [m], the distance to the first known segment, inf for
    none). ``origins`` broadcasts against ``bearing``."""
    step = max_range / samples
    s = (np.arange(samples) + 0.5) * step  # (S,)
    u = np.stack([np.cos(bearing), np.sin(bearing)], axis=-1)  # (..., 2)
    pts = np.asarray(origins, float)[..., None, :] + s[:, None] * u[..., None, :]
    return pts, s < np.asarray(first_hit, float)[..., None]


class CoverageGrid:
    """Cells of side ``cell`` [m] (map frame) and the step each was last covered; a cell's
    value is its staleness ``min(1, age / revisit)`` (age in steps), 1 if never covered. The
    array grows as the vehicle goes (a dense array over the cells covered so far)."""

    def __init__(self, cell: float, revisit: float) -> None:
        if not cell > 0 or not revisit > 0:
            raise ValueError(f"cell {cell} and revisit {revisit} must be positive")
        self.cell = float(cell)
        self.revisit = float(revisit)
        self._lo = np.zeros(2, dtype=np.int64)  # integer cell of the array's [0, 0]
        self._last = np.full((0, 0), -np.inf)

    def cells(self, pts: NDArray) -> NDArray[np.int64]:
        """Integer cell coordinates (..., 2) of map-frame points (..., 2)."""
        return np.floor(np.asarray(pts, float) / self.cell).astype(np.int64)

    def keys(self, pts: NDArray) -> NDArray[np.int64]:
        """One integer per cell of points (..., 2): equal for points in one cell."""
        return self.cell_keys(self.cells(pts))

    @staticmethod
    def cell_keys(c: NDArray) -> NDArray[np.int64]:
        """:meth:`keys` of integer cells (..., 2)."""
        return (c[..., 0] + _OFF) * (2 * _OFF) + (c[..., 1] + _OFF)

    @staticmethod
    def key_cells(key: NDArray) -> NDArray[np.int64]:
        """The integer cells (..., 2) of :meth:`keys` (...)."""
        return np.stack(np.divmod(np.asarray(key, np.int64), 2 * _OFF), axis=-1) - _OFF

    def value(self, pts: NDArray, k: float) -> NDArray[np.float64]:
        """The staleness in [0, 1] at step ``k`` of the cells of points (..., 2)."""
        return self.cell_value(self.cells(pts), k)

    def cell_value(self, c: NDArray, k: float) -> NDArray[np.float64]:
        """:meth:`value` of integer cells (..., 2)."""
        nx, ny = self._last.shape
        if not self._last.size:
            return np.ones(c.shape[:-1])
        x, y = c[..., 0] - self._lo[0], c[..., 1] - self._lo[1]
        inside = (x >= 0) & (x < nx) & (y >= 0) & (y < ny)
        last = np.where(inside, self._last.ravel()[np.where(inside, x * ny + y, 0)], -np.inf)
        return np.minimum(1.0, (k - last) / self.revisit)

    def mark(self, pts: NDArray, k: float) -> None:
        """Record that the cells of points (..., 2) were covered at step ``k``."""
        c = self.cells(pts).reshape(-1, 2)
        if len(c) == 0:
            return
        self._grow(c.min(axis=0), c.max(axis=0))
        c = c - self._lo
        self._last[c[:, 0], c[:, 1]] = k

    def _grow(self, lo: NDArray, hi: NDArray) -> None:
        """Extend the array to hold cells ``lo`` .. ``hi`` (with a margin, so that it grows
        rarely)."""
        shape = np.array(self._last.shape, dtype=np.int64)
        if self._last.size and np.all(lo >= self._lo) and np.all(hi < self._lo + shape):
            return
        old_lo, old_hi = self._lo, self._lo + shape - 1
        if self._last.size:
            lo, hi = np.minimum(lo, old_lo), np.maximum(hi, old_hi)
        margin = np.maximum(8, (hi - lo + 1) // 2)
        new_lo, new_hi = lo - margin, hi + margin
        grid = np.full(tuple(new_hi - new_lo + 1), -np.inf)
        if self._last.size:
            o = old_lo - new_lo
            grid[o[0]:o[0] + shape[0], o[1]:o[1] + shape[1]] = self._last
        self._lo, self._last = new_lo, grid


__all__ = ["SAMPLES", "CoverageGrid", "ray_samples"]
