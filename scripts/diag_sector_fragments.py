"""Angle errors of the voting front-end's lines by segment length, on the marina sector
re-simulation (continuous scan, a fixed 90 deg sector to the left, a sector sweeping 90 deg per
step), each line put in the map frame with the TRUE pose and compared with its closest synthetic
wall. The measurement behind ``VotingConfig.min_length`` (run it with ``min_length = 0`` in the
code's default to see the fragments).

    python scripts/diag_sector_fragments.py NAV_DIR STEPS SEEDS   # e.g. ... 150 100000,100001
"""

import sys
from pathlib import Path

import numpy as np

from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.scenario import MarinaConfig, wall_truth
from linesam.datasets.marina.sector_sim import SectorScanSimulator
from linesam.datasets.marina.sonar_sim import SonarSimConfig
from linesam.datasets.marina.walls import load_walls
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.metrics.maps import associate


def lines_of(mode: str, seed: int, steps: int, logs, walls, mc) -> list[tuple]:
    """(length [m], angle error [rad], modelled angle sd [rad], d_h to the wall [m]) per line."""
    truth = wall_truth(walls)
    sim = SectorScanSimulator(logs, walls, mc, SonarSimConfig(seed=seed), seed,
                              np.deg2rad(90.0), steps)
    rows, pan = [], 0.0
    for _ in range(steps):
        if mode == "continuous":
            st = sim.step(None)
        elif mode == "fixed":
            st = sim.step(np.deg2rad(90.0))
        else:
            pan = float(wrap_angle(pan + np.deg2rad(90.0)))
            st = sim.step(pan)
        m = st.measurements
        if len(m.z_vehicle) == 0:
            continue
        _, _, D = associate(m.z_map, truth, np.deg2rad(10.0), True)
        for i in range(len(m.z_vehicle)):
            j = int(np.argmin(D[i]))
            w = walls[j]
            dw = w[1] - w[0]
            th_w = np.arctan2(dw[0], -dw[1])
            e1 = angle_diff(m.z_map[i, 1], th_w)
            e2 = angle_diff(m.z_map[i, 1], th_w + np.pi)
            e = e1 if abs(e1) < abs(e2) else e2
            length = float(np.linalg.norm(m.segments_vehicle[i, 1] - m.segments_vehicle[i, 0]))
            rows.append((length, float(e), float(np.sqrt(m.R_vehicle[i, 1, 1])), float(D[i, j])))
    return rows


def main() -> None:
    nav, steps = Path(sys.argv[1]), int(sys.argv[2])
    seeds = [int(s) for s in sys.argv[3].split(",")]
    logs, walls, mc = load_logs(nav), load_walls(), MarinaConfig()
    for mode in ("continuous", "fixed", "sweep"):
        r = np.array([row for s in seeds for row in lines_of(mode, s, steps, logs, walls, mc)])
        print(mode, "lines", len(r))
        if len(r) == 0:
            continue
        for lo, hi in [(0, 3), (3, 6), (6, 10), (10, 1000)]:
            s = (r[:, 0] >= lo) & (r[:, 0] < hi) & (r[:, 3] < 3.0)
            if s.sum():
                print(f"  length {lo}-{hi} m: n {s.sum():4d}, RMS angle error "
                      f"{np.rad2deg(np.sqrt(np.mean(r[s, 1] ** 2))):5.2f} deg, modelled sd "
                      f"{np.rad2deg(np.sqrt(np.mean(r[s, 2] ** 2))):5.2f} deg, mean (err/sd)^2 "
                      f"{np.mean((r[s, 1] / r[s, 2]) ** 2):5.2f}, over 1 m d_h "
                      f"{np.mean(r[s, 3] > 1):.0%}")


if __name__ == "__main__":
    main()
