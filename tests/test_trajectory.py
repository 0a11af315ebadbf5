import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.cli import main
from linesam.metrics.trajectory import (
    ate,
    chi2_bounds,
    nees,
    nees_consistency,
    pose_error,
    rpe,
    tum_text,
)


def test_ate_rpe_known_values():
    true = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    est = true + np.array([0.0, 0.3, 0.0])
    pos, head = ate(est, true)
    assert np.isclose(pos, 0.3) and head == 0.0
    t, r = rpe(est, true, 1)
    assert np.isclose(t, 0.0, atol=1e-12) and np.isclose(r, 0.0)  # a constant offset
    est2 = true.copy()
    est2[2, 0] = 2.5
    t2, _ = rpe(est2, true, 1)
    assert np.isclose(t2, np.sqrt(0.25 / 2))


def test_pose_error_wraps_heading():
    e = pose_error([0, 0, np.pi - 0.01], [0, 0, -np.pi + 0.01])
    assert np.isclose(e[2], -0.02)


def test_nees_summaries_leave_out_the_exactly_known_start():
    lo, hi = chi2_bounds(3)
    assert nees_consistency([0.0, 3.0, 3.0]) == (3.0, 1.0)  # was (2.0, 2/3) with the start
    mean, inside = nees_consistency([0.0, 0.1, 3.0, 20.0])
    assert mean == pytest.approx(23.1 / 3) and inside == pytest.approx(1 / 3)
    assert 0.1 < lo and 3.0 < hi < 20.0
    assert nees_consistency([0.0, 0.0]) == (None, None)  # nothing estimated: nothing to test
    assert nees_consistency([0.0, np.inf, 3.0])[0] == np.inf  # a singular covariance counts
    assert nees_consistency([0.0, 1.0, 7.0], dof=2)[0] == 4.0


def test_nees_and_bounds():
    P = np.diag([0.04, 0.01, 0.0001])
    assert np.isclose(nees([0.2, 0.1, 0.01], P, [0, 0, 0]), 3.0)
    lo, hi = chi2_bounds(3)
    assert np.isclose(lo, 0.2158, atol=1e-3) and np.isclose(hi, 9.348, atol=1e-3)
    lo50, hi50 = chi2_bounds(3, 50)
    assert 2.3 < lo50 < 3 < hi50 < 3.8


@given(st.lists(st.tuples(st.floats(-100, 100), st.floats(-100, 100),
                          st.floats(-np.pi, np.pi)), min_size=1, max_size=20))
def test_tum_round_trip(poses):
    poses = np.array(poses)
    text = tum_text(np.arange(len(poses)) * 0.5, poses)
    rows = np.loadtxt(text.splitlines()[1:], ndmin=2)
    assert rows.shape == (len(poses), 8)
    np.testing.assert_allclose(rows[:, 1:3], poses[:, :2], atol=1e-5)
    np.testing.assert_allclose(rows[:, 3:6], 0.0)  # z, qx, qy
    psi = 2 * np.arctan2(rows[:, 6], rows[:, 7])
    np.testing.assert_allclose(np.angle(np.exp(1j * (psi - poses[:, 2]))), 0.0, atol=1e-7)
    np.testing.assert_allclose(np.hypot(rows[:, 6], rows[:, 7]), 1.0, atol=1e-8)


def test_slam_run_end_to_end(tmp_path, capsys):
    out = tmp_path / "s"
    code = main(["run", "--preset", "slam", "--steps", "20", "--conditions", "slam",
                 "--out", str(out), "--quiet"])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    b = res["conditions"]["slam"]["backends"]
    assert set(b) == {"dr", "ekf", "ukf", "submap", "batch", "isam2", "rbphd", "kf", "phd"}
    truth = np.loadtxt((out / "traj_slam_truth.tum").read_text().splitlines()[1:])
    for name in ("dr", "ekf", "ukf", "submap"):
        s = b[name]["summary"]
        # the reported scores are those of the trajectory written beside them
        tum = np.loadtxt((out / f"traj_slam_{name}.tum").read_text().splitlines()[1:])
        np.testing.assert_array_equal(tum[:, 0], truth[:, 0])
        rmse = np.sqrt(np.mean(np.sum((tum[:, 1:3] - truth[:, 1:3]) ** 2, axis=1)))
        assert s["ate_pos_m"] == pytest.approx(rmse, rel=1e-6, abs=1e-9)
        assert s["final_pos_err_m"] == pytest.approx(np.hypot(*(tum[-1, 1:3] - truth[-1, 1:3])),
                                                     abs=1e-6)
        nees_steps = [r["nees"] for r in b[name]["steps"]]
        assert len(nees_steps) == 20 and min(nees_steps[1:]) > 0  # step 0: the known start
        assert nees_steps[0] == 0.0  # the known start: no error to test, left out
        assert s["mean_nees"] == pytest.approx(np.mean(nees_steps[1:]))
        lo, hi = chi2_bounds(3)
        inside = [lo <= v <= hi for v in nees_steps[1:]]
        assert s["nees_in_bounds"] == pytest.approx(np.mean(inside))
        assert 0 < s["rpe_trans_m"] < 1.0  # 0.5 m steps: per-step drift is a fraction of it
    assert b["ekf"]["summary"]["ate_pos_m"] < b["dr"]["summary"]["ate_pos_m"]
    assert "ate_pos_m" not in b["kf"]["summary"]
    csv = (out / "map_slam_ekf.csv").read_text().splitlines()
    assert csv[0].startswith("id,rho_m,theta_rad") and len(csv) > 2
    # a pose back-end's map lines carry their observed extents (x0, y0, x1, y1 written)
    assert all(all(v != "" for v in row.split(",")[-4:]) for row in csv[1:])
    report = (out / "report.md").read_text()
    assert "ATE position (m)" in report and "fig_slam_trajectories.png" in report
    for f in ("fig_slam_trajectories.png", "fig_slam_nees.png", "fig_slam_ate.png"):
        assert (out / f).read_bytes()[:4] == b"\x89PNG"
    assert truth.shape == (20, 8)
    assert "Every back-end reports its lines' observed extents" in report
    assert "d_h alone" not in report
