"""A curved wall as a circle seen by a line sensor, with analytic Jacobians.

A circle landmark is ``c = (cx [m], cy [m], r [m])`` in the map frame, ``r > 0``. A line sensor
reports a piece of a curved wall as one line, the tangent at that piece
(:meth:`linesam.geometry.segments.Arc.tangent` simulates it so). The tangent predicted for a
measurement is the circle's tangent at the bearing, from the centre, of the measured segment's
midpoint ``m_v`` (vehicle frame) taken to the map frame with the pose,
``m = (x, y) + R(psi) m_v``:

``phi = atan2(m - (cx, cy))``, ``theta = phi``, ``rho = cx cos phi + cy sin phi + r``

(the normal points away from the centre; ``rho`` is in the signed chart of
:mod:`linesam.geometry.lines`, negative where the map origin lies beyond the tangent). So the
tangent point moves with what is seen, as the sensor's tangents do, and a rotation of the
vehicle and its view about the centre leaves the prediction unchanged: a circle does not
constrain that rotation, which line landmarks for the pieces of a curve wrongly claim to do
(benchmarks/RESULTS.md, "Why the long runs with the arc fail").

Undefined where the midpoint is at the centre (no bearing): :func:`circle_tangent` raises there.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linesam.geometry.lines import as_lines, line_residual
from linesam.geometry.transforms import h, transform_point_to_map

#: Below this distance [m] between the midpoint and the centre the bearing is undefined.
MIN_CENTRE_DISTANCE = 1e-9


class CircleTangent(NamedTuple):
    """A predicted line with its Jacobians: ``line`` (..., 2) ``(rho, theta)`` (signed chart),
    ``J_pose`` (..., 2, 3) w.r.t. the map-frame pose ``(x, y, psi)`` and ``J_circle``
    (..., 2, 3) w.r.t. ``(cx, cy, r)``."""

    line: NDArray[np.float64]
    J_pose: NDArray[np.float64]
    J_circle: NDArray[np.float64]


def _as(a: ArrayLike, n: int, what: str) -> NDArray[np.float64]:
    v = np.asarray(a, dtype=float)
    if v.ndim == 0 or v.shape[-1] != n:
        raise ValueError(f"{what} must have shape (..., {n}); got {v.shape}")
    return v


def circle_tangent(pose: ArrayLike, circle: ArrayLike, mid_vehicle: ArrayLike) -> CircleTangent:
    """The map-frame tangent of ``circle`` at the bearing of ``mid_vehicle`` (see the module
    docstring), with its Jacobians. Broadcasts over leading axes."""
    p, c = _as(pose, 3, "poses"), _as(circle, 3, "circles")
    m = transform_point_to_map(p, _as(mid_vehicle, 2, "midpoints"))
    rx, ry = m[..., 0] - p[..., 0], m[..., 1] - p[..., 1]  # R(psi) m_v
    dx, dy = m[..., 0] - c[..., 0], m[..., 1] - c[..., 1]
    dist = np.hypot(dx, dy)
    if np.any(~(dist > MIN_CENTRE_DISTANCE)):
        raise ValueError("circle_tangent: a segment midpoint is at the circle's centre "
                         "(no bearing)")
    phi = np.arctan2(dy, dx)
    nx, ny = dx / dist, dy / dist
    tx, ty = -ny, nx  # d n / d phi
    rho = c[..., 0] * nx + c[..., 1] * ny + c[..., 2]
    lever = c[..., 0] * tx + c[..., 1] * ty  # d rho / d phi
    shape = rho.shape
    Jp = np.zeros((*shape, 2, 3))
    Jc = np.zeros((*shape, 2, 3))
    # d phi = t . (d m - d c) / dist; d m / d psi = (-ry, rx)
    Jp[..., 1, 0], Jp[..., 1, 1] = tx / dist, ty / dist
    Jp[..., 1, 2] = (-tx * ry + ty * rx) / dist
    Jc[..., 1, 0], Jc[..., 1, 1] = -tx / dist, -ty / dist
    # d rho = lever d phi + n . d c + d r
    Jp[..., 0, :] = lever[..., None] * Jp[..., 1, :]
    Jc[..., 0, :] = lever[..., None] * Jc[..., 1, :]
    Jc[..., 0, 0] += nx
    Jc[..., 0, 1] += ny
    Jc[..., 0, 2] = 1.0
    return CircleTangent(np.stack([rho, phi], axis=-1), Jp, Jc)


def observe_circle(pose: ArrayLike, circle: ArrayLike, mid_vehicle: ArrayLike) -> CircleTangent:
    """The vehicle-frame line predicted for a measurement of ``circle`` whose segment midpoint
    is ``mid_vehicle``: ``h(pose, circle_tangent(...))`` in the signed chart (callers align
    the branch to the measurement, as for line landmarks:
    :func:`linesam.geometry.lines.line_residual`), with the chained Jacobians."""
    t = circle_tangent(pose, circle, mid_vehicle)
    v = h(pose, t.line, signed=True)
    return CircleTangent(v.line, v.J_pose + v.J_line @ t.J_pose, v.J_line @ t.J_circle)


def circle_residual(pose: ArrayLike, circle: ArrayLike, z: ArrayLike, mid_vehicle: ArrayLike
                    ) -> tuple[NDArray, NDArray, NDArray]:
    """Residuals ``z - h`` (..., 2) of measured vehicle-frame lines ``z`` against
    :func:`observe_circle`, the prediction written in the branch closest to each measurement
    (:func:`linesam.geometry.lines.line_residual`), with the Jacobians of that prediction in
    the map-frame pose and in the circle (the twin negates their rho rows)."""
    pred = observe_circle(pose, circle, mid_vehicle)
    res, flip = line_residual(z, pred.line)
    sign = np.where(flip, -1.0, 1.0)[..., None]
    Jp, Jc = pred.J_pose.copy(), pred.J_circle.copy()
    Jp[..., 0, :] *= sign
    Jc[..., 0, :] *= sign
    return res, Jp, Jc


class CircleFit(NamedTuple):
    """A circle fitted to tangent lines: ``circle`` (cx, cy, r), its covariance (3, 3), the
    weighted sum of squared rho residuals ``chi2`` and its degrees of freedom ``dof``."""

    circle: NDArray[np.float64]
    cov: NDArray[np.float64]
    chi2: float
    dof: int


def fit_circle(lines: ArrayLike, covs: ArrayLike | None = None, iterations: int = 3
               ) -> CircleFit:
    """The circle tangent to map-frame ``lines`` (k >= 3, each line's normal pointing away from
    the centre, i.e. in the chart of :func:`circle_tangent`), by weighted least squares.

    Each tangent gives ``cos(theta) cx + sin(theta) cy + r = rho``, linear in the circle.
    ``covs`` (k, 2, 2) are the lines' covariances; a tangent's weight is the inverse of the
    variance of its residual ``rho - n(theta) . c - r``, whose differential is
    ``d rho - (t . c) d theta`` (``t = (-sin theta, cos theta)``), at the current fit
    (``iterations`` passes), since theta enters the design matrix. A tangent whose error is a
    rotation about its tangent point (``d rho = (t . c) d theta``) leaves the residual
    unchanged to first order: it is still tangent to the circle. Without ``covs`` every
    tangent has unit weight and the covariance is scaled by the residual variance (with
    exactly three tangents there is none: it is then ``(A^T A)^-1``, i.e. unit rho variance).
    Raises ValueError with fewer than three tangents, when their normals do not span the
    plane (parallel tangents) or when ``r <= 0``.
    """
    ln = as_lines(lines).reshape(-1, 2)
    k = len(ln)
    if k < 3:
        raise ValueError(f"fit_circle needs at least 3 tangents; got {k}")
    C = None if covs is None else np.asarray(covs, dtype=float).reshape(k, 2, 2)
    A = np.column_stack([np.cos(ln[:, 1]), np.sin(ln[:, 1]), np.ones(k)])
    b = ln[:, 0]
    if np.linalg.matrix_rank(A, tol=1e-9) < 3:
        raise ValueError("fit_circle: the tangents do not determine a circle (parallel normals)")
    w = np.ones(k)

    def solve(w: NDArray) -> NDArray:
        return np.linalg.lstsq(A * np.sqrt(w)[:, None], b * np.sqrt(w), rcond=None)[0]

    sol = solve(w)
    for _ in range(max(1, iterations) if C is not None else 0):
        lever = -np.sin(ln[:, 1]) * sol[0] + np.cos(ln[:, 1]) * sol[1]
        w = 1.0 / (C[:, 0, 0] - 2 * lever * C[:, 0, 1] + lever**2 * C[:, 1, 1])
        sol = solve(w)  # the returned circle, cov and chi2 all use these weights
    if not sol[2] > 0:
        raise ValueError(f"fit_circle: radius {sol[2]:.3g} m <= 0 (normals towards the centre?)")
    res = b - A @ sol
    N = (A * w[:, None]).T @ A
    cov = np.linalg.inv(N)
    chi2 = float(res @ (w * res))
    if C is None and k > 3:  # unit weights: scale by the residual variance
        cov = cov * chi2 / (k - 3)
    return CircleFit(sol, 0.5 * (cov + cov.T), chi2, k - 3)
