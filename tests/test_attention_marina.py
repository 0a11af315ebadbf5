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
