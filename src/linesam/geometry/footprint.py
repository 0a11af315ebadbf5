"""Which map lines a sensor can see from a pose (for state-dependent detection probabilities).

A line is in view when some point of it (of its known extent, or of the infinite line within
``max_range`` when the extent is unknown) lies inside the sensor's sector (``pan +- fov / 2``
about the vehicle heading, within ``max_range``) and is seen at an incidence angle within
``max_incidence``. Occlusion is not modelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linesam.config import DATA_LIMITS
from linesam.errors import InputError
from linesam.geometry.angles import angle_diff
from linesam.geometry.lines import normal, point_on_line, project_to_line


@dataclass(frozen=True)
class SensorView:
    """Where the sonar looked at this step: pan angle relative to the vehicle x axis [rad],
    horizontal field of view [rad], maximum range [m] and maximum incidence angle [rad]."""

    pan: float
    fov: float
    max_range: float
    max_incidence: float

    def __post_init__(self) -> None:
        """Finite numbers, ``0 < fov <= 2 pi``, ``0 < max_range <= DATA_LIMITS["max_range"]``,
        ``0 < max_incidence <= pi`` (a view from a reader that let a bad one through fails
        here, not as NaN visibilities)."""
        bad = (not math.isfinite(self.pan) or not 0 < self.fov <= 2 * math.pi
               or not 0 < self.max_range <= DATA_LIMITS["max_range"]
               or not 0 < self.max_incidence <= math.pi)
        if bad:
            raise InputError(f"sensor view pan={self.pan!r}, fov={self.fov!r}, max_range="
                             f"{self.max_range!r}, max_incidence={self.max_incidence!r} outside "
                             f"its bounds (fov (0, 2 pi], max_range (0, "
                             f"{DATA_LIMITS['max_range']:g}] m, max_incidence (0, pi])")


def visible_length(
    lines: NDArray, extents: NDArray, pose: NDArray, view: SensorView, samples: int = 41
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Length [m] of each line's (extent's) part that the sensor sees, sampled at ``samples``
    points, and the length of the extent considered (the known extent, or the chord of the
    infinite line within ``max_range``): ``lines`` (K, 2), ``extents`` (K, 2, 2) end points or
    NaN, ``pose`` (3,) -> two (K,) arrays."""
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    k = len(lines)
    if k == 0:
        return np.zeros(0), np.zeros(0)
    o = np.asarray(pose[:2], dtype=float)
    n = normal(lines[:, 1])
    dist = np.einsum("ki,i->k", n, o) - lines[:, 0]
    half = np.sqrt(np.maximum(view.max_range**2 - dist**2, 0.0))
    s0 = project_to_line(lines, o[None, :])
    lo, hi = s0 - half, s0 + half
    ext = np.asarray(extents, dtype=float).reshape(k, 2, 2)
    known = np.all(np.isfinite(ext), axis=(1, 2))
    if np.any(known):
        se = project_to_line(lines[known, None, :], ext[known])
        lo[known] = np.maximum(lo[known], se.min(axis=1))
        hi[known] = np.minimum(hi[known], se.max(axis=1))
    t = np.linspace(0.0, 1.0, samples)
    s = lo[:, None] + (hi - lo)[:, None] * t[None, :]
    pts = point_on_line(lines[:, None, :], s)  # (K, S, 2)
    d = pts - o
    rng = np.hypot(d[..., 0], d[..., 1])
    bearing = np.arctan2(d[..., 1], d[..., 0])
    in_sector = np.abs(angle_diff(bearing, pose[2] + view.pan)) <= view.fov / 2
    cos_inc = np.abs(np.cos(bearing - lines[:, 1:2]))
    ok_inc = cos_inc >= np.cos(view.max_incidence) - 1e-12
    valid = (hi >= lo)[:, None] & (np.abs(dist) <= view.max_range)[:, None]
    seen = valid & (rng <= view.max_range) & in_sector & ok_inc
    # the extent of a line seen from far away can be longer than its chord within range
    known_len = np.where(known, np.maximum(hi - lo, 0.0), 2.0 * half)
    return seen.mean(axis=1) * np.maximum(hi - lo, 0.0), known_len


def lines_in_view(
    lines: NDArray,
    extents: NDArray,
    pose: NDArray,
    view: SensorView,
    min_length: float = 0.0,
    min_fraction: float = 0.5,
) -> NDArray[np.bool_]:
    """True where a line is in view: more than ``min(min_length, min_fraction * L)`` metres of
    it is seen, ``L`` being its known extent (or its chord within range when unknown); so a
    line known only over a short piece counts as seen when most of that piece is in view."""
    vis, total = visible_length(lines, extents, pose, view)
    need = np.minimum(min_length, min_fraction * total)
    return (vis > need) & (vis > 0)


def merge_extent(lines: NDArray, extent_points: NDArray) -> NDArray[np.float64]:
    """Extent (2, 2) end points on each line covering all finite ``extent_points`` (K, P, 2).

    Points are projected on the line; NaN end points are ignored; all-NaN gives NaN.
    """
    lines = np.asarray(lines, dtype=float).reshape(-1, 2)
    pts = np.asarray(extent_points, dtype=float)
    s = project_to_line(lines[:, None, :], pts)
    s = np.where(np.all(np.isfinite(pts), axis=-1), s, np.nan)
    out = np.full((len(lines), 2, 2), np.nan)
    ok = np.any(np.isfinite(s), axis=1)
    if np.any(ok):
        smin = np.nanmin(s[ok], axis=1)
        smax = np.nanmax(s[ok], axis=1)
        out[ok] = point_on_line(lines[ok, None, :], np.stack([smin, smax], axis=1))
    return out


__all__ = ["lines_in_view", "merge_extent", "visible_length"]
