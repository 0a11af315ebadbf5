"""Diagnostics (read-only): where a long arena run's heading overconfidence comes from. One run
of a SLAM back-end on the arena of ``benchmarks/bench_smoothers.py`` (with or without the arc);
per step the normalised squared heading error (error / sd)^2 (ideal mean 1, 0.27 % beyond 9),
the scan's NIS per degree of freedom, how many of its lines came from the arc (truth id 5) and
the map size. Prints them by stretch of the run and by the share of arc lines in the last
``--window`` scans, and the first step from which the heading stays beyond 5 sd.

    .venv/bin/python scripts/diag_arc_heading.py --steps 10000 --backend ekf
    .venv/bin/python scripts/diag_arc_heading.py --steps 10000 --backend ekf --no-arc
    .venv/bin/python scripts/diag_arc_heading.py --steps 10000 --backend ekf --seed 1 --facets

``--facets`` measures the arc as fixed facets (``sonar.arc_lines = "facets"``: a polygonal wall,
every arc line one of a few fixed lines) instead of tangents that move along the curve with
what is seen: the same path and noise, without the curved wall's model error.
"""

from __future__ import annotations

import argparse
import itertools
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_smoothers import _arena
from linesam.backends import Context, create
from linesam.geometry.angles import wrap_angle

ARC_ID = 5


def trace(steps: int, backend: str, arc: bool, seed: int = 0, facets: bool = False
          ) -> np.ndarray:
    """(steps, 7): heading error [rad], its sd [rad], NIS, NIS dof, arc lines, lines, map size."""
    sc = _arena(steps, seed=seed, include_arc=arc, arc_lines="facets" if facets else "visible")
    est = create(backend, {}, Context(initial_pose=sc.steps[0].true_pose))
    rows = []
    for st in sc.steps:
        est.step(st)
        e = est.estimate()
        m = st.measurements
        n_all = 0 if m is None else len(m.z_vehicle)
        n_arc = int(np.sum(m.truth_id == ARC_ID)) if n_all and m.truth_id is not None else 0
        rows.append((wrap_angle(e.pose[2] - st.true_pose[2]), np.sqrt(e.pose_cov[2, 2]),
                     np.nan if e.nis is None else e.nis, e.nis_dof, n_arc, n_all,
                     len(e.map.lines)))
    return np.array(rows, float)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--backend", default="ekf")
    ap.add_argument("--no-arc", action="store_true")
    ap.add_argument("--window", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--facets", action="store_true")
    a = ap.parse_args()
    t = trace(a.steps, a.backend, not a.no_arc, a.seed, a.facets)
    err, sd, nis, dof, n_arc, n_all, lines = t.T
    z2 = (err / sd) ** 2
    k = np.arange(len(t))
    beyond = np.nonzero([(z2[i:i + 20] > 25).all() for i in range(len(t) - 20)])[0]
    end = int(beyond[0]) if beyond.size else len(t)
    kind = "no arc" if a.no_arc else "arc as facets" if a.facets else "arc"
    print(f"{a.backend}, {kind}, seed {a.seed}, {a.steps} steps: map {int(lines[-1])} lines; "
          f"heading beyond 5 sd for 20 steps from step {end if beyond.size else 'never'}; "
          f"median (err/sd)^2 {np.median(z2[40:]):.2f}, beyond 9 {np.mean(z2[40:] > 9):.3f}")
    bounds = [40, 1000, 3000, 6000, end, len(t)]
    for lo, hi in itertools.pairwise(bounds):
        s = (k >= lo) & (k < hi)
        if s.any():
            print(f"  steps {lo}-{hi}: mean (err/sd)^2 {z2[s].mean():.2f}, beyond 9 "
                  f"{np.mean(z2[s] > 9):.3f}, map {int(lines[s][-1])} lines")
    w = a.window
    c_arc, c_all = np.concatenate([[0], np.cumsum(n_arc)]), np.concatenate([[0], np.cumsum(n_all)])
    tot = c_all[w:] - c_all[:-w]
    share = np.full(len(t), np.nan)
    share[w - 1:] = np.where(tot > 0, (c_arc[w:] - c_arc[:-w]) / np.maximum(tot, 1), np.nan)
    before = (k >= 40) & (k < end)
    print(f"  before step {end}, by the share of arc lines in the last {w} scans:")
    for lo, hi in [(0.0, 0.3), (0.3, 0.6), (0.6, 1.01)]:
        s = before & (share >= lo) & (share < hi)
        if s.any():
            print(f"    {lo:.1f}-{min(hi, 1):.1f}: {s.sum()} steps, mean (err/sd)^2 "
                  f"{z2[s].mean():.2f}, beyond 9 {np.mean(z2[s] > 9):.3f}, NIS/dof "
                  f"{np.nansum(nis[s]) / max(dof[s].sum(), 1):.2f}")


if __name__ == "__main__":
    main()
