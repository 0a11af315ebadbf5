"""The ``joint`` policy (look-ahead on the joint covariance, ray-cast visibility, exploration),
the estimate's pose-line cross-covariances, and the attention-ceiling diagnostic's oracle."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from linesam.attention import AttentionConfig, LocalMap, SensorLimits, create_policy
from linesam.attention.joint import joint_gains, joint_prior, predicted_poses, ray_visibility
from linesam.attention.planning import candidate_targets, pan_sequences
from linesam.backends import Context, Estimate, MapEstimate, create
from linesam.datasets.arena import ArenaSimulator
from linesam.evaluation.attention import AttentionExperiment, closed_loop
from linesam.geometry.angles import angle_diff

R = np.diag([0.15**2, np.deg2rad(2.0) ** 2])
LIM = SensorLimits(np.deg2rad(30.0), 10.0, np.deg2rad(60.0), np.pi, np.deg2rad(30.0))


def _wall(rho, theta, half=3.0):
    n = np.array([np.cos(theta), np.sin(theta)])
    t = np.array([-n[1], n[0]])
    return np.stack([rho * n - half * t, rho * n + half * t])


def _lmap(walls, cov=1e-3):
    seg = np.stack([_wall(*w) for w in walls])
    k = len(seg)
    return LocalMap(seg, np.arange(k), np.tile(np.eye(2) * cov, (k, 1, 1)),
                    np.array([[abs(r), t] for r, t in walls], float), np.zeros(3))


def test_ray_visibility_sees_the_wall_in_view_and_a_near_wall_occludes_a_far_one():
    poses = np.zeros((1, 3))
    pans = np.array([[0.0], [np.pi]])
    seg = np.stack([_wall(5.0, 0.0)])
    vis, unknown, _ = ray_visibility(seg, poses, pans, LIM)
    assert vis[0, 0, 0] and not vis[0, 1, 0]
    assert not unknown[0, 0].any() and unknown[0, 1].all()
    both = np.stack([_wall(3.0, 0.0, half=3.0), _wall(6.0, 0.0, half=3.0)])
    vis, _, _ = ray_visibility(both, poses, pans[:1], LIM)
    assert vis[0, 0, 0] and not vis[0, 0, 1]
    far = np.stack([_wall(12.0, 0.0)])  # beyond the range
    assert not ray_visibility(far, poses, pans[:1], LIM)[0].any()


def test_joint_gains_turn_towards_the_only_wall_and_exploration_towards_stale_bearings():
    lmap = _lmap([(5.0, np.pi / 2)])  # a wall to the left
    poses, F, GQG = predicted_poses(np.zeros(3), None, 7)
    pans = pan_sequences(LIM, 0.0, candidate_targets(LIM), 7)
    P0 = joint_prior(lmap, Estimate(0, MapEstimate.empty(), np.zeros(3),
                                    np.diag([0.3, 0.3, 0.01])))
    g = joint_gains(lmap, P0, lmap.segments, poses, F, GQG, pans, LIM, R, None,
                    explore_weight=0.0)
    assert g.max() > 0 and angle_diff(pans[int(np.argmax(g)), 0], 0.0) > 0  # turns left
    # the lines' entropy counts with map_weight: more gain where the wall is seen, none added
    # where it is not
    gm = joint_gains(lmap, P0, lmap.segments, poses, F, GQG, pans, LIM, R, None,
                     map_weight=1.0, explore_weight=0.0)
    best, blind = int(np.argmax(g)), int(np.argmin(g))
    assert gm[best] > g[best] and gm[blind] == pytest.approx(g[blind])
    # no map: exploration only; bearings to the right are stale, the left ones fresh
    empty = _lmap([(5.0, 0.0)])
    empty = LocalMap(empty.segments[:0], empty.ids[:0], empty.covs[:0], empty.lines_map[:0],
                     np.zeros(3))
    stale = lambda b: np.where(np.sin(b) < 0, 1.0, 0.0)  # noqa: E731
    g = joint_gains(empty, np.eye(3) * 1e-3, empty.segments, poses, F, GQG, pans, LIM, R,
                    stale, explore_weight=1.0)
    assert angle_diff(pans[int(np.argmax(g)), 0], 0.0) < 0


def test_joint_prior_uses_the_cross_covariance_only_when_positive_definite():
    lmap = _lmap([(5.0, 0.0)], cov=0.01)
    mp = MapEstimate(lmap.lines_map, lmap.covs, np.ones(1), np.array([0]), np.full((1, 2, 2),
                                                                                  np.nan))
    good = np.array([[[0.005, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    e = Estimate(0, mp, np.zeros(3), np.eye(3) * 0.01, pose_line_cov=good)
    P = joint_prior(lmap, e)
    assert P[0, 3] == pytest.approx(0.005) and P[3, 0] == pytest.approx(0.005)
    bad = good * 10  # |corr| 5: not a covariance
    P = joint_prior(lmap, Estimate(0, mp, np.zeros(3), np.eye(3) * 0.01, pose_line_cov=bad))
    assert P[0, 3] == 0.0
    # a correlated wall tells less about the pose than an independent one
    poses, F, GQG = predicted_poses(np.zeros(3), None, 1)
    pans = np.zeros((1, 1))
    corr = np.array([[[0.009, 0.0], [0.0, 0.0], [0.0, 0.0]]])
    Pc = joint_prior(lmap, Estimate(0, mp, np.zeros(3), np.eye(3) * 0.01,
                                    pose_line_cov=corr))
    Pi = joint_prior(lmap, Estimate(0, mp, np.zeros(3), np.eye(3) * 0.01))
    gc = joint_gains(lmap, Pc, lmap.segments, poses, F, GQG, pans, LIM, R, None, 0.0, 0.0)
    gi = joint_gains(lmap, Pi, lmap.segments, poses, F, GQG, pans, LIM, R, None, 0.0, 0.0)
    assert 0 < gc[0] < gi[0]


def test_ekf_estimate_reports_the_pose_line_cross_covariance_in_the_reported_chart():
    exp = AttentionExperiment.from_mapping({"arena": {"path": {"steps": 12}}})
    sim = ArenaSimulator(exp.arena, 3)
    est = create("ekf", {}, Context(initial_pose=sim.poses[0].copy()))
    while not sim.done:
        est.step(sim.step(float(sim.k)))
    e = est.estimate()
    f = est.filter
    assert e.pose_line_cov is not None and e.pose_line_cov.shape == (len(e.map), 3, 2)
    for i in range(len(e.map)):
        block = f.P[:3, 3 + 2 * i:5 + 2 * i].copy()
        if f.x[3 + 2 * i] < 0:
            block[:, 0] *= -1
        np.testing.assert_allclose(e.pose_line_cov[i], block)
    assert np.any(np.abs(e.pose_line_cov) > 0)


def test_joint_policy_closed_loop_respects_the_rate_and_ignores_the_truth():
    exp = AttentionExperiment.from_mapping({"arena": {"path": {"steps": 16},
                                                      "sonar": {"fov_deg": 30.0}},
                                            "attention": {"pan_rate_deg": 30.0}})
    a, _ = closed_loop(exp, "joint", 3)
    b, _ = closed_loop(exp, "joint", 3)
    np.testing.assert_array_equal(a.pans, b.pans)
    steps = np.abs(angle_diff(np.diff(np.r_[0.0, a.pans]), 0.0))
    assert np.all(steps <= np.deg2rad(30.0) + 1e-9)
    assert len(set(np.round(a.pans, 6))) > 3  # it looks round
    assert set(a.modes) == {"joint"}  # no full scans
    pol = create_policy("joint", AttentionConfig(), LIM, R, np.zeros(3),
                        np.random.default_rng(0))
    assert pol.cfg.map_weight == 0.0 and pol.cfg.explore_weight == 3.0


def _diag():
    path = Path(__file__).resolve().parents[1] / "scripts" / "diag_attention_ceiling.py"
    spec = importlib.util.spec_from_file_location("diag_attention_ceiling", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_ceiling_oracle_prefers_the_sequence_that_sees_walls():
    d = _diag()
    exp = AttentionExperiment.from_mapping({"arena": {"sonar": {"fov_deg": 30.0}}})
    sim = ArenaSimulator(exp.arena, 100000)
    pose = np.array([0.0, 0.0, 0.0])
    ahead = d.visible_lines(sim.truth, pose, exp.arena.sonar, np.pi / 2)  # the top wall
    assert len(ahead) == 1 and ahead[0] == pytest.approx([7.0, np.pi / 2])
    poses = np.zeros((3, 3))
    seqs = np.array([[np.pi / 2] * 3, [0.0] * 3])  # at the top wall, at the arc's far side

    def seen(j, pan):
        return d.visible_lines(sim.truth, poses[j], exp.arena.sonar, pan)

    P = np.diag([0.1, 0.1, 0.01, 0.01, 0.001])
    lines = np.array([[7.0, np.pi / 2]])
    g = d.oracle_gains(P, lines, poses, np.diag([1e-3, 1e-3, 1e-4]), seqs, seen, R)
    assert g[0] > 0
    none = d.oracle_gains(P, lines, poses, np.diag([1e-3, 1e-3, 1e-4]), seqs,
                          lambda j, pan: np.zeros((0, 2)), R)
    np.testing.assert_array_equal(none, 0.0)


# --- the vehicle's plan in the look-ahead, the first step's motion noise, the motion option


def _odo(dx, dpsi=0.0, q=1e-3):
    from linesam.steps import Odometry
    return Odometry(np.array([dx, 0.0, dpsi]), np.diag([q, q, q / 10]))


def test_predicted_poses_follow_the_plan_after_the_first_step():
    """Step j >= 1 composes the plan's motion j (here: a turn back after one step) with its
    covariance; without a plan the coming odometry repeats."""
    plan = [_odo(0.5), _odo(0.5), _odo(0.0, np.pi, q=4e-3), _odo(0.5)]
    poses, _, GQG = predicted_poses(np.zeros(3), _odo(0.5), 5, plan)
    np.testing.assert_allclose(poses[:3, :2], [[0, 0], [0.5, 0], [0.5, 0]], atol=1e-12)
    assert abs(angle_diff(poses[2, 2], np.pi)) < 1e-12
    np.testing.assert_allclose(poses[3:, :2], [[0.0, 0], [-0.5, 0]], atol=1e-12)  # repeats
    assert GQG[2, 0, 0] == pytest.approx(4e-3) and GQG[1, 0, 0] == pytest.approx(1e-3)
    plain, _, _ = predicted_poses(np.zeros(3), _odo(0.5), 5)
    np.testing.assert_allclose(plain[:, 0], 0.5 * np.arange(5))


def test_joint_reads_the_simulators_plan_only_with_motion_plan():
    calls = []

    def plan(H):
        calls.append(H)
        return [_odo(0.5), _odo(0.0, np.pi), _odo(0.0, np.pi)]

    for motion, follows in (("plan", True), ("odometry", False)):
        pol = create_policy("joint", AttentionConfig(motion=motion), LIM, R, np.zeros(3),
                            np.random.default_rng(0))
        pol.choose(_odo(0.5), plan)
        poses, _, _ = pol.horizon_poses(np.zeros(3), 4)
        # the plan turns the vehicle round on the spot; the odometry drives on
        assert bool(abs(poses[3, 0]) < 1e-12) is follows
        assert bool(poses[3, 0] > 1.0) is not follows
    assert calls == [7, 4]  # only the "plan" policy asked: its choice (H 7), then ours


def test_the_closed_loop_hands_the_arena_plan_to_the_policy():
    """The arena's plan is its commanded path (the true relative motion, the odometry's
    covariance); joint on it points differently from joint repeating the odometry."""
    from linesam.geometry.transforms import between
    narrow = {"arena": {"path": {"steps": 40}, "sonar": {"fov_deg": 30.0}}}
    exp = AttentionExperiment.from_mapping(narrow | {"attention": {"pan_rate_deg": 30.0}})
    sim = ArenaSimulator(exp.arena, 100001)
    sim.step(0.0)
    sim.step(0.0)
    plan = sim.planned_motion(3)
    assert len(plan) == 3
    for j, o in enumerate(plan):
        np.testing.assert_allclose(o.delta, between(sim.poses[1 + j], sim.poses[2 + j]))
    np.testing.assert_allclose(plan[0].cov, sim.odometry.cov)
    assert len(sim.planned_motion(100)) == len(sim) - 2
    pans = {}
    for motion in ("odometry", "plan"):
        e = AttentionExperiment.from_mapping(
            narrow | {"attention": {"pan_rate_deg": 30.0, "motion": motion}})
        pans[motion] = closed_loop(e, "joint", 100001)[0].pans
    assert np.any(np.abs(np.asarray(pans["odometry"]) - np.asarray(pans["plan"])) > 1e-9)


def test_joint_starts_its_look_ahead_after_the_coming_steps_motion_noise(monkeypatch):
    """The estimate is of step k - 1 and the ping of step k: the prior of the look-ahead is
    the estimate's joint covariance predicted through the coming odometry (pose block
    F P F^T + G Q G^T, the pose-line cross-covariance F C)."""
    import linesam.attention.joint as jm
    from linesam.backends.motion import motion
    lmap = _lmap([(5.0, 0.0)], cov=0.01)
    mp = MapEstimate(lmap.lines_map, lmap.covs, np.ones(1), np.array([0]),
                     np.full((1, 2, 2), np.nan))
    base = np.array([1.0, -2.0, 0.7])
    C = np.array([[[0.004, 0.0], [0.001, 0.0], [0.0, 0.0005]]])
    P = np.diag([0.02, 0.03, 0.004])
    e = Estimate(0, mp, base, P, pose_line_cov=C)
    odo = _odo(0.5, 0.1, q=2e-3)
    P1 = jm.predict_prior(joint_prior(lmap, e), base, odo)
    _, F, G = motion(base, odo.delta)
    np.testing.assert_allclose(P1[:3, :3], F @ P @ F.T + G @ odo.cov @ G.T)
    np.testing.assert_allclose(P1[:3, 3:5], F @ C[0])
    np.testing.assert_allclose(P1[3:, 3:], lmap.covs[0])
    assert jm.predict_prior(P1, base, None) is P1
    # the policy hands that prior to the look-ahead
    seen = []
    real = jm.joint_gains
    monkeypatch.setattr(jm, "joint_gains", lambda lm, P0, *a, **k: (seen.append(P0),
                                                                    real(lm, P0, *a, **k))[1])
    pol = create_policy("joint", AttentionConfig(), LIM, R, base, np.random.default_rng(0))
    pol.estimate = e
    pol.choose(odo)
    lm = pol.last.local_map
    np.testing.assert_allclose(seen[0][:3, :3], F @ P @ F.T + G @ odo.cov @ G.T)
    assert len(lm) == 1 and seen[0].shape == (5, 5)


def test_attention_motion_must_be_odometry_or_plan():
    from linesam.errors import ConfigError
    with pytest.raises(ConfigError, match="attention.motion must be one of 'odometry', 'plan'"):
        AttentionConfig.from_mapping({"motion": "truth"}, "attention")
    assert AttentionConfig.from_mapping({"motion": "plan"}, "attention").motion == "plan"
    assert AttentionConfig().for_policy("plan").motion == "odometry"
