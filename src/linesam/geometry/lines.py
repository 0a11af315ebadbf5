"""Infinite lines in normal form and the distances between them.

Convention (every frame, map or vehicle): a line is the set of points ``p`` with
``p . n(theta) = rho`` where ``n(theta) = (cos theta, sin theta)``. Arrays of lines have shape
``(..., 2)`` holding ``(rho [m], theta [rad])``. The *normal form* keeps ``rho >= 0`` and
``theta in (-pi, pi]``; ``(rho, theta)`` and its *twin* ``(-rho, theta + pi)`` are the same line.
Estimators may hold a signed ``rho`` internally (a chart of the line manifold that does not jump
when a line passes through the frame origin) and normalise only on output.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linesam.geometry.angles import angle_diff, wrap_angle

#: Jacobian of the twin map ``(rho, theta) -> (-rho, theta + pi)``.
TWIN_JACOBIAN = np.diag([-1.0, 1.0])

#: The thesis's default angular scale of ``d_h`` (10 degrees).
DEFAULT_H = np.deg2rad(10.0)


def as_lines(lines: ArrayLike) -> NDArray[np.float64]:
    """Return ``lines`` as a float array of shape ``(..., 2)``; raise ValueError otherwise."""
    a = np.asarray(lines, dtype=float)
    if a.ndim == 0 or a.shape[-1] != 2:
        raise ValueError(f"lines must have shape (..., 2) holding (rho, theta); got {a.shape}")
    return a


def twin(lines: ArrayLike) -> NDArray[np.float64]:
    """The other parameterisation ``(-rho, theta + pi)`` of the same lines (theta wrapped)."""
    a = as_lines(lines)
    return np.stack([-a[..., 0], wrap_angle(a[..., 1] + np.pi)], axis=-1)


def normalise(lines: ArrayLike) -> NDArray[np.float64]:
    """Normal form: ``rho >= 0``, ``theta in (-pi, pi]``."""
    a = as_lines(lines)
    neg = a[..., 0] < 0
    rho = np.abs(a[..., 0])
    theta = wrap_angle(np.where(neg, a[..., 1] + np.pi, a[..., 1]))
    return np.stack([rho, theta], axis=-1)


def flip_covariance(cov: ArrayLike, mask: ArrayLike) -> NDArray[np.float64]:
    """Covariances ``(..., 2, 2)`` re-expressed for twinned lines where ``mask`` is true.

    The twin map has Jacobian ``diag(-1, 1)``, so only the rho-theta cross term changes sign.
    """
    c = np.array(cov, dtype=float, copy=True)
    m = np.asarray(mask, dtype=bool)
    c[..., 0, 1] = np.where(m, -c[..., 0, 1], c[..., 0, 1])
    c[..., 1, 0] = np.where(m, -c[..., 1, 0], c[..., 1, 0])
    return c


def align_to(reference: ArrayLike, lines: ArrayLike) -> tuple[NDArray, NDArray[np.bool_]]:
    """Write ``lines`` in the parameterisation (signed rho) with normal closest to ``reference``.

    Broadcasts over leading axes. Returns the aligned lines and a mask of which were twinned.
    This is the chart used for every innovation and every mixture reduction: the residual
    ``aligned - reference`` is continuous where a naive normal form jumps by pi (lines through
    the frame origin, a vehicle crossing a line).
    """
    ref = as_lines(reference)
    a = as_lines(lines)
    a, ref = np.broadcast_arrays(a, ref)
    flip = np.abs(angle_diff(a[..., 1], ref[..., 1])) > np.pi / 2
    tw = twin(a)
    out = np.where(flip[..., None], tw, a)
    # keep theta on the reference's side of the wrap so that theta - theta_ref is small
    out[..., 1] = ref[..., 1] + angle_diff(out[..., 1], ref[..., 1])
    return out, flip


def line_residual(
    measured: ArrayLike, predicted: ArrayLike
) -> tuple[NDArray, NDArray[np.bool_]]:
    """Residual ``measured - predicted`` on the line manifold, shape ``(..., 2)``.

    ``predicted`` is expressed in the parameterisation whose normal is closest to the measured
    normal; the returned mask says where the predicted line was twinned (the caller must then
    negate the rho row of its Jacobian). The angle part is wrapped into ``(-pi, pi]``.
    """
    z = as_lines(measured)
    aligned, flip = align_to(z, predicted)
    res = np.stack([z[..., 0] - aligned[..., 0], angle_diff(z[..., 1], aligned[..., 1])], axis=-1)
    return res, flip


def d_h(line_a: ArrayLike, line_b: ArrayLike, h: float = DEFAULT_H) -> NDArray[np.float64]:
    """The weighted Euclidean line distance in metres (broadcasting).

    ``d_h(a, b) = min over b' in {b, twin(b)} sqrt((rho_a - rho_b')^2 + (1 m * dtheta / h)^2)``
    with ``dtheta = wrap(theta_a - theta_b')``: an angular error of ``h`` radians weighs as much
    as 1 m of range error. The minimum over the twin makes it a distance between lines, not
    between parameter vectors, so a line and its ``(-rho, theta + pi)`` twin are at distance 0.
    """
    if not h > 0:
        raise ValueError(f"h must be positive, got {h}")
    a = as_lines(line_a)
    b = as_lines(line_b)
    out = None
    for cand in (b, twin(b)):
        dr = a[..., 0] - cand[..., 0]
        dt = angle_diff(a[..., 1], cand[..., 1]) / h
        d = np.sqrt(dr * dr + dt * dt)
        out = d if out is None else np.minimum(out, d)
    return out


def same_line(line_a: ArrayLike, line_b: ArrayLike, atol: float = 1e-9) -> NDArray[np.bool_]:
    """True where two parameter vectors describe the same line (twin-aware, within ``atol``)."""
    return d_h(line_a, line_b, h=1.0) <= atol


def normal(theta: ArrayLike) -> NDArray[np.float64]:
    """Unit normals ``(cos theta, sin theta)``, shape ``(..., 2)``."""
    t = np.asarray(theta, dtype=float)
    return np.stack([np.cos(t), np.sin(t)], axis=-1)


def direction(theta: ArrayLike) -> NDArray[np.float64]:
    """Unit directions along the line, ``n`` rotated by +90 deg: ``(-sin theta, cos theta)``."""
    t = np.asarray(theta, dtype=float)
    return np.stack([-np.sin(t), np.cos(t)], axis=-1)


def foot_point(lines: ArrayLike) -> NDArray[np.float64]:
    """The point of each line closest to the frame origin, ``rho * n(theta)``."""
    a = as_lines(lines)
    return a[..., :1] * normal(a[..., 1])


def line_through(p: ArrayLike, q: ArrayLike) -> NDArray[np.float64]:
    """Normal-form line through points ``p`` and ``q`` (shape ``(..., 2)``); p != q required."""
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    d = q - p
    length = np.hypot(d[..., 0], d[..., 1])
    if np.any(length <= 0):
        raise ValueError("line_through needs two distinct points")
    theta = np.arctan2(d[..., 0], -d[..., 1])  # normal = direction rotated by -90 deg
    rho = p[..., 0] * np.cos(theta) + p[..., 1] * np.sin(theta)
    return normalise(np.stack([rho, theta], axis=-1))


def signed_distance(lines: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """``p . n - rho``: positive on the side the normal points to (away from the origin)."""
    a = as_lines(lines)
    p = np.asarray(points, dtype=float)
    return p[..., 0] * np.cos(a[..., 1]) + p[..., 1] * np.sin(a[..., 1]) - a[..., 0]


def project_to_line(lines: ArrayLike, points: ArrayLike) -> NDArray[np.float64]:
    """Coordinate of ``points`` along each line's direction, measured from its foot point [m]."""
    a = as_lines(lines)
    p = np.asarray(points, dtype=float)
    d = direction(a[..., 1])
    return p[..., 0] * d[..., 0] + p[..., 1] * d[..., 1]


def point_on_line(lines: ArrayLike, s: ArrayLike) -> NDArray[np.float64]:
    """Point at coordinate ``s`` along each line (inverse of :func:`project_to_line`)."""
    a = as_lines(lines)
    s = np.asarray(s, dtype=float)
    return foot_point(a) + s[..., None] * direction(a[..., 1])


@dataclass(frozen=True)
class Lines:
    """An array of infinite lines in normal form, shape ``(N, 2)``: ``(rho [m], theta [rad])``.

    Construction normalises (``rho >= 0``, ``theta in (-pi, pi]``).
    """

    data: NDArray[np.float64]

    def __post_init__(self) -> None:
        arr = normalise(np.atleast_2d(as_lines(self.data)))
        if arr.ndim != 2:
            raise ValueError(f"Lines holds a flat list of lines; got shape {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise ValueError("Lines must be finite")
        object.__setattr__(self, "data", arr)

    @property
    def rho(self) -> NDArray[np.float64]:
        return self.data[:, 0]

    @property
    def theta(self) -> NDArray[np.float64]:
        return self.data[:, 1]

    def __len__(self) -> int:
        return self.data.shape[0]

    def distance_to(self, other: Lines | ArrayLike, h: float = DEFAULT_H) -> NDArray[np.float64]:
        """Pairwise ``d_h`` matrix of shape ``(len(self), len(other))``."""
        o = other.data if isinstance(other, Lines) else np.atleast_2d(as_lines(other))
        return d_h(self.data[:, None, :], o[None, :, :], h)
