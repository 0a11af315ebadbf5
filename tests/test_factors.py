import gtsam
import numpy as np
import pytest

from conftest import gtsam_numeric_jacobian
from linesam.factors import heading_factor, line_error, line_factor, odometry_factor, scan_factor
from linesam.factors.line_factor import pose_prior
from linesam.geometry import d_h, h, normalise

X, L = (lambda i: gtsam.symbol("x", i)), (lambda i: gtsam.symbol("l", i))


def _numeric_jacobians(factor, values, keys, eps=1e-6):
    """Central differences of the unwhitened error in each variable's tangent space."""
    return gtsam_numeric_jacobian(factor, values, keys, eps=eps, per_key=True)


def _analytic(factor, values):
    lin = factor.linearize(values)  # whitened: undo with the noise model's R
    A, _ = lin.jacobian()
    R = factor.noiseModel().R()
    return np.linalg.solve(R, A)


@pytest.mark.parametrize("offset", [3.0, 0.02, 1e-4, -1e-4, -0.02, -3.0])
def test_line_factor_jacobians_both_branches_and_at_the_boundary(offset, rng):
    for _ in range(10):
        theta = rng.uniform(-np.pi, np.pi)
        rho = rng.uniform(0.0, 8.0) if offset > 2 else rng.uniform(2.0, 8.0)
        n = np.array([np.cos(theta), np.sin(theta)])
        p = (rho + offset) * n + rng.uniform(-3, 3) * np.array([-n[1], n[0]])
        pose = np.r_[p, rng.uniform(-np.pi, np.pi)]
        line = np.array([rho, theta])
        z = normalise(h(pose, line).line + rng.normal(0, 0.01, 2))
        f = line_factor(X(0), L(0), z, np.diag([0.01, 0.001]))
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*pose))
        v.insert(L(0), line + rng.normal(0, 0.01, 2))
        Jnum = np.hstack(_numeric_jacobians(f, v, [X(0), L(0)]))
        np.testing.assert_allclose(_analytic(f, v), Jnum, atol=2e-6, rtol=1e-5)


def test_line_factor_near_map_origin_and_residual_continuity():
    pose = np.array([2.0, 1.0, 0.4])
    for rho in (1e-6, 0.0, -1e-6):
        line = np.array([rho, 0.9])
        z = normalise(h(pose, line).line)
        f = line_factor(X(0), L(0), z, np.diag([0.01, 0.001]))
        v = gtsam.Values()
        v.insert(X(0), gtsam.Pose2(*pose))
        v.insert(L(0), line)
        assert f.error(v) < 1e-20
        Jnum = np.hstack(_numeric_jacobians(f, v, [X(0), L(0)]))
        np.testing.assert_allclose(_analytic(f, v), Jnum, atol=2e-6)
    # a vehicle 1 mm either side of the line: the error stays small (no pi jump)
    line = np.array([4.0, 0.0])
    z = h([3.999, 0.0, 0.0], line).line
    e, _, _ = line_error(np.array([4.001, 0.0, 0.0]), line[None], z[None])
    assert np.all(np.abs(e) < 3e-3)


def test_scan_factor_jacobians_and_shape(rng):
    pose = np.array([0.5, -0.3, 0.2])
    lines = np.array([[5.0, 0.1], [3.0, 1.7], [0.2, -2.0]])
    z = normalise(h(pose, lines).line)
    R = np.broadcast_to(np.diag([0.01, 0.001]), (3, 2, 2)).copy()
    f = scan_factor(X(0), [L(0), L(1), L(2)], z, R)
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*(pose + 0.01)))
    for j in range(3):
        v.insert(L(j), lines[j] + rng.normal(0, 0.01, 2))
    Jnum = np.hstack(_numeric_jacobians(f, v, [X(0), L(0), L(1), L(2)]))
    A = _analytic(f, v)
    assert A.shape == (6, 9)
    np.testing.assert_allclose(A, Jnum, atol=2e-6)


def test_bad_factor_input():
    with pytest.raises(ValueError, match="non-finite"):
        line_factor(X(0), L(0), [np.nan, 0.0], np.eye(2))
    with pytest.raises(ValueError, match="one line key per measurement"):
        scan_factor(X(0), [L(0)], np.zeros((2, 2)), np.stack([np.eye(2)] * 2))


def test_tiny_graph_converges_to_known_solution():
    walls = np.array([[4.0, 0.0], [3.0, np.pi / 2], [5.0, np.pi]])
    poses = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.1], [2.0, 0.5, 0.3]])
    graph = gtsam.NonlinearFactorGraph()
    graph.add(pose_prior(X(0), poses[0], np.diag([1e-6] * 3)))
    R = np.diag([0.01**2, 0.001**2])
    from linesam.geometry.transforms import between

    for k in range(1, 3):
        graph.add(odometry_factor(X(k - 1), X(k), between(poses[k - 1], poses[k]),
                                  np.diag([0.1, 0.1, 0.01])))
    for k in range(3):
        z = normalise(h(poses[k], walls).line)
        graph.add(scan_factor(X(k), [L(0), L(1), L(2)], z, np.stack([R] * 3)))
    graph.add(heading_factor(X(2), poses[2, 2], 0.01))
    init = gtsam.Values()
    for k in range(3):
        init.insert(X(k), gtsam.Pose2(*(poses[k] + [0.3, -0.2, 0.05])))
    for j in range(3):
        init.insert(L(j), walls[j] + [0.3, 0.05])
    res = gtsam.LevenbergMarquardtOptimizer(graph, init).optimize()
    for k in range(3):
        p = res.atPose2(X(k))
        np.testing.assert_allclose([p.x(), p.y(), p.theta()], poses[k], atol=1e-6)
    for j in range(3):
        assert d_h(res.atVector(L(j)), walls[j], 1.0) < 1e-6
    assert graph.error(res) < 1e-9


def test_fast_scan_path_matches_vectorised_line_error(rng):
    from linesam.factors.line_factor import _scan_error

    for _ in range(200):
        pose = np.r_[rng.uniform(-6, 6, 2), rng.uniform(-np.pi, np.pi)]
        lines = np.c_[rng.uniform(-1, 8, 4), rng.uniform(-4, 4, 4)]
        z = normalise(np.c_[rng.uniform(0, 8, 4), rng.uniform(-np.pi, np.pi, 4)])
        e, Jp, Jl = line_error(pose, lines, z)
        e2, Jp2, Jl2 = _scan_error(*pose, lines, z, 4, True)
        np.testing.assert_allclose(e2, e.ravel(), atol=1e-12)
        np.testing.assert_allclose(Jp2, Jp.reshape(8, 3), atol=1e-12)
        np.testing.assert_allclose(Jl2, Jl, atol=1e-12)


def test_robust_and_prior_factors():
    from linesam.factors import line_prior

    pose = np.array([0.0, 0.0, 0.0])
    line = np.array([5.0, 0.0])
    outlier = np.array([2.0, 0.0])  # 3 m off
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*pose))
    v.insert(L(0), line)
    R = np.diag([0.01, 0.001])
    plain = line_factor(X(0), L(0), outlier, R)
    huber = line_factor(X(0), L(0), outlier, R, robust="huber")
    cauchy = line_factor(X(0), L(0), outlier, R, robust="cauchy")
    assert cauchy.error(v) < huber.error(v) < plain.error(v)
    assert np.isclose(plain.error(v), 0.5 * 9.0 / 0.01)
    prior = line_prior(L(0), line + np.array([0.1, 0.0]), np.diag([0.01, 0.01]))
    assert np.isclose(prior.error(v), 0.5)


def test_indeterminant_system_raises_runtime_error():
    from linesam.backends.smoothers import SmootherConfig, optimize
    from linesam.factors.graph import GraphRecord, build_graph

    rec = GraphRecord()  # no prior: the pose chain has no anchor
    rec.odometry.append((1, np.array([1.0, 0.0, 0.0]), np.eye(3) * 0.01))
    graph = build_graph(rec)
    init = gtsam.Values()
    init.insert(X(0), gtsam.Pose2())
    init.insert(X(1), gtsam.Pose2(0.5, 0.2, 0.0))  # off the optimum: GN must solve
    with pytest.raises(RuntimeError):  # GTSAM's indeterminant-system error, caught by type
        optimize(graph, init, SmootherConfig(optimizer="gn"))


@pytest.mark.parametrize("name", ["isam2", "batch"])
def test_indeterminant_system_in_a_smoother_is_an_error_naming_the_step(name):
    # a zero odometry covariance leaves iSAM2 an indeterminant system: the back-end reports it
    # as an EstimationError naming the step (not GTSAM's RuntimeError)
    import dataclasses

    from linesam.backends import Context, create
    from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
    from linesam.errors import EstimationError

    sc = make_arena(ArenaConfig(path=PathConfig(steps=6), sonar=SonarConfig(
        noise_frame="vehicle")), 0)
    est = create(name, {}, Context(initial_pose=sc.steps[0].true_pose))
    for st in sc.steps[:3]:
        est.step(st)
    bad = dataclasses.replace(sc.steps[3], odometry=dataclasses.replace(
        sc.steps[3].odometry, cov=np.zeros((3, 3))))
    with pytest.raises(EstimationError, match="^step 3: iSAM2 update failed"):
        est.step(bad)


def test_scan_factor_takes_the_joint_covariance_of_a_scan():
    pose = np.array([0.5, -0.3, 0.2])
    lines = np.array([[5.0, 0.1], [3.0, 1.7]])
    z = normalise(h(pose, lines).line)
    keys = [X(0), L(0), L(1)]
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*(pose + np.array([0.05, -0.02, 0.01]))))
    for j in range(2):
        v.insert(L(j), lines[j])
    blocks = np.stack([np.diag([0.01, 0.001]), np.diag([0.02, 0.002])])
    C = np.zeros((4, 4))
    C[:2, :2], C[2:, 2:] = blocks
    # the block-diagonal joint covariance is the same factor as the per-line covariances
    e_blocks = scan_factor(X(0), keys[1:], z, blocks).error(v)
    assert scan_factor(X(0), keys[1:], z, C).error(v) == pytest.approx(e_blocks, rel=1e-12)
    # a correlated joint covariance weighs the stacked error by its inverse: 0.5 e^T C^-1 e
    C[0, 2] = C[2, 0] = 0.8 * np.sqrt(C[0, 0] * C[2, 2])
    f = scan_factor(X(0), keys[1:], z, C)
    e, _, _ = line_error(_pose_of(v), lines, z)
    e = e.ravel()
    assert f.error(v) == pytest.approx(0.5 * e @ np.linalg.solve(C, e), rel=1e-9)
    assert f.error(v) != pytest.approx(e_blocks, rel=1e-3)
    with pytest.raises(ValueError, match=r"\(k, 2, 2\) or \(2k, 2k\)"):
        scan_factor(X(0), keys[1:], z, np.eye(3))


def _pose_of(v):
    p = v.atPose2(X(0))
    return np.array([p.x(), p.y(), p.theta()])
