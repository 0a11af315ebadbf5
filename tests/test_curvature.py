"""Extents and the curvature test of the SLAM back-ends: extent-aware association, curvature
statistics on either chart, the curvature model and rotation errors, their gates and limits."""

import numpy as np
import pytest

from conftest import numerical_jacobian
from linesam.association import Hypotheses
from linesam.backends import Context, create
from linesam.backends.line_ekf import LineEKF
from linesam.backends.slam_association import SLAMAssociationConfig, associate_scan
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.steps import LineMeasurements, Odometry, Step
from test_slam import VIEW, _hyp, _step  # noqa: F401 (shared fixtures of the SLAM tests)


def test_extents_overlap_on_either_chart_of_a_line():
    from linesam.backends.slam_association import Extents

    ext = Extents()
    ext.add()
    pose = np.zeros(3)
    # the line x = 5 (rho 5, theta 0), seen on y in [0, 2]
    ext.widen(np.array([[5.0, 0.0]]), pose, np.array([[[5.0, 0.0], [5.0, 2.0]]]), [(0, 0)])
    seg = np.array([[[5.0, 4.0], [5.0, 6.0]],      # 2 m beyond the extent
                    [[5.0, 2.5], [5.0, 4.0]],      # 0.5 m beyond
                    [[np.nan, np.nan], [np.nan, np.nan]]])  # no end points: no check
    for line in (np.array([[5.0, 0.0]]), np.array([[-5.0, np.pi]])):  # the same line twice
        np.testing.assert_array_equal(ext.check(line, pose, seg, 1.0).allowed[:, 0],
                                      [False, True, True])
        assert ext.check(line, pose, seg, 2.5).allowed[:, 0].all()
        assert ext.check(line, pose, seg, -1.0).allowed is None
    np.testing.assert_allclose(ext.endpoints(np.array([[5.0, 0.0]]))[0], [[5, 0], [5, 2]])


def _arc_steps(jump_deg: float, r: float = 8.0):
    """A vehicle at the centre of a circular wall of radius ``r``: it looks at one piece for 6
    steps, turns by ``jump_deg`` at once and looks at another piece for 6 steps. Each piece is
    measured as its tangent line (vehicle frame rho = r, theta = 0) with end points +-1.5 m
    along it; the theta noise is so large (40 deg) that every tangent is individually
    compatible with the first line: only the extents can tell the pieces apart."""

    R = np.diag([0.05**2, np.deg2rad(40.0)**2])[None]
    meas = LineMeasurements(np.array([[r, 0.0]]), R, np.array([[[r, -1.5], [r, 1.5]]]),
                            truth_id=np.array([5]))
    steps = []
    for k in range(12):
        odo = None if k == 0 else Odometry(
            np.array([0.0, 0.0, np.deg2rad(jump_deg) if k == 6 else 0.0]),
            np.diag([1e-6, 1e-6, 1e-6]))
        steps.append(Step(k, float(k), odo, meas))
    return steps


@pytest.mark.parametrize("backend", ["ekf", "ukf", "submap", "isam2"])
def test_extent_aware_association_splits_a_curved_wall(backend):

    for jump, tol, expected in ((60.0, 3.0, 2), (60.0, -1.0, 1), (10.0, 3.0, 1)):
        est = create(backend, {"association": {"extent_tolerance": tol}}, Context())
        for st in _arc_steps(jump):
            est.step(st)
        n = len(est.estimate().map)
        assert n == expected, (backend, jump, tol, n)


def _sweep_steps(curved: bool, n: int = 18):
    """A wall 4 m ahead, always measured as the line straight ahead (vehicle frame rho 4,
    theta 0, end points +-1.5 m along it, noise-free). ``curved``: the vehicle turns on the
    spot by 3 deg a step, so the wall is a circle of radius 4 m around it and its tangents
    drift along it (0.21 m and 3 deg a step, slope 14.3 deg/m); else the vehicle moves 0.21 m
    a step along a straight wall. The declared theta noise (10 deg) lets every tangent pass
    the IC gate against one line and the segments overlap: only the curvature test can tell
    the curve from the wall."""

    R = np.diag([0.05**2, np.deg2rad(10.0)**2])[None]
    meas = LineMeasurements(np.array([[4.0, 0.0]]), R, np.array([[[4.0, -1.5], [4.0, 1.5]]]),
                            truth_id=np.array([5]))
    u = np.array([0.0, 0.0, np.deg2rad(3.0)]) if curved else np.array([0.0, 0.21, 0.0])
    return [Step(k, float(k), None if k == 0 else Odometry(u, np.diag([1e-6] * 3)), meas)
            for k in range(n)]


@pytest.mark.parametrize("backend", ["ekf", "ukf", "submap", "isam2", "batch"])
def test_curvature_test_splits_a_curved_wall_and_keeps_a_straight_one(backend):

    def lines(curved: bool, probability: float) -> int:
        est = create(backend, {"association": {"curvature_probability": probability}},
                     Context())
        for st in _sweep_steps(curved):
            est.step(st)
        return len(est.estimate().map)

    assert lines(True, 0.0) == 1  # extents and IC alone: one line dragged along the curve
    assert lines(True, 0.99) >= 2  # the theta-vs-s slope (14.3 deg/m) splits it
    assert lines(False, 0.99) == 1  # a straight wall seen along 3.6 m stays one line


def test_curvature_statistics_follow_either_chart_of_a_line():
    from linesam.backends.slam_association import Extents, SLAMAssociationConfig

    test = SLAMAssociationConfig(curvature_probability=0.99, min_curvature=2.0,
                             curvature_jitter=0.0).curvature_test()
    R = np.diag([0.01, np.deg2rad(1.0) ** 2])[None]
    seg = np.array([[[5.0, -1.0], [5.0, 1.0]]])
    for sign in (1.0, -1.0):  # the line x = 5 on its two charts
        ext = Extents()
        ext.add()
        line = np.array([[5.0, 0.0]]) if sign > 0 else np.array([[-5.0, np.pi]])
        for y, deg in ((0.0, 0.0), (0.5, 0.5)):  # two straight-wall measurements
            pose = np.array([0.0, y, 0.0])
            chk = ext.check(line, pose, seg, 3.0, np.array([[5.0, np.deg2rad(deg)]]), R, test)
            ext.widen(line, pose, seg, [(0, 0)], chk.observed)
        # a tangent 1 m further on, 7 deg (curved) or 0.5 deg (straight) off: s and theta
        # enter the slope with the same signs on either chart
        for deg, ok in ((7.0, False), (0.5, True)):
            got = ext.check(line, np.array([0.0, 1.5, 0.0]), seg, 3.0,
                            np.array([[5.0, np.deg2rad(deg)]]), R, test).allowed
            assert bool(got[0, 0]) is ok, (sign, deg)
        # the same tangent within the landmark's own tangent points is kept
        assert ext.check(line, np.array([0.0, 0.25, 0.0]), seg, 3.0,
                         np.array([[5.0, np.deg2rad(7.0)]]), R, test).allowed[0, 0]


def _one_wall_landmark(half_length: float):
    """One landmark on the line x = 5 (map frame), a vehicle-frame segment of it of
    ``half_length`` either side of the x axis, a measurement covariance and fresh extents:
    ``(ext, line, seg, R)``."""
    from linesam.backends.slam_association import Extents

    R = np.diag([0.01, np.deg2rad(1.0) ** 2])[None]
    seg = np.array([[[5.0, -half_length], [5.0, half_length]]])
    line = np.array([[5.0, 0.0]])
    ext = Extents()
    ext.add()
    return ext, line, seg, R


def _wall_extents(slope_deg_per_m: float, inflation: float = 1.0):
    """A landmark on the line x = 5 fed noise-free tangents at y = 0, 0.5, 1 (vehicle at
    (0, y), heading 0) whose theta changes by ``slope_deg_per_m`` along the wall; returns the
    extents, the line, the test and the measured segment (vehicle frame)."""
    from linesam.backends.slam_association import SLAMAssociationConfig

    test = SLAMAssociationConfig(curvature_jitter=0.0,
                             curvature_inflation=inflation).curvature_test()
    ext, line, seg, R = _one_wall_landmark(1.0)
    for y in (0.0, 0.5, 1.0):
        pose = np.array([0.0, y, 0.0])
        chk = ext.check(line, pose, seg, 3.0,
                        np.array([[5.0, np.deg2rad(slope_deg_per_m * y)]]), R, test)
        ext.widen(line, pose, seg, [(0, 0)], chk.observed)
    return ext, line, test, seg


def test_curvature_model_error_is_zero_on_a_straight_wall_and_grows_along_a_curved_one():
    z = np.array([[5.0, 0.0]])
    ext, line, test, seg = _wall_extents(0.0)
    for y in (1.5, 2.5):
        assert np.all(ext.model_error(line, np.array([0.0, y, 0.0]), z, seg, test) == 0.0)
    ext, line, test, seg = _wall_extents(6.0)  # 6 deg/m, beyond min_curvature (2 deg/m)
    # slope 6 deg/m, its standard error 1 deg / sqrt(sum (s - s_bar)^2 = 0.5 m^2); s_bar 0.5
    kappa = np.deg2rad(6.0) + 1.0 * np.deg2rad(1.0) / np.sqrt(0.5)
    sig = []
    for y in (1.5, 2.5, 0.5):  # 1 m, 2 m and 0 m from the landmark's mean tangent point
        E = ext.model_error(line, np.array([0.0, y, 0.0]), z, seg, test)[0, 0]
        sig.append(np.sqrt(E[1, 1]))
        assert E[0, 0] == pytest.approx(0.0, abs=1e-12)  # midpoint on the foot: no lever arm
    assert sig[0] == pytest.approx(kappa * 1.0, rel=1e-6)
    assert sig[1] == pytest.approx(kappa * 2.0, rel=1e-6)
    assert sig[2] == pytest.approx(0.0, abs=1e-9)
    ext, line, test, seg = _wall_extents(6.0, inflation=-1.0)
    assert ext.model_error(line, np.array([0.0, 1.5, 0.0]), z, seg, test) is None


def test_curvature_model_error_lever_arm_matches_a_rotation_about_the_segment_midpoint():
    """J = (t_v . m_v, 1) against the line through the end points of the measured segment
    rotated by delta about its midpoint (numerically)."""

    ext, line, test, _ = _wall_extents(6.0)
    rho, th = 4.0, 0.3
    n, t = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    seg = np.array([[rho * n + 0.5 * t, rho * n + 2.5 * t]])  # midpoint 1.5 m from the foot
    pose = np.array([0.0, 1.5, -th])  # the line in the map: x = 5 - ..., near the landmark
    E = ext.model_error(line, pose, np.array([[rho, th]]), seg, test)[0, 0]
    assert E[1, 1] > 0
    J = E[:, 1] / E[1, 1]
    mid = seg[0].mean(axis=0)

    def rotated(d):
        c, s = np.cos(d[0]), np.sin(d[0])
        p = (seg[0] - mid) @ np.array([[c, -s], [s, c]]).T + mid
        direction = p[1] - p[0]
        theta = np.arctan2(direction[1], direction[0]) - np.pi / 2
        return np.array([np.array([np.cos(theta), np.sin(theta)]) @ p[0], theta])

    assert J == pytest.approx(numerical_jacobian(rotated, [0.0])[:, 0], abs=1e-6)
    assert J[0] == pytest.approx(1.5)


@pytest.mark.parametrize("backend", ["ekf", "isam2"])
def test_a_landmark_split_by_the_curvature_test_keeps_its_curvature(backend):

    for curved in (True, False):
        est = create(backend, {}, Context())
        for st in _sweep_steps(curved):
            est.step(st)
        kappa = est.extents.kappa
        if curved:  # the split landmarks carry the slope the test found (14.3 deg/m)
            assert len(kappa) >= 2 and np.all(kappa[:2] > np.deg2rad(5.0)), kappa
        else:
            assert np.all(kappa == 0.0)


def test_model_error_enters_the_pairs_covariance_and_the_gate():
    ekf = LineEKF(np.zeros(3), np.eye(3) * 1e-4)
    ekf.add_lines(np.array([[5.0, 0.0]]), np.diag([0.01, 0.001])[None])
    R = np.diag([0.01, 0.001])[None]
    z = np.array([[5.3, 0.05]])
    without = _hyp(ekf, z, R)
    with_ = _hyp(ekf, z, R, model_error=np.diag([0.5, 0.2])[None, None])
    assert with_.pairs_cov([(0, 0)]) == pytest.approx(without.pairs_cov([(0, 0)])
                                                      + np.diag([0.5, 0.2]))
    assert with_.d2[0, 0] < without.d2[0, 0]
    assert with_.joint_d2([(0, 0)]) == pytest.approx(with_.d2[0, 0])


def test_rotation_error_tops_up_a_curved_landmarks_rotation_variance_only():
    """``Extents.rotation_error``: on a curved landmark, model error + rotation error has the
    variance ``rotation_var`` along J = (t_v . m_v, 1) (the rotation about the segment's
    midpoint), wherever the measurement lies; nothing on a straight one; off at 0."""
    z = np.array([[5.0, 0.0]])
    var = np.deg2rad(20.0) ** 2
    for y in (0.5, 1.5, 2.5):
        pose = np.array([0.0, y, 0.0])
        ext, line, test, seg = _wall_extents(6.0)
        E = ext.model_error(line, pose, z, seg, test)[0, 0]
        X = ext.rotation_error(line, pose, z, seg, test._replace(rotation_var=var))[0, 0]
        assert (E + X)[1, 1] == pytest.approx(max(var, E[1, 1]), rel=1e-9)
        assert np.linalg.matrix_rank(E + X, tol=1e-12) == 1  # one direction only
        assert ext.rotation_error(line, pose, z, seg, test) is None  # rotation_var 0: off
        ext, line, test, seg = _wall_extents(0.0)
        assert np.all(ext.rotation_error(line, pose, z, seg, test._replace(rotation_var=var))
                      == 0.0)


def test_curvature_max_error_caps_the_model_error():
    from linesam.backends.slam_association import SLAMAssociationConfig

    z = np.array([[5.0, 0.0]])
    ext, line, _, seg = _wall_extents(6.0)
    pose = np.array([0.0, 2.5, 0.0])  # 2 m from the mean tangent point: sd about 14.8 deg
    sd = {}
    for cap in (180.0, 10.0):
        test = SLAMAssociationConfig(curvature_jitter=0.0,
                                 curvature_max_error=cap).curvature_test()
        sd[cap] = np.degrees(np.sqrt(ext.model_error(line, pose, z, seg, test)[0, 0, 1, 1]))
    assert sd[180.0] > 14.0 and sd[10.0] == pytest.approx(10.0)


def test_an_unanchored_scan_starts_no_landmark_while_the_heading_is_unsure():
    def associate(d2, cfg, heading_var):
        asg = associate_scan(Hypotheses(d2, d2, cfg.gate_probability,
                                        cfg.new_landmark_probability), cfg, heading_var)
        return asg.landmark, asg.new

    cfg = SLAMAssociationConfig(unanchored_birth_max_heading_std=4.0)
    far = np.array([[50.0, 60.0], [70.0, 80.0]])  # both beyond every gate: new landmarks
    sure, unsure = np.deg2rad(3.0) ** 2, np.deg2rad(5.0) ** 2
    assert associate(far, cfg, sure)[1].tolist() == [True, True]
    assert associate(far, cfg, unsure)[1].tolist() == [False, False]
    anchored = np.array([[1.0, 60.0], [70.0, 80.0]])  # the first is associated
    assigned, new = associate(anchored, cfg, unsure)
    assert assigned.tolist() == [0, -1] and new.tolist() == [False, True]
    off = SLAMAssociationConfig()
    assert associate(far, off, unsure)[1].tolist() == [True, True]
    # a pair dropped as ambiguous does not anchor the scan
    strict = SLAMAssociationConfig(unanchored_birth_max_heading_std=4.0, reject_ambiguous=True)
    ambiguous = np.array([[1.0, 1.5], [70.0, 80.0]])  # the first fits both landmarks
    assigned, new = associate(ambiguous, strict, unsure)
    assert assigned.tolist() == [-1, -1] and new.tolist() == [False, False]
    assert associate(ambiguous, strict, sure)[1].tolist() == [False, True]


def test_update_error_enters_the_update_not_the_gate():
    """The update error (``LineEKF.update``'s argument) is not in the gates (individual and
    joint); the update takes the measurement as less sure (larger posterior heading variance)
    and its NIS with it."""
    z, R = np.array([[5.3, 0.05]]), np.diag([0.01, 0.001])[None]
    out = {}
    for extra in (None, np.diag([0.0, 0.3])[None, None]):
        ekf = LineEKF(np.zeros(3), np.diag([1e-2, 1e-2, 1e-2]))
        ekf.add_lines(np.array([[5.0, 0.0]]), np.diag([0.01, 0.001])[None])
        ekf.P[:3, :3] += np.diag([1e-2, 1e-2, 1e-2])  # the pose less sure than the line
        hyp = _hyp(ekf, z, R)
        nis = ekf.update([(0, 0)], hyp, 0, extra)
        out[extra is None] = (hyp.d2[0, 0], hyp.joint_d2([(0, 0)]), nis, ekf.P[2, 2])
    (d_off, j_off, n_off, p_off), (d_on, j_on, n_on, p_on) = out[True], out[False]
    assert d_on == pytest.approx(d_off) and j_on == pytest.approx(j_off)
    assert n_on < n_off and p_on > 1.5 * p_off


@pytest.mark.parametrize("backend", ["ekf", "ukf", "submap", "isam2"])
def test_curvature_rotation_std_reaches_every_pose_estimating_backend(backend):
    """On the arena with its curved wall, 150 steps: the setting changes the heading estimate
    of every back-end that estimates the pose (it is used in each update), not its gates'
    inputs only."""

    sc = make_arena(ArenaConfig(path=PathConfig(steps=150, odometry_std=(0.05, 0.05, 2.0)),
                                sonar=SonarConfig(noise_frame="vehicle")), 0)
    heading = {}
    for std in (0.0, 30.0):
        est = create(backend, {"association": {"curvature_rotation_std": std}},
                     Context(initial_pose=sc.steps[0].true_pose))
        for st in sc.steps:
            est.step(st)
        heading[std] = est.estimate().pose_cov[2, 2]
    assert heading[30.0] != pytest.approx(heading[0.0], rel=1e-6)


def test_curvature_test_is_off_at_an_uncertain_heading():
    """Tangents of a curve (theta +3 deg per 0.21 m along the line, 14 deg/m) measured from
    poses of predicted heading std 9 deg: with no heading limit the test still finds the
    curvature and blocks a tangent; with ``curvature_max_heading_std`` 8 deg it never runs."""
    from linesam.backends.slam_association import SLAMAssociationConfig

    def blocked(max_std: float) -> bool:
        test = SLAMAssociationConfig(curvature_probability=0.99, min_curvature=2.0,
                                 curvature_jitter=0.0,
                                 curvature_max_heading_std=max_std).curvature_test()
        ext, line, seg, R = _one_wall_landmark(0.5)
        for k in range(30):
            pose = np.array([0.0, 0.21 * k, 0.0])
            z = np.array([[5.0, np.deg2rad(3.0 * k)]])
            chk = ext.check(line, pose, seg, 3.0, z, R, test, np.deg2rad(9.0) ** 2)
            if not chk.allowed[0, 0]:
                return True
            ext.widen(line, pose, seg, [(0, 0)], chk.observed)
        return False

    assert blocked(180.0)
    assert not blocked(8.0)


def test_negative_curvature_margin_blocks_a_curved_landmark_everywhere():
    """A landmark whose tangents bend 15 deg/m: with margin 0 a tangent inside its own span,
    on the curve, is still taken (only the part beyond is cut off); with a negative margin
    the curved landmark takes it nowhere; beyond the span both block it."""
    from linesam.backends.slam_association import Extents, SLAMAssociationConfig

    def allowed(margin: float, y: float, deg: float) -> bool:
        test = SLAMAssociationConfig(curvature_probability=0.99, min_curvature=2.0,
                                 curvature_jitter=0.0, curvature_margin=margin).curvature_test()
        R = np.diag([0.01, np.deg2rad(1.0) ** 2])[None]
        seg = np.array([[[5.0, -0.2], [5.0, 0.2]]])
        line = np.array([[5.0, 0.0]])
        ext = Extents()
        ext.add()
        for k in range(6):  # tangent points 0.2 m apart, theta +3 deg each
            pose = np.array([0.0, 0.2 * k, 0.0])
            chk = ext.check(line, pose, seg, 3.0, np.array([[5.0, np.deg2rad(3.0 * k)]]), R,
                            test)
            ext.widen(line, pose, seg, [(0, 0)], chk.observed)
        z = np.array([[5.0, np.deg2rad(deg)]])
        return bool(ext.check(line, np.array([0.0, y, 0.0]), seg, 3.0, z, R, test).allowed[0, 0])

    assert allowed(0.0, 0.5, 7.5)
    assert not allowed(-1.0, 0.5, 7.5)
    assert not allowed(0.0, 1.6, 24.0) and not allowed(-1.0, 1.6, 24.0)
