"""The ``joint`` policy (look-ahead on the joint covariance, ray-cast visibility, exploration),
the estimate's pose-line cross-covariances, and the attention-ceiling diagnostic's oracle."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.attention import AttentionConfig, LocalMap, SensorLimits, create_policy
from linesam.attention.joint import (
    Sequences,
    candidate_sequence_set,
    joint_gains,
    joint_prior,
    predicted_poses,
    ray_visibility,
)
from linesam.attention.planning import (
    candidate_sequences,
    candidate_targets,
    pan_sequences,
    reach_steps,
)
from linesam.backends import Context, Estimate, MapEstimate, create
from linesam.backends.motion import motion as motion_model
from linesam.datasets.arena import ArenaSimulator
from linesam.evaluation.attention import AttentionExperiment, closed_loop
from linesam.geometry.angles import angle_diff
from linesam.geometry.segments import segment_lines
from linesam.geometry.transforms import h
from linesam.steps import Odometry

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


def test_ray_visibility_of_no_candidate_sequence_is_empty():
    """No pan sequence (T = 0, e.g. every target out of reach): empty (H, 0, ...) answers,
    not an error from the distinct-pan bookkeeping."""
    poses = np.zeros((2, 3))
    vis, unknown, bearing = ray_visibility(np.stack([_wall(5.0, 0.0)]), poses,
                                           np.zeros((0, 2)), LIM)
    assert vis.shape == (2, 0, 1) and unknown.shape[:2] == (2, 0) and bearing.shape[:2] == (2, 0)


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
    for motion in ("odometry", "plan", "auto"):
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
    with pytest.raises(ConfigError,
                       match="attention.motion must be one of 'odometry', 'plan', 'auto'"):
        AttentionConfig.from_mapping({"motion": "truth"}, "attention")
    assert AttentionConfig.from_mapping({"motion": "plan"}, "attention").motion == "plan"
    assert AttentionConfig().for_policy("plan").motion == "odometry"
    assert AttentionConfig().for_policy("joint").motion == "auto"  # joint's default
    assert AttentionConfig(motion="odometry").for_policy("joint").motion == "odometry"


# ---------------------------------------------------------------- the optimised gains' reference
# The straightforward implementation the optimised ``ray_visibility`` / ``joint_gains`` replaced
# (commit 1212452): every ray of every (step, sequence) cast, and the EKF's line-by-line updates
# on the full (T, 3 + 2N, 3 + 2N) joint covariance. The optimised code must give the same.

def _ref_ray_visibility(seg_map, poses, pans, limits, beams=16, min_hits=2):
    """Ray-cast ``seg_map`` (N, 2, 2) map-frame segments from ``poses`` (H, 3) with ``pans``
    (T, H): which lines a ping would measure (H, T, N) (at least ``min_hits`` rays hit the
    segment first, within range and the incidence limit), which rays hit no segment within
    range (H, T, beams), and the rays' map-frame bearings (H, T, beams)."""
    H = len(poses)
    T = pans.shape[0]
    off = np.linspace(-limits.fov / 2, limits.fov / 2, beams)
    bearing = poses[:, None, None, 2] + pans.T[:, :, None] + off  # (H, T, B)
    u = np.stack([np.cos(bearing), np.sin(bearing)], axis=-1)[..., None, :]  # (H,T,B,1,2)
    N = len(seg_map)
    if N == 0:
        return np.zeros((H, T, 0), bool), np.ones((H, T, beams), bool), bearing
    o = poses[:, None, None, None, :2]
    p, q = seg_map[:, 0], seg_map[:, 1]  # (N, 2)
    e = q - p

    def cross(a, b):
        return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]

    denom = cross(u, e)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = cross(p - o, e) / denom
        w = cross(p - o, u) / denom
    hit = (np.abs(denom) > 1e-12) & (t > 1e-9) & (w >= 0.0) & (w <= 1.0)
    t = np.where(hit, t, np.inf)  # (H, T, B, N)
    first = np.argmin(t, axis=-1)
    rng = np.take_along_axis(t, first[..., None], axis=-1)[..., 0]
    nrm = np.stack([-e[:, 1], e[:, 0]], axis=-1)
    nrm = nrm / np.maximum(np.hypot(*nrm.T), 1e-12)[:, None]
    cos_inc = np.abs(np.einsum("htbi,ni->htbn", u[..., 0, :], nrm))
    cos_first = np.take_along_axis(cos_inc, first[..., None], axis=-1)[..., 0]
    good = (rng <= limits.max_range) & (cos_first >= np.cos(limits.max_incidence))
    counts = np.zeros((H, T, N))
    hh, tt, _ = np.nonzero(good)
    np.add.at(counts, (hh, tt, first[good]), 1.0)
    return counts >= min_hits, ~(rng <= limits.max_range), bearing


def _ref_logdet3(P):
    d = np.linalg.det(P[..., :3, :3])
    return np.log(np.maximum(d, 1e-300))


def _ref_joint_gains(lmap, P0, seg_map, poses, F, GQG, pans, limits, meas_cov, staleness,
                     map_weight=0.0, explore_weight=1.0):
    """The score [nats] of each candidate pan sequence ``pans`` (T, H) (module docstring).

    ``P0`` the joint covariance at the first ping's predicted pose (:func:`joint_prior`),
    ``seg_map`` (N, 2, 2) the local map's segments in the map frame, ``poses``/``F``/``GQG``
    from :func:`predicted_poses`, ``staleness(bearings)`` -> the staleness in [0, 1] of
    map-frame bearings (any shape), or ``None`` for no exploration value."""
    T, H = pans.shape
    N = len(lmap)
    vis, unknown, bearing = _ref_ray_visibility(seg_map, poses, pans, limits)
    gain = np.zeros(T)
    if staleness is not None and explore_weight > 0:
        nbin = max(1, int(np.ceil(2 * np.pi / min(limits.fov, limits.pan_rate) - 1e-9)))
        b = np.floor(np.mod(bearing + np.pi, 2 * np.pi) / (2 * np.pi) * nbin).astype(int)
        b = np.minimum(b, nbin - 1)
        stale = staleness(bearing)  # (H, T, B)
        claimed = np.zeros((T, nbin), bool)
        for j in range(H):
            val = np.where(unknown[j], stale[j], 0.0)  # (T, B)
            fresh = ~np.take_along_axis(claimed, b[j], axis=1)
            gain += explore_weight * np.mean(val * fresh, axis=1)
            np.put_along_axis(claimed, b[j], True, axis=1)
    if N == 0:
        return gain
    R = np.asarray(meas_cov, float)
    tr = h(poses[:, None, :], lmap.lines_map[None])
    Jp, Jl = tr.J_pose, tr.J_line  # (H, N, 2, 3), (H, N, 2, 2)
    n = P0.shape[0]
    P = np.broadcast_to(P0, (T, n, n)).copy()
    Pn = P0.copy()  # the same horizon without a ping
    ld_lines0 = np.array([np.linalg.slogdet(lmap.covs[i])[1] for i in range(N)])
    for j in range(H):
        if j > 0:
            for Q in (P, Pn):
                Q[..., :3, :] = F[j] @ Q[..., :3, :]
                Q[..., :, :3] = Q[..., :, :3] @ F[j].T
                Q[..., :3, :3] += GQG[j]
        for i in range(N):
            m = vis[j, :, i]
            if not np.any(m):
                continue
            Hm = np.zeros((2, n))
            Hm[:, :3] = Jp[j, i]
            Hm[:, 3 + 2 * i:5 + 2 * i] = Jl[j, i]
            PHt = P @ Hm.T  # (T, n, 2)
            S = Hm @ PHt + R
            K = np.linalg.solve(S, np.swapaxes(PHt, -1, -2))  # (T, 2, n) = S^-1 H P
            P = P - m[:, None, None] * (PHt @ K)
            P = 0.5 * (P + np.swapaxes(P, -1, -2))
        gain += 0.5 * (_ref_logdet3(Pn) - _ref_logdet3(P))
    if map_weight > 0:
        blocks = np.stack([P[:, k:k + 2, k:k + 2] for k in 3 + 2 * np.arange(N)],
                          axis=1)  # (T, N, 2, 2)
        ld = np.log(np.maximum(np.linalg.det(blocks), 1e-300))
        gain += map_weight * 0.5 * np.sum(ld_lines0[None] - ld, axis=1)
    return gain


def _random_case(rng, n_lines, lim):
    """A random local map around the origin with a line through the map origin and one through
    the vehicle, a random joint covariance (with line-line cross terms), a look-ahead."""
    mid = rng.uniform(-0.8, 0.8, (n_lines, 2)) * lim.max_range
    ang = rng.uniform(-np.pi, np.pi, n_lines)
    half = rng.uniform(1.0, 8.0, n_lines)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    seg = np.stack([mid - half, mid + half], 1)
    pose = np.r_[rng.uniform(-3, 3, 2), rng.uniform(-np.pi, np.pi)]
    seg[0] = [[-4.0, -4.0 * np.tan(ang[0])], [4.0, 4.0 * np.tan(ang[0])]]  # through the origin
    d = np.array([np.cos(ang[1]), np.sin(ang[1])])
    seg[1] = [pose[:2] - 5 * d, pose[:2] + 3 * d]  # through the vehicle
    lines = segment_lines(seg)
    A = rng.normal(size=(3 + 2 * n_lines, 3 + 2 * n_lines)) * 0.05
    P0 = A @ A.T + np.diag(np.r_[0.2, 0.2, 0.01, np.tile([0.05, 0.002], n_lines)])
    covs = np.stack([P0[3 + 2 * i:5 + 2 * i, 3 + 2 * i:5 + 2 * i] for i in range(n_lines)])
    lmap = LocalMap(seg, np.arange(n_lines), covs, lines, pose)
    odo = Odometry(np.r_[rng.uniform(0.2, 1.5), rng.normal(0, 0.1), rng.normal(0, 0.1)],
                   np.diag([0.02, 0.01, 0.003]))
    H = reach_steps(lim)
    poses, F, GQG = predicted_poses(pose, odo, H)
    pans = pan_sequences(lim, rng.uniform(-np.pi, np.pi), candidate_targets(lim), H)
    return lmap, P0, seg, poses, F, GQG, pans


@pytest.mark.parametrize("lim", [LIM, SensorLimits(np.pi / 2, 30.0, np.deg2rad(60.0), np.pi,
                                                   np.pi / 4)], ids=["narrow", "marina"])
def test_optimised_joint_gains_equal_the_reference_on_random_maps(lim):
    rng = np.random.default_rng(7)
    phase = rng.uniform(0, 2 * np.pi, 1)
    stale = lambda b: 0.5 + 0.5 * np.sin(3 * b + phase)  # noqa: E731
    for case in range(12):
        n_lines = [0, 1, 2, 5, 12, 20][case % 6]
        lmap, P0, seg, poses, F, GQG, pans = _random_case(rng, max(n_lines, 2), lim)
        if n_lines == 0:
            lmap = LocalMap(seg[:0], lmap.ids[:0], lmap.covs[:0], lmap.lines_map[:0], lmap.pose)
            P0, seg = P0[:3, :3], seg[:0]
        for want, got in zip(_ref_ray_visibility(seg, poses, pans, lim),
                             ray_visibility(seg, poses, pans, lim), strict=True):
            np.testing.assert_array_equal(got, want)
        for mw, ew in ((0.0, 3.0), (0.7, 0.0)):
            args = (lmap, P0, seg, poses, F, GQG, pans, lim, R, stale, mw, ew)
            want, got = _ref_joint_gains(*args), joint_gains(*args)
            np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-9)
            assert int(np.argmax(got)) == int(np.argmax(want))


@pytest.mark.parametrize("policy", ["joint", "plan"])
def test_motion_plan_on_a_simulator_without_a_plan_repeats_the_odometry_and_warns(
        monkeypatch, policy):
    """The marina's simulator declares no planned_motion: motion = "plan" there points as
    motion = "odometry" does, and says so once (a UserWarning), not silently; "auto" (joint's
    default) points the same without a warning."""
    import warnings
    monkeypatch.delattr(ArenaSimulator, "planned_motion")
    narrow = {"arena": {"path": {"steps": 20}, "sonar": {"fov_deg": 30.0}}}
    pans = {}
    for motion in ("odometry", "plan", "auto"):
        e = AttentionExperiment.from_mapping(
            narrow | {"attention": {"pan_rate_deg": 30.0, "motion": motion}})
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            pans[motion] = closed_loop(e, policy, 100002)[0].pans
        mine = [w for w in caught if "declares no planned_motion" in str(w.message)]
        assert len(mine) == (1 if motion == "plan" else 0)
        if mine:
            assert issubclass(mine[0].category, UserWarning) and policy in str(mine[0].message)
    np.testing.assert_array_equal(pans["plan"], pans["odometry"])
    np.testing.assert_array_equal(pans["auto"], pans["odometry"])  # "auto": silently


# --- the hot path's shortcuts (the marina's policy step) keep the arithmetic they replace ---

@settings(max_examples=60, deadline=None)
@given(st.floats(-np.pi, np.pi), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0),
       st.sampled_from([np.pi, -np.pi, np.pi - 1e-15, 0.0, 1.0]), st.integers(1, 8))
def test_predicted_poses_repeat_the_motion_model_bit_for_bit(psi, dx, dy, dpsi, H):
    """The float loop of predicted_poses gives the poses, Jacobians and noise of composing
    backends.motion.motion step by step, to the last bit (headings across +-pi too)."""
    odo = Odometry(np.array([dx, dy, dpsi]), np.diag([0.02, 0.01, 0.003]))
    poses, F, GQG = predicted_poses(np.array([1.0, -2.0, psi]), odo, H)
    want, Fw, Gw = [np.array([1.0, -2.0, psi])], [np.eye(3)], [np.zeros((3, 3))]
    for _ in range(1, H):
        x, Fj, G = motion_model(want[-1], odo.delta)
        want.append(x)
        Fw.append(Fj)
        Gw.append(G @ odo.cov @ G.T)
    np.testing.assert_array_equal(poses, np.array(want))
    np.testing.assert_array_equal(F, np.array(Fw))
    np.testing.assert_array_equal(GQG, np.array(Gw))


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 12), st.integers(1, 6), st.integers(0, 2**32 - 1))
def test_prefix_groups_are_the_sequences_sharing_their_first_pans(T, H, seed):
    pans = np.random.default_rng(seed).choice([-0.5, 0.0, 0.5], size=(T, H))
    seq = Sequences.of(pans)
    prev = np.zeros(T, int)
    for j, (rep, parent, group) in enumerate(seq.groups):
        same = np.all(pans[:, None, :j + 1] == pans[None, :, :j + 1], axis=-1)
        assert np.array_equal(group[:, None] == group[None, :], same)
        assert np.array_equal(group[rep], np.arange(len(rep)))  # rep: a member of its group
        assert np.array_equal(parent, prev[rep])  # the group it came from at step j - 1
        prev = group


def test_candidate_sequences_are_the_pan_sequences_cached_and_read_only():
    a = candidate_sequences(LIM, 0.3, 7)
    np.testing.assert_array_equal(a, pan_sequences(LIM, 0.3, candidate_targets(LIM), 7))
    assert candidate_sequences(LIM, 0.3, 7) is a and not a.flags.writeable
    assert candidate_sequence_set(LIM, 0.3, 7).pans is a


def test_joint_ab_benchmark_records_real_calls_and_loads_a_revision():
    """benchmarks/bench_joint_ab.py: the recorded calls of a short marina loop replay to the
    same gains, and a revision's module (HEAD's) loads beside this tree's and agrees on them
    (the benchmark's bit-identity check is not vacuous: a perturbed input changes them)."""
    import shutil
    import subprocess
    import sys

    from conftest import marina_logs_folder

    root = Path(__file__).resolve().parents[1]
    if shutil.which("git") is None or subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True).returncode != 0:
        pytest.skip("not a git checkout (the benchmark loads a revision with git show)")
    spec = importlib.util.spec_from_file_location("bench_joint_ab",
                                                  root / "benchmarks" / "bench_joint_ab.py")
    bench = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = bench
    spec.loader.exec_module(bench)
    calls = bench.record_calls(str(marina_logs_folder()), 40, 100000)
    assert len(calls) == 40 and any(len(args[0]) for args, _ in calls)  # lines in the map
    old = bench.baseline_module("HEAD")
    assert old.JointPlanningPolicy is not create_policy.__globals__.get("JointPlanningPolicy")
    changed = 0
    for args, kw in calls:
        g = joint_gains(*args, **kw)
        np.testing.assert_array_equal(g, old.joint_gains(*args, **kw))
        P0 = args[1] * 4.0  # a wider prior changes the expected information
        changed += not np.array_equal(g, joint_gains(args[0], P0, *args[2:], **kw))
    assert changed > 0
