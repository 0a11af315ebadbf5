"""The planning policy (``plan``) and the sensor-scaled full-scan rule."""

import numpy as np
import pytest

from linesam.attention import AttentionConfig, LocalMap, SensorLimits, create_policy
from linesam.attention.planning import candidate_targets, pan_sequences, plan_gains
from linesam.geometry.angles import angle_diff
from linesam.steps import Odometry

R = np.diag([0.15**2, np.deg2rad(2.0) ** 2])


def _lim(fov_deg=30.0, rate_deg=30.0, limit_deg=180.0):
    return SensorLimits(np.deg2rad(fov_deg), 10.0, np.deg2rad(60.0), np.deg2rad(limit_deg),
                        np.deg2rad(rate_deg))


def _wall(rho, theta, cov=1e-3, half=3.0):
    """A local map of one wall (map frame = vehicle frame: the pose is 0)."""
    n = np.array([np.cos(theta), np.sin(theta)])
    t = np.array([-n[1], n[0]])
    seg = np.stack([rho * n - half * t, rho * n + half * t])[None]
    return LocalMap(seg, np.array([1]), np.eye(2)[None] * cov, np.array([[rho, theta]]),
                    np.zeros(3))


@pytest.mark.parametrize("fov,rate", [(30, 30), (90, 90), (30, 10), (60, 20)])
def test_pan_sequences_respect_the_rate_and_reach_their_targets(fov, rate):
    lim = _lim(fov, rate)
    targets = candidate_targets(lim)
    assert np.all(np.abs(np.diff(targets)) <= 0.5 * np.deg2rad(min(fov, rate)) + 1e-9)
    seq = pan_sequences(lim, 0.3, targets, 20)
    steps = np.abs(angle_diff(np.diff(np.c_[np.full(len(seq), 0.3), seq], axis=1), 0.0))
    assert np.all(steps <= lim.pan_rate + 1e-9)
    np.testing.assert_allclose(angle_diff(seq[:, -1], targets), 0.0, atol=1e-9)


def test_pan_sequences_stay_inside_pan_limits():
    lim = _lim(30, 30, limit_deg=60)
    seq = pan_sequences(lim, 0.0, candidate_targets(lim), 6)
    assert np.all(np.abs(seq) <= lim.pan_limit + 1e-12)


@pytest.mark.parametrize("theta_deg", [0.0, 90.0, -120.0, 180.0])
def test_plan_points_at_the_only_wall(theta_deg):
    """One wall; the best first pan turns towards it (a pan-rate step in its direction)."""
    th = np.deg2rad(theta_deg)
    lim = _lim(30, 30)
    gains, first = plan_gains(_wall(5.0, th, half=1.0), np.diag([0.3, 0.3, 0.01]), None, lim,
                              0.0, R, 3)
    assert gains.max() > 0.1
    best = first[int(np.argmax(gains))]
    move = angle_diff(best, 0.0)
    if abs(angle_diff(th, 0.0)) <= lim.pan_rate + 1e-9:
        assert abs(angle_diff(best, th)) <= lim.fov / 2 + 1e-9
    else:  # it cannot get there in one step: it turns towards the wall at the full rate
        assert np.sign(move) == np.sign(angle_diff(th, 0.0)) or abs(abs(th) - np.pi) < 1e-9
        assert abs(move) == pytest.approx(lim.pan_rate)
    # a pan away from the wall gains nothing
    away = int(np.argmin(np.abs(angle_diff(candidate_targets(lim), th + np.pi))))
    assert gains[away] < 1e-9


def test_plan_gain_grows_with_the_pose_uncertainty_and_line_uncertainty_counts():
    lim = _lim(30, 30)
    small, _ = plan_gains(_wall(5.0, 0.0), np.diag([0.01, 0.01, 1e-4]), None, lim, 0.0, R, 2)
    large, _ = plan_gains(_wall(5.0, 0.0), np.diag([1.0, 1.0, 0.01]), None, lim, 0.0, R, 2)
    assert large.max() > small.max() > 0.0
    # the same pose, a badly known line: its own entropy reduction adds to the gain
    known, _ = plan_gains(_wall(5.0, 0.0, cov=1e-4), np.diag([0.1, 0.1, 1e-3]), None, lim,
                          0.0, R, 2, map_weight=1.0)
    vague, _ = plan_gains(_wall(5.0, 0.0, cov=1.0), np.diag([0.1, 0.1, 1e-3]), None, lim,
                          0.0, R, 2, map_weight=1.0)
    pose_only, _ = plan_gains(_wall(5.0, 0.0, cov=1.0), np.diag([0.1, 0.1, 1e-3]), None, lim,
                              0.0, R, 2, map_weight=0.0)
    assert vague.max() > pose_only.max()
    assert known.max() > pose_only.max()  # a well-known wall tells more about the pose


def test_plan_gain_matches_a_kalman_update_for_one_step():
    """Horizon 1, a wall straight ahead in full view, no line uncertainty weight: the pose
    gain equals the log-det reduction of a Kalman update, times the overlap weight 1."""
    lim = _lim(30, 30)
    P = np.diag([0.4, 0.2, 0.02])
    lmap = _wall(4.0, 0.0, cov=1e-3, half=10.0)
    gains, first = plan_gains(lmap, P, None, lim, 0.0, R, 1, map_weight=0.0, extend=False)
    k = int(np.argmin(np.abs(first)))
    J = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    S = J @ P @ J.T + 1e-3 * np.eye(2) + R
    post = P - P @ J.T @ np.linalg.solve(S, J @ P)
    assert gains[k] == pytest.approx(0.5 * np.log(np.linalg.det(P) / np.linalg.det(post)),
                                     rel=1e-6)


def test_plan_gain_is_zero_without_a_map_and_odometry_moves_the_view():
    lim = _lim(30, 30)
    empty = LocalMap(np.zeros((0, 2, 2)), np.zeros(0, np.int64), np.zeros((0, 2, 2)),
                     np.zeros((0, 2)), np.zeros(3))
    g, _ = plan_gains(empty, np.eye(3), None, lim, 0.0, R, 3)
    assert np.all(g == 0.0)
    # a wall 1 m wide at 9 m ahead, driving away from it at 2 m per step: out of range later
    odo = Odometry(np.array([-2.0, 0.0, 0.0]), np.diag([0.01, 0.01, 1e-4]))
    near = plan_gains(_wall(9.0, 0.0, half=0.5), np.diag([0.3, 0.3, 0.01]), None, lim, 0.0,
                      R, 3)[0].max()
    away = plan_gains(_wall(9.0, 0.0, half=0.5), np.diag([0.3, 0.3, 0.01]), odo, lim, 0.0,
                      R, 3)[0].max()
    assert np.isfinite(near) and np.isfinite(away) and away != near


@pytest.mark.parametrize("fov,rate,n_scan,interval", [(90, 90, 4, 10), (30, 30, 12, 30),
                                                      (30, 10, 36, 90)])
def test_full_scan_rule_scales_with_the_sensor(fov, rate, n_scan, interval):
    pol = create_policy("plan", AttentionConfig(pan_rate_deg=rate), _lim(fov, rate), R,
                        np.zeros(3), np.random.default_rng(0))
    assert pol.scan_length() == n_scan
    assert pol.rescan_interval() == interval


def test_attention_run_with_plan_labels_the_sweep_as_baseline(tmp_path):
    import json

    from linesam.cli import main

    out = tmp_path / "att"
    assert main(["attention", "--seeds", "0-1", "--steps", "8", "--policies", "sweep,plan",
                 "--jobs", "1", "--out", str(out), "--quiet"]) == 0
    data = json.loads((out / "attention.json").read_text())
    assert "plan" in data["goal"] and "sweep" not in data["goal"]
    sweep_ate = [r["ate_m"] for r in data["per_seed"]["sweep"]]
    c = data["vs_sweep"]["plan"]["ate_m"]
    assert c["median_baseline"] == pytest.approx(float(np.median(sweep_ate)))
    assert "median_fixed" not in c
    assert len(data["per_seed"]["plan"][0]["pans_deg"]) == 8


def _reference_gains(lmap, pose_cov, odometry, lim, pan, meas_cov, horizon, map_weight=1.0):
    """The module docstring's recursion written plainly: per target, per step, per line, with
    numpy's inv and slogdet (the vectorised plan_gains must agree with it)."""
    from linesam.attention.planning import reach_steps
    from linesam.attention.salience import segment_weights
    from linesam.geometry.transforms import (
        compose,
        h,
        transform_point_to_map,
        transform_point_to_vehicle,
    )

    targets = candidate_targets(lim)
    H = max(horizon, reach_steps(lim))
    pans = pan_sequences(lim, pan, targets, H)
    seg_map = transform_point_to_map(lmap.pose, lmap.segments)
    out = np.zeros(len(targets))
    for t in range(len(targets)):
        P = 0.5 * (pose_cov + pose_cov.T)
        S = [c + 1e-12 * np.eye(2) for c in lmap.covs]
        pose = np.asarray(lmap.pose, float)
        for j in range(H):
            c, s = np.cos(pose[2]), np.sin(pose[2])
            G = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            P = P + G @ odometry.cov @ G.T
            if j > 0:
                pose = compose(pose, odometry.delta)
            seg = transform_point_to_vehicle(pose, seg_map)
            u = np.array([[np.cos(pans[t, j]), np.sin(pans[t, j])]])
            v = segment_weights(u, seg, lim)[1][0]
            if not np.any(v > 0):
                continue
            tr = h(pose, lmap.lines_map)
            info = np.zeros((3, 3))
            S_new = []
            for n in range(len(S)):
                J, Jl = tr.J_pose[n], tr.J_line[n]
                info += v[n] * J.T @ np.linalg.inv(meas_cov + Jl @ S[n] @ Jl.T) @ J
                li = v[n] * Jl.T @ np.linalg.inv(meas_cov + J @ P @ J.T) @ Jl
                S_new.append(np.linalg.inv(np.linalg.inv(S[n]) + li))
                out[t] += map_weight * 0.5 * (np.linalg.slogdet(S[n])[1]
                                              - np.linalg.slogdet(S_new[n])[1])
            P_new = np.linalg.inv(np.linalg.inv(P) + info)
            out[t] += 0.5 * (np.linalg.slogdet(P)[1] - np.linalg.slogdet(P_new)[1])
            P, S = P_new, S_new
    return np.maximum(out, 0.0), pans[:, 0]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_vectorised_plan_gains_match_the_plain_recursion(seed):
    from linesam.geometry.segments import segment_lines
    from linesam.geometry.transforms import transform_point_to_map

    rng = np.random.default_rng(seed)
    n = 12
    r = 25 * np.sqrt(rng.uniform(0.02, 1, n))
    a = rng.uniform(-np.pi, np.pi, n)
    mid = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    ang = rng.uniform(-np.pi, np.pi, n)
    half = rng.uniform(1, 8, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    seg = np.stack([mid - half, mid + half], 1)
    pose = np.array([rng.normal(), rng.normal(), rng.uniform(-3, 3)])
    covs = np.array([[[x, 0.3 * np.sqrt(x * y)], [0.3 * np.sqrt(x * y), y]]
                     for x, y in rng.uniform(1e-4, 1e-1, (n, 2))])
    lm = LocalMap(seg, np.arange(n), covs, segment_lines(transform_point_to_map(pose, seg)),
                  pose)
    lim = SensorLimits(np.pi / 2, 30.0, np.deg2rad(60), np.pi, np.deg2rad(45))
    odo = Odometry(np.array([0.3, 0.02, 0.03]), np.diag([1e-3, 2e-3, 1e-4]))
    Pc = np.array([[0.2, 0.05, 0.01], [0.05, 0.3, -0.02], [0.01, -0.02, 0.02]])
    Rm = np.array([[0.09, 0.002], [0.002, 0.003]])
    g, f = plan_gains(lm, Pc, odo, lim, 0.4, Rm, 3, map_weight=0.7)
    g_ref, f_ref = _reference_gains(lm, Pc, odo, lim, 0.4, Rm, 3, map_weight=0.7)
    assert g.max() > 0.1
    np.testing.assert_allclose(f, f_ref)
    np.testing.assert_allclose(g, g_ref, rtol=1e-6, atol=1e-9)


def test_plan_gains_follow_the_commanded_motion_when_given():
    """A wall ahead; the odometry drives on (keep looking ahead), the plan turns the vehicle
    left by 90 deg after the coming step (the wall is then on its right: look right)."""
    lim = _lim()
    lmap = _wall(5.0, 0.0)
    odo = Odometry(np.array([0.2, 0.0, 0.0]), np.diag([1e-3, 1e-3, 1e-4]))
    turn = Odometry(np.array([0.0, 0.0, np.pi / 2]), np.diag([1e-3, 1e-3, 1e-4]))
    still = Odometry(np.zeros(3), np.diag([1e-3, 1e-3, 1e-4]))
    g, _ = plan_gains(lmap, np.diag([0.1, 0.1, 0.01]), odo, lim, 0.0, R, 3)
    gp, _ = plan_gains(lmap, np.diag([0.1, 0.1, 0.01]), odo, lim, 0.0, R, 3,
                       plan=[odo, turn, still])
    targets = candidate_targets(lim)
    assert abs(angle_diff(targets[int(np.argmax(g))], 0.0)) < 0.3
    assert angle_diff(targets[int(np.argmax(gp))], 0.0) < -1.0  # to the right
