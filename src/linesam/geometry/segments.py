"""Line segments, circular arcs and ray casting against them (map frame, metres, radians).

Segments are arrays of shape ``(..., 2, 2)``: two end points ``(x, y)``. An :class:`Arc` is the
part of a circle swept anticlockwise from ``start`` to ``start + span`` (angles of the arc's
points as seen from its centre). A tangent of the arc at angle ``phi`` is the line with normal
``n(phi)`` through ``centre + radius * n(phi)``: ``rho = centre . n(phi) + radius``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linesam.geometry.angles import TWO_PI, angle_diff, wrap_angle
from linesam.geometry.lines import DEFAULT_H, as_lines, d_h, line_through, normalise


def segment_lines(segments: ArrayLike) -> NDArray[np.float64]:
    """Normal-form lines carrying each segment, shape ``(..., 2)``."""
    s = np.asarray(segments, dtype=float)
    return line_through(s[..., 0, :], s[..., 1, :])


def point_segment_distance(points: ArrayLike, segments: ArrayLike) -> NDArray[np.float64]:
    """Euclidean distance from points ``(..., 2)`` to segments ``(..., 2, 2)`` (broadcasting)."""
    p = np.asarray(points, dtype=float)
    s = np.asarray(segments, dtype=float)
    a, b = s[..., 0, :], s[..., 1, :]
    ab = b - a
    denom = np.maximum((ab * ab).sum(-1), 1e-300)
    t = np.clip(((p - a) * ab).sum(-1) / denom, 0.0, 1.0)
    closest = a + t[..., None] * ab
    return np.linalg.norm(p - closest, axis=-1)


def cross2(a: NDArray, b: NDArray) -> NDArray:
    """z components of the 2-d cross products ``a x b`` (broadcast over leading axes)."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def segment_segment_distance(a: ArrayLike, b: ArrayLike) -> NDArray[np.float64]:
    """Euclidean distance between segments ``a`` (..., 2, 2) and ``b`` (..., 2, 2) [m]
    (broadcasting): 0 where they cross, else the least of the four end-point-to-segment
    distances (which is 0 where one touches the other)."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    p, r = a[..., 0, :], a[..., 1, :] - a[..., 0, :]
    q, s = b[..., 0, :], b[..., 1, :] - b[..., 0, :]
    # a proper crossing: each segment's end points strictly on both sides of the other's line
    crossing = ((cross2(r, q - p) * cross2(r, q + s - p) < 0)
                & (cross2(s, p - q) * cross2(s, p + r - q) < 0))
    ends = np.stack([point_segment_distance(b[..., 0, :], a),
                     point_segment_distance(b[..., 1, :], a),
                     point_segment_distance(a[..., 0, :], b),
                     point_segment_distance(a[..., 1, :], b)], axis=-1).min(axis=-1)
    return np.where(crossing, 0.0, ends)


def segments_intersect(a: ArrayLike, b: ArrayLike, atol: float = 1e-12) -> NDArray[np.bool_]:
    """Whether segments ``a`` and ``b`` (..., 2, 2) share a point (within ``atol`` [m];
    touching and collinear overlap count)."""
    return segment_segment_distance(a, b) <= atol


def ray_segment_hits(
    origin: ArrayLike, directions: ArrayLike, segments: ArrayLike
) -> NDArray[np.float64]:
    """Distance along each ray to each segment, ``inf`` where it misses.

    ``origin`` (2,), ``directions`` (R, 2) unit vectors, ``segments`` (S, 2, 2) -> (R, S).
    """
    return ray_distances(np.asarray(origin, dtype=float),
                         np.asarray(directions, dtype=float)[:, None, :],
                         np.asarray(segments, dtype=float)[None])


def ray_distances(o: NDArray, u: NDArray, s: NDArray) -> NDArray[np.float64]:
    """Distance along rays ``u`` (..., 1, 2; unit vectors) from ``o`` (2,) or (..., 1, 1, 2)
    to segments ``s`` (..., S, 2, 2), broadcast -> (..., S) [m]; ``inf`` where a ray misses
    (or the segment is NaN)."""
    p, q = s[..., 0, :], s[..., 1, :]
    e = q - p
    denom = cross2(u, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross2(p - o, e) / denom
        w = cross2(p - o, u) / denom
    ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (w >= 0.0) & (w <= 1.0)
    return np.where(ok, t, np.inf)


def nearest_hit_grouped(origin: ArrayLike, directions: ArrayLike, segments: ArrayLike,
                        group: ArrayLike, block: int = 4096) -> NDArray[np.float64]:
    """Distance along each ray to the nearest segment of its own group, ``inf`` where it
    misses them all: ``origin`` (2,), ``directions`` (R, 2) unit vectors, ``segments``
    (G, W, 2, 2) (each group's segments, padded with NaN, which nothing hits), ``group`` (R,)
    the group of each ray -> (R,). The rays are taken ``block`` at a time (memory)."""
    u_all = np.asarray(directions, dtype=float)
    seg = np.asarray(segments, dtype=float)
    grp = np.asarray(group, dtype=np.int64)
    o = np.asarray(origin, dtype=float)
    out = np.full(len(u_all), np.inf)
    if seg.shape[1] == 0:
        return out
    for a in range(0, len(u_all), block):  # each ray against its group's (B, W, 2, 2)
        out[a:a + block] = ray_distances(o, u_all[a:a + block, None, :],
                                         seg[grp[a:a + block]]).min(axis=1)
    return out


@dataclass(frozen=True)
class Arc:
    """A circular arc: ``centre`` (x, y) [m], ``radius`` [m], ``start`` and ``span`` [rad]."""

    centre: tuple[float, float]
    radius: float
    start: float
    span: float

    def __post_init__(self) -> None:
        if not (self.radius > 0 and 0 < self.span <= TWO_PI):
            raise ValueError("Arc needs radius > 0 and 0 < span <= 2 pi")

    def contains_angle(self, phi: ArrayLike) -> NDArray[np.bool_]:
        """True where angle ``phi`` (seen from the centre) lies on the arc."""
        return np.mod(np.asarray(phi, float) - self.start, TWO_PI) <= self.span + 1e-12

    def points(self, phi: ArrayLike) -> NDArray[np.float64]:
        """Points of the circle at angles ``phi``, shape ``(..., 2)``."""
        phi = np.asarray(phi, dtype=float)
        c = np.asarray(self.centre, dtype=float)
        return c + self.radius * np.stack([np.cos(phi), np.sin(phi)], axis=-1)

    def tangent(self, phi: ArrayLike) -> NDArray[np.float64]:
        """Normal-form tangent lines at angles ``phi``."""
        phi = np.asarray(phi, dtype=float)
        rho = self.centre[0] * np.cos(phi) + self.centre[1] * np.sin(phi) + self.radius
        return normalise(np.stack([rho, wrap_angle(phi)], axis=-1))

    def sample_angles(self, n: int) -> NDArray[np.float64]:
        """``n`` angles evenly covering the arc, ends included."""
        return wrap_angle(self.start + np.linspace(0.0, self.span, n))

    def polyline(self, n: int = 100) -> NDArray[np.float64]:
        """Points along the arc for drawing, shape ``(n, 2)``."""
        return self.points(self.start + np.linspace(0.0, self.span, n))

    def ray_hits(self, origin: ArrayLike, directions: ArrayLike) -> NDArray[np.float64]:
        """Distance along each ray (``(R, 2)`` unit vectors) to the arc, ``inf`` if it misses."""
        o = np.asarray(origin, dtype=float)
        u = np.asarray(directions, dtype=float)
        oc = o - np.asarray(self.centre, dtype=float)
        b = u @ oc
        disc = b * b - (oc @ oc - self.radius**2)
        best = np.full(u.shape[0], np.inf)
        root = np.sqrt(np.maximum(disc, 0.0))
        for t in (-b - root, -b + root):  # nearer root first; keep the nearest valid hit
            hit = oc + t[:, None] * u
            ok = (disc >= 0) & (t > 1e-9) & self.contains_angle(np.arctan2(hit[:, 1], hit[:, 0]))
            best = np.where(ok & (t < best), t, best)
        return best

    def closest_tangent(
        self, lines: ArrayLike, h: float = DEFAULT_H, grid: int = 721
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The tangent of the arc closest in ``d_h`` to each line, and that distance.

        Minimises ``d_h(line, tangent(phi))`` over ``phi`` on the arc: a dense grid over the
        arc, then golden-section refinement within one grid cell either side (vectorised).
        Returns ``(tangents (..., 2), distances (...))``.
        """
        a = as_lines(lines)
        flat = a.reshape(-1, 2)
        phis = self.start + np.linspace(0.0, self.span, grid)
        d = d_h(flat[:, None, :], self.tangent(phis)[None, :, :], h)
        k = np.argmin(d, axis=1)
        cell = self.span / (grid - 1)
        lo = np.maximum(phis[k] - cell, self.start)
        hi = np.minimum(phis[k] + cell, self.start + self.span)
        gr = (np.sqrt(5.0) - 1.0) / 2.0
        for _ in range(40):
            m1 = hi - gr * (hi - lo)
            m2 = lo + gr * (hi - lo)
            f1 = d_h(flat, self.tangent(m1), h)
            f2 = d_h(flat, self.tangent(m2), h)
            left = f1 < f2
            hi = np.where(left, m2, hi)
            lo = np.where(left, lo, m1)
        phi = 0.5 * (lo + hi)
        tan = self.tangent(phi)
        dist = d_h(flat, tan, h)
        return tan.reshape(a.shape), dist.reshape(a.shape[:-1])


def arc_tangent_angles(arc: Arc, visible_angles: ArrayLike, max_span: float) -> NDArray:
    """Tangent angles representing the visible part of an arc.

    ``visible_angles`` are the angles (from the centre) of the arc points that a sensor sees; the
    visible range is split into ``ceil(range / max_span)`` equal pieces and the tangent at the
    middle of each piece is returned (so a long visible arc yields several lines).
    """
    phi = np.asarray(visible_angles, dtype=float)
    rel = np.mod(phi - arc.start, TWO_PI)
    lo, hi = rel.min(), rel.max()
    n = max(1, int(np.ceil((hi - lo) / max_span - 1e-9)))
    edges = np.linspace(lo, hi, n + 1)
    return wrap_angle(arc.start + 0.5 * (edges[:-1] + edges[1:]))


__all__ = [
    "Arc",
    "angle_diff",
    "arc_tangent_angles",
    "point_segment_distance",
    "ray_distances",
    "ray_segment_hits",
    "segment_lines",
    "segment_segment_distance",
    "segments_intersect",
]
