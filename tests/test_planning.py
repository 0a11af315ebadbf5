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
