"""Diagnostics (uses the truth): why does a policy end with fewer walls than the sweep?

For each seed and policy the closed loop of :mod:`diag_attention_ceiling` is run and every true
wall that the final map does not represent (``linesam.metrics.maps.score_map``: a map line
within d_h ``match_threshold`` whose extent overlaps the wall) is put in one class:

* ``never measured``: no ping of the run measured the wall;
* ``off, stale``: the nearest map line is more than the threshold away and the wall was last
  measured more than ``--stale`` steps before the end (the line drifted with the pose, or was
  left as first mapped, and no later ping corrected it);
* ``off, recent``: the same but measured within the last ``--stale`` steps;
* ``near, no overlap``: a line within the threshold whose extent misses the wall;
* ``no line``: measured, but no map line within 3x the threshold (never confirmed or removed).

Per class the script prints the count per policy, and for the ``off`` classes the median d_h
[m] of the nearest line, the median heading error [deg] of the estimate at the wall's last
measurement and the median step of that measurement. Seeds should be tuning seeds.

    PYTHONPATH=src:scripts python scripts/diag_attention_walls.py \\
        --config docs/attention-narrow.toml --seeds 100000-100039 --policies sweep,joint
"""

from __future__ import annotations

import argparse
import collections
import dataclasses

import numpy as np
from diag_attention_ceiling import run_one

from linesam.config import parse_seeds
from linesam.datasets.arena import observe
from linesam.evaluation.attention import AttentionExperiment
from linesam.geometry.angles import wrap_angle
from linesam.metrics.maps import associate, score_map

CLASSES = ("never measured", "off, stale", "off, recent", "near, no overlap", "no line")


def measurable_steps(exp: AttentionExperiment, run, truth, wall: int, n_pans: int = 24
                     ) -> tuple[list[int], list[int]]:
    """The steps at which a noise-free ping from the true pose would measure ``wall`` at some
    pan of ``n_pans`` over the pan limits, and the steps at which it would at the pan the
    policy chose (the simulator's detection rule, p_D 1, no clutter)."""
    sonar = dataclasses.replace(exp.arena.sonar, noise_std=(0.0, 0.0), p_detect=1.0,
                                clutter_rate=0.0, noise_frame="map")
    lim = exp.limits()
    pans = np.linspace(-lim.pan_limit, lim.pan_limit, n_pans)
    rng = np.random.default_rng(0)
    anywhere, chosen = [], []
    for i, (s, pan) in enumerate(zip(run.steps, run.pans, strict=True)):
        def sees(p: float, s=s) -> bool:
            m = observe(truth, np.asarray(s.true_pose, float), sonar, sonar.view(float(p)), rng)
            return wall in set(np.asarray(m.truth_id).tolist())
        if any(sees(p) for p in pans):
            anywhere.append(i)
        if sees(pan):
            chosen.append(i)
    return anywhere, chosen


def missing_walls(exp: AttentionExperiment, policy: str, seed: int, stale: int) -> list[dict]:
    """One row per true wall the final map misses: its class and the numbers above."""
    run, scen = run_one(exp, policy, seed)
    cfg = exp.experiment.evaluation
    final = run.estimates[-1]
    truth = scen.truth
    seen = {int(i) for s in run.steps for i in s.measurements.truth_id if i >= 0}
    score = score_map(final.map.lines, truth, seen, cfg, final.map.extents)
    _, _, D = associate(final.map.lines, truth, cfg.h, cfg.local_dh)
    last_step = len(run.steps) - 1
    rows = []
    for k, lm in enumerate(truth.landmarks):
        if lm.index in score.represented:
            continue
        meas = [i for i, s in enumerate(run.steps) if lm.index in set(s.measurements.truth_id)]
        dmin = float(D[:, k].min()) if D.shape[0] else np.inf
        row = {"seed": seed, "wall": lm.index, "n_meas": len(meas), "d_h": dmin}
        if not meas:
            row["class"] = CLASSES[0]
            anywhere, chosen = measurable_steps(exp, run, truth, lm.index)
            row |= {"measurable": len(anywhere), "at_chosen_pan": len(chosen),
                    "first_measurable": anywhere[0] if anywhere else -1}
        elif dmin <= cfg.match_threshold:
            row["class"] = CLASSES[3]
        elif dmin > 3 * cfg.match_threshold:
            row["class"] = CLASSES[4]
        else:
            last = meas[-1]
            e, s = run.estimates[last], run.steps[last]
            row |= {"last": last,
                    "heading_err_deg": abs(float(np.rad2deg(wrap_angle(e.pose[2]
                                                                       - s.true_pose[2]))))}
            row["class"] = CLASSES[1] if last_step - last > stale else CLASSES[2]
        rows.append(row)
    return rows


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="docs/attention-narrow.toml")
    ap.add_argument("--seeds", default="100000-100039")
    ap.add_argument("--policies", default="sweep,joint")
    ap.add_argument("--stale", type=int, default=10, help="steps since the last measurement "
                    "beyond which an off line counts as stale")
    a = ap.parse_args(argv)
    exp = AttentionExperiment.load(a.config)
    seeds = parse_seeds(a.seeds)
    pols = a.policies.split(",")
    rows = {p: [r for s in seeds for r in missing_walls(exp, p, s, a.stale)] for p in pols}
    print(f"config {a.config}, seeds {a.seeds} ({len(seeds)}); walls missing over all runs")
    print(f"{'class':18s} " + " ".join(f"{p:>10s}" for p in pols))
    for c in CLASSES:
        print(f"{c:18s} " + " ".join(f"{sum(r['class'] == c for r in rows[p]):10d}"
                                     for p in pols))
    for p in pols:
        off = [r for r in rows[p] if r["class"].startswith("off")]
        if off:
            print(f"{p}: off lines: median d_h {np.median([r['d_h'] for r in off]):.2f} m, "
                  f"heading error at last measurement "
                  f"{np.median([r['heading_err_deg'] for r in off]):.1f} deg, last measured at "
                  f"step {np.median([r['last'] for r in off]):.0f}, measured "
                  f"{np.median([r['n_meas'] for r in off]):.0f} times")
        never = [r for r in rows[p] if r["class"] == CLASSES[0]]
        if never:
            print(f"{p}: never measured (seed, wall, steps measurable at some pan, at the "
                  f"chosen pan, first measurable step): "
                  + ", ".join(f"({r['seed']}, {r['wall']}, {r['measurable']}, "
                              f"{r['at_chosen_pan']}, {r['first_measurable']})" for r in never))
        by_wall = collections.Counter(r["wall"] for r in rows[p])
        print(f"{p}: missing per wall {dict(sorted(by_wall.items()))}; seeds "
              f"{sorted({r['seed'] for r in rows[p]})}")


if __name__ == "__main__":
    main()
