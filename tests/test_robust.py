"""Robust smoothing: one factor per line measurement (:func:`linesam.factors.line_factor.
line_factors`) and graduated non-convexity in the batch (:func:`linesam.backends.smoothers.
solve.gnc`, ``optimizer = "gnc"``)."""

import gtsam
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from conftest import gtsam_numeric_jacobian, run_backend_on
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.records import without_measurements
from linesam.backends.smoothers.solve import _gnc_weights, gnc, measurement_costs
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.factors.graph import GraphRecord, L, X, build_graph, poses_of
from linesam.factors.line_factor import line_error, line_factors, scan_factor
from linesam.factors.solve import levenberg_marquardt
from linesam.geometry import h, normalise
from linesam.geometry.transforms import between


def _values(pose, lines):
    v = gtsam.Values()
    v.insert(X(0), gtsam.Pose2(*pose))
    for j, ln in enumerate(lines):
        v.insert(L(j), np.asarray(ln, float))
    return v


def _correlated_cov(rng, k):
    A = rng.normal(size=(2 * k, 2 * k))
    return 0.01 * A @ A.T + np.diag(np.tile([0.002, 0.0005], k))


def _numeric(factor, values, keys, eps=1e-6):
    """Central differences of the whitened error in each variable's tangent space."""
    return gtsam_numeric_jacobian(factor, values, keys, whitened=True, eps=eps)


def _scan(seed, k=3):
    rng = np.random.default_rng(seed)
    pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
    lines = np.stack([rng.uniform(1.0, 8.0, k), rng.uniform(-np.pi, np.pi, k)], axis=1)
    z = normalise(h(pose, lines).line + rng.normal(0, 0.05, (k, 2)))
    v = _values(pose + rng.normal(0, 0.05, 3), lines + rng.normal(0, 0.05, (k, 2)))
    return rng, pose, lines, z, v


@given(seed=st.integers(0, 2**32 - 1), k=st.integers(2, 5))
def test_per_line_factors_are_the_joint_scan_factor_without_a_kernel(seed, k):
    """With the scan's correlated joint covariance, the per-line factors (decorrelated by its
    Cholesky factor) have the scan factor's error and linearisation (the same Hessian and
    gradient, so the same Gauss-Newton step and optimum)."""
    rng, _, _, z, v = _scan(seed, k)
    C = _correlated_cov(rng, k)
    keys = [L(j) for j in range(k)]
    joint = scan_factor(X(0), keys, z, C)
    per = line_factors(X(0), keys, z, C)
    assert len(per) == k
    e, _, _ = line_error(_pose(v), np.array([v.atVector(kk) for kk in keys]), z)
    e = e.ravel()
    expected = 0.5 * e @ np.linalg.solve(C, e)
    assert joint.error(v) == pytest.approx(expected, rel=1e-9)
    assert sum(f.error(v) for f in per) == pytest.approx(expected, rel=1e-9)
    g1, g2 = gtsam.NonlinearFactorGraph(), gtsam.NonlinearFactorGraph()
    g1.add(joint)
    for f in per:
        g2.add(f)
    (H1, b1), (H2, b2) = g1.linearize(v).hessian(), g2.linearize(v).hessian()
    scale = np.abs(H1).max()
    np.testing.assert_allclose(H2, H1, atol=1e-9 * scale)
    np.testing.assert_allclose(b2, b1, atol=1e-9 * max(np.abs(b1).max(), 1.0))
    # factor i depends on lines 1..i only (lower-triangular whitening)
    assert [f.keys()[1:] for f in per] == [keys[:i + 1] for i in range(k)]


@given(seed=st.integers(0, 2**32 - 1))
def test_per_line_factor_jacobians_match_numerical_ones(seed):
    rng, _, _, z, v = _scan(seed, 3)
    C = _correlated_cov(rng, 3)
    for f in line_factors(X(0), [L(0), L(1), L(2)], z, C):
        lin = f.linearize(v)
        A, _ = lin.jacobian()
        keys = list(f.keys())
        np.testing.assert_allclose(A, _numeric(f, v, keys), atol=1e-5, rtol=1e-5)


def test_block_diagonal_covariances_give_independent_line_factors():
    _, _, _, z, v = _scan(3, 3)
    R = np.stack([np.diag([0.01, 0.001]), np.diag([0.02, 0.002]), np.diag([0.03, 0.003])])
    per = line_factors(X(0), [L(0), L(1), L(2)], z, R)
    assert [len(f.keys()) for f in per] == [2, 2, 2]
    assert sum(f.error(v) for f in per) == pytest.approx(
        scan_factor(X(0), [L(0), L(1), L(2)], z, R).error(v), rel=1e-12)
    # a weight scales a factor's cost; zero leaves it out
    w = line_factors(X(0), [L(0), L(1), L(2)], z, R, weights=np.array([1.0, 0.25, 0.0]))
    assert w[2] is None
    assert w[1].error(v) == pytest.approx(0.25 * per[1].error(v), rel=1e-12)
    with pytest.raises(ValueError, match="weights"):
        line_factors(X(0), [L(0), L(1), L(2)], z, R, weights=np.array([1.0, 2.0, 0.0]))


def test_a_robust_kernel_weighs_each_line_alone():
    """One gross outlier line in a scan: with the kernel on the whole scan every line's weight
    drops; with one factor per line only the outlier's does."""
    _, pose, lines, z, _ = _scan(5, 4)
    v = _values(pose, lines)
    z = normalise(h(pose, lines).line)
    z[0, 0] += 3.0  # a gross outlier on line 0
    R = np.stack([np.diag([0.01, 0.001])] * 4)
    keys = [L(j) for j in range(4)]
    per = line_factors(X(0), keys, z, R, "cauchy", 1.0)

    def weight(f):  # the kernel's weight at the factor's Mahalanobis norm
        plain = f.noiseModel().noise()
        return f.noiseModel().robust().weight(np.linalg.norm(plain.whiten(
            f.unwhitenedError(v))))

    weights = [weight(f) for f in per]
    assert weights[0] < 0.01 and all(w == pytest.approx(1.0) for w in weights[1:])
    # the whole-scan kernel: the outlier's norm is the scan's, so all four lines weigh < 0.01
    assert weight(scan_factor(X(0), keys, z, R, "cauchy", 1.0)) < 0.01


@given(u=st.lists(st.floats(0.0, 1e4), min_size=1, max_size=20),
       mu=st.floats(1e-3, 1e3), barc=st.floats(0.1, 10.0))
def test_gnc_weights_are_in_range_and_monotone(u, mu, barc):
    u = np.sort(np.array(u))
    for loss in ("tls", "gm"):
        w = _gnc_weights(u, mu, barc, loss)
        assert np.all((w >= 0) & (w <= 1))
        assert np.all(np.diff(w) <= 1e-12)  # a larger cost never weighs more
    w = _gnc_weights(u, mu, barc, "tls")
    assert np.all(w[u <= mu / (mu + 1) * barc] == 1.0)
    assert np.all(w[u >= (mu + 1) / mu * barc] == 0.0)


def _toy_record(outlier: float):
    """Three walls seen from five poses; measurement 1 of scan 2 moved by ``outlier`` m."""
    walls = np.array([[4.0, 0.0], [3.0, np.pi / 2], [5.0, np.pi]])
    poses = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.05], [1.0, 0.2, 0.1], [1.5, 0.3, 0.1],
                      [2.0, 0.4, 0.15]])
    R = np.stack([np.diag([0.01 ** 2, np.deg2rad(0.5) ** 2])] * 3)
    rec = GraphRecord(prior=(poses[0], np.diag([1e-6] * 3)))
    for k in range(1, len(poses)):
        rec.odometry.append((k, between(poses[k - 1], poses[k]), np.diag([1e-4, 1e-4, 1e-5])))
    for k in range(len(poses)):
        z = normalise(h(poses[k], walls).line)
        if k == 2:
            z[1, 0] += outlier
        rec.scans.append((k, [0, 1, 2], z, R.copy()))
        rec.measurement_rows[k] = np.arange(3)
    rec.first_seen = {j: (0, normalise(h(poses[0], walls).line)[j]) for j in range(3)}
    vals = gtsam.Values()
    for k in range(len(poses)):
        vals.insert(X(k), gtsam.Pose2(*poses[k]))
    for j in range(3):
        vals.insert(L(j), walls[j])
    return rec, vals, poses


@pytest.mark.parametrize("loss", ["tls", "gm"])
def test_gnc_rejects_the_outlier_and_only_it(loss):
    rec, vals, poses = _toy_record(1.0)
    cfg = SmootherConfig(optimizer="gnc", gnc_loss=loss)
    ls, _ = levenberg_marquardt(build_graph(rec), vals)
    assert np.abs(poses_of(ls, 5) - poses).max() > 0.01  # the outlier pulls least squares
    values, weights, info = gnc(rec, ls, cfg)
    assert info["converged"]
    flat = np.concatenate(weights)
    assert flat[2 * 3 + 1] < 0.5 and np.all(np.delete(flat, 2 * 3 + 1) >= 0.5)
    kept = without_measurements(rec, [w >= 0.5 for w in weights])
    solved, _ = levenberg_marquardt(build_graph(kept), values)
    np.testing.assert_allclose(poses_of(solved, 5), poses, atol=1e-6)


def test_gnc_without_outliers_changes_nothing():
    rec, vals, _ = _toy_record(0.0)
    values, weights, info = gnc(rec, vals, SmootherConfig(optimizer="gnc"))
    assert info["stop_reason"] == "all_inliers" and all(np.all(w == 1.0) for w in weights)
    assert max(np.concatenate(measurement_costs(rec, values))) < 1e-12


def test_without_measurements_drops_a_line_only_rejected_ones_saw():
    rec, _, _ = _toy_record(0.0)
    rec.scans.append((4, [3], np.array([[2.0, 0.3]]), np.diag([0.01, 0.001])[None]))
    rec.first_seen[3] = (4, np.array([2.0, 0.3]))
    keep = [np.ones(3, bool)] * 5 + [np.zeros(1, bool)]
    out = without_measurements(rec, keep)
    assert sorted(out.first_seen) == [0, 1, 2] and len(out.scans) == 5


def _arena(seed, clutter):
    cfg = ArenaConfig(path=PathConfig(steps=25, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle", clutter_rate=clutter))
    return make_arena(cfg, seed)


_run = run_backend_on


def test_batch_gnc_reports_inliers_and_rejected_measurements():
    sc = _arena(7, 2.0)
    est = _run("batch", sc, optimizer="gnc")
    d = est.result().diagnostics
    assert d["gnc_candidates"] == sum(len(s[1]) for s in est.rec.scans)
    assert d["gnc_inliers"] + d["gnc_rejected"] == d["gnc_candidates"]
    assert len(d["gnc_rejected_measurements"]) == d["gnc_rejected"]
    for k, row in d["gnc_rejected_measurements"]:
        assert row in est.rec.measurement_rows[k]
    # the final graph holds no rejected measurement
    n_final = sum(len(s[1]) for s in est.final_record.scans)
    assert n_final <= d["gnc_inliers"]


def test_isam2_robust_kernel_per_line_runs_and_records_rows():
    sc = _arena(3, 0.0)
    plain = _run("isam2", sc)
    robust = _run("isam2", sc, robust="huber", robust_k=100.0)  # wide: every line inside
    a, b = plain.result().smoothed_trajectory, robust.result().smoothed_trajectory
    np.testing.assert_allclose(a, b, atol=1e-6)
    for k, ids, _, _ in robust.rec.scans:
        assert len(robust.rec.measurement_rows[k]) == len(ids)


def _pose(v):
    p = v.atPose2(X(0))
    return np.array([p.x(), p.y(), p.theta()])


def test_gnc_costs_and_removal_with_a_joint_scan_covariance():
    """With a scan's joint covariance the measurement costs add up to the scan factor's error,
    and a removed measurement takes its rows out of the joint covariance."""
    rng, _, _, z, v = _scan(11, 3)
    C = _correlated_cov(rng, 3)
    rec = GraphRecord(scans=[(0, [0, 1, 2], z, np.stack([C[2 * i:2 * i + 2, 2 * i:2 * i + 2]
                                                          for i in range(3)]))],
                      scan_covs={0: C}, measurement_rows={0: np.array([0, 2, 3])})
    rec.first_seen = {j: (0, z[j]) for j in range(3)}
    costs = measurement_costs(rec, v)[0]
    assert costs.sum() == pytest.approx(scan_factor(X(0), [L(0), L(1), L(2)], z, C).error(v),
                                        rel=1e-9)
    out = without_measurements(rec, [np.array([True, False, True])])
    rows = [0, 1, 4, 5]
    np.testing.assert_array_equal(out.scan_covs[0], C[np.ix_(rows, rows)])
    np.testing.assert_array_equal(out.measurement_rows[0], [0, 3])
    assert out.scans[0][1] == [0, 2] and sorted(out.first_seen) == [0, 2]


@pytest.mark.parametrize(("data", "message"), [
    ({"optimizer": "gncx"}, r"backends\.batch\.optimizer must be one of .*'gnc'"),
    ({"gnc_loss": "huber"}, r"backends\.batch\.gnc_loss must be one of 'tls', 'gm'"),
    ({"gnc_inlier_probability": 0.2}, r"backends\.batch\.gnc_inlier_probability = 0\.2 is out"),
])
def test_gnc_settings_are_validated(data, message):
    from linesam.errors import ConfigError

    assert SmootherConfig.from_mapping({"optimizer": "gnc", "gnc_loss": "gm"}).optimizer == "gnc"
    with pytest.raises(ConfigError, match=message):
        SmootherConfig.from_mapping(data, "backends.batch")
