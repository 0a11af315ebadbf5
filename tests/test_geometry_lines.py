import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from linesam.geometry import (
    align_to,
    angle_diff,
    d_h,
    line_residual,
    line_through,
    normalise,
    same_line,
    twin,
    wrap_angle,
)
from linesam.geometry.lines import Lines, flip_covariance, signed_distance

angles = st.floats(-50.0, 50.0, allow_nan=False)
rhos = st.floats(-30.0, 30.0, allow_nan=False)


@given(angles)
def test_wrap_angle_range_and_equivalence(a):
    w = wrap_angle(a)
    assert -np.pi < w <= np.pi
    assert abs(np.sin(w) - np.sin(a)) < 1e-9 and abs(np.cos(w) - np.cos(a)) < 1e-9


def test_wrap_angle_edges():
    assert wrap_angle(np.pi) == np.pi
    assert wrap_angle(-np.pi) == np.pi
    assert wrap_angle(3 * np.pi) == np.pi
    np.testing.assert_allclose(wrap_angle([0.0, 2 * np.pi, -0.5]), [0.0, 0.0, -0.5], atol=1e-15)
    # just above pi: np.mod rounds up to 2 pi there; the result must stay in (-pi, pi]
    just_above = np.pi + 4.669697461688542e-16
    assert -np.pi < wrap_angle(just_above) <= np.pi
    assert -np.pi < normalise([-1.0, 4.669697461688542e-16])[1] <= np.pi  # found by hypothesis
    for k in range(1, 60):
        a = np.nextafter(-np.pi, -4.0) - k * 1e-16
        assert -np.pi < wrap_angle(a) <= np.pi


@given(rhos, angles)
def test_normal_form_and_twin(rho, theta):
    n = normalise([rho, theta])
    assert n[0] >= 0 and -np.pi < n[1] <= np.pi
    np.testing.assert_allclose(normalise(n), n)
    assert same_line([rho, theta], twin([rho, theta]), atol=1e-9)
    assert d_h([rho, theta], n) < 1e-9


@given(rhos, angles, rhos, angles, rhos, angles)
def test_d_h_is_a_metric_on_lines(r1, t1, r2, t2, r3, t3):
    a, b, c = np.array([r1, t1]), np.array([r2, t2]), np.array([r3, t3])
    h = np.deg2rad(10)
    assert abs(d_h(a, b, h) - d_h(b, a, h)) < 1e-9
    assert abs(d_h(a, b, h) - d_h(twin(a), b, h)) < 1e-9
    assert d_h(a, c, h) <= d_h(a, b, h) + d_h(b, c, h) + 1e-9  # triangle inequality
    # zero for the same line (and its twin) only; never more than the direct parameter distance
    assert d_h(a, twin(a), h) < 1e-12 and d_h(a, a + [1e-3, 0.0], h) > 0.99e-3
    if d_h(a, b, h) < 1e-12:
        assert same_line(a, b, atol=1e-6)
    direct = np.hypot(r1 - r2, angle_diff(t1, t2) / h)
    assert d_h(a, b, h) <= direct + 1e-9
    assert d_h(a, b, h) >= min(abs(r1 - r2), abs(r1 + r2)) - 1e-9  # rho alone bounds it below


def test_d_h_formula_values():
    h = np.deg2rad(10)
    assert np.isclose(d_h([5.0, 0.0], [5.5, 0.0], h), 0.5)
    assert np.isclose(d_h([5.0, 0.0], [5.0, h], h), 1.0)  # angular error h weighs like 1 m
    # parallel lines on either side of the origin are distinct, 0.2 m apart
    assert np.isclose(d_h([0.1, 0.0], [0.1, np.pi], h), 0.2)
    # a wrap across +-pi is a small angle
    assert np.isclose(d_h([3.0, np.pi - 0.01], [3.0, -np.pi + 0.01], h), 0.02 / h)


def test_align_to_keeps_rho_near_zero_continuous():
    ref = np.array([0.01, 0.3])
    meas = normalise([-0.02, 0.31])  # crosses the origin: normal form flips theta by pi
    assert abs(angle_diff(meas[1], ref[1])) > 3
    al, flip = align_to(ref, meas)
    assert flip
    np.testing.assert_allclose(al, [-0.02, 0.31], atol=1e-12)
    res, _ = line_residual(meas, ref)
    assert np.all(np.abs(res) < 0.05)


def test_flip_covariance_is_twin_jacobian():
    P = np.array([[0.04, 0.003], [0.003, 0.001]])
    J = np.diag([-1.0, 1.0])
    np.testing.assert_allclose(flip_covariance(P, True), J @ P @ J.T)
    np.testing.assert_allclose(flip_covariance(P, False), P)


@given(st.floats(-20, 20), st.floats(-20, 20), st.floats(-20, 20), st.floats(-20, 20))
def test_line_through_contains_both_points(x1, y1, x2, y2):
    p, q = np.array([x1, y1]), np.array([x2, y2])
    if np.hypot(*(q - p)) < 1e-3:
        return
    ln = line_through(p, q)
    assert ln[0] >= 0
    assert abs(signed_distance(ln, p)) < 1e-7 * (1 + np.abs(p).max())
    assert abs(signed_distance(ln, q)) < 1e-7 * (1 + np.abs(q).max())


def test_lines_type_normalises_and_rejects_nan():
    L = Lines(np.array([[-1.0, 0.0], [2.0, 4.0]]))
    assert np.all(L.rho >= 0) and np.all(np.abs(L.theta) <= np.pi)
    assert L.distance_to(L.data).shape == (2, 2)
    try:
        Lines(np.array([[np.nan, 0.0]]))
    except ValueError:
        pass
    else:
        raise AssertionError("NaN line accepted")
