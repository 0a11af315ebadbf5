"""Time per step of the SLAM filters as the map grows (run: python benchmarks/bench_slam.py).

A synthetic corridor: short walls (4 m segments at random offsets and orientations) on both
sides of a straight 0.5 m/step track; a wall is measured (vehicle frame, noise 0.1 m / 1 deg)
while the vehicle is within 8 m of it. The map grows by about one line per step, so the EKF's
quadratic cost per step shows, and the sub-map filter's local maps keep it bounded (except the
steps that join a local map into the global one, reported separately). A step is timed as a
user runs it: ``step()`` and then ``estimate()`` (for the sub-map filter the estimate joins the
open local map into a copy of the global one). Times are CPU times (``time.process_time``), so
that a loaded machine inflates them less than wall-clock times.
"""

from __future__ import annotations

import argparse
import itertools
import time

import numpy as np

from linesam.backends import Context, create
from linesam.geometry.lines import normalise
from linesam.geometry.segments import point_segment_distance, segment_lines
from linesam.geometry.transforms import compose, h
from linesam.steps import LineMeasurements, Odometry, SensorView, Step


def corridor(steps: int, seed: int = 0) -> list[Step]:
    rng = np.random.default_rng(seed)
    length = 0.5 * steps + 10
    n = int(length / 1.0)
    cx = rng.uniform(0, length, n)
    side = rng.choice([-1.0, 1.0], n)
    cy = side * rng.uniform(3.0, 8.0, n)
    ang = rng.uniform(-0.5, 0.5, n)
    d = 2.0 * np.stack([np.cos(ang), np.sin(ang)], 1)
    segs = np.stack([np.stack([cx, cy], 1) - d, np.stack([cx, cy], 1) + d], 1)
    lines = segment_lines(segs)
    R = np.diag([0.1**2, np.deg2rad(1) ** 2])
    Q = np.diag([0.02**2, 0.02**2, np.deg2rad(0.5) ** 2])
    view = SensorView(0.0, 2 * np.pi, 8.0, np.pi / 2)
    pose = np.zeros(3)
    out = []
    for k in range(steps):
        odo = None
        if k:
            pose = compose(pose, np.array([0.5, 0.0, 0.0]))
            odo = Odometry(np.array([0.5, 0.0, 0.0]) + rng.normal(0, np.sqrt(np.diag(Q))), Q)
        vis = point_segment_distance(pose[:2], segs) < 8.0
        z = normalise(h(pose, lines[vis]).line + rng.normal(0, np.sqrt(np.diag(R)),
                                                             (vis.sum(), 2)))
        m = LineMeasurements(z, np.broadcast_to(R, (len(z), 2, 2)).copy(),
                             np.full((len(z), 2, 2), np.nan))
        out.append(Step(k, float(k), odo, m, view, pose.copy()))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=800)
    a = ap.parse_args()
    steps = corridor(a.steps)
    edges = [0, 25, 50, 100, 200, 300, 400, 600, 10**9]
    print(f"# SLAM time per step vs map size (corridor, {a.steps} steps)\n")
    print("| back-end | lines at end | " + " | ".join(
        f"{lo}-{hi if hi < 10**9 else 'inf'} lines" for lo, hi in itertools.pairwise(edges)) +
          " | join steps: n, max ms | total s |")
    print("|---" * (len(edges) + 3) + "|")
    base, share = {}, {}
    for name in ("ekf", "ukf", "submap"):
        est = create(name, {"max_lines": 40, "max_distance": 20.0} if name == "submap" else {},
                     Context())
        times, sizes, joins = [], [], []
        t_estimate = 0.0
        for s in steps:
            j0 = getattr(est, "n_joins", 0)
            t0 = time.process_time()  # CPU time of what a user runs per step: step(), estimate()
            est.step(s)
            t1 = time.process_time()
            est.estimate()
            dt = time.process_time() - t0
            t_estimate += dt - (t1 - t0)
            if getattr(est, "n_joins", 0) > j0:
                joins.append(dt)
            else:
                times.append(dt)
                sizes.append(len(est.glob.x) // 2 if name == "submap" else
                             (len(est.filter.x) - 3) // 2)
        times, sizes = np.array(times), np.array(sizes)
        cells = []
        for lo, hi in itertools.pairwise(edges):
            sel = (sizes >= lo) & (sizes < hi)
            cells.append(f"{1e3 * np.median(times[sel]):.2f} ms" if sel.any() else "-")
        base[name] = times
        share[name] = t_estimate / (times.sum() + sum(joins))
        n_final = len(est.estimate().map)
        jtxt = f"{len(joins)}, {1e3 * max(joins):.1f}" if joins else "0, -"
        print(f"| {name} | {n_final} | " + " | ".join(cells) +
              f" | {jtxt} | {times.sum() + sum(joins):.2f} |")
    print("\nMedian CPU ms per (non-join) step in each band of global map size.")
    print("Share of estimate() in the whole run's time: "
          + ", ".join(f"{b} {100 * v:.0f} %" for b, v in share.items()))
    r = np.median(base["ekf"][-100:]) / np.median(base["submap"][-100:])
    print(f"Ratio EKF / sub-map step time over the last 100 non-join steps: {r:.1f}x")


if __name__ == "__main__":
    main()
