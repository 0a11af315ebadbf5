"""Where the whole-mission marina sector runs lose against the continuous scan (issue 28):
error growth, walls seen, where ghost lines come from, NEES over time. Tuning sonar seeds only
(>= 100000: anything chosen from this output is chosen on them).

Per policy and seed, from one whole-mission closed loop
(:func:`linesam.evaluation.attention.marina_closed_loop`, EKF):

* error growth: position error [m] (unaligned) per step; its growth per step over the steps
  with and without line measurements (a sector pointing away from every wall measures none);
* walls: landmarks represented at the end, at any step, and measured at all (a measurement
  put in the map frame with the TRUE pose represents a wall: d_h <= 1 m, extents overlap);
* ghost provenance: each line measurement at the true pose is a *front-end ghost* if it
  represents no wall; split by whether its segment reaches within ``--edge-deg`` of the sector's
  edges (pan +- sector / 2) or not; each final-map ghost line is attributed to a front-end
  ghost when one (at the true pose) lies within d_h 1 m of it, else to the map (a wall's line
  displaced by the pose error, or a measurement of a wall merged off it);
* NEES: the pose NEES per step, its mean over quarters of the mission.

    python scripts/diag_sector_mission.py --nav NAV --seeds 100000 --policies continuous,sweep,plan
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

from linesam.config import parse_seeds
from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.walls import load_walls
from linesam.evaluation.attention import MARINA_BASELINE, MarinaAttention, marina_closed_loop
from linesam.evaluation.seed_roles import TUNING, in_spans
from linesam.geometry.angles import angle_diff
from linesam.geometry.segments import segment_lines
from linesam.geometry.transforms import h, transform_point_to_map
from linesam.metrics import trajectory as T
from linesam.metrics.maps import EvaluationConfig, associate, overlaps, score_map

EVAL = EvaluationConfig(local_dh=True)


def represents(lines: np.ndarray, extents: np.ndarray, truth) -> np.ndarray:
    """(N,) whether each map-frame line with its extent represents some wall."""
    if len(lines) == 0:
        return np.zeros(0, bool)
    _, _, D = associate(lines, truth, EVAL.h, EVAL.local_dh)
    rep = (D <= EVAL.match_threshold) & overlaps(lines, extents, truth,
                                                  EVAL.overlap_tolerance, EVAL.h)
    return rep.any(axis=1)


def diagnose(cfg: MarinaAttention, policy: str, seed: int, logs, walls, edge_deg: float
             ) -> dict:
    c0 = time.process_time()
    run, scen = marina_closed_loop(cfg, policy, seed, logs, walls)
    cpu = time.process_time() - c0
    truth = scen.truth
    half = np.deg2rad(cfg.sector_deg) / 2
    edge = np.deg2rad(edge_deg)
    err, nees, n_meas = [], [], []
    fe = {"interior": [0, 0], "edge": [0, 0]}  # [measurements, front-end ghosts]
    d2: dict[str, list[float]] = {"interior": [], "edge": []}  # measurement NEES (2 dof)
    wall_lines = np.array([segment_lines(lm.segment[None])[0] for lm in truth.landmarks])
    ghost_meas: list[np.ndarray] = []
    measured: set[int] = set()
    ever: set[int] = set()
    for k, (st, e) in enumerate(zip(run.steps, run.estimates, strict=True)):
        d = T.pose_error(e.pose, st.true_pose)
        err.append(float(np.hypot(d[0], d[1])))
        nees.append(float(T.nees(e.pose, e.pose_cov, st.true_pose)))
        m = st.measurements
        n_meas.append(len(m.z_vehicle))
        if k % 10 == 0 or k == len(run.steps) - 1:  # every 10th step: walls represented
            ever |= set(score_map(e.map.lines, truth, set(), EVAL, e.map.extents).represented)
        if len(m.z_vehicle) == 0:
            continue
        seg_map = transform_point_to_map(st.true_pose, m.segments_vehicle)
        ok = represents(m.z_map, seg_map, truth)
        _, _, D = associate(m.z_map, truth, EVAL.h, EVAL.local_dh)
        numbers = np.array([lm.index for lm in truth.landmarks])
        measured |= {int(numbers[j]) for j in np.argmin(D, axis=1)[ok]}
        b = np.arctan2(m.segments_vehicle[..., 1], m.segments_vehicle[..., 0])  # (M, 2)
        if policy == MARINA_BASELINE:
            at_edge = np.zeros(len(b), bool)
        else:
            pan = run.pans[k]
            off = np.abs(angle_diff(b, pan))  # bearing of each end point from the centre
            at_edge = np.any(np.abs(off - half) <= edge, axis=1)
        j_near = np.argmin(D, axis=1)
        wl = h(st.true_pose, wall_lines[j_near]).line  # the wall in the vehicle frame
        err_z = np.stack([m.z_vehicle[:, 0] - wl[:, 0],
                          angle_diff(m.z_vehicle[:, 1], wl[:, 1])], axis=1)
        nz = np.einsum("mi,mij,mj->m", err_z, np.linalg.inv(m.R_vehicle), err_z)
        for flag, key in ((False, "interior"), (True, "edge")):
            sel = at_edge == flag
            fe[key][0] += int(sel.sum())
            fe[key][1] += int((sel & ~ok).sum())
            d2[key] += [float(x) for x in nz[sel & ok]]
        if np.any(~ok):  # the ghost measurement's line and midpoint (map frame, true pose)
            ghost_meas.append(np.c_[m.z_map[~ok], seg_map[~ok].mean(axis=1)])
    final = run.estimates[-1]
    sc = score_map(final.map.lines, truth, set(), EVAL, final.map.extents)
    ghosts = final.map.lines[np.array([s == "ghost" for s in sc.status], bool)] \
        if sc.status else np.zeros((0, 2))
    from_fe = 0
    if len(ghosts) and ghost_meas:
        gm = np.concatenate(ghost_meas)
        # the same line locally: normals within 10 deg (either orientation) and the
        # measurement's midpoint within 1 m of the ghost line
        dth = np.abs(angle_diff(2 * ghosts[:, None, 1], 2 * gm[None, :, 1])) / 2
        mid = gm[:, 2:]
        dist = np.abs(mid[None, :, 0] * np.cos(ghosts[:, None, 1])
                      + mid[None, :, 1] * np.sin(ghosts[:, None, 1]) - ghosts[:, None, 0])
        from_fe = int(np.any((dth <= np.deg2rad(10.0)) & (dist <= 1.0), axis=1).sum())
    err_a, n_a = np.array(err), np.array(n_meas)
    growth = np.diff(err_a)
    none = n_a[1:] == 0
    q = np.array_split(np.array(nees), 4)
    return {
        "policy": policy, "seed": seed, "cpu_s": round(cpu, 1), "steps": len(run.steps),
        "ate_m": T.ate(np.array([e.pose for e in run.estimates]),
                       np.array([s.true_pose for s in run.steps]))[0],
        "final_err_m": err[-1], "max_err_m": float(err_a.max()),
        "steps_without_lines": float(none.mean()),
        "err_growth_mm_per_step": {"without_lines": 1e3 * float(growth[none].mean())
                                   if none.any() else None,
                                   "with_lines": 1e3 * float(growth[~none].mean())
                                   if (~none).any() else None},
        "walls_final": len(sc.represented), "walls_ever": len(ever),
        "walls_measured": len(measured), "map_lines": len(final.map),
        "ghosts_final": len(ghosts), "ghosts_near_frontend_ghost": from_fe,
        "measurements": fe,
        "measurement_nees": {k: {"n": len(v), "mean": float(np.mean(v)) if v else None,
                                 "median": float(np.median(v)) if v else None,
                                 "share_over_chi2_99": float(np.mean(np.array(v) > 9.21))
                                 if v else None} for k, v in d2.items()},
        "nees_quarters": [float(np.mean(x)) for x in q],
        "mean_nees": float(np.mean(nees)), "scan_steps": int(sum(m == "scan" for m in run.modes)),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nav", required=True)
    ap.add_argument("--seeds", default="100000")
    ap.add_argument("--policies", default="continuous,sweep,plan")
    ap.add_argument("--steps", type=int, default=0, help="0: the whole mission")
    ap.add_argument("--edge-deg", type=float, default=5.0)
    ap.add_argument("--min-coverage", type=float, help="the policies' full-scan rule "
                    "(default: the marina's, no coverage-triggered rescans)")
    ap.add_argument("--out", help="JSON of every row")
    a = ap.parse_args(argv)
    seeds = parse_seeds(a.seeds)
    bad = [s for s in seeds if not in_spans(s, TUNING)]
    if bad:
        print(f"diag_sector_mission.py: error: seed {bad[0]} is not a tuning seed (>= 100000)",
              file=sys.stderr)
        return 2
    cfg = MarinaAttention(a.nav, steps=a.steps)
    if a.min_coverage is not None:
        cfg = dataclasses.replace(cfg, attention=dataclasses.replace(
            cfg.attention, min_coverage=a.min_coverage))
    logs, walls = load_logs(Path(a.nav)), load_walls()
    print(f"load average {os.getloadavg()[0]:.1f}", flush=True)
    rows = []
    for s in seeds:
        for p in a.policies.split(","):
            r = diagnose(cfg, p, s, logs, walls, a.edge_deg)
            rows.append(r)
            print(json.dumps(r), flush=True)
    if a.out:
        tmp = Path(a.out).with_suffix(".tmp")
        tmp.write_text(json.dumps(rows, indent=1))
        os.replace(tmp, a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
