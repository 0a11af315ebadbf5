"""Sector scanning on the marina: the step-wise MSIS re-simulation and its closed loop."""


import numpy as np
import pytest

from conftest import marina_logs_folder
from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.scenario import MarinaConfig
from linesam.datasets.marina.sector_sim import SectorScanSimulator
from linesam.datasets.marina.sonar_sim import SonarSimConfig
from linesam.datasets.marina.walls import load_walls
from linesam.evaluation.attention import MarinaAttention, marina_seed

DATA = marina_logs_folder()  # the real logs when at hand, else the synthetic mission
# only the logs' format matters here; with the synthetic mission standing in, the guard below
# no longer skips (kept so that tests written against it still read the same)
needs_data = pytest.mark.skipif(not (DATA / "_040825_1735_DVL.log").exists(),
                                reason=f"the marina navigation logs are not at {DATA}")


@needs_data
def test_sector_scan_stays_in_its_sector_and_keeps_the_beam_budget():
    logs = load_logs(DATA)
    mc = MarinaConfig()
    sim = SectorScanSimulator(logs, load_walls(), mc, SonarSimConfig(), 0,
                              np.deg2rad(60.0), max_steps=12)
    pan = np.deg2rad(90.0)  # 90 deg left of the vehicle
    centre = pan - np.deg2rad(mc.mounting.sonar_yaw_deg)
    angles = []
    for _ in range(12):
        sim.step(pan)
        angles.append(sim._swept[-1][-mc.step_beams:])
    a = np.concatenate(angles[6:])  # after the head has turned into the sector
    off = np.angle(np.exp(1j * (a - centre)))
    assert np.all(np.abs(off) <= np.deg2rad(30.0) + 1e-6)
    assert np.ptp(off) > np.deg2rad(50.0)  # it sweeps the whole sector
    step = np.abs(np.angle(np.exp(1j * np.diff(np.concatenate(angles)))))
    np.testing.assert_allclose(step, logs.setup.step, atol=1e-9)  # 1.8 deg per beam
    assert sim.done and len(sim) == 12


@needs_data
def test_marina_closed_loop_reproducible_and_equal_budget():
    cfg = MarinaAttention(str(DATA), steps=8)
    a = marina_seed(cfg, ["continuous", "salience"], 3)
    b = marina_seed(cfg, ["continuous", "salience"], 3)
    assert a["salience"]["pans_deg"] == b["salience"]["pans_deg"]
    assert a["salience"]["ate_m"] == b["salience"]["ate_m"]
    assert a["continuous"]["beams"] == a["salience"]["beams"] == 8 * 25
    assert a["salience"]["modes"][0] == "scan"  # empty map: a full scan first


@needs_data
def test_sector_scan_prior_is_the_first_steps_true_pose():
    """The first step has no odometry, so the prior must be the pose at that step's time: a
    prior one step earlier (t0) gave a first-step NEES of ~9000 and a mean NEES of ~61."""
    logs = load_logs(DATA)
    sim = SectorScanSimulator(logs, load_walls(), MarinaConfig(), SonarSimConfig(), 0,
                              np.deg2rad(90.0), max_steps=3)
    first = sim.step(None)
    assert first.odometry is None
    np.testing.assert_allclose(sim.initial_pose, first.true_pose, atol=1e-12)
    assert sim.step(None).odometry is not None
    cfg = MarinaAttention(str(DATA), steps=20)
    assert marina_seed(cfg, ["continuous"], 0)["continuous"]["mean_nees"] < 6.0


@needs_data
def test_whole_mission_report_checks_budget_and_issue_28_goal(tmp_path):
    """The marina report on (short) runs labelled as the whole mission: the ghosts metric,
    the comparisons against sweep and the issue-28 goal block; unequal budgets are refused."""
    import dataclasses
    import json

    from linesam.report.attention import write_marina_attention

    cfg = MarinaAttention(str(DATA), steps=4)
    pols = ["continuous", "sweep", "salience"]
    res = [{"seed": s, "policies": marina_seed(cfg, pols, s)} for s in (1000, 1001)]
    whole = dataclasses.replace(cfg, steps=0)
    data = write_marina_attention(whole, pols, [1000, 1001], res, tmp_path)
    mg = data["mission_goal"]
    assert mg["best"] == "salience" and set(mg["policies"]) == {"salience"}
    g = mg["policies"]["salience"]
    assert g["ate_met"] == (g["ate_median"] <= g["ate_median_baseline"])
    assert "final_spurious" in data["comparisons"]["salience"]
    assert "final_spurious" in data["vs_sweep"]["salience"]
    md = (tmp_path / "report.md").read_text()
    assert "## Issue 28: the whole mission" in md and "ghost lines" in md
    assert "4 (the whole mission)" in md
    json.loads((tmp_path / "attention.json").read_text())
    res[1]["policies"]["sweep"]["beams"] += 25
    with pytest.raises(ValueError, match="beam budgets differ"):
        write_marina_attention(whole, pols, [1000, 1001], res, tmp_path / "bad")


@needs_data
def test_whole_mission_is_1744_steps_at_equal_beams():
    """`--steps all` (0): every beam time of the recording, 25 per step, for any policy."""
    from conftest import REAL_LOGS_REASON, real_marina_folder

    real = real_marina_folder()
    if real is None:  # the synthetic mission is shorter
        pytest.skip(REAL_LOGS_REASON)
    sim = SectorScanSimulator(load_logs(real), load_walls(), MarinaConfig(), SonarSimConfig(),
                              0, np.deg2rad(90.0), max_steps=0)
    assert len(sim) == 1744
    assert len(sim.times) // sim.cfg.step_beams == 1744


def test_steps_all_on_the_cli():
    from linesam.cli.attention import steps_arg
    from linesam.errors import LinesamError

    assert steps_arg("all") == 0 and steps_arg("ALL") == 0 and steps_arg("12") == 12
    assert steps_arg(None) is None
    for bad in ("0", "-3", "many"):
        with pytest.raises(LinesamError, match="--steps"):
            steps_arg(bad)


@needs_data
def test_marina_runs_keep_a_decimated_series():
    cfg = MarinaAttention(str(DATA), steps=23)
    r = marina_seed(cfg, ["continuous"], 1000)["continuous"]["series"]
    assert r["step"] == [0, 10, 20, 22]
    assert all(len(v) == 4 for v in r.values())
    assert all(np.isfinite(r["nees"])) and r["pos_err_m"][0] < 0.05


def test_marina_joint_reads_its_own_explore_weight_and_the_arena_keeps_its_default():
    from linesam.attention import AttentionConfig
    from linesam.evaluation.attention import MARINA_EXPLORE_WEIGHT

    att = MarinaAttention("nav").attention
    assert att.for_policy("joint").explore_weight == MARINA_EXPLORE_WEIGHT == 40.0
    assert AttentionConfig().for_policy("joint").explore_weight == 3.0  # the arena's
    # the other policies' settings are the marina's as before (grid 2 m, no rescans)
    sal = att.for_policy("salience")
    assert sal.grid_spacing == 2.0 and sal.min_coverage == 0.0
    assert sal.overlap_length == AttentionConfig().for_policy("salience").overlap_length
