"""Diagnostics (read-only): how a long ``isam2`` arena run (the arena of
``benchmarks/bench_smoothers.py``) loses its heading. Runs until the heading stays beyond 5 sd
for 20 steps (the failure, as in ``diag_arc_heading.py``) or ``--steps``, then prints

* the ``--before`` steps before the failure and 10 after it: heading error and sd [deg], the
  step's odometry heading error in its own sd (from the simulation's truth), the NIS, and each
  kept measurement as ``wall -> line`` with the line's home wall (the wall most of its
  measurements came from, truth ids; 5 is the arc) and, for a line born at that step, ``new``;
* the map at the failure by home wall: each line's ``(rho, theta)``, theta sd, measurement
  count, the step it was born and the heading sd after that step's update, and how many of
  its birth step's other measurements were associated with existing lines (0: nothing
  anchored the pose it was born from).

Also prints the median and the share beyond 9 of the heading's ``(err/sd)^2`` up to the failure
and any circle landmark found (on by default; ``circle_landmarks=false``: lines only). No
ground truth reaches the estimator. ``name=value`` are ``isam2`` settings (JSON values).

    .venv/bin/python scripts/diag_isam2_failure.py --steps 16000 --seed 0
"""

from __future__ import annotations

import argparse
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_smoothers import _arena
from linesam.backends import Context, create
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import between
from trace_isam2 import _value


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=16000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--facets", action="store_true")
    ap.add_argument("--before", type=int, default=40)
    ap.add_argument("settings", nargs="*", help="isam2 settings as name=value")
    a = ap.parse_args()
    settings = {k: _value(v) for k, v in (s.split("=", 1) for s in a.settings)}
    sc = _arena(a.steps, seed=a.seed, arc_lines="facets" if a.facets else "visible")
    est = create("isam2", settings, Context(initial_pose=sc.steps[0].true_pose))
    home: dict[int, Counter] = {}
    rows, birth = [], {}  # birth: line -> (step, heading sd [deg], anchored measurements)
    fail, run = None, 0
    for k, st in enumerate(sc.steps):
        n_scans, n_lines, n_obs = len(est.rec.scans), est.n_lines, len(est.circle_obs)
        est.step(st)
        e = est.estimate()
        err, sd = wrap_angle(e.pose[2] - st.true_pose[2]), np.sqrt(e.pose_cov[2, 2])
        odo = np.nan
        if st.odometry is not None:
            t = between(sc.steps[k - 1].true_pose, st.true_pose)
            odo = wrap_angle(st.odometry.delta[2] - t[2]) / np.sqrt(st.odometry.cov[2, 2])
        pairs = []
        if len(est.rec.scans) > n_scans:
            _, ids, zk, _ = est.rec.scans[-1]
            z, tid = st.measurements.z_vehicle, st.measurements.truth_id
            for zi, j in zip(zk, ids, strict=True):
                wall = int(tid[np.flatnonzero(np.all(z == zi, axis=1))[0]])
                home.setdefault(j, Counter())[wall] += 1
                pairs.append((wall, j, j >= n_lines))
            for j in range(n_lines, est.n_lines):
                birth[j] = (k, float(np.degrees(sd)), sum(not b for *_, b in pairs))
        on_circle = sum(len(o[2]) for o in est.circle_obs[n_obs:])
        rows.append((k, np.degrees(err), np.degrees(sd), odo, e.nis, e.nis_dof, pairs,
                     on_circle))
        run = run + 1 if (err / sd) ** 2 > 25 else 0
        if fail is None and run == 20:
            fail = k - 19
        if fail is not None and k >= fail + 10:
            break
    print(f"isam2, seed {a.seed}{', facets' if a.facets else ''}, {settings or 'defaults'}: "
          f"heading beyond 5 sd for 20 steps from step {fail if fail is not None else 'never'} "
          f"({len(rows)} steps run)")
    end = fail if fail is not None else len(rows)
    for k, err, sd, odo, nis, dof, pairs, on_circle in rows[max(0, end - a.before):end + 10]:
        seen = "; ".join(f"{w}->L{j}{' new' if b else ''} (home {home[j].most_common(1)[0][0]})"
                         for w, j, b in pairs)
        nis_s = "-" if nis is None else f"{nis:.1f}/{dof}"
        print(f"  {k}: heading err {err:6.1f} sd {sd:4.1f} deg, odometry {odo:5.2f} sd, "
              f"NIS {nis_s}; {seen}{f'; {on_circle} on circles' if on_circle else ''}")
    r2 = np.array([(err / sd) ** 2 for _, err, sd, *_ in rows[:end]])
    print(f"heading (err/sd)^2 up to there: median {np.median(r2):.2f}, beyond 9 "
          f"{100 * np.mean(r2 > 9):.2f} % (ideal 0.45, 0.27 %)")
    for c in range(len(getattr(est, "circles", ()))):
        print(f"circle {c}: found at step {est.circle_found[c]}, (cx, cy, r) "
              f"{np.round(est.circles[c], 3).tolist()} m, took over lines "
              f"{est.circle_members[c]}")
    print("map at that step, by home wall (theta and its sd in deg):")
    by_wall: dict[int, list[int]] = {}
    for j in np.flatnonzero(est.alive):
        if j in home:
            by_wall.setdefault(home[j].most_common(1)[0][0], []).append(int(j))
    for wall in sorted(by_wall):
        print(f"  wall {wall}: {len(by_wall[wall])} lines")
        for j in by_wall[wall]:
            rho, th = est.lines[j]
            b = birth.get(j, (0, np.nan, 0))
            print(f"    L{j}: rho {rho:6.2f} m, theta {np.degrees(th):7.1f} "
                  f"sd {np.degrees(np.sqrt(est.line_covs[j][1, 1])):4.1f}, "
                  f"{sum(home[j].values())} measurements (other walls "
                  f"{sum(home[j].values()) - home[j][wall]}); born at step {b[0]}, heading sd "
                  f"{b[1]:.1f}, {b[2]} anchored"
                  f"{'; taken over by a circle' if est.retired[j] else ''}")


if __name__ == "__main__":
    main()
