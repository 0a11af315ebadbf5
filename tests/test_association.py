"""Contract tests of linesam.association: every registered associator, the hypothesisers, the
assignment object and the association table."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.association import (
    Assignment,
    AssociationConfig,
    Hypotheses,
    LineHypothesiser,
    MapHypothesiser,
    associator,
    available,
    gate,
)
from linesam.association.jcbb import jcbb
from linesam.errors import ConfigError
from linesam.geometry.lines import line_residual, normalise, twin
from linesam.geometry.transforms import h


def _spd(rng, n, scale):
    A = rng.normal(size=(n, n))
    return scale * (A @ A.T / n + 0.2 * np.eye(n))


def _scene(seed: int, m: int, n_lines: int, spread: float = 1.0):
    """A predicted state (pose, lines in the signed chart) with a correlated covariance, and a
    scan of ``m`` measurements of some of its lines (others clutter) with a joint covariance
    that couples them."""
    rng = np.random.default_rng(seed)
    pose = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
    lines = np.stack([rng.uniform(-6, 6, n_lines), rng.uniform(-np.pi, np.pi, n_lines)], -1)
    x = np.concatenate([pose, lines.ravel()])
    P = _spd(rng, len(x), 0.02 * spread)
    which = rng.integers(0, n_lines, m)
    z = normalise(h(pose, lines[which]).line + rng.normal(0, [0.1, 0.03], (m, 2)))
    z[rng.random(m) < 0.2] += [0.5, 0.1]  # some clutter
    Rj = _spd(rng, 2 * m, 0.005 * spread)
    R = np.stack([Rj[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(m)])
    return x, P, z, R, Rj


def _hypotheses(seed, m=4, n_lines=4, spread=1.0, probability=0.99):
    x, P, z, R, Rj = _scene(seed, m, n_lines, spread)
    return LineHypothesiser(probability, 0.9999).hypothesise(x, P, z, R, Rj), (x, P, z, R, Rj)


@pytest.mark.parametrize("name", available())
@pytest.mark.parametrize("seed", range(12))
def test_every_associator_returns_a_one_to_one_assignment_within_the_gate(name, seed):
    hyp, _ = _hypotheses(seed, m=5, n_lines=4, spread=3.0)
    asg = associator(name).associate(hyp)
    assert isinstance(asg, Assignment)
    lm = asg.landmark
    assert lm.shape == (5,) and asg.new.shape == (5,)
    paired = lm[lm >= 0]
    assert len(set(paired.tolist())) == len(paired)
    assert all(hyp.d2[i, j] <= hyp.ic_gate for i, j in asg.pairs)
    # an unpaired measurement is new exactly when it is beyond the new gate of every landmark
    far = hyp.d2.min(axis=1) > hyp.new_gate
    np.testing.assert_array_equal(asg.new, (lm < 0) & far)
    np.testing.assert_array_equal(asg.dropped, (lm < 0) & ~far)
    with pytest.raises(ValueError):
        asg.landmark[0] = 1  # immutable


@pytest.mark.parametrize("name", available())
def test_every_associator_respects_masks_and_empty_maps(name):
    hyp, (x, P, z, R, Rj) = _hypotheses(3, m=3, n_lines=3, spread=3.0)
    none = np.zeros(hyp.d2.shape, dtype=bool)
    masked = LineHypothesiser(0.99, 0.9999).hypothesise(x, P, z, R, Rj, allowed=none)
    asg = associator(name).associate(masked)
    assert asg.n_paired == 0 and asg.new.all()  # masked everywhere: every one is far
    empty = LineHypothesiser(0.99, 0.9999).hypothesise(x[:3], P[:3, :3], z, R, Rj)
    asg = associator(name).associate(empty, births=False)
    assert asg.n_paired == 0 and asg.new.all()  # no landmark: all new, whatever births


def test_assignment_rejects_what_is_not_one_to_one_or_outside_the_gate():
    d2 = np.array([[1.0, 2.0], [1.5, 100.0]])
    with pytest.raises(ValueError, match="more than one"):
        Assignment(np.array([0, 0]), np.zeros(2, bool), d2, 9.21)
    with pytest.raises(ValueError, match="outside the individual gate"):
        Assignment(np.array([-1, 1]), np.zeros(2, bool), np.array([[1.0, 2.0], [1.5, 10.0]]),
                   9.21)
    with pytest.raises(ValueError, match="new landmark"):
        Assignment(np.array([0, -1]), np.array([True, False]), d2, 9.21)


def test_nearest_neighbours_known_cases():
    d2 = np.array([[1.0, 2.0], [1.5, 100.0]])
    hyp = Hypotheses(d2, d2, 0.99, 0.9999)
    np.testing.assert_array_equal(associator("gnn").assign(hyp), [1, 0])  # total 3.5 < 101
    np.testing.assert_array_equal(associator("nn").assign(hyp), [0, -1])  # greedy: 1.0 first
    d2 = np.array([[20.0, 3.0, 4.0], [2.0, 1.0, 30.0], [9.0, 8.0, 7.0]])
    hyp = Hypotheses(d2, d2, 0.99, 0.9999)  # gate 9.21
    np.testing.assert_array_equal(associator("gnn").assign(hyp), [1, 0, 2])  # 3 + 2 + 7
    np.testing.assert_array_equal(associator("nn").assign(hyp), [2, 1, 0])  # 1, 4, then 9


def _brute_force_jcbb(hyp: Hypotheses):
    """Every one-to-one set of individually compatible pairs whose every partial hypothesis
    (its pairs in measurement order) passes the joint gate of its size: the most pairs, then
    the least joint distance."""
    m, n = hyp.d2.shape
    ok = hyp.compatible
    best, best_d2 = [], np.inf
    for combo in itertools.product(range(-1, n), repeat=m):
        pairs = [(i, j) for i, j in enumerate(combo) if j >= 0]
        if len({j for _, j in pairs}) < len(pairs) or not all(ok[i, j] for i, j in pairs):
            continue
        d2s = [hyp.joint_d2(pairs[:k]) for k in range(1, len(pairs) + 1)]
        if any(d > gate(hyp.gate_probability, 2 * k) for k, d in enumerate(d2s, start=1)):
            continue
        d2 = d2s[-1] if pairs else 0.0
        if len(pairs) > len(best) or (len(pairs) == len(best) and d2 < best_d2):
            best, best_d2 = pairs, d2
    out = np.full(m, -1)
    for i, j in best:
        out[i] = j
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 10**6), m=st.integers(1, 4), n_lines=st.integers(1, 4),
       spread=st.sampled_from([1.0, 5.0, 20.0]))
def test_jcbb_equals_brute_force(seed, m, n_lines, spread):
    hyp, _ = _hypotheses(seed, m, n_lines, spread)
    np.testing.assert_array_equal(associator("jcbb").assign(hyp), _brute_force_jcbb(hyp))


def test_jcbb_rejects_what_individual_compatibility_accepts():
    """Two parallel walls 0.6 m apart, the pose uncertain along their normal: the crossed
    pairing is individually compatible pair by pair, not jointly."""
    x = np.array([0.0, 0.0, 0.0, 5.0, 0.0, 5.6, 0.0])
    P = np.diag([0.25, 0.01, 1e-6, 1e-4, 1e-6, 1e-4, 1e-6])
    R = np.broadcast_to(np.diag([0.01, 1e-4]), (2, 2, 2)).copy()
    z = np.array([[4.4, 0.0], [5.0, 0.0]])  # the vehicle is really at x = 0.6
    hyp = LineHypothesiser(0.99, 0.9999).hypothesise(x, P, z, R)
    assert hyp.d2[1, 0] <= hyp.ic_gate and hyp.d2[0, 1] <= hyp.ic_gate
    np.testing.assert_array_equal(associator("nn").assign(hyp), [1, 0])  # greedy: wrong
    assert hyp.joint_d2([(0, 1), (1, 0)]) > 20
    np.testing.assert_array_equal(associator("jcbb").assign(hyp), [0, 1])


def test_jcbb_search_is_bounded_on_mutually_compatible_lines():
    """Twelve measurements each compatible with twelve independent lines: the unbounded search
    visits every jointly compatible hypothesis; the bound keeps it to a path and its
    siblings."""
    m = 12
    d2 = np.full((m, m), 1.0) + np.eye(m) * -0.9  # the diagonal is the best pairing
    hyp = Hypotheses(d2, d2, 0.99, 0.9999)  # independent pairs
    got, nodes = jcbb(hyp)
    np.testing.assert_array_equal(got, np.arange(m))
    assert nodes < 20 * m


def test_jcbb_search_is_bounded_when_the_best_hypothesis_leaves_measurements_unpaired():
    """Parallel walls 1 m apart, the pose uncertain by 2 m along their normal, every other
    measured wall not in the map (0.5 m off its neighbours): each measurement is individually
    compatible with 7-13 walls. The best hypothesis pairs half of them; an unpaired branch's
    bound must see that the rest cannot pair, or the search grows exponentially (the legacy
    search took 61,315 joint evaluations at 20 measurements, 2.6x per 4 more)."""
    rng = np.random.default_rng(0)
    n, m = 22, 20
    lines = np.stack([1.0 + np.arange(n) + rng.normal(0, 0.05, n), np.zeros(n)], -1)
    x = np.concatenate([[0.0, 0.0, 0.0], lines.ravel()])
    P = np.diag(np.r_[4.0, 0.01, 1e-5, np.tile([1e-3, 1e-5], n)])
    seen = lines[1:m + 1].copy()
    seen[1::2, 0] += 0.5  # not in the map
    z = h(np.array([0.4, 0.0, 0.0]), seen).line + rng.normal(0, [0.05, 0.002], (m, 2))
    R = np.broadcast_to(np.diag([0.05**2, 0.002**2]), (m, 2, 2)).copy()
    hyp = LineHypothesiser(0.99, 0.9999).hypothesise(x, P, z, R)
    assert hyp.compatible.sum(axis=1).min() >= 7
    got, nodes = jcbb(hyp)
    # the mapped walls, or the unmapped ones 0.5 m off theirs (the scan shifted by 0.5 m):
    # ten pairs either way, the joint distance decides
    k = np.arange(m)
    assert got.tolist() in (np.where(k % 2 == 0, k + 1, -1).tolist(),
                            np.where(k % 2 == 1, k + 1, -1).tolist())
    assert nodes < 2000


def test_jcbb_ignores_measurements_without_candidates():
    """Measurements with no candidate are unpaired in every hypothesis and do not widen the
    search."""
    m = 6
    d2 = np.full((m, m), 1.0) + np.eye(m) * -0.9
    rows = [-1, 0, -1, -1, 1, 2, -1, -1, 3, -1, -1, 4, -1, -1, 5, -1, -1, -1]
    full = np.full((len(rows), m), 50.0)
    for r, i in enumerate(rows):
        if i >= 0:
            full[r] = d2[i]
    alone, n_alone = jcbb(Hypotheses(d2, d2, 0.99, 0.9999))
    mixed, n_mixed = jcbb(Hypotheses(full, full, 0.99, 0.9999))
    np.testing.assert_array_equal(alone, np.arange(m))
    np.testing.assert_array_equal(mixed, rows)
    assert n_mixed == n_alone


@pytest.mark.parametrize("rho", [5.0, 0.02])  # 0.02 m: a line through the origin's neighbourhood
def test_line_hypothesiser_d2_matches_a_direct_computation(rho):
    """Per pair ``nu^T (H P H^T + R)^-1 nu`` with ``nu`` the residual in the predicted line's
    chart; a measurement written as the twin of a line near the origin is as near."""
    rng = np.random.default_rng(0)
    pose = np.array([0.3, -0.2, 0.4])
    lines = np.array([[rho, 1.0], [-3.0, -2.0]])
    x = np.concatenate([pose, lines.ravel()])
    P = _spd(rng, 7, 0.001)
    z_true = h(pose, lines[0]).line
    z = np.stack([normalise(z_true + [0.01, 0.005]), twin(z_true + [0.01, 0.005])])
    R = np.broadcast_to(np.diag([0.01, 1e-3]), (2, 2, 2)).copy()
    hyp = LineHypothesiser(0.99, 0.9999).hypothesise(x, P, z, R)
    eps = 1e-7
    for i in range(2):
        for j in range(2):
            def pred(xx, j=j):
                return h(xx[:3], xx[3 + 2 * j:5 + 2 * j], signed=True).line
            nu, _ = line_residual(z[i], pred(x))
            H = np.zeros((2, 7))
            for k in range(7):
                dx = np.zeros(7)
                dx[k] = eps
                r_plus, _ = line_residual(z[i], pred(x + dx))
                H[:, k] = -(r_plus - nu) / eps
            S = H @ P @ H.T + R[i]
            assert hyp.d2[i, j] == pytest.approx(nu @ np.linalg.solve(S, nu), rel=1e-4)
    assert hyp.d2[0, 0] == pytest.approx(hyp.d2[1, 0], rel=1e-9)  # twin: the same line
    assert hyp.d2[0, 0] < 1.0 and hyp.d2[0, 1] > 100


def test_joint_distance_uses_the_scan_joint_covariance():
    """The joint distance of a set of pairs is that of the stacked innovation with the scan's
    joint covariance (the cross terms between measurements of one scan), not block-diagonal."""
    hyp, (x, P, _, R, Rj) = _hypotheses(7, m=3, n_lines=3, spread=20.0)
    pairs = [(i, int(np.argmin(hyp.d2[i]))) for i in range(3)]
    pairs = [p for p in pairs if hyp.compatible[p]]
    pairs = list({j: (i, j) for i, j in pairs}.values())
    assert len(pairs) >= 2
    lin = hyp.model
    H = np.zeros((2 * len(pairs), len(x)))
    for r, (i, j) in enumerate(pairs):
        H[2 * r:2 * r + 2, :3] = lin.Jp[i, j]
        H[2 * r:2 * r + 2, 3 + 2 * j:5 + 2 * j] = lin.Jl[i, j]
    v = np.concatenate([lin.nu[i, j] for i, j in pairs])
    rows = np.ravel([[2 * i, 2 * i + 1] for i, _ in pairs])
    joint = v @ np.linalg.solve(H @ P @ H.T + Rj[np.ix_(rows, rows)], v)
    diag = v @ np.linalg.solve(H @ P @ H.T + hyp_block(R, pairs), v)
    assert hyp.joint_d2(pairs) == pytest.approx(joint, rel=1e-9)
    assert abs(joint - diag) > 1e-3 * joint  # the cross terms matter here


def hyp_block(R, pairs):
    out = np.zeros((2 * len(pairs), 2 * len(pairs)))
    for r, (i, _) in enumerate(pairs):
        out[2 * r:2 * r + 2, 2 * r:2 * r + 2] = R[i]
    return out


def test_map_hypothesiser_is_twin_aware():
    means = np.array([[0.01, 0.5], [5.0, 0.5]])
    covs = np.broadcast_to(np.diag([0.01, 0.001]), (2, 2, 2)).copy()
    z = np.array(normalise(twin([0.02, 0.5])))[None]
    R = np.diag([0.01, 0.001])[None]
    hyp = MapHypothesiser(0.99, 0.9999).hypothesise(means, covs, z, R)
    assert hyp.d2[0, 0] < 1.0 and hyp.d2[0, 1] > 100
    assert hyp.joint_d2([(0, 0)]) == pytest.approx(hyp.d2[0, 0])


def test_association_table_lists_the_registered_associators():
    import typing

    assert {"clutter", "gnn", "nn", "jcbb"} <= set(available())
    assert typing.get_args(AssociationConfig.hints()["method"]) == tuple(available())
    assert AssociationConfig.from_mapping({"method": "jcbb"}).method == "jcbb"
    with pytest.raises(ConfigError, match="backends.kf.association.method must be one of "
                                          "'clutter', 'gnn', 'jcbb', 'nn'"):  # the registry's names
        AssociationConfig.from_mapping({"method": "hungarian"}, "backends.kf.association")


@pytest.mark.parametrize(("text", "line", "message"), [
    ('[backends.kf]\nassociation = "nn"\n', 2,
     'backends.kf.association moved: write [backends.kf.association] method = "nn"'),
    ("seed = 1\n[backends.kf]\ngate_probability = 0.9\n", 3,
     "backends.kf.gate_probability moved: write [backends.kf.association] gate_probability = "
     "0.9"),
    ('[backends.ekf.association]\nmethod = "hungarian"\n', 2,
     "backends.ekf.association.method must be one of 'clutter', 'gnn', 'jcbb', 'nn', got "
     "'hungarian'"),
    ('[backends.submap]\njoin_method = "x"\n', 2,
     "backends.submap.join_method must be one of 'clutter', 'gnn', 'jcbb', 'nn'"),
])
def test_one_association_table_and_the_old_keys_say_the_new_spelling(tmp_path, text, line,
                                                                      message):
    from linesam.config import config_file
    from linesam.evaluation.experiment import ExperimentConfig

    p = tmp_path / "c.toml"
    p.write_text(text)
    with pytest.raises(ConfigError) as exc:
        with config_file(p):
            ExperimentConfig.load(str(p))
    assert str(exc.value).startswith(f"{p}:{line}: {message}")
    assert "\n" not in str(exc.value)


def test_kf_reads_its_association_table():
    from linesam.backends import Context, create

    kf = create("kf", {"association": {"method": "nn", "gate_probability": 0.9}}, Context())
    assert kf.config.association.method == "nn"
    assert kf.config.association.gate_probability == 0.9


@pytest.mark.parametrize("method", ["gnn", "jcbb"])
def test_the_smoothers_association_uses_the_scans_joint_covariance(method):
    """The online smoother's association (its hypotheses from its predicted pose, lines and
    joint marginal, no filter): the pairs' NIS is that of the stacked innovation with the
    scan's joint covariance, and the associator's choice is the filters' on the same state."""
    from linesam.backends.circle_map import BearingExtent
    from linesam.backends.slam_association import Extents, SLAMAssociationConfig
    from linesam.backends.smoothers.online_association import associate_scan

    x, P, z, R, Rj = _scene(11, 3, 3, spread=3.0)
    seg = np.full((3, 2, 2), np.nan)  # no end points: no extent check
    ext = Extents()
    ext.add(3)
    cfg = SLAMAssociationConfig(method=method, curvature_probability=0.0)
    lines = x[3:].reshape(-1, 2)
    a = associate_scan(x[:3], P, z, R, Rj, seg, lines, np.ones(3, bool), np.zeros((0, 3)),
                       BearingExtent(), ext, cfg)
    hyp = LineHypothesiser(0.99, 0.9999).hypothesise(x, P, z, R, Rj)
    np.testing.assert_array_equal(a.line, associator(method).associate(hyp).landmark)
    pairs = [(i, int(j)) for i, j in enumerate(a.line) if j >= 0]
    assert pairs and a.nis[1] == 2 * len(pairs)
    assert a.nis[0] == pytest.approx(hyp.joint_d2(pairs), rel=1e-9)
    unused = associate_scan(x[:3], P, z, R, None, seg, lines, np.ones(3, bool),
                            np.zeros((0, 3)), BearingExtent(), ext, cfg)
    assert unused.line.tolist() == a.line.tolist()
    assert abs(unused.nis[0] - a.nis[0]) > 1e-3 * a.nis[0]  # the cross terms count
