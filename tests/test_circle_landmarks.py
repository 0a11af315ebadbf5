"""Circle landmarks: the GTSAM factor, finding a circle among line landmarks, the bearing
extent, and ``isam2`` with ``circle_landmarks`` on the arena's curved wall."""

import gtsam
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import gtsam_numeric_jacobian
from linesam.backends import Context, create
from linesam.backends.circle_map import (
    BearingExtent,
    C,
    circle_compatibility,
    find_circle,
    orient,
    tangent_to,
)
from linesam.datasets.arena import ARC_CENTRE, ARC_RADIUS
from linesam.factors.circle_factor import circle_error, circle_factor
from linesam.factors.line_factor import odometry_factor, pose_prior
from linesam.factors.solve import levenberg_marquardt
from linesam.geometry import normalise
from linesam.geometry.circles import observe_circle
from linesam.geometry.transforms import (
    between,
    transform_point_to_map,
    transform_point_to_vehicle,
)

X = lambda i: gtsam.symbol("x", i)  # noqa: E731
CIRCLE = np.array([3.0, 0.0, np.sqrt(74.0)])


def _numeric(factor, values, keys, eps=1e-6):
    """Central differences of the unwhitened error in each variable's tangent space."""
    return gtsam_numeric_jacobian(factor, values, keys, eps=eps)


def _analytic(factor, values):
    A, _ = factor.linearize(values).jacobian()
    return np.linalg.solve(factor.noiseModel().R(), A)


def _seen(pose, circle, bearings):
    """Measured vehicle-frame lines (normal form) and segment midpoints of the circle's
    tangents at ``bearings`` seen from ``pose``."""
    pts = circle[:2] + circle[2] * np.stack([np.cos(bearings), np.sin(bearings)], axis=-1)
    mid_v = transform_point_to_vehicle(pose, pts)
    z = normalise(observe_circle(pose, circle, mid_v).line)
    return z, mid_v


def _values(pose, circle):
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*pose))
    v.insert(C(0), np.asarray(circle, float))
    return v


@settings(max_examples=40, deadline=None)
@given(x=st.floats(-4, 8), y=st.floats(-6, 6), psi=st.floats(-3.1, 3.1),
       b=st.floats(-1.0, 1.0), dc=st.floats(-0.3, 0.3))
def test_factor_jacobians_match_numerical_ones(x, y, psi, b, dc):
    pose = np.array([x, y, psi])
    z, mid = _seen(pose, CIRCLE, np.array([b, b + 0.3]))
    f = circle_factor(X(0), C(0), z, np.stack([np.diag([0.01, 0.001])] * 2), mid)
    v = _values(pose, CIRCLE + [dc, -dc, 0.5 * dc])
    np.testing.assert_allclose(_analytic(f, v), _numeric(f, v, [X(0), C(0)]),
                               atol=2e-5, rtol=1e-4)


@pytest.mark.parametrize("offset", [1e-4, -1e-4])
def test_factor_at_a_vehicle_on_the_tangent_and_a_tangent_through_the_origin(offset):
    # a vehicle (almost) on the tangent line at bearing 0.4: the branch changes between the
    # two offsets; the error stays continuous and the Jacobians match numerical ones
    b = 0.4
    n = np.array([np.cos(b), np.sin(b)])
    p = CIRCLE[:2] + (CIRCLE[2] + offset) * n + 3.0 * np.array([-n[1], n[0]])
    pose = np.r_[p, 0.7]
    z, mid = _seen(pose, CIRCLE, np.array([b]))
    f = circle_factor(X(0), C(0), z, np.diag([0.01, 0.001])[None], mid)
    v = _values(pose, CIRCLE + [0.01, -0.01, 0.0])
    assert np.all(np.abs(f.unwhitenedError(v)) < 0.05)
    np.testing.assert_allclose(_analytic(f, v), _numeric(f, v, [X(0), C(0)]), atol=2e-5)
    # the circle (5, 0, 3): its tangent at (3.2, 2.4) passes through the map origin
    circle = np.array([5.0, 0.0, 3.0])
    bt = np.arctan2(2.4, -1.8)
    pose = np.array([1.0, -2.0, 0.3])
    z, mid = _seen(pose, circle, np.array([bt]))
    f = circle_factor(X(0), C(0), z, np.diag([0.01, 0.001])[None], mid)
    v = _values(pose, circle + [1e-3, 0.0, 0.0])
    np.testing.assert_allclose(_analytic(f, v), _numeric(f, v, [X(0), C(0)]), atol=2e-5)


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-20, 20), y=st.floats(-20, 20), psi=st.floats(-3.2, 3.2),
       cx=st.floats(-20, 20), cy=st.floats(-20, 20), r=st.floats(0.5, 30),
       mx=st.floats(-15, 15), my=st.floats(-15, 15), zr=st.floats(-30, 30),
       zt=st.floats(-3.2, 3.2))
def test_the_factors_scalar_path_is_circle_error(x, y, psi, cx, cy, r, mx, my, zr, zt):
    """The callback's scalar fast path gives circle_error's errors and Jacobians, on both
    branches (any measured normal) and for any pose, circle and midpoint."""
    from linesam.factors.circle_factor import _circle_scan_error

    pose, circle = np.array([x, y, psi]), np.array([cx, cy, r])
    mid = np.array([[mx, my], [0.5 * mx + 1.0, -my]])
    z = np.array([[zr, zt], [-zr, zt + 2.0]])
    if np.min(np.hypot(*(transform_point_to_map(pose, mid) - circle[:2]).T)) < 1e-3:
        return  # no bearing at the centre (both raise: tested elsewhere)
    e, Jp, Jc = circle_error(pose, circle, z, mid)
    e2, Jp2, Jc2 = _circle_scan_error(x, y, psi, cx, cy, r, z, mid, 2, True)
    np.testing.assert_allclose(e2, e.ravel(), atol=1e-9)
    np.testing.assert_allclose(Jp2, Jp.reshape(4, 3), atol=1e-9)
    np.testing.assert_allclose(Jc2, Jc.reshape(4, 3), atol=1e-9)
    assert _circle_scan_error(x, y, psi, cx, cy, r, z, mid, 2, False)[1] is None


def test_a_rotation_about_the_centre_is_not_observed_by_the_factor():
    pose = np.array([2.0, 1.0, 0.3])
    z, mid = _seen(pose, CIRCLE, np.array([0.1, 0.5]))
    e0, Jp, _ = circle_error(pose, CIRCLE, z, mid)
    d = 0.2  # rotate the vehicle (and so its view) about the centre
    Rd = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    moved = np.r_[CIRCLE[:2] + Rd @ (pose[:2] - CIRCLE[:2]), pose[2] + d]
    e1, _, _ = circle_error(moved, CIRCLE, z, mid)
    np.testing.assert_allclose(e0, 0.0, atol=1e-12)
    np.testing.assert_allclose(e1, 0.0, atol=1e-9)
    # the body-frame generator of that rotation is in the pose Jacobian's null space
    r = pose[:2] - CIRCLE[:2]
    c, s = np.cos(pose[2]), np.sin(pose[2])
    gen_map = np.array([-r[1], r[0], 1.0])
    gen_body = np.r_[np.array([[c, s], [-s, c]]) @ gen_map[:2], 1.0]
    np.testing.assert_allclose(Jp @ gen_body, 0.0, atol=1e-9)


def test_bad_circle_factor_input():
    with pytest.raises(ValueError, match="non-finite"):
        circle_factor(X(0), C(0), [[np.nan, 0.0]], np.eye(2)[None], [[1.0, 0.0]])
    with pytest.raises(ValueError, match="one midpoint"):
        circle_factor(X(0), C(0), np.zeros((2, 2)), np.eye(2)[None], [[1.0, 0.0]])


def test_a_small_graph_recovers_the_circle(rng):
    """Poses on a path inside the circle, odometry and noisy tangents: linesam's LM from a
    perturbed start finds the circle within a few of its standard errors."""
    poses = np.array([[0.5 * k, 0.3 * np.sin(k), 0.1 * k] for k in range(8)])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(pose_prior(X(0), poses[0], np.diag([1e-6] * 3)))
    Q = np.diag([1e-4, 1e-4, 1e-5])
    R = np.diag([0.02**2, np.deg2rad(0.5) ** 2])
    for k in range(1, len(poses)):
        graph.add(odometry_factor(X(k - 1), X(k), between(poses[k - 1], poses[k]), Q))
    for k, p in enumerate(poses):
        z, mid = _seen(p, CIRCLE, np.array([-0.6, 0.0, 0.6]) + 0.05 * k)
        z = normalise(z + rng.normal(0, [0.02, np.deg2rad(0.5)], z.shape))
        graph.add(circle_factor(X(k), C(0), z, np.stack([R] * 3), mid))
    init = gtsam.Values()
    for k, p in enumerate(poses):
        init.insert(X(k), gtsam.Pose2(*(p + [0.1, -0.1, 0.02])))
    init.insert(C(0), CIRCLE + [0.5, -0.4, 0.3])
    values, info = levenberg_marquardt(graph, init)
    assert info["converged"]
    cov = gtsam.Marginals(graph, values).marginalCovariance(C(0))
    err = values.atVector(C(0)) - CIRCLE
    assert float(err @ np.linalg.solve(cov, err)) < 16.3  # chi-square 0.999, 3 dof


def _tangent_lines(circle, bearings):
    """Map-frame normal-form tangents and their tangent points."""
    pts = circle[:2] + circle[2] * np.stack([np.cos(bearings), np.sin(bearings)], axis=-1)
    lines = normalise(np.column_stack([circle[:2] @ np.stack([np.cos(bearings),
                                                               np.sin(bearings)]) + circle[2],
                                       bearings]))
    return lines, pts


def test_find_circle_on_the_arena_arc_and_not_on_straight_walls(rng):
    b = np.linspace(-0.8, 0.8, 6)
    lines, pts = _tangent_lines(CIRCLE, b)
    covs = np.stack([np.diag([0.05**2, np.deg2rad(1.0) ** 2])] * len(b))
    noisy = lines + rng.normal(0, [0.05, np.deg2rad(1.0)], lines.shape)
    views = np.tile(np.array(ARC_CENTRE) + [1.0, 0.5], (len(b), 1))  # inside the circle
    found = find_circle(noisy, covs, np.stack([pts, pts], axis=1), views)
    assert found is not None and found.inside
    assert len(found.members) == 6
    np.testing.assert_allclose(found.circle, CIRCLE, atol=0.3)
    # a line of another wall among them is dropped, the circle still found
    wall = np.array([[7.0, np.pi / 2]])
    wall_pts = np.array([[[2.0, 7.0], [6.0, 7.0]]])
    found = find_circle(np.vstack([noisy, wall]), np.vstack([covs, covs[:1]]),
                        np.vstack([np.stack([pts, pts], axis=1), wall_pts]),
                        np.vstack([views, views[:1]]))
    assert found is not None and 6 not in found.members and len(found.members) == 6
    # the four walls of a room: no circle (every circle tangent to them misses the points)
    room = np.array([[4.0, 0.0], [3.0, np.pi / 2], [4.0, np.pi], [3.0, -np.pi / 2]])
    room_pts = np.array([[[4, -1], [4, 1]], [[-1, 3], [1, 3]], [[-4, -1], [-4, 1]],
                         [[-1, -3], [1, -3]]], float)
    assert find_circle(room, covs[:4], room_pts, np.zeros((4, 2))) is None


def test_orient_and_tangent_to():
    b = np.array([-0.5, 0.0, 0.5])
    lines, pts = _tangent_lines(CIRCLE, b)
    twins = normalise(np.column_stack([-lines[:, 0], lines[:, 1] + np.pi]))
    view = np.tile([3.5, 0.2], (3, 1))
    np.testing.assert_allclose(orient(twins, view, inside=True)[0][:, 1], b, atol=1e-12)
    covs = np.stack([np.diag([0.01, 1e-4])] * 3)
    ok = tangent_to(CIRCLE, np.eye(3) * 1e-4, True, lines, covs,
                    np.stack([pts, pts], axis=1), view)
    assert ok.all()
    shifted = lines + [0.5, 0.0]  # 0.5 m off the circle: 5 sd
    assert not tangent_to(CIRCLE, np.eye(3) * 1e-4, True, shifted, covs,
                          np.stack([pts, pts], axis=1), view).any()
    # tangent points recorded 30 deg off (a line born while the heading was off): only the
    # alternative of the circle's observed extent takes the line, and only inside the extent
    d = np.deg2rad(30.0)
    Rd = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    off_pts = CIRCLE[:2] + (pts - CIRCLE[:2]) @ Rd.T
    tp = np.stack([off_pts, off_pts], axis=1)
    assert not tangent_to(CIRCLE, np.eye(3) * 1e-4, True, lines, covs, tp, view).any()
    ext = BearingExtent()
    ext.add(CIRCLE, pts[:2])  # seen from bearing -0.5 to 0
    taken = tangent_to(CIRCLE, np.eye(3) * 1e-4, True, lines, covs, tp, view,
                       extent=(ext, 0, 0.5))
    assert taken.tolist() == [True, True, False]
    assert not tangent_to(CIRCLE, np.eye(3) * 1e-4, True, lines, covs, tp, view,
                          extent=(ext, 0, -1.0)).any()  # extent checks off: no alternative


def test_a_twinned_line_keeps_its_covariance_in_the_circle_chart():
    """A pillar seen from outside, the map origin beyond its tangent: the normal form of the
    tangent is the twin of the circle's chart, and its rho-theta covariance changes sign with
    it. A line 5 cm off the circle with strongly correlated errors (rho sd 9 mm along the
    circle's residual) is not a tangent, whichever chart it comes in."""
    pillar = np.array([20.0, 0.0, 3.0])
    bt = np.deg2rad(150.0)
    n = np.array([np.cos(bt), np.sin(bt)])
    oriented = np.array([[pillar[:2] @ n + pillar[2] + 0.05, bt]])  # rho < 0: twinned form
    sr, st_, rho = 0.02, 0.002, -0.9
    cov_o = np.array([[[sr**2, rho * sr * st_], [rho * sr * st_, st_**2]]])
    normal = normalise(oriented)
    cov_n = cov_o * np.array([[1.0, -1.0], [-1.0, 1.0]])
    view = np.array([[12.0, 0.0]])
    touch = (pillar[:2] + pillar[2] * n)[None, None]
    ln, cv = orient(normal, view, inside=False, covs=cov_n)
    np.testing.assert_allclose(ln, oriented, atol=1e-12)
    np.testing.assert_allclose(cv, cov_o, atol=1e-18)
    for line, cov in ((oriented, cov_o), (normal, cov_n)):
        assert not tangent_to(pillar, np.eye(3) * 1e-8, False, line, cov, touch, view)[0]
    # on the circle it is one
    on = normalise(oriented - [[0.05, 0.0]])
    assert tangent_to(pillar, np.eye(3) * 1e-8, False, on, cov_n, touch, view)[0]


def test_bearing_extent_allows_only_tangent_points_inside_it():
    def on_circle(*b):
        b = np.asarray(b, float)
        return CIRCLE[:2] + CIRCLE[2] * np.stack([np.cos(b), np.sin(b)], axis=-1)

    ext = BearingExtent()
    ext.add(CIRCLE, on_circle(-0.3, 0.3))
    pts = on_circle(0.2, 0.5, -0.6, 3.0)
    assert ext.allowed(CIRCLE[None], pts, 0.0)[:, 0].tolist() == [True, False, False, False]
    # a tolerance of 2 m of arc (0.23 rad at r = 8.6 m) reaches the second, not the third
    assert ext.allowed(CIRCLE[None], pts, 2.0)[:, 0].tolist() == [True, True, False, False]
    assert ext.allowed(CIRCLE[None], pts, -1.0).all()  # negative tolerance: no check
    ext.extend(0, CIRCLE, on_circle(0.5))
    assert ext.allowed(CIRCLE[None], pts, 0.0)[:, 0].tolist() == [True, True, False, False]
    # the extent is the interval of the tangent points' bearings
    np.testing.assert_allclose(np.degrees([ext.lo[0], ext.hi[0]]) + np.degrees(ext.ref[0]),
                               [-0.3 * 180 / np.pi, 0.5 * 180 / np.pi], atol=1e-9)


def test_circle_compatibility_is_blind_to_a_rotation_about_the_centre_only():
    pose = np.array([2.0, 1.0, 0.3])
    z, mid = _seen(pose, CIRCLE, np.array([0.0, 0.4]))
    R = np.stack([np.diag([0.02**2, np.deg2rad(1.0) ** 2])] * 2)
    P = np.zeros((6, 6))
    P[:3, :3] = np.diag([1e-4, 1e-4, np.deg2rad(0.1) ** 2])
    P[3:, 3:] = np.eye(3) * 1e-4
    cp = circle_compatibility(pose, P, 3, CIRCLE[None], z, R, mid)
    np.testing.assert_allclose(cp.d2, 0.0, atol=1e-12)
    # rotated about the centre by 10 deg: the same view (not observed); moved 0.3 m towards
    # the wall: far outside the gate
    d = np.deg2rad(10.0)
    Rd = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    rotated = np.r_[CIRCLE[:2] + Rd @ (pose[:2] - CIRCLE[:2]), pose[2] + d]
    np.testing.assert_allclose(
        circle_compatibility(rotated, P, 3, CIRCLE[None], z, R, mid).d2, 0.0, atol=1e-9)
    moved = np.r_[pose[:2] + 0.3 * np.array([np.cos(0.2), np.sin(0.2)]), pose[2]]
    assert np.all(circle_compatibility(moved, P, 3, CIRCLE[None], z, R, mid).d2 > 20)


def _arena(steps, seed=0):
    """The arena of ``benchmarks/bench_smoothers.py`` (its arc measured as tangents)."""
    from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena

    cfg = ArenaConfig(path=PathConfig(steps=steps, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle"))
    return make_arena(cfg, seed)


def _ran(name, steps, **cfg):
    """The arena of :func:`_arena` and back-end ``name`` (settings ``cfg``) after its steps."""
    sc = _arena(steps)
    est = create(name, cfg, Context(initial_pose=sc.steps[0].true_pose))
    for st_ in sc.steps:
        est.step(st_)
    return sc, est


def test_isam2_with_circle_landmarks_finds_the_arc_and_keeps_its_lines_in_the_map(tmp_path):
    sc, est = _ran("isam2", 300, circle_landmarks=True)
    assert len(est.circles) == 1
    np.testing.assert_allclose(est.circles[0], [*ARC_CENTRE, ARC_RADIUS], atol=0.3)
    members = est.circle_members[0]
    assert len(members) >= 4 and est.retired[members].all()
    e = est.estimate()
    assert set(members) <= set(e.map.ids.tolist())  # the replaced lines stay in the map
    r = est.result()
    assert r.diagnostics["circle_measurements"] > 50
    assert r.diagnostics["circles"][0]["replaced_lines"] == members
    # the circle's factors fit their measurements as their noise says: twice their error per
    # residual dimension (chi-square / dof; the arc's tangents have no model error here) near 1
    values = est.solver.values()
    dims = sum(2 * len(o[2]) for o in est.circle_obs)
    assert 0.3 < 2 * est.circle_graph().error(values) / dims < 3.0
    # graph.txt holds the circles: read back, the same measurements; solved, the same optimum
    from linesam.backends.smoothers import solve_graph_file
    from linesam.factors.graph_io import read_graph

    path = tmp_path / "graph.txt"
    path.write_text(r.exports["graph.txt"])
    back, n_poses, _, _ = read_graph(path)
    assert n_poses == len(sc.steps) and len(back.circle_priors) == 1
    assert sum(len(o[2]) for o in back.circle_obs) == r.diagnostics["circle_measurements"]
    np.testing.assert_allclose(back.circle_estimates[0], est.circles[0])
    _, _, info = solve_graph_file(path)
    assert info["final_error"] <= r.diagnostics["final_error"] * (1 + 1e-6)
    # several pieces of the arc in one scan all go to the circle
    assert max(len(o[2]) for o in est.circle_obs) >= 2
    # the circle got a copy at pose 200 (line_copy_steps); values() answers for C(0) only
    assert gtsam.Symbol(est.solver._current[C(0)]).chr() == ord("n")
    keys = [gtsam.Symbol(key) for key in values.keys()]
    assert not any(sym.chr() in (ord("m"), ord("n")) for sym in keys)
    np.testing.assert_allclose(values.atVector(C(0)), est.circles[0], atol=0.05)
    np.testing.assert_allclose(est.pose_cov, est.pose_cov.T)
    assert np.all(np.linalg.eigvalsh(est.pose_cov) > 0)


def test_lines_a_circle_took_over_cost_no_marginal_query():
    """A line a circle took over sinks in the Bayes tree (it takes no measurements), where a
    marginal costs in proportion to its depth; the copy steps refresh its estimate only (its
    covariance stays that of the step it was taken over), so no step queries one."""
    sc = _arena(260)
    est = create("isam2", {}, Context(initial_pose=sc.steps[0].true_pose))
    asked: list[int] = []
    cov = est.solver.cov
    est.solver.cov = lambda key: (asked.append(key), cov(key))[1]
    frozen = {}
    for st_ in sc.steps:
        est.step(st_)
        for j in np.flatnonzero(est.retired):
            frozen.setdefault(int(j), (est.lines[j].copy(), est.line_covs[j].copy()))
    retired = np.flatnonzero(est.retired)
    assert len(retired) >= 4 and not asked
    # the copy step at pose 200 moved their estimates, not their covariances
    assert any(np.abs(est.lines[j] - frozen[j][0]).max() > 1e-9 for j in retired)
    for j in retired:
        np.testing.assert_array_equal(est.line_covs[j], frozen[j][1])


def test_circle_landmarks_with_jcbb():
    sc = _arena(200)
    est = create("isam2", {"circle_landmarks": True, "association": {"method": "jcbb"}},
                 Context(initial_pose=sc.steps[0].true_pose))
    for st_ in sc.steps:
        est.step(st_)
        e = est.estimate()
        if e.nis is not None:
            assert np.isfinite(e.nis)
    assert len(est.circles) == 1 and len(est.circle_obs) > 10
    assert np.linalg.norm(est.pose[:2] - sc.steps[-1].true_pose[:2]) < 1.0


def test_batch_solves_the_graph_with_its_circles_at_no_more_than_isam2s_error():
    sc, est = _ran("batch", 300, circle_landmarks=True)
    r = est.result()
    d = r.diagnostics
    assert len(d["circles"]) == 1
    assert d["batch_realigned_segments"] == 0  # no odometry step is weak on this arena
    # the re-association keeps the circle's measurements and factors in the final graph
    assert est.final_record.circle_obs == est.rec.circle_obs
    assert sum(len(o[2]) for o in est.final_record.circle_obs) == d["circle_measurements"]
    # the same graph as iSAM2's (with the circle factors): LM from its estimate never worse
    assert d["batch_final_error"] <= d["isam2_final_error"] * (1 + 1e-9)
    assert C(0) in est.final_values.keys()
    np.testing.assert_allclose(est.final_values.atVector(C(0)), [*ARC_CENTRE, ARC_RADIUS],
                               atol=0.3)
    assert r.smoothed_covariances is not None and np.all(np.isfinite(r.smoothed_covariances))
    ate = np.linalg.norm(r.smoothed_trajectory[:, :2]
                         - np.array([s.true_pose[:2] for s in sc.steps]), axis=1)
    assert np.sqrt(np.mean(ate**2)) < 0.5


def test_batch_realigns_segments_of_a_graph_with_circles():
    """With weak steps (the long returns to the origin, heading std > 5 deg) the realignment
    runs on the graph with its circle: the prefix, window and hypothesis graphs hold the
    circle's prior and measurements, and the reported graph keeps them."""
    sc, est = _ran("batch", 300, circle_landmarks=True, realign_heading_std_deg=5.0)
    r = est.result()
    d = r.diagnostics
    assert len(d["circles"]) == 1 and d["batch_realigned_segments"] >= 1
    assert est.final_record.circle_obs == est.rec.circle_obs
    np.testing.assert_allclose(est.final_values.atVector(C(0)), [*ARC_CENTRE, ARC_RADIUS],
                               atol=0.3)
    ate = np.linalg.norm(r.smoothed_trajectory[:, :2]
                         - np.array([s.true_pose[:2] for s in sc.steps]), axis=1)
    assert np.sqrt(np.mean(ate**2)) < 0.5
    assert "CIRCLE 0 " in r.exports["graph.txt"]
    circle_line = next(x for x in r.exports["graph.txt"].splitlines()
                       if x.startswith("CIRCLE 0 "))
    np.testing.assert_allclose([float(v) for v in circle_line.split()[2:5]],
                               est.final_values.atVector(C(0)), atol=1e-6)


def test_realignment_hypotheses_do_not_pair_with_lines_a_circle_took_over(monkeypatch):
    """Online, a line a circle took over takes no more measurements (the circle measures its
    wall); the realignment's hypotheses keep that rule (review of session 11: 24 pairings of
    a segment's measurement with such a line in this run before the fix)."""
    from linesam.backends.smoothers import realign

    real, hits = realign._nearest_lines, []

    def spy(seg, blocks, P, lines, gate, next_id):
        out = real(seg, blocks, P, lines, gate, next_id)
        hits.extend((seg[0][0], j) for _, ids, _, _ in out[0] for j in ids)
        return out

    monkeypatch.setattr(realign, "_nearest_lines", spy)
    _, est = _ran("batch", 300, circle_landmarks=True, realign_heading_std_deg=5.0)
    used = sorted({j for _, ids, _, _ in est.rec.scans for j in ids})
    new_id = {j: n for n, j in enumerate(used)}
    retired = {new_id[j]: k for j, k in est.retired_at.items() if j in new_id}
    assert len(retired) >= 4
    est.result()
    assert hits  # the hypotheses ran
    weak = [k for k, _, Q in est.rec.odometry if np.sqrt(Q[2, 2]) > np.deg2rad(5.0)]
    starts = [max(w for w in weak if w <= k0) for k0, _ in hits]  # each segment's first pose
    late = [(a, j) for a, (_, j) in zip(starts, hits, strict=True)
            if j in retired and retired[j] < a]
    assert not late, late[:5]


def test_the_prefix_prior_with_circles_reproduces_the_whole_graph_solve():
    """The realignment's window solve with a circle measured before and inside the segment:
    the prefix's marginal (its last pose, its lines and the circle) stands in for the prefix,
    and the segment lands where the whole-graph solve lands."""
    from linesam.backends.smoothers import optimize
    from linesam.backends.smoothers.realign import _prefix_prior, _solved, _solved_window
    from linesam.backends.smoothers.records import (
        _circles_of,
        _record_until,
        _values_of,
        _with_first_seen,
    )
    from linesam.factors.graph import L, build_graph, poses_of

    _, est = _ran("isam2", 260, circle_landmarks=True)
    rec, cfg, n = est.rec, est.config, est.n_poses
    rec.circle_estimates = {}
    vals = est.solver.values()
    P = poses_of(vals, n)
    lines = {j: vals.atVector(L(j)) for j in rec.first_seen}
    circles = _circles_of(vals, rec)
    a, b = 220, 250
    ks = [o[0] for o in rec.circle_obs]
    assert sum(k < a for k in ks) >= 5 and sum(a <= k < b for k in ks) >= 3
    pre = _record_until(_with_first_seen(rec), a)
    pre_graph = build_graph(pre, cfg.robust, cfg.robust_k)
    pv, info = optimize(pre_graph, _values_of(P[:a], lines, pre.first_seen, circles), cfg)
    C_pre = _circles_of(pv, pre)
    prior = _prefix_prior(pre_graph, pv, a, list(pre.first_seen), list(C_pre))
    head = _record_until(_with_first_seen(rec), b)
    seg = [sc_ for sc_ in head.scans if sc_[0] >= a]
    P0 = P[:b].copy()
    P0[:a] = poses_of(pv, a)
    L_pre = {j: pv.atVector(L(j)) for j in pre.first_seen}
    c_full, P_full, _, C_full = _solved(head, P0, {**lines, **L_pre}, a, 18.4, cfg, C_pre)
    c_win, P_win, _, C_win = _solved_window(seg, head, prior, info["final_error"], P0,
                                            {**lines, **L_pre}, a, b, set(L_pre), 18.4, cfg,
                                            C_pre)
    assert c_win == pytest.approx(c_full, rel=1e-4)  # measured 2.6e-6
    assert np.abs(P_win[a:b, :2] - P_full[a:b, :2]).max() < 0.01
    np.testing.assert_allclose(C_win[0], C_full[0], atol=0.01)
    # without the circle's measurements in the window the cost is not the whole graph's
    head_nc = _record_until(_with_first_seen(rec), b)
    head_nc.circle_obs = [o for o in head_nc.circle_obs if o[0] < a]
    c_nc = _solved_window(seg, head_nc, prior, info["final_error"], P0, {**lines, **L_pre},
                          a, b, set(L_pre), 18.4, cfg, C_pre)[0]
    assert c_full - c_nc > 20.0  # measured 83


def test_reassociation_drops_a_gross_circle_measurement():
    """The hindsight re-association judges circle measurements as it judges line ones: one
    circle measurement moved by 20 sd is dropped, and nothing else of the circle is."""
    import copy

    from linesam.backends.smoothers import (
        SmootherConfig,
        circle_measurement_d2,
        optimize,
        reassociate,
        renumbered,
    )
    from linesam.factors.graph import build_graph

    _, est = _ran("isam2", 300, circle_landmarks=True)
    rec, init = renumbered(est.rec, est.solver.values(), est.n_poses)
    cfg = SmootherConfig()
    base_values, _ = optimize(build_graph(rec), init, cfg)
    base_rec, base = reassociate(rec, build_graph(rec), base_values, cfg)
    bad = copy.deepcopy(rec)
    o = len(bad.circle_obs) // 2
    k, c, z, R, mid = bad.circle_obs[o]
    z = z.copy()
    z[0, 0] += 20.0 * np.sqrt(R[0][0, 0])
    bad.circle_obs[o] = (k, c, z, R, mid)
    graph = build_graph(bad)
    values, _ = optimize(graph, base_values, cfg)
    assert circle_measurement_d2(bad, values)[o][0] > 100.0
    new, stats = reassociate(bad, graph, values, cfg)
    assert stats["dropped"] == base["dropped"] + 1
    kept = [obs for obs in new.circle_obs if obs[0] == k]
    def n_circle(r):
        return sum(len(obs[2]) for obs in r.circle_obs)

    assert n_circle(new) == n_circle(bad) - 1 - (n_circle(rec) - n_circle(base_rec))
    assert all(not np.any(np.all(obs[2] == z[0], axis=1)) for obs in kept)
    assert new.circle_priors == bad.circle_priors


def test_graph_file_circle_records_are_validated(tmp_path):
    from linesam.errors import InputError
    from linesam.factors.graph_io import read_graph

    head = ("LINESAM_GRAPH 1\nPRIOR 0 0 0 0 1e-6 0 0 1e-6 0 1e-6\n"
            "ODOM 1 1 0 0 0.01 0 0 0.01 0 0.001\n")
    prior = "CIRCLE_PRIOR 0 3 0 8.6 0.01 0 0 0.01 0 0.01\n"
    obs = "CIRCLE_SCAN 1 0 1 8 1 10 0.1 0.01 0 0.001\n"
    good = tmp_path / "good.txt"
    good.write_text(head + prior + obs)
    rec, n, _, _ = read_graph(good)
    assert n == 2 and len(rec.circle_obs) == 1
    np.testing.assert_allclose(rec.circle_obs[0][4], [[8.0, 1.0]])
    cases = {
        "CIRCLE_PRIOR 0 3 0 -1 0.01 0 0 0.01 0 0.01\n" + obs: ":4: CIRCLE_PRIOR field r must be",
        prior + "CIRCLE_SCAN 1 1 1 8 1 10 0.1 0.01 0 0.001\n": ":5: CIRCLE_SCAN field c: circle 1",
        prior + "CIRCLE_SCAN 5 0 1 8 1 10 0.1 0.01 0 0.001\n": ":5: CIRCLE_SCAN references pose 5",
        prior + "CIRCLE_SCAN 1 0 2 8 1 10 0.1 0.01 0 0.001\n": "missing field mx_2",
        "CIRCLE_PRIOR 1 3 0 8 0.01 0 0 0.01 0 0.01\n": "circles must be numbered 0..0",
        "CIRCLE_PRIOR 0 3 0 8 0.01 0 0 -0.01 0 0.01\n": "not positive definite",
        prior + prior: "circle 0 already has a prior",
    }
    for i, (body, message) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}.txt"
        bad.write_text(head + body)
        with pytest.raises(InputError, match=message.replace("(", r"\(").replace(".", r"\.")):
            read_graph(bad)


def test_circle_landmarks_by_default_in_full_isam2_only():
    """Full iSAM2 finds the arc's circle with the default settings; the fixed-lag smoother
    (which cannot hold circles) runs without them and says so."""
    sc = _arena(200)
    ctx = Context(initial_pose=sc.steps[0].true_pose)
    full, lag = create("isam2", {}, ctx), create("isam2", {"fixed_lag_steps": 50}, ctx)
    for st_ in sc.steps:
        full.step(st_)
        lag.step(st_)
    d_full, d_lag = full.result().diagnostics, lag.result().diagnostics
    assert len(d_full["circles"]) == 1 and "circle_note" not in d_full
    assert "circles" not in d_lag and "fixed-lag" in d_lag["circle_note"]
    off = create("isam2", {"circle_landmarks": False, "fixed_lag_steps": 50}, ctx)
    off.step(sc.steps[0])
    assert "circle_note" not in off.result().diagnostics


@settings(max_examples=60, deadline=None)
@given(cx=st.floats(-30, 30), cy=st.floats(-30, 30), r=st.floats(4.0, 40.0),
       start=st.floats(-3.1, 3.1), span=st.floats(0.8, 2.5), k=st.integers(4, 8),
       inside=st.booleans(), frac=st.floats(0.1, 0.8))
def test_find_circle_recovers_any_circle_from_exact_tangents(cx, cy, r, start, span, k, inside,
                                                              frac):
    """Exact tangents of any circle, wherever the map origin lies (some tangents then come in
    normal form as the twin of the circle's chart), seen from inside (concave wall) or from
    outside (a pillar): found exactly, with the right orientation. (Radius >= 4 m, an arc
    >= 0.8 rad and 1 mm tangents, so that the radius is known to 5 %, find_circle's
    condition: a 2 m circle seen over 50 deg with 1 cm tangents has a radius se of 0.11 m and
    is refused.)"""
    circle = np.array([cx, cy, r])
    b = start + np.linspace(0.0, span, k)
    n = np.stack([np.cos(b), np.sin(b)], axis=-1)
    pts = circle[:2] + r * n
    lines = normalise(np.column_stack([n @ circle[:2] + r, b]))
    # a viewpoint per tangent: towards the centre (inside) or away from it (outside)
    views = circle[:2] + (1.0 - frac if inside else 1.0 + frac) * r * n
    covs = np.stack([np.diag([1e-6, 1e-10])] * k)
    found = find_circle(lines, covs, np.stack([pts, pts], axis=1), views)
    assert found is not None and found.inside == inside
    assert len(found.members) == k
    np.testing.assert_allclose(found.circle, circle, atol=1e-6 * max(1.0, abs(cx), abs(cy), r))


def test_circle_factor_callbacks_in_isam2_get_its_held_values(monkeypatch):
    """Structural (not timing): every circle-factor callback inside the back-end's iSAM2 is
    handed iSAM2's held linearisation point itself, not a copy of the whole Values."""
    import importlib
    import types

    cf = importlib.import_module("linesam.factors.circle_factor")  # the module, not the function

    seen: list = []

    def spying(noise, keys, error):
        def wrapped(this, values, H):
            seen.append(values)
            return error(this, values, H)
        return gtsam.CustomFactor(noise, keys, wrapped)

    proxy = types.SimpleNamespace(CustomFactor=spying, noiseModel=gtsam.noiseModel)
    monkeypatch.setattr(cf, "gtsam", proxy)
    _, est = _ran("isam2", 200, circle_landmarks=True)
    assert len(est.circle_obs) > 10 and len(seen) > 10
    assert all(v is est.solver.lp for v in seen)
