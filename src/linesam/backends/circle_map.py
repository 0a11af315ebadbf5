"""Circle landmarks for curved walls in the smoothers: finding one among the line landmarks,
and associating measurements with it.

A curved wall measured as tangents ends up as a fan of line landmarks (the extent check and the
curvature test of :mod:`linesam.backends.slam_association` split it). Under a rotation of the
vehicle about the wall's centre that fan is self-similar: a rotated view pairs each tangent with
a neighbouring line, so the fan pulls a heading error towards the rotated map instead of
resisting it (benchmarks/RESULTS.md, "How a long isam2 run with the arc loses its heading").
A circle ``(cx, cy, r)`` (:mod:`linesam.geometry.circles`) observes the distance to the centre
and the bearing of the centre in the vehicle frame, not that rotation.

:func:`find_circle` looks for a circle among line landmarks the curvature test found curved:
each line is oriented so that its normal points away from the hypothesised centre (with the
vehicle that first saw it inside the circle, or outside), :func:`~linesam.geometry.circles.
fit_circle` fits them, and the worst-fitting line is dropped until the rest pass (chi-square
gate on the fit, radius within :data:`RADIUS_RANGE` and known to :data:`MAX_RADIUS_SE`, the
members' normals spread over :data:`MIN_SPREAD`, every line's observed tangent points at the
circle's tangent points of their own bearing) or fewer than ``min_lines`` are left.

:func:`circle_compatibility`: squared Mahalanobis distance of each measurement to each circle
with the joint covariance of the predicted pose and the circles. A circle's observed extent is
the interval of bearings, from its centre, of the measured segments' midpoints (the tangent
points); a measurement whose midpoint's bearing lies outside it widened by ``tolerance / r`` is
not associated with it (:meth:`BearingExtent.allowed`), the angular form of the line landmarks'
extent check. (The segments' end points, as for lines, let a long segment of a straight wall
next to the curved one overlap it, and then widen it.)
"""

from __future__ import annotations

from typing import NamedTuple

import gtsam
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam.geometry.angles import wrap_angle
from linesam.geometry.circles import circle_residual, fit_circle
from linesam.geometry.lines import as_lines, flip_covariance, normal, twin

#: admissible radii [m] of a circle found among line landmarks
RADIUS_RANGE = (1.0, 200.0)
#: largest angle [rad] between a line's normal and the bearing, from the found circle's
#: centre, of its observed tangent points (a straight wall's lines fail it)
MAX_BEARING_ERROR = np.deg2rad(15.0)
#: a found circle's radius standard error, at most this fraction of the radius
MAX_RADIUS_SE = 0.05
#: least spread [rad] of the members' normal angles (tangents over a wider arc fix the centre)
MIN_SPREAD = np.deg2rad(30.0)


def C(j: int) -> int:
    """GTSAM key of circle ``j``."""
    return gtsam.symbol("c", j)


class FoundCircle(NamedTuple):
    """A circle fitted to line landmarks ``members``: ``circle`` (cx, cy, r), ``cov`` (3, 3)
    the fit's covariance, ``chi2`` / ``dof`` of the fit and ``inside`` (the viewpoints lie
    inside it: a concave wall)."""

    circle: NDArray
    cov: NDArray
    members: NDArray
    chi2: float
    dof: int
    inside: bool


def orient(lines: NDArray, viewpoints: NDArray, inside: bool, covs: NDArray | None = None
           ) -> tuple[NDArray, NDArray | None]:
    """Each map-frame line (k, 2) in the chart whose normal points away from a circle's centre,
    given a point it was seen from (k, 2): with the viewpoint inside the circle the viewpoint
    is on the centre's side of the tangent (``n . v < rho``), outside on the other side. Returns
    the lines and their covariances ``covs`` (k, 2, 2) in that chart (a twinned line's
    rho-theta covariance changes sign), ``None`` without ``covs``."""
    ln = as_lines(lines).reshape(-1, 2)
    side = ln[:, 0] - np.einsum("ki,ki->k", normal(ln[:, 1]), viewpoints)
    flip = (side < 0) if inside else (side > 0)
    ln = np.where(flip[:, None], twin(ln), ln)
    return ln, None if covs is None else flip_covariance(np.reshape(covs, (-1, 2, 2)), flip)


def _tangent_points_ok(circle: NDArray, lines: NDArray, points: NDArray) -> NDArray:
    """(k,) every finite tangent point of line ``i`` (points (k, p, 2)) has a bearing from the
    centre within :data:`MAX_BEARING_ERROR` of the oriented line's normal angle."""
    d = points - circle[:2]
    bearing = np.arctan2(d[..., 1], d[..., 0])
    err = np.abs(wrap_angle(bearing - lines[:, 1:2]))
    return np.all(np.where(np.isfinite(err), err <= MAX_BEARING_ERROR, True), axis=1)


def find_circle(lines: NDArray, covs: NDArray, tangent_points: NDArray, viewpoints: NDArray,
                min_lines: int = 4, probability: float = 0.999) -> FoundCircle | None:
    """A circle tangent to at least ``min_lines`` of the map-frame ``lines`` (k, 2) with
    covariances ``covs`` (k, 2, 2), observed tangent points ``tangent_points`` (k, p, 2) and
    viewpoints (k, 2) (see the module docstring); ``None`` if there is none. ``members`` index
    into ``lines``."""
    best: FoundCircle | None = None
    for inside in (True, False):
        ln, cv = orient(lines, viewpoints, inside, covs)
        idx = np.arange(len(ln))
        while len(idx) >= max(min_lines, 3):
            try:
                fit = fit_circle(ln[idx], cv[idx])
            except ValueError:
                break
            c = fit.circle
            lever = -np.sin(ln[idx, 1]) * c[0] + np.cos(ln[idx, 1]) * c[1]
            C_ = cv[idx]
            var = C_[:, 0, 0] - 2 * lever * C_[:, 0, 1] + lever**2 * C_[:, 1, 1]
            res = ln[idx, 0] - (np.cos(ln[idx, 1]) * c[0] + np.sin(ln[idx, 1]) * c[1] + c[2])
            z2 = res**2 / var
            ok_pts = _tangent_points_ok(c, ln[idx], tangent_points[idx])
            th = ln[idx, 1]
            spread = np.ptp(wrap_angle(th - np.arctan2(np.sin(th).mean(), np.cos(th).mean())))
            if (ok_pts.all() and fit.dof > 0 and fit.chi2 <= chi2.ppf(probability, fit.dof)
                    and RADIUS_RANGE[0] <= c[2] <= RADIUS_RANGE[1]
                    and np.sqrt(fit.cov[2, 2]) <= MAX_RADIUS_SE * c[2]
                    and spread >= MIN_SPREAD):
                if best is None or len(idx) > len(best.members):
                    best = FoundCircle(c, fit.cov, idx.copy(), fit.chi2, fit.dof, inside)
                break
            worst = int(np.argmax(np.where(ok_pts, z2, np.inf)))
            idx = np.delete(idx, worst)
    return best


def tangent_to(circle: NDArray, cov: NDArray, inside: bool, lines: NDArray, covs: NDArray,
               tangent_points: NDArray, viewpoints: NDArray, probability: float = 0.999,
               extent: tuple[BearingExtent, int, float] | None = None) -> NDArray[np.bool_]:
    """(k,): map-frame line ``i`` (``lines`` (k, 2), ``covs`` (k, 2, 2), observed tangent
    points (k, p, 2), viewpoints (k, 2)) is a tangent of the circle (``cov`` (3, 3)): its rho
    residual against the circle is within the chi-square gate of ``probability`` (1 dof; the
    variance of both), and either its tangent points pass the bearing test of
    :func:`find_circle` or, with ``extent = (extents, j, tolerance)``, the point where it
    touches the circle lies in circle ``j``'s observed extent (a line born while the heading
    was off has tangent points recorded at that heading; measured on seed 0, two such arc lines
    born at 29.9 and -21.6 deg heading errors took 152 and 91 arc measurements). Used to let a
    circle take over lines of its wall born later."""
    ln, covs = orient(lines, viewpoints, inside, covs)
    if len(ln) == 0:
        return np.zeros(0, dtype=bool)
    n = np.stack([np.cos(ln[:, 1]), np.sin(ln[:, 1])], axis=-1)
    t = np.stack([-n[:, 1], n[:, 0]], axis=-1)
    res = ln[:, 0] - (n @ circle[:2] + circle[2])
    lever = t @ circle[:2]
    var_l = covs[:, 0, 0] - 2 * lever * covs[:, 0, 1] + lever**2 * covs[:, 1, 1]
    J = np.column_stack([n, np.ones(len(ln))])  # d(n . c + r) / d(cx, cy, r)
    var_c = np.einsum("ki,ij,kj->k", J, cov, J)
    ok = res**2 <= chi2.ppf(probability, 1) * (var_l + var_c)
    seen = _tangent_points_ok(circle, ln, tangent_points)
    if extent is not None and extent[2] >= 0:
        ext, j, tolerance = extent
        touch = circle[:2] + circle[2] * n  # the oriented normal points away from the centre
        seen |= ext.allowed(circle[None], touch, tolerance, [j])[:, 0]
    return ok & seen


def bearings(circle: NDArray, points: NDArray) -> NDArray:
    """Bearings [rad] of map-frame points (..., 2) from the circle's centre."""
    d = np.asarray(points, float) - circle[:2]
    return np.arctan2(d[..., 1], d[..., 0])


class BearingExtent:
    """Observed extent of each circle as an interval of bearings: ``ref`` (C,) a reference
    bearing and ``lo``, ``hi`` (C,) the interval as offsets from it, in ``(-pi, pi]``."""

    def __init__(self) -> None:
        self.ref = np.zeros(0)
        self.lo = np.zeros(0)
        self.hi = np.zeros(0)

    def add(self, circle: NDArray, points: NDArray) -> None:
        """A new circle whose extent covers the bearings of map-frame ``points`` (n, 2)."""
        p = np.asarray(points, float).reshape(-1, 2)
        p = p[np.all(np.isfinite(p), axis=1)]
        b = bearings(circle, p)
        ref = float(np.arctan2(np.sin(b).mean(), np.cos(b).mean())) if len(b) else 0.0
        off = wrap_angle(b - ref) if len(b) else np.zeros(1)
        self.ref = np.append(self.ref, ref)
        self.lo = np.append(self.lo, off.min())
        self.hi = np.append(self.hi, off.max())

    def extend(self, j: int, circle: NDArray, points: NDArray) -> None:
        """Widen circle ``j``'s extent by the bearings of ``points`` (n, 2)."""
        off = wrap_angle(bearings(circle, points) - self.ref[j])
        off = off[np.isfinite(off)]
        if len(off):
            self.lo[j] = min(self.lo[j], off.min())
            self.hi[j] = max(self.hi[j], off.max())

    def allowed(self, circles: NDArray, points: NDArray, tolerance: float,
                ids: list[int] | None = None) -> NDArray[np.bool_]:
        """(M, C): the bearing of map-frame tangent point ``i`` (a measured segment's midpoint,
        (M, 2)) from circle ``j``'s centre lies in its extent widened by ``tolerance`` metres of
        arc on each side (negative: no check). ``ids``: which circles ``circles`` are (default:
        the first ``C``)."""
        m, c = len(points), len(circles)
        if tolerance < 0 or c == 0:
            return np.ones((m, c), dtype=bool)
        out = np.zeros((m, c), dtype=bool)
        for col, circ in enumerate(circles):
            j = col if ids is None else ids[col]
            off = wrap_angle(bearings(circ, points) - self.ref[j])  # (M,)
            widen = tolerance / max(float(circ[2]), 1e-9)
            out[:, col] = (off >= self.lo[j] - widen) & (off <= self.hi[j] + widen)
        return out


class CirclePrediction(NamedTuple):
    """Innovations ``nu`` (M, C, 2) (``z - h``, branch aligned), map-frame Jacobians
    ``Jp`` (M, C, 2, 3) in the pose and ``Jc`` (M, C, 2, 3) in the circle, and ``d2`` (M, C)."""

    nu: NDArray
    Jp: NDArray
    Jc: NDArray
    d2: NDArray


def circle_compatibility(pose: NDArray, P: NDArray, offset: int, circles: NDArray,
                         z: NDArray, R: NDArray, mid_vehicle: NDArray) -> CirclePrediction:
    """Individual compatibility of measurements ``z`` (M, 2) with covariances ``R`` (M, 2, 2)
    and segment midpoints ``mid_vehicle`` (M, 2) (vehicle frame) with ``circles`` (C, 3).
    ``P``: the joint covariance of the map-frame pose (rows 0-2) and the circles (circle ``j``
    at rows ``offset + 3 j``)."""
    m, c = len(z), len(circles)
    nu = np.zeros((m, c, 2))
    Jp = np.zeros((m, c, 2, 3))
    Jc = np.zeros((m, c, 2, 3))
    d2 = np.full((m, c), np.inf)
    for j in range(c):
        res, jp, jc = circle_residual(pose, circles[j], z, mid_vehicle)
        o = offset + 3 * j
        Ppp, Ppc, Pcc = P[:3, :3], P[:3, o:o + 3], P[o:o + 3, o:o + 3]
        cross = jp @ Ppc @ np.swapaxes(jc, -1, -2)
        S = (jp @ Ppp @ np.swapaxes(jp, -1, -2) + cross + np.swapaxes(cross, -1, -2)
             + jc @ Pcc @ np.swapaxes(jc, -1, -2) + R)
        nu[:, j], Jp[:, j], Jc[:, j] = res, jp, jc
        with np.errstate(invalid="ignore"):
            d2[:, j] = np.einsum("mi,mi->m", res, np.linalg.solve(S, res[..., None])[..., 0])
    return CirclePrediction(nu, Jp, Jc, d2)

