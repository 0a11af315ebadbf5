import dataclasses

import numpy as np
import pytest

from linesam.config import ConfigSection
from linesam.datasets.arena import (
    ArenaConfig,
    PathConfig,
    SonarConfig,
    arena_truth,
    make_arena,
)
from linesam.errors import ConfigError
from linesam.geometry import between, d_h, h
from linesam.geometry.lines import signed_distance


def test_truth_matches_thesis_description():
    t = arena_truth()
    assert [lm.index for lm in t.landmarks] == [1, 2, 3, 4, 5]
    np.testing.assert_allclose(t.landmarks[0].line(), [7.0, np.pi / 2])
    np.testing.assert_allclose(t.landmarks[3].line(), [7.0, -np.pi / 2])
    arc = t.landmarks[4].arc
    assert arc.centre == (3.0, 0.0) and np.isclose(arc.radius, np.sqrt(74))


def test_path_is_seeded_and_stays_inside():
    cfg = ArenaConfig(path=PathConfig(steps=200))
    a, b = make_arena(cfg, 7), make_arena(cfg, 7)
    pa = np.array([s.true_pose for s in a.steps])
    np.testing.assert_array_equal(pa, np.array([s.true_pose for s in b.steps]))
    assert not np.array_equal(pa, np.array([s.true_pose for s in make_arena(cfg, 8).steps]))
    np.testing.assert_allclose(pa[0, :2], 0.0)
    truth = arena_truth()
    for lm in truth.landmarks[:4]:
        assert np.all(signed_distance(lm.line(), pa[:, :2]) < 0)
    assert np.all(np.hypot(pa[:, 0] - 3, pa[:, 1]) < np.sqrt(74))
    # legs: ten steps forward, then back at the origin
    returns = np.flatnonzero(np.all(np.abs(pa[:, :2]) < 1e-12, axis=1))
    assert np.all(np.diff(returns) == 11)


def test_measurements_consistent_between_frames():
    sc = make_arena(ArenaConfig(), 3)
    n = 0
    for s in sc.steps:
        m = s.measurements
        n += len(m)
        back = h(s.true_pose, m.z_map).line
        assert np.all(d_h(back, m.z_vehicle, 1.0) < 1e-9)
        assert m.R_vehicle.shape == (len(m), 2, 2)
        np.testing.assert_allclose(m.R_vehicle, np.swapaxes(m.R_vehicle, 1, 2))
        assert set(m.truth_id.tolist()) <= {1, 2, 3, 4, 5}
    assert n > 50


def test_noise_statistics_match_config():
    sonar = SonarConfig(noise_std=(0.3, 4.0))
    sc = make_arena(ArenaConfig(path=PathConfig(steps=600), sonar=sonar), 1)
    truth = arena_truth()
    errs = []
    for s in sc.steps:
        m = s.measurements
        for z, tid in zip(m.z_map, m.truth_id, strict=True):
            if tid in (1, 2, 3, 4):
                t = truth.landmarks[tid - 1].line()
                errs.append([z[0] - t[0], np.angle(np.exp(1j * (z[1] - t[1])))])
    e = np.array(errs)
    assert len(e) > 300
    np.testing.assert_allclose(e.std(axis=0), [0.3, np.deg2rad(4.0)], rtol=0.12)
    assert np.all(np.abs(e.mean(axis=0)) < 3 * e.std(axis=0) / np.sqrt(len(e)) + 1e-3)


def test_clutter_rate_and_labels():
    sonar = SonarConfig(clutter_rate=4.0)
    sc = make_arena(ArenaConfig(path=PathConfig(steps=300), sonar=sonar), 2)
    n_clutter = [int((s.measurements.truth_id == -1).sum()) for s in sc.steps]
    assert 3.5 < np.mean(n_clutter) < 4.5
    for s in sc.steps:
        m = s.measurements
        assert np.all(np.isnan(m.segments_vehicle[m.truth_id == -1]))
        assert np.all(np.isfinite(m.segments_vehicle[m.truth_id > 0]))
    assert np.isclose(sc.metadata["clutter_density"], 4.0 / (15.0 * 2 * np.pi))


def test_segment_end_points_lie_on_observed_wall():
    sc = make_arena(ArenaConfig(), 4)
    from linesam.geometry.transforms import transform_point_to_map

    truth = arena_truth()
    for s in sc.steps:
        m = s.measurements
        for seg, tid in zip(m.segments_vehicle, m.truth_id, strict=True):
            if tid in (1, 2, 3, 4):
                pm = transform_point_to_map(s.true_pose, seg)
                assert np.all(np.abs(signed_distance(truth.landmarks[tid - 1].line(), pm)) < 1e-6)
                assert np.all(np.hypot(*(pm - s.true_pose[:2]).T) <= 10.0 + 1e-6)


def test_pan_changes_what_is_seen():
    cfg = ArenaConfig(path=PathConfig(steps=30))
    fwd = make_arena(cfg, 5)
    back = make_arena(cfg, 5, pans=np.full(30, np.pi))
    seen_f = [tuple(sorted(s.measurements.truth_id)) for s in fwd.steps]
    seen_b = [tuple(sorted(s.measurements.truth_id)) for s in back.steps]
    assert seen_f != seen_b
    assert back.steps[0].view.pan == pytest.approx(np.pi)


def test_odometry_is_noisy_relative_motion():
    sc = make_arena(ArenaConfig(path=PathConfig(steps=100)), 6)
    assert sc.steps[0].odometry is None
    d = np.array([s.odometry.delta - between(sc.steps[k].true_pose, s.true_pose)
                  for k, s in enumerate(sc.steps[1:])])
    d[:, 2] = np.angle(np.exp(1j * d[:, 2]))
    assert 0 < np.abs(d[:, :2]).mean() < 0.2


def test_vehicle_frame_noise_option():
    sc = make_arena(ArenaConfig(sonar=SonarConfig(noise_frame="vehicle")), 0)
    m = sc.steps[0].measurements
    np.testing.assert_allclose(m.R_vehicle[0], SonarConfig().noise_cov)


def test_config_errors_name_the_key():
    with pytest.raises(ConfigError, match="sonar.fov_deg"):
        ArenaConfig.from_mapping({"sonar": {"fov_deg": 400}}, "arena")
    with pytest.raises(ConfigError, match="unknown key arena.sonar.fovv"):
        ArenaConfig.from_mapping({"sonar": {"fovv": 40}}, "arena")
    with pytest.raises(ConfigError, match="noise_std"):
        ArenaConfig.from_mapping({"sonar": {"noise_std": [1.0]}}, "arena")
    with pytest.raises(ConfigError, match="steps must be an integer"):
        ArenaConfig.from_mapping({"path": {"steps": 1.5}}, "arena")
    assert isinstance(ArenaConfig.from_mapping({}, "arena"), ConfigSection)
    c = ArenaConfig.from_mapping({"sonar": {"noise_std": [0.5, 5]}}, "arena")
    assert c.sonar.noise_std == (0.5, 5.0)
    assert dataclasses.asdict(c)["sonar"]["noise_std"] == (0.5, 5.0)
