import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st

from conftest import numerical_jacobian
from linesam.geometry.angles import angle_diff
from linesam.geometry.circles import circle_tangent, fit_circle, observe_circle
from linesam.geometry.lines import align_to
from linesam.geometry.segments import Arc
from linesam.geometry.transforms import transform_point_to_vehicle

coord = st.floats(-20, 20, allow_nan=False)
ang = st.floats(-np.pi, np.pi, allow_nan=False)
radius = st.floats(0.5, 20.0, allow_nan=False)


def _diff(a, b):
    """Line difference with the theta wrapped (numerical Jacobians across +-pi)."""
    return np.array([a[0] - b[0], angle_diff(a[1], b[1])])


def _check(fun, pose, circle, mid, tol=1e-6):
    out = fun(pose, circle, mid)
    for J, x0, put in ((out.J_pose, pose, lambda x: (x, circle)),
                       (out.J_circle, circle, lambda x: (pose, x))):
        def f(x, put=put):
            p, c = put(x)
            return _diff(fun(p, c, mid).line, out.line)

        np.testing.assert_allclose(J, numerical_jacobian(f, x0), atol=1e-6, rtol=1e-5)


@given(coord, coord, radius, ang, st.floats(0.5, 30.0))
def test_the_tangent_at_a_point_of_the_arc_is_the_arcs_tangent(cx, cy, r, phi, rng_m):
    """In the chart of the module docstring (normal away from the centre: theta = phi), the
    same line as ``Arc.tangent``; a fit of such tangents gives the circle back."""
    circle = np.array([cx, cy, r])
    point = np.array([cx, cy]) + r * np.array([np.cos(phi), np.sin(phi)])
    # any pose that sees that point: the prediction does not depend on where it is seen from
    pose = np.array([point[0] - rng_m * np.cos(phi), point[1] - rng_m * np.sin(phi), 0.3])
    mid = transform_point_to_vehicle(pose, point)
    t = circle_tangent(pose, circle, mid)
    assert angle_diff(t.line[1], phi) == pytest.approx(0.0, abs=1e-9)
    assert t.line[0] == pytest.approx(cx * np.cos(phi) + cy * np.sin(phi) + r, abs=1e-9)
    arc = Arc((cx, cy), r, start=phi - 0.1, span=0.2)
    aligned, _ = align_to(arc.tangent(phi), t.line)  # the same line, whatever its sign
    np.testing.assert_allclose(_diff(aligned, arc.tangent(phi)), 0.0, atol=1e-9)
    n = np.array([np.cos(t.line[1]), np.sin(t.line[1])])
    assert n @ point == pytest.approx(t.line[0], abs=1e-9)  # the line passes through the point
    # round trip: tangents predicted at three points of the circle fit the circle
    phis = phi + np.array([0.0, 0.7, -0.9])
    pts = np.array([cx, cy]) + r * np.c_[np.cos(phis), np.sin(phis)]
    lines = np.array([circle_tangent([0.0, 0.0, 0.0], circle, p).line for p in pts])
    np.testing.assert_allclose(fit_circle(lines).circle, circle, atol=1e-7)


@given(coord, coord, ang, coord, coord, radius, coord, coord)
def test_jacobians_match_numerical_ones(x, y, psi, cx, cy, r, mx, my):
    pose, circle, mid = np.array([x, y, psi]), np.array([cx, cy, r]), np.array([mx, my])
    c, s = np.cos(psi), np.sin(psi)
    m = np.array([x + c * mx - s * my, y + s * mx + c * my])
    assume(np.hypot(*(m - [cx, cy])) > 0.5)
    for fun in (circle_tangent, observe_circle):
        _check(fun, pose, circle, mid)


@pytest.mark.parametrize("case", ["tangent through the map origin", "vehicle on the tangent"])
def test_jacobians_at_the_edge_cases(case):
    if case == "tangent through the map origin":  # origin outside the circle (5, 0, 3): the
        # tangent at (3.2, 2.4) passes through it (rho = 5 cos(phi) + 3 = 0), with a slope
        circle, pose = np.array([5.0, 0.0, 3.0]), np.array([0.5, 1.0, 0.4])
        point = np.array([3.2, 2.4])
    else:  # the vehicle at the tangent point: rho_v = 0 in the vehicle frame
        circle = np.array([1.0, -2.0, 5.0])
        point = circle[:2] + 5.0 * np.array([0.6, 0.8])
        pose = np.array([point[0], point[1], -0.7])
    mid = transform_point_to_vehicle(pose, point)
    t = circle_tangent(pose, circle, mid)
    v = observe_circle(pose, circle, mid)
    if case == "tangent through the map origin":
        assert abs(t.line[0]) < 1e-12
    else:
        assert abs(v.line[0]) < 1e-12
    for fun in (circle_tangent, observe_circle):
        _check(fun, pose, circle, mid)
        # and either side of the edge: no jump, no explosion
        signs = set()
        for eps in (1e-6, -1e-6):
            shifted = fun(pose + [eps, eps, 0.0], circle, mid)
            assert np.all(np.abs(_diff(shifted.line, fun(pose, circle, mid).line)) < 1e-4)
            signs.add(bool(shifted.line[0] > 0))
        if fun is (circle_tangent if case == "tangent through the map origin"
                   else observe_circle):
            assert signs == {True, False}  # the edge is crossed, in the signed chart


@given(coord, coord, ang, coord, coord, radius, ang, st.floats(-np.pi, np.pi))
def test_a_rotation_about_the_centre_is_not_observed(x, y, psi, cx, cy, r, phi, alpha):
    """The vehicle and its view rotated about the centre see the same line: the prediction and
    its pose Jacobian along that rotation are zero (what line landmarks get wrong)."""
    point = np.array([cx, cy]) + r * np.array([np.cos(phi), np.sin(phi)])
    pose = np.array([x, y, psi])
    assume(np.hypot(x - point[0], y - point[1]) > 0.1)
    mid = transform_point_to_vehicle(pose, point)
    circle = np.array([cx, cy, r])
    v = observe_circle(pose, circle, mid)
    ca, sa = np.cos(alpha), np.sin(alpha)
    d = pose[:2] - [cx, cy]
    rotated = np.array([cx + ca * d[0] - sa * d[1], cy + sa * d[0] + ca * d[1], psi + alpha])
    np.testing.assert_allclose(_diff(observe_circle(rotated, circle, mid).line, v.line), 0.0,
                               atol=1e-9)
    generator = np.array([-d[1], d[0], 1.0])  # d pose / d alpha at alpha = 0
    np.testing.assert_allclose(v.J_pose @ generator, 0.0, atol=1e-9)


def test_midpoint_at_the_centre_is_an_error():
    with pytest.raises(ValueError, match="centre"):
        circle_tangent([1.0, 2.0, 0.0], [1.0, 2.0, 3.0], [0.0, 0.0])


def test_broadcasts_over_measurements(rng):
    mids = rng.uniform(2, 6, (7, 2))
    t = circle_tangent([0.0, 0.0, 0.2], [0.5, -0.5, 8.0], mids)
    assert t.line.shape == (7, 2) and t.J_pose.shape == (7, 2, 3)
    for i in range(7):
        np.testing.assert_allclose(circle_tangent([0.0, 0.0, 0.2], [0.5, -0.5, 8.0],
                                                  mids[i]).J_circle, t.J_circle[i])


def test_fit_recovers_the_circle_from_noise_free_tangents(rng):
    circle = np.array([3.0, 0.0, np.sqrt(74.0)])  # the arena's curved wall
    phi = rng.uniform(-0.95, 0.95, 6)
    lines = np.c_[3.0 * np.cos(phi) + circle[2], phi]
    fit = fit_circle(lines)
    np.testing.assert_allclose(fit.circle, circle, atol=1e-9)
    assert fit.chi2 < 1e-15 and fit.dof == 3


@pytest.mark.parametrize("rotated", [False, True])
def test_fit_with_noise_is_within_its_covariance(rng, rotated):
    """Tangents with Gaussian errors of a known covariance: independent rho and theta errors,
    or (``rotated``) a theta error that rotates the tangent about its tangent point plus a rho
    error along its normal (correlated in the map frame). The fit's error against its
    covariance: mean 3 (3 dof)."""
    circle = np.array([3.0, 0.0, np.sqrt(74.0)])  # the arena's curved wall
    D = np.diag([0.1**2, np.deg2rad(4.0) ** 2])
    z2 = []
    for _ in range(400):
        phi = rng.uniform(-0.95, 0.95, 8)
        lever = -np.sin(phi) * circle[0] + np.cos(phi) * circle[1]  # d rho / d theta about it
        J = np.zeros((8, 2, 2))
        J[:, 0, 0] = J[:, 1, 1] = 1.0
        J[:, 0, 1] = lever if rotated else 0.0
        C = J @ D @ np.swapaxes(J, 1, 2)
        noise = np.einsum("kij,kj->ki", np.linalg.cholesky(C), rng.normal(size=(8, 2)))
        lines = np.c_[circle[0] * np.cos(phi) + circle[2], phi] + noise
        fit = fit_circle(lines, C)
        e = fit.circle - circle
        z2.append(e @ np.linalg.solve(fit.cov, e))
    assert 2.6 < np.mean(z2) < 3.4


def test_fit_refuses_what_is_not_a_circle():
    with pytest.raises(ValueError, match="at least 3"):
        fit_circle([[1.0, 0.0], [1.0, 0.5]])
    with pytest.raises(ValueError, match="parallel"):
        fit_circle([[1.0, 0.3], [2.0, 0.3], [3.0, 0.3]])
    phi = np.array([-0.5, 0.0, 0.5])  # normals towards the centre: the twin chart
    with pytest.raises(ValueError, match="radius"):
        fit_circle(np.c_[-(np.cos(phi) * 3.0 + 8.0), phi + np.pi])
