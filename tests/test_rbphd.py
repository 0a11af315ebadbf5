"""RB-PHD-SLAM (``rbphd``): its set likelihood, resampling, grouped GM-PHD pieces,
reproducibility and clutter. The interface contract is in tests/test_contracts.py."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.backends import create
from linesam.backends.gmphd_map import (
    Mixture,
    phd_update,
    phd_update_groups,
    prune_merge_cap,
    prune_merge_cap_groups,
)
from linesam.backends.rbphd import (
    RBPHDConfig,
    effective_sample_size,
    musso_bandwidth,
    regularise,
    resample_groups,
    set_log_likelihood,
    systematic_resample,
)
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.evaluation.experiment import context_of
from linesam.metrics.maps import EvaluationConfig, score_map


def _mix(w, m, P, label=None):
    n = len(w)
    return Mixture(np.asarray(w, float), np.asarray(m, float).reshape(n, 2),
                   np.asarray(P, float).reshape(n, 2, 2),
                   np.arange(n) if label is None else np.asarray(label),
                   np.full((n, 2, 2), np.nan))


def _random_mix(rng, n):
    P = np.zeros((n, 2, 2))
    P[:, [0, 1], [0, 1]] = rng.uniform(0.01, 0.2, (n, 2))
    m = np.c_[rng.uniform(-5, 5, n), rng.uniform(-np.pi, np.pi, n)]
    return _mix(rng.uniform(0.01, 1.0, n), m, P)


def test_set_likelihood_one_line_one_measurement_known_clutter():
    # one line (w = 0.8, P = diag(0.03, 0.01)), one measurement 0.2 m and 0.1 rad away with
    # R = diag(0.01, 0.03): S = diag(0.04, 0.04), d2 = (0.04 + 0.01) / 0.04 = 1.25
    w, pd, kappa = 0.8, 0.9, 0.05
    mix = _mix([w], [[3.0, 0.5]], np.diag([0.03, 0.01]))
    z = np.array([[[3.2, 0.6]]])
    R = np.diag([0.01, 0.03])[None, None]
    q = np.exp(-0.5 * 1.25) / (2 * np.pi * 0.04)
    upd = phd_update_groups(mix, np.zeros(1, dtype=int), z, R, np.full((1, 1, 2, 2), np.nan),
                            np.array([pd]), kappa, np.inf)
    np.testing.assert_allclose(upd.denominator, [[kappa + pd * w * q]])
    explained = pd * w * q / (kappa + pd * w * q)
    np.testing.assert_allclose(upd.explained, [[explained]])
    expected = np.array([pd * w])
    np.testing.assert_allclose(
        set_log_likelihood("poisson", upd.explained, upd.denominator, expected, kappa),
        [np.log((kappa + pd * w * q) / kappa) - pd * w])
    np.testing.assert_allclose(
        set_log_likelihood("empty_map", upd.explained, upd.denominator, expected, kappa),
        [explained - pd * w])
    # the empty-map value is m_{k|k} - m_{k|k-1}: the updated mixture's weight minus w
    np.testing.assert_allclose(upd.mixture.w.sum() - w, explained - pd * w)


def test_set_likelihood_prefers_the_particle_whose_map_explains_the_measurement():
    # particle 0's line is at the measurement, particle 1's 1 m away; particle 2 has no map
    mix = _mix([1.0, 1.0], [[3.0, 0.0], [4.0, 0.0]], np.stack([np.eye(2) * 0.01] * 2))
    z = np.tile([[[3.0, 0.0]]], (3, 1, 1))
    R = np.tile(np.eye(2) * 0.01, (3, 1, 1, 1))
    upd = phd_update_groups(mix, np.array([0, 1]), z, R, np.full((3, 1, 2, 2), np.nan),
                            np.full(2, 0.9), 0.05, np.inf)
    expected = np.bincount([0, 1], [0.9, 0.9], minlength=3)
    for kind in ("poisson", "empty_map"):
        ll = set_log_likelihood(kind, upd.explained, upd.denominator, expected, 0.05)
        assert ll[0] > ll[2] > ll[1], kind
        assert ll[2] == 0.0


def test_grouped_update_equals_one_update_per_group():
    rng = np.random.default_rng(7)
    mixes = [_random_mix(rng, n) for n in (4, 0, 6)]
    z = np.stack([np.c_[rng.uniform(-5, 5, 3), rng.uniform(-np.pi, np.pi, 3)]
                  for _ in mixes])
    R = np.broadcast_to(np.diag([0.05, 0.02]), (3, 3, 2, 2)).copy()
    seg = np.full((3, 3, 2, 2), np.nan)
    group = np.repeat(np.arange(3), [len(m) for m in mixes])
    allm = Mixture.concat(mixes)
    p_d = rng.uniform(0, 1, len(allm))
    upd = phd_update_groups(allm, group, z, R, seg, p_d, 0.02, 9.0)
    start = 0
    for gi, mix in enumerate(mixes):
        pd = p_d[start:start + len(mix)]
        start += len(mix)
        one, expl = phd_update(mix, z[gi], R[gi], seg[gi], pd, 0.02, 9.0)
        mine = upd.mixture.take(upd.group == gi)
        np.testing.assert_allclose(np.sort(mine.w), np.sort(one.w), atol=1e-14)
        np.testing.assert_allclose(upd.explained[gi], expl, atol=1e-14)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_grouped_reduction_equals_one_reduction_per_group(seed, groups):
    rng = np.random.default_rng(seed)
    mixes = [_random_mix(rng, int(rng.integers(0, 12))) for _ in range(groups)]
    # near-copies, so that clusters form
    mixes = [Mixture.concat([m, Mixture(m.w * 0.5, m.m + 0.01, m.P, m.label, m.extent)])
             for m in mixes]
    group = np.repeat(np.arange(groups), [len(m) for m in mixes])
    red, rgroup = prune_merge_cap_groups(Mixture.concat(mixes), group, 0.02, 4.0, 5)
    assert np.all(np.diff(rgroup) >= 0)
    for gi, mix in enumerate(mixes):
        one = prune_merge_cap(mix, 0.02, 4.0, 5)  # in head order; the groups' by weight
        one = one.take(np.argsort(one.label))
        mine = red.take(rgroup == gi)
        mine = mine.take(np.argsort(mine.label))
        assert len(mine) == len(one)
        np.testing.assert_allclose(mine.w, one.w, rtol=1e-12)
        np.testing.assert_allclose(mine.m, one.m, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(mine.P, one.P, rtol=1e-12, atol=1e-15)
        assert mine.label.tolist() == one.label.tolist()


def test_systematic_resampling_by_hand():
    # points (k + 0.5) / 4 = 0.125, 0.375, 0.625, 0.875 in cumulative 0.5, 0.75, 1, 1
    idx = systematic_resample(np.array([0.5, 0.25, 0.25, 0.0]), 0.5)
    assert idx.tolist() == [0, 0, 1, 2]
    assert effective_sample_size(np.array([0.5, 0.25, 0.25, 0.0])) == pytest.approx(8 / 3)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(0.0, 1.0), min_size=1, max_size=40), st.floats(0.0, 0.999999))
def test_systematic_resampling_draws_each_particle_floor_or_ceil_of_n_w(w, u):
    w = np.asarray(w) + 1e-3
    w /= w.sum()
    idx = systematic_resample(w, u)
    n = len(w)
    counts = np.bincount(idx, minlength=n)
    assert counts.sum() == n and np.all(np.diff(idx) >= 0)
    assert np.all(counts >= np.floor(n * w - 1e-9) - 1) and np.all(counts <= np.ceil(n * w) + 1)
    assert np.all(np.abs(counts - n * w) < 1.0 + 1e-9)


def test_resampled_particles_carry_copies_of_their_maps():
    mix = _mix([0.1, 0.2, 0.3, 0.4, 0.5], np.arange(10.0).reshape(5, 2),
               np.stack([np.eye(2)] * 5))
    group = np.array([0, 0, 1, 2, 2])
    new, ng = resample_groups(mix, group, np.array([2, 2, 0]))
    assert ng.tolist() == [0, 0, 1, 1, 2, 2]
    np.testing.assert_allclose(new.w, [0.4, 0.5, 0.4, 0.5, 0.1, 0.2])


def _arena(seed, steps, clutter=0.0, noise=(0.15, 2.0)):
    cfg = ArenaConfig(path=PathConfig(steps=steps, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle", noise_std=noise,
                                        clutter_rate=clutter))
    return make_arena(cfg, seed)


def _run(name, scenario, config=None):
    est = create(name, config or {}, context_of(scenario))
    out = []
    for s in scenario.steps:
        est.step(s)
        out.append(est.estimate())
    return out


def test_reproducible_from_its_seed_and_different_with_another():
    sc = _arena(1000, 15)
    a = _run("rbphd", sc, {"particles": 20})
    b = _run("rbphd", sc, {"particles": 20})
    c = _run("rbphd", sc, {"particles": 20, "seed": 1})
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x.pose, y.pose)
        np.testing.assert_array_equal(x.pose_cov, y.pose_cov)
        np.testing.assert_array_equal(x.map.lines, y.map.lines)
    assert not np.array_equal(a[-1].pose, c[-1].pose)


def test_rbphd_keeps_fewer_ghost_lines_than_ekf_under_clutter():
    # the clutter condition, evaluation seed 1000 (chose nothing)
    sc = _arena(1000, 80, clutter=2.0)
    seen = {int(i) for s in sc.steps for i in s.measurements.truth_id if i > 0}
    ghosts = {}
    for name in ("rbphd", "ekf"):
        e = _run(name, sc)[-1]
        ghosts[name] = score_map(e.map.lines, sc.truth, seen, EvaluationConfig(),
                                 e.map.extents).spurious
    assert ghosts["rbphd"] < ghosts["ekf"], ghosts


def test_musso_bandwidth_by_hand():
    # (4 / (n (d + 2)))^(1 / (d + 4)) with n = 100, d = 3: 0.008^(1/7)
    assert musso_bandwidth(100) == pytest.approx(0.008 ** (1 / 7), rel=1e-12)
    assert musso_bandwidth(400) < musso_bandwidth(100)


def test_regularisation_keeps_the_mean_and_adds_h2_times_the_covariance():
    rng = np.random.default_rng(3)
    cov = np.array([[0.04, 0.01, 0.0], [0.01, 0.09, 0.002], [0.0, 0.002, 0.001]])
    poses = np.tile([1.0, -2.0, 0.3], (200_000, 1))
    moved = regularise(poses, cov, 0.5, rng)
    d = moved - poses
    np.testing.assert_allclose(d.mean(axis=0), 0.0, atol=3e-3)
    np.testing.assert_allclose(np.cov(d.T), 0.25 * cov, rtol=0.03, atol=2e-5)
    # a singular covariance (no heading spread) moves no heading
    flat = cov.copy()
    flat[2, :] = flat[:, 2] = 0.0
    np.testing.assert_allclose(regularise(poses[:10], flat, 0.5, rng)[:, 2], 0.3, atol=1e-12)


def test_reported_covariance_includes_the_kernel():
    sc = _arena(100000, 12)  # a tuning seed
    plain = create("rbphd", {"particles": 30}, context_of(sc))
    reg = create("rbphd", {"particles": 30, "jitter": "gaussian", "jitter_scale": 2.0},
                 context_of(sc))
    h = 2.0 * musso_bandwidth(30)
    for est, k in ((plain, 1.0), (reg, 1.0 + h * h)):
        for s in sc.steps:
            est.step(s)
        mean, cov = est._pose()  # the moments every estimate reports (before a resampling)
        w = est.weights()
        d = est.poses - mean
        d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
        sample = (w[:, None] * d).T @ d
        np.testing.assert_allclose(cov, k * sample, rtol=1e-9, atol=1e-15)
        assert est.resamples > 0


def test_regularised_run_is_reproducible():
    sc = _arena(100001, 12)
    cfg = {"particles": 20, "jitter": "gaussian"}
    a, b = _run("rbphd", sc, cfg), _run("rbphd", sc, cfg)
    np.testing.assert_array_equal(a[-1].pose, b[-1].pose)
    np.testing.assert_array_equal(a[-1].pose_cov, b[-1].pose_cov)
    assert not np.array_equal(a[-1].pose, _run("rbphd", sc, {"particles": 20})[-1].pose)


@pytest.mark.parametrize("key,value", [("jitter", "uniform"), ("jitter_scale", -1.0),
                                       ("occlusion", 3)])
def test_a_bad_config_value_is_a_one_line_error(key, value):
    from linesam.errors import ConfigError

    with pytest.raises(ConfigError) as err:
        RBPHDConfig.from_mapping({key: value}, "backends.rbphd")
    assert "\n" not in str(err.value) and key in str(err.value)


def test_grouped_occlusion_hides_a_line_only_behind_its_own_groups_wall():
    from linesam.geometry.segments import nearest_hit_grouped

    # a ray along +x from the origin; group 0 has a wall at x = 2, group 1 none (NaN padding)
    seg = np.full((2, 1, 2, 2), np.nan)
    seg[0, 0] = [[2.0, -1.0], [2.0, 1.0]]
    u = np.array([[1.0, 0.0], [1.0, 0.0]])
    hit = nearest_hit_grouped(np.zeros(2), u, seg, np.array([0, 1]), block=1)
    assert hit[0] == pytest.approx(2.0) and np.isinf(hit[1])


def test_grouped_occluders_give_each_groups_own_detections():
    from linesam.backends.gmphd_map import detection_mask
    from linesam.steps import SweptView

    # a wall 8 m ahead (x = 8) behind a nearer wall (x = 4) that only group 0's map holds
    view = SweptView(0.0, np.deg2rad(90.0), 30.0, np.deg2rad(60.0), lookahead=0.0)
    far = np.array([[8.0, 0.0]])
    far_ext = np.array([[[8.0, -3.0], [8.0, 3.0]]])
    occ = np.full((2, 1, 2, 2), np.nan)
    occ[0, 0] = [[4.0, -5.0], [4.0, 5.0]]
    lines, ext = np.repeat(far, 2, axis=0), np.repeat(far_ext, 2, axis=0)
    grouped = detection_mask(lines, ext, np.zeros(3), view, 1.0, 0.0, occ, False,
                             occluder_group=np.array([0, 1]))
    alone = [detection_mask(far, far_ext, np.zeros(3), view, 1.0, 0.0, o, False)
             for o in (occ[0], np.zeros((0, 2, 2)))]
    assert grouped.tolist() == [False, True] == [bool(a[0]) for a in alone]


def test_each_particles_occluders_are_its_heavy_components_in_its_vehicle_frame():
    from linesam.backends import Context

    est = create("rbphd", {"particles": 3, "occlusion": True}, Context())
    ext = np.array([[[4.0, -1.0], [4.0, 1.0]], [[0.0, 5.0], [2.0, 5.0]],
                    [[1.0, 1.0], [1.0, 2.0]]])
    est.mix = Mixture(np.array([0.9, 0.2, 0.8]), np.array([[4.0, 0.0], [5.0, np.pi / 2],
                                                            [1.0, 0.0]]),
                      np.stack([np.eye(2)] * 3), np.arange(3), ext)
    est.group = np.array([0, 0, 2])  # particle 0: one heavy, one light; particle 1: none
    poses = np.array([[1.0, 0.0, np.pi / 2], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    occ = est._occluders(poses)
    assert occ.shape == (3, 1, 2, 2)
    # particle 0 at (1, 0) heading +y: the wall at x = 4 is 3 m to its right (y_v = -3)
    np.testing.assert_allclose(occ[0, 0], [[-1.0, -3.0], [1.0, -3.0]], atol=1e-12)
    assert np.all(np.isnan(occ[1])) and np.allclose(occ[2, 0], ext[2])
