"""Closed-loop sector scanning on the marina: the MSIS re-simulated beam by beam along the
recorded track, its sector chosen step by step by the caller (a focus-of-attention policy).

It reuses the stand-in sonar of :mod:`linesam.datasets.marina.sonar_sim` (its echo model
:func:`simulate_beams` and the sonar poses along the recorded trajectory :func:`beam_poses`),
the voting front-end and the step construction of :mod:`linesam.datasets.marina.scenario`
(dead-reckoned odometry, compass heading, DGPS + MTi reference pose), at the **real beam
times** of ``_IS_timestamps.log``: the beam budget is the recording's, one beam per time stamp,
``step_beams`` beams per step, whatever the head does.

Head model: the transducer steps by the setup's angle (1.8 deg) per beam, as the real head.
``step(None)`` continues the continuous 360 deg scan (the recorded set-up, the baseline);
``step(pan)`` scans the sector ``pan +- sector / 2`` (``pan`` relative to the vehicle x axis,
radians): the head turns towards the sector at one step per beam, then sweeps back and forth
inside it. Per step the head can therefore turn by at most ``step_beams`` x 1.8 deg (the pan
rate). The voting buffer keeps the latest 180 deg of head *travel*, so in a narrow sector it
holds several passes over the same walls.

Streams: ``SeedSequence(seed)`` -> the sonar's noise (speckle, noise floor, spurious returns).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.datasets.marina.logs import MarinaLogs
from linesam.datasets.marina.navigation import Heading, dead_reckoning, dgps_ground_truth
from linesam.datasets.marina.scenario import MarinaConfig, sonar_pose, wall_truth
from linesam.datasets.marina.sonar_sim import SonarSimConfig, beam_poses, simulate_beams
from linesam.frontend.msis import VotingExtractor, beam_returns
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.transforms import g
from linesam.steps import GroundTruth, LineMeasurements, Odometry, SensorView, Step


class SectorScanSimulator:
    """Step-wise MSIS simulation along the recorded track (see the module docstring).

    ``max_steps`` (0: the whole mission) limits the run; ``sector`` [rad] is the width of a
    sector scan.
    """

    def __init__(self, logs: MarinaLogs, walls: NDArray, cfg: MarinaConfig,
                 sim: SonarSimConfig, seed: int, sector: float = np.deg2rad(90.0),
                 max_steps: int = 0) -> None:
        if logs.is_timestamps is None:
            from linesam.errors import InputError

            raise InputError(f"{logs.folder}: no _IS_timestamps.log to take the beam times from")
        self.logs, self.walls, self.cfg, self.sim = logs, np.asarray(walls, float), cfg, sim
        self.sector = float(sector)
        m = cfg.mounting
        self.gt = dgps_ground_truth(logs)
        self.head = Heading(logs, m)
        t0 = max(logs.dvl["time"][0], logs.mti["time"][0], self.gt.time[0])
        t1 = min(logs.dvl["time"][-1], logs.mti["time"][-1], self.gt.time[-1])
        start = np.r_[self.gt.at(np.array([t0]))[0], self.head.at(np.array([t0]))[0]]
        self.dr = dead_reckoning(logs, m, start[:2], t0)
        t_all = logs.is_timestamps["time"]
        self.times = t_all[(t_all >= t0) & (t_all <= t1)]
        n = len(self.times) // cfg.step_beams
        if max_steps:
            n = min(n, max_steps)
        self.n_steps = n
        # the prior is the true pose at the first step's time (its last beam), as in the marina
        # scenario: the first step has no odometry, so a prior at t0 (one step earlier) left the
        # first estimate ~0.1 m off with a 1 mm prior sd, a NEES of ~9000 that made the mean
        # NEES of a 150-step run ~61 (measured on sonar seed 0; median 0.66)
        t_first = np.array([self.times[cfg.step_beams - 1] if n else t0])
        self.initial_pose = np.r_[self.gt.at(t_first)[0], self.head.at(t_first)[0]]
        self.rng = np.random.default_rng(np.random.SeedSequence(seed))
        self.extractor = VotingExtractor(cfg.voting)
        self.angle = float(sim.start_angle)  # transducer angle of the last beam [rad]
        self.direction = 1.0
        self.k = 0
        self._last_t: float | None = None
        self._swept: list[NDArray] = []
        self.truth: GroundTruth = wall_truth(self.walls)

    def __len__(self) -> int:
        return self.n_steps

    @property
    def done(self) -> bool:
        return self.k >= self.n_steps

    def _step_times(self, k: int) -> NDArray:
        b = self.cfg.step_beams
        return self.times[k * b:(k + 1) * b]

    @property
    def odometry(self) -> Odometry | None:
        """The dead-reckoned odometry of the next step (known before its beams)."""
        if self._last_t is None:
            return None
        u, Q = self.dr.odometry(self._last_t, float(self._step_times(self.k)[-1]),
                                self.cfg.mounting)
        return Odometry(u, Q)

    def _angles(self, n: int, pan: float | None) -> NDArray:
        """Transducer angles of the next ``n`` beams (head frame)."""
        step = self.logs.setup.step
        out = np.empty(n)
        a = self.angle
        if pan is None:
            out = wrap_angle(a + step * (np.arange(n) + 1))
            self.angle = float(out[-1])
            return out
        centre = float(wrap_angle(pan - np.deg2rad(self.cfg.mounting.sonar_yaw_deg)))
        half = self.sector / 2
        for i in range(n):
            off = float(angle_diff(a, centre))
            if abs(off) > half + 1e-9:  # outside the sector: turn towards it, then across it
                self.direction = -float(np.sign(off))
            elif abs(off + self.direction * step) > half + 1e-9:  # at an edge: turn back
                self.direction = -self.direction
            a = a + self.direction * step
            a = float(wrap_angle(a))
            out[i] = a
        self.angle = a
        return out

    def step(self, pan: float | None = None) -> Step:
        """Simulate the next ``step_beams`` beams (sector ``pan`` or the continuous scan),
        extract lines and return the step."""
        if self.done:
            raise IndexError(f"the run has {self.n_steps} steps")
        cfg, m, setup = self.cfg, self.cfg.mounting, self.logs.setup
        t = self._step_times(self.k)
        angles = self._angles(len(t), pan)
        bins = simulate_beams(beam_poses(self.logs, t, m), angles, self.walls, setup.n_bins,
                              setup.bin_size, self.sim, self.rng)
        b, r, w = beam_returns(bins, setup.bin_size, cfg.beams)
        poses = sonar_pose(self.dr.at(t), m)  # each beam with the dead-reckoned pose
        self.extractor.add_beams(poses, angles, t, b, r, w)
        self._swept.append(angles)
        n_buf = int(np.ceil(np.deg2rad(cfg.voting.buffer_angle_deg) / setup.step))
        swept = np.concatenate(self._swept)[-n_buf:]
        self._swept = [swept]
        ts = float(t[-1])
        vpose = self.dr.at(np.array([ts]))[0]
        lines = self.extractor.extract(vpose)
        sd = np.array([cfg.extra_line_std[0], np.deg2rad(cfg.extra_line_std[1])])
        R = lines.R + np.diag(sd**2)[None]
        true_pose = np.r_[self.gt.at(np.array([ts]))[0], self.head.at(np.array([ts]))[0]]
        tm = g(true_pose, lines.z)
        meas = LineMeasurements(lines.z, R, lines.segments, tm.line,
                                tm.J_line @ R @ np.swapaxes(tm.J_line, -1, -2),
                                -np.ones(len(lines.z), dtype=np.int64))
        centre = float(np.angle(np.mean(np.exp(1j * swept))))
        span = float(min(2 * np.pi, np.ptp(np.unwrap(swept)) + setup.step))
        view = SensorView(float(np.deg2rad(m.sonar_yaw_deg) + centre), span,
                          cfg.beams.max_range, float(np.deg2rad(cfg.voting.max_incidence_deg)))
        odo = self.odometry
        hstd = np.deg2rad(m.heading_std_deg)
        st = Step(self.k, ts, odo, meas, view, true_pose,
                  heading=(float(self.head.at(np.array([ts]))[0]), float(hstd)))
        self._last_t = ts
        self.k += 1
        return st

    def metadata(self) -> dict:
        return {"dataset": "marina", "clutter_density": 0.0, "sector_deg":
                float(np.rad2deg(self.sector)), "beams_per_step": self.cfg.step_beams}


__all__ = ["SectorScanSimulator"]
