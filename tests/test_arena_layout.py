"""The arena's ``layout = "piers"``: interior walls that occlude, that the path keeps clear of,
that every back-end and the evaluation's wall matching take as landmarks."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.backends import available
from linesam.datasets.arena import (
    PIERS,
    ArenaConfig,
    ArenaSimulator,
    PathConfig,
    SonarConfig,
    _ray_cast,
    arena_truth,
    make_arena,
    observe,
    pier_segments,
)
from linesam.errors import ConfigError
from linesam.evaluation.attention import AttentionExperiment, closed_loop
from linesam.evaluation.experiment import SLAM_CONDITIONS, ExperimentConfig, run_condition
from linesam.geometry import d_h, h
from linesam.geometry.lines import signed_distance
from linesam.geometry.segments import segment_segment_distance, segments_intersect
from linesam.metrics.maps import EvaluationConfig, score_map

ROOT = Path(__file__).resolve().parents[1]
EXACT = SonarConfig(p_detect=1.0, noise_std=(0.0, 0.0), fov_deg=30.0)


def test_piers_are_landmarks_numbered_after_the_walls():
    five = arena_truth()
    t = arena_truth(True, "piers")
    assert [lm.index for lm in t.landmarks] == list(range(1, 9))
    assert [lm.name for lm in t.landmarks[5:]] == [name for name, _ in PIERS["piers"]]
    for a, b in zip(five.landmarks[:4], t.landmarks[:4], strict=True):
        np.testing.assert_array_equal(a.segment, b.segment)
    for lm in t.landmarks[5:]:
        assert lm.segment.shape == (2, 2) and not lm.is_arc
        assert lm.line()[0] > 3.0  # no pier line near the origin's normal-form ambiguity
    no_arc = arena_truth(False, "piers")
    assert [lm.index for lm in no_arc.landmarks] == list(range(1, 8))
    assert [lm.name for lm in no_arc.landmarks[4:]] == [name for name, _ in PIERS["piers"]]
    assert len(arena_truth(True, "five_walls").landmarks) == 5
    assert pier_segments().shape == (0, 2, 2)
    with pytest.raises(ValueError, match="unknown arena layout"):
        arena_truth(True, "moat")


def test_piers_stand_clear_of_the_start_the_walls_and_each_other():
    piers = pier_segments("piers")
    walls = np.stack([lm.segment for lm in arena_truth().landmarks[:4]])
    from linesam.geometry.segments import point_segment_distance

    assert np.all(point_segment_distance(np.zeros(2), piers) > 3.0)
    assert segment_segment_distance(piers[:, None], walls[None]).min() > 2.5
    d = segment_segment_distance(piers[:, None], piers[None])
    assert d[~np.eye(len(piers), dtype=bool)].min() > 3.0
    # inside the convex boundary
    for lm in arena_truth().landmarks[:4]:
        assert np.all(signed_distance(lm.line(), piers.reshape(-1, 2)) < -2.0)


def test_layout_is_validated_and_reaches_every_condition():
    with pytest.raises(ConfigError, match="arena.layout must be one of 'five_walls', 'piers'"):
        ArenaConfig.from_mapping({"layout": "pier"}, "arena")
    assert ArenaConfig().layout == "five_walls"
    cfg = ExperimentConfig.from_mapping({"arena": {"layout": "piers"}}, "slam")
    assert {cfg.arena_for(c).layout for c in cfg.conditions} == {"piers"}
    assert cfg.arena_for("slam_no_arc").include_arc is False
    over = ExperimentConfig.from_mapping({"conditions": {"slam": {"layout": "piers"}}}, "slam")
    assert over.arena_for("slam").layout == "piers"
    assert over.arena_for("nonlinear").layout == "five_walls"
    with pytest.raises(ConfigError, match="conditions.slam.layout"):
        ExperimentConfig.from_mapping({"conditions": {"slam": {"layout": 3}}}, "slam")
    exp = AttentionExperiment.load(str(ROOT / "docs" / "attention-piers.toml"))
    assert exp.arena.layout == "piers" and exp.arena.sonar.fov_deg == 30.0
    assert exp.attention.pan_rate_deg == 30.0


def test_a_pier_hides_the_wall_behind_it_only_where_it_blocks_the_beams():
    piers, five = arena_truth(True, "piers"), arena_truth(True, "five_walls")
    rng = np.random.default_rng(0)
    # below the north pier (6), looking up: the pier spans bearings 46-120 deg from here, so
    # every beam of the 30 deg sector (75-105 deg) meets it before the top wall (1)
    blocked = np.array([1.75, 1.0, np.pi / 2])
    r, which, *_ = _ray_cast(piers, blocked, EXACT.view(0.0), EXACT.beams)
    assert np.all(which == 5) and np.all(r < 3.0)  # the pier, 1.5-2.5 m away
    assert set(observe(piers, blocked, EXACT, EXACT.view(0.0), rng).truth_id) == {6}
    # the same pose without the piers measures the top wall
    assert set(observe(five, blocked, EXACT, EXACT.view(0.0), rng).truth_id) == {1}
    # from where the view to the top wall is clear (the pier at bearings 16-47 deg), it is
    # measured with the piers there too
    clear = np.array([-2.0, 1.0, np.pi / 2])
    assert set(observe(piers, clear, EXACT, EXACT.view(0.0), rng).truth_id) == {1}
    # a beam that grazes past the pier's end reaches the wall: part of the sector hidden
    half = np.array([1.75, 1.0, np.pi / 2])
    m = observe(piers, half, EXACT, EXACT.view(np.deg2rad(40.0)), rng)  # bearings 115-145
    assert {1, 6} <= set(m.truth_id) or {2, 6} <= set(m.truth_id)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), margin=st.sampled_from([0.0, 0.5, 1.0, 1.5]),
       steer=st.sampled_from([20.0, 60.0, 120.0]), length=st.sampled_from([0.5, 1.0, 2.0]))
def test_the_path_keeps_clear_of_the_piers_and_never_crosses_one(seed, margin, steer, length):
    path = PathConfig(steps=120, wall_margin=margin, steering_std_deg=steer, step_length=length)
    poses = ArenaSimulator(ArenaConfig(path=path, layout="piers"), seed).poses
    segs = np.stack([poses[:-1, :2], poses[1:, :2]], axis=1)  # returns to the origin included
    piers = pier_segments("piers")
    assert not np.any(segments_intersect(segs[:, None], piers[None]))
    assert segment_segment_distance(segs[:, None], piers[None]).min() >= margin - 1e-9
    for lm in arena_truth().landmarks[:4]:  # and the outer walls as before
        assert np.all(signed_distance(lm.line(), poses[:, :2]) <= -margin + 1e-9)


def test_five_walls_paths_are_unchanged_by_the_pier_checks():
    # poses of this seed as the arena made them before the layouts existed (1212452)
    cfg = ArenaConfig(path=PathConfig(steps=200, steering_std_deg=60.0))
    a = ArenaSimulator(cfg, 11).poses
    np.testing.assert_allclose(a[[7, 60, 123, 199]], [
        [1.319592051517, 2.109547409944, 1.781259357268],
        [-0.970418956908, 0.669019466188, 1.085020767963],
        [-0.011903176823, -0.788077352698, -0.922928352974],
        [-0.454168337212, -0.209119873456, -2.710086086267]], atol=1e-9)
    assert not np.array_equal(a, ArenaSimulator(dataclasses.replace(cfg, layout="piers"),
                                                11).poses)


def test_a_pier_on_a_line_through_the_origin_is_measured_and_scored(monkeypatch):
    """rho = 0: the line's normal form has two angles (theta and theta + pi); the sonar's
    lines and the scoring must treat both as the same line."""
    monkeypatch.setitem(PIERS, "piers", (("diagonal pier", ((1.5, 1.5), (3.5, 3.5))),))
    truth = arena_truth(True, "piers")
    pier = truth.landmarks[5]
    assert pier.line()[0] == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(1)
    for frame in ("map", "vehicle"):
        sonar = dataclasses.replace(EXACT, noise_frame=frame, noise_std=(0.05, 1.0))
        for pose in (np.array([3.0, 0.5, np.pi / 2]), np.array([0.5, 3.0, 0.0])):  # both sides
            m = observe(truth, pose, sonar, sonar.view(0.0), rng)
            sel = m.truth_id == 6
            assert sel.sum() == 1
            assert np.all(m.z_map[:, 0] >= 0)
            assert d_h(m.z_map[sel], pier.line(), np.deg2rad(10.0))[0] < 0.3
            assert np.all(d_h(h(pose, m.z_map).line, m.z_vehicle, 1.0) < 1e-9)
    # both parameterisations score as the pier, with its segment as extent
    lines = np.array([[1e-9, np.pi * 3 / 4], [1e-9, -np.pi / 4]])
    ext = np.stack([pier.segment, pier.segment])
    s = score_map(lines, truth, {6}, EvaluationConfig(), ext)
    assert s.found == 1 and s.spurious == 0 and s.duplicates == 1
    # the path keeps clear of it, and the EKF maps it
    cfg = ArenaConfig(path=PathConfig(steps=40, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle"), layout="piers")
    scen = make_arena(cfg, 5)
    poses = np.array([s.true_pose for s in scen.steps])
    segs = np.stack([poses[:-1, :2], poses[1:, :2]], axis=1)
    assert segment_segment_distance(segs, pier.segment[None]).min() >= 1.0 - 1e-9
    assert any(6 in s.measurements.truth_id for s in scen.steps)
    run = run_condition(scen, ["ekf"], ExperimentConfig.from_mapping({}, "slam"))
    assert 6 in run.backends["ekf"].steps[-1]["represented"]


def test_wall_matching_scores_the_piers_as_landmarks():
    truth = arena_truth(True, "piers")
    pier_lms = truth.landmarks[5:]
    lines = np.stack([lm.line() for lm in pier_lms])
    ext = np.stack([lm.segment for lm in pier_lms])
    s = score_map(lines, truth, {6, 7, 8}, EvaluationConfig(), ext)
    assert (s.found, s.spurious) == (3, 0)
    five = score_map(lines, arena_truth(), set(), EvaluationConfig(), ext)
    assert (five.found, five.spurious) == (0, 3)  # without the layout they are ghosts


STEPS = 30


@pytest.fixture(scope="module")
def piers_run():
    cfg = ExperimentConfig.from_mapping({"arena": {"layout": "piers", "path": {"steps": STEPS}}},
                                        "slam")
    scen = make_arena(cfg.arena_for("slam"), np.random.SeedSequence(4))
    return scen, run_condition(scen, sorted(available()), cfg)


@pytest.mark.parametrize("name", sorted(available()))
def test_every_backend_runs_and_is_scored_on_the_piers(name, piers_run):
    scen, run = piers_run
    assert {i for s in scen.steps for i in s.measurements.truth_id} & {6, 7, 8}
    br = run.backends[name]
    assert br.summary["n_landmarks"] == 8 and len(br.estimates) == STEPS
    cls = available()[name]
    for e in br.estimates:
        assert np.all(np.isfinite(e.map.lines)) and np.all(np.isfinite(e.map.covs))
        if not cls.uses_true_pose:
            assert np.all(np.isfinite(e.pose)) and np.all(np.isfinite(e.pose_cov))
    for row in br.steps:
        assert set(row["represented"]) <= set(range(1, 9))
        assert row["found"] <= 8
    if not cls.baseline:  # a mapping back-end finds some wall or pier
        assert br.steps[-1]["found"] >= 2, (name, br.steps[-1]["found"])


def test_kf_with_true_poses_finds_the_piers(piers_run):
    _, run = piers_run
    assert set(run.backends["kf"].steps[-1]["represented"]) & {6, 7, 8}


@pytest.mark.parametrize("policy", ["sweep", "joint"])
def test_attention_runs_on_the_piers(policy):
    data = {"arena": {"layout": "piers", "path": {"steps": 15}, "sonar": {"fov_deg": 30.0}},
            "attention": {"pan_rate_deg": 30.0}, "condition": dict(SLAM_CONDITIONS["slam"])}
    run, scen = closed_loop(AttentionExperiment.from_mapping(data), policy, 100000)
    assert len(scen.truth.landmarks) == 8 and len(run.estimates) == 15
    assert np.all(np.isfinite(run.estimates[-1].pose))


def test_make_results_knows_the_piers_document(monkeypatch):
    monkeypatch.syspath_prepend(str(ROOT / "scripts"))
    import make_results

    args = make_results.DOCS["attention-piers"][0][0]
    assert args[args.index("--config") + 1] == "docs/attention-piers.toml"
    dataset, seeds, components = make_results.evaluation_of(args)
    assert dataset == "arena" and seeds == list(range(1000, 1100))
    assert components == {"attention", "ekf"}
    make_results.check_seed_roles(["attention-piers"])
