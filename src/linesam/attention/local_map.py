"""The local map (thesis Sec. 5.1): the estimate's map segments in the predicted vehicle frame.

A map line's segment is its observed extent as the back-end reports it
(``MapEstimate.extents``: the measured end points the back-end's own association attributed to
the line, map frame, on the line as estimated); a line with no observed extent is represented by
its chord within the sonar's range. Nothing here sees the true pose: the local map is built at
the predicted pose from the estimate alone.

Pruning rule (the thesis's): a segment is dropped when the distance from the vehicle to the
segment's line at its foot point (only when the foot lies on the segment) and the distances to
both of its end points all exceed the sonar's maximum range; the minimum of these three is the
vehicle-to-segment distance, so a segment is kept exactly when some part of it is within range.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linesam.backends.base import Estimate
from linesam.geometry.lines import normal, point_on_line, project_to_line
from linesam.geometry.segments import segment_lines
from linesam.geometry.transforms import transform_point_to_vehicle


@dataclass(frozen=True)
class LocalMap:
    """Map segments in the (predicted) vehicle frame: ``segments`` (N, 2, 2) end points [m],
    ``ids`` (N,) the map line identities, ``covs`` (N, 2, 2) the map-frame line covariances
    (``(rho, theta)``, m^2 / rad^2), ``lines_map`` (N, 2) the map-frame lines; ``pose`` (3,)
    the predicted vehicle pose (map frame) it was built at."""

    segments: NDArray[np.float64]
    ids: NDArray[np.int64]
    covs: NDArray[np.float64]
    lines_map: NDArray[np.float64]
    pose: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.segments.shape[0])


def segment_distances(segments: NDArray, point: NDArray | None = None
                      ) -> tuple[NDArray, NDArray, NDArray]:
    """The thesis's three distances from ``point`` (default the origin) to each of
    ``segments`` (N, 2, 2): to the foot point on the segment's line (inf when the foot is
    outside the segment), to the first and to the second end point. Three (N,) arrays [m]."""
    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    o = np.zeros(2) if point is None else np.asarray(point, float)
    a, b = seg[:, 0] - o, seg[:, 1] - o
    ab = b - a
    L2 = np.einsum("ni,ni->n", ab, ab)
    t = -np.einsum("ni,ni->n", a, ab) / np.where(L2 > 0, L2, 1.0)
    foot = a + t[:, None] * ab
    d_foot = np.where((t >= 0) & (t <= 1) & (L2 > 0), np.hypot(*foot.T), np.inf)
    return d_foot, np.hypot(*a.T), np.hypot(*b.T)


def keep_in_range(segments: NDArray, max_range: float) -> NDArray[np.bool_]:
    """The pruning rule: keep a segment (vehicle frame) unless all three distances of
    :func:`segment_distances` exceed ``max_range``."""
    d_foot, d_a, d_b = segment_distances(segments)
    return ~((d_foot > max_range) & (d_a > max_range) & (d_b > max_range))


def local_map(estimate: Estimate | None, pose: NDArray, max_range: float) -> LocalMap:
    """The local map at the predicted ``pose`` (map frame): each map line's observed extent
    (``estimate.map.extents``, map frame) in the vehicle frame, pruned by
    :func:`keep_in_range` (``max_range`` [m]). A line with no known extent is represented by its
    chord within ``max_range`` of the vehicle."""
    pose = np.asarray(pose, float)
    if estimate is None or len(estimate.map) == 0:
        z = np.zeros((0, 2))
        return LocalMap(np.zeros((0, 2, 2)), np.zeros(0, np.int64), np.zeros((0, 2, 2)), z,
                        pose)
    mp = estimate.map
    ext = np.array(mp.extents, dtype=float).reshape(-1, 2, 2)
    unknown = ~np.all(np.isfinite(ext), axis=(1, 2))
    if np.any(unknown):
        ln = mp.lines[unknown]
        s0 = project_to_line(ln, pose[None, :2])
        dist = np.abs(np.einsum("ki,i->k", normal(ln[:, 1]), pose[:2]) - ln[:, 0])
        half = np.sqrt(np.maximum(max_range**2 - dist**2, 0.0))
        ext[unknown] = point_on_line(ln[:, None, :], np.stack([s0 - half, s0 + half], 1))
    seg_v = transform_point_to_vehicle(pose, ext)
    keep = keep_in_range(seg_v, max_range)
    keep &= np.hypot(*(seg_v[:, 1] - seg_v[:, 0]).T) > 1e-9
    return LocalMap(seg_v[keep], mp.ids[keep].copy(), mp.covs[keep].copy(),
                    mp.lines[keep].copy(), pose)


def clip_to_circle(segments: NDArray, radius: float) -> tuple[NDArray, NDArray]:
    """Clip vehicle-frame ``segments`` (N, 2, 2) to the disc of ``radius`` about the origin:
    the clipped end points (N, 2, 2) and whether anything is left (N,)."""
    seg = np.asarray(segments, float).reshape(-1, 2, 2)
    a, d = seg[:, 0], seg[:, 1] - seg[:, 0]
    A = np.einsum("ni,ni->n", d, d)
    B = 2 * np.einsum("ni,ni->n", a, d)
    C = np.einsum("ni,ni->n", a, a) - radius**2
    disc = B**2 - 4 * A * C
    ok = (disc > 0) & (A > 0)
    sq = np.sqrt(np.maximum(disc, 0.0))
    A_ = np.where(A > 0, A, 1.0)
    t0 = np.clip((-B - sq) / (2 * A_), 0.0, 1.0)
    t1 = np.clip((-B + sq) / (2 * A_), 0.0, 1.0)
    ok &= t1 > t0
    out = np.stack([a + t0[:, None] * d, a + t1[:, None] * d], axis=1)
    return out, ok


__all__ = ["LocalMap", "clip_to_circle", "keep_in_range", "local_map",
           "segment_distances", "segment_lines"]
