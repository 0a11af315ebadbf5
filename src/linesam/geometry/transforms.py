"""The line transforms between the vehicle and the map frame, with analytic Jacobians.

Frames: the map frame is fixed; a vehicle pose ``x = (x [m], y [m], psi [rad])`` is the vehicle
frame's origin and heading in the map frame (x forward, y to the left, psi anticlockwise from
the map x axis). Lines are ``(rho, theta)`` as in :mod:`linesam.geometry.lines`.

``g`` maps a vehicle-frame line into the map frame, ``h`` a map-frame line into the vehicle
frame. Both are piecewise: with the unconstrained expression ``rho'`` the result is
``(rho', theta')`` when ``rho' >= 0`` (vehicle and map origin on the same side of the line) and
``(-rho', theta' + pi)`` otherwise; on the second branch the rho row of each Jacobian is negated.

All functions broadcast: poses ``(..., 3)`` and lines ``(..., 2)``; Jacobians ``(..., 2, 3)``
with respect to the pose and ``(..., 2, 2)`` with respect to the line.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linesam.geometry.angles import wrap_angle
from linesam.geometry.lines import as_lines


class LineTransform(NamedTuple):
    """A transformed line with the Jacobians of the chosen branch."""

    line: NDArray[np.float64]  # (..., 2), normal form unless ``signed=True`` was asked for
    J_pose: NDArray[np.float64]  # (..., 2, 3)
    J_line: NDArray[np.float64]  # (..., 2, 2)
    flipped: NDArray[np.bool_]  # (...,) True on the second branch


def _pose(pose: ArrayLike) -> NDArray[np.float64]:
    p = np.asarray(pose, dtype=float)
    if p.ndim == 0 or p.shape[-1] != 3:
        raise ValueError(f"poses must have shape (..., 3) holding (x, y, psi); got {p.shape}")
    return p


def _finish(rho, theta, jp, jl, signed: bool) -> LineTransform:
    flipped = (rho < 0) & (not signed)
    sign = np.where(flipped, -1.0, 1.0)
    jp[..., 0, :] *= sign[..., None]
    jl[..., 0, :] *= sign[..., None]
    theta = wrap_angle(np.where(flipped, theta + np.pi, theta))
    line = np.stack([sign * rho, theta], axis=-1)
    return LineTransform(line, jp, jl, np.asarray(flipped))


def g(pose: ArrayLike, line_vehicle: ArrayLike, signed: bool = False) -> LineTransform:
    """Vehicle-frame line to the map frame.

    ``theta_m' = theta_v + psi``, ``rho_m' = rho_v + x cos(theta_m') + y sin(theta_m')``;
    second branch when ``rho_m' < 0``. With ``signed=True`` no branch is taken (signed rho,
    the smooth chart used inside filters).
    """
    p = _pose(pose)
    z = as_lines(line_vehicle)
    x, y, psi = p[..., 0], p[..., 1], p[..., 2]
    theta = z[..., 1] + psi
    c, s = np.cos(theta), np.sin(theta)
    rho = z[..., 0] + x * c + y * s
    drho_dtheta = -x * s + y * c
    shape = np.broadcast_shapes(p.shape[:-1], z.shape[:-1])
    jp = np.zeros((*shape, 2, 3))
    jl = np.zeros((*shape, 2, 2))
    jp[..., 0, 0] = c
    jp[..., 0, 1] = s
    jp[..., 0, 2] = drho_dtheta
    jp[..., 1, 2] = 1.0
    jl[..., 0, 0] = 1.0
    jl[..., 0, 1] = drho_dtheta
    jl[..., 1, 1] = 1.0
    return _finish(np.broadcast_to(rho, shape), np.broadcast_to(theta, shape), jp, jl, signed)


def h(pose: ArrayLike, line_map: ArrayLike, signed: bool = False) -> LineTransform:
    """Map-frame line to the vehicle frame (the observation function).

    ``theta_v' = theta_m - psi``, ``rho_v' = rho_m - (x cos theta_m + y sin theta_m)``;
    second branch when ``rho_v' < 0`` (vehicle and map origin on opposite sides of the line).
    """
    p = _pose(pose)
    m = as_lines(line_map)
    x, y, psi = p[..., 0], p[..., 1], p[..., 2]
    c, s = np.cos(m[..., 1]), np.sin(m[..., 1])
    rho = m[..., 0] - (x * c + y * s)
    theta = m[..., 1] - psi
    shape = np.broadcast_shapes(p.shape[:-1], m.shape[:-1])
    jp = np.zeros((*shape, 2, 3))
    jl = np.zeros((*shape, 2, 2))
    jp[..., 0, 0] = -c
    jp[..., 0, 1] = -s
    jp[..., 1, 2] = -1.0
    jl[..., 0, 0] = 1.0
    jl[..., 0, 1] = x * s - y * c
    jl[..., 1, 1] = 1.0
    return _finish(np.broadcast_to(rho, shape), np.broadcast_to(theta, shape), jp, jl, signed)


def transform_point_to_map(pose: ArrayLike, points_vehicle: ArrayLike) -> NDArray[np.float64]:
    """Vehicle-frame points ``(..., 2)`` to map-frame points."""
    p = _pose(pose)
    q = np.asarray(points_vehicle, dtype=float)
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack(
        [p[..., 0] + c * q[..., 0] - s * q[..., 1], p[..., 1] + s * q[..., 0] + c * q[..., 1]],
        axis=-1,
    )


def transform_point_to_vehicle(pose: ArrayLike, points_map: ArrayLike) -> NDArray[np.float64]:
    """Map-frame points ``(..., 2)`` to vehicle-frame points."""
    p = _pose(pose)
    q = np.asarray(points_map, dtype=float)
    dx, dy = q[..., 0] - p[..., 0], q[..., 1] - p[..., 1]
    c, s = np.cos(p[..., 2]), np.sin(p[..., 2])
    return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=-1)


def compose(pose: ArrayLike, delta: ArrayLike) -> NDArray[np.float64]:
    """``pose (+) delta``: apply a motion ``delta`` expressed in the vehicle frame of ``pose``."""
    p = _pose(pose)
    d = _pose(delta)
    xy = transform_point_to_map(p, d[..., :2])
    return np.concatenate([xy, wrap_angle(p[..., 2] + d[..., 2])[..., None]], axis=-1)


def between(pose_a: ArrayLike, pose_b: ArrayLike) -> NDArray[np.float64]:
    """``pose_a (-) pose_b`` inverse of :func:`compose`: the motion from a to b in a's frame."""
    a = _pose(pose_a)
    b = _pose(pose_b)
    xy = transform_point_to_vehicle(a, b[..., :2])
    return np.concatenate([xy, wrap_angle(b[..., 2] - a[..., 2])[..., None]], axis=-1)
