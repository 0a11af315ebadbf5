"""Diagnostics (read-only, uses the truth): are the marina's ghost lines spurious lines or walls
drawn where a drifted pose put them?

Runs ``linesam marina --simulate-sonar`` in-process on one sonar seed (default 100000, a tuning
seed: linesam.evaluation.seed_roles) and re-scores each pose back-end's final map three ways
against the SYNTHETIC walls, with the marina's scoring settings:

* ``as scored``: the map as the report scores it (its own map frame, which starts at the first
  DGPS fix);
* ``aligned``: every line moved by the SE(2) alignment of the back-end's whole online
  trajectory onto DGPS (the one behind the aligned ATE): a global frame error removed;
* ``kf with these poses``: the kf mapper (DGPS poses in the report, no ghosts there) run on
  the same measurements placed with the back-end's online poses instead: the ghosts that pose
  error alone makes, without the back-end's own association;
* ``pose-corrected``: each line moved by the back-end's own pose error at the step it was
  first in the map (``T_true(k) T_est(k)^-1``: the line as the vehicle saw it then, put where
  the vehicle really was) and, separately, at the last step it changed.

A ghost that becomes a wall once its pose error is removed is a wall drawn in the wrong place
(a localisation error, counted again in the map scores), not clutter or a wrong association.

    PYTHONPATH=src .venv/bin/python scripts/diag_marina_ghosts.py \
        --nav /work/shared/datasets/stpere-marina --backends dr,ekf,ukf,isam2,submap \
        --out /tmp/diag_marina_ghosts

Measured at 17c934d on sonar seed 100000 (ghosts of lines; the kf with DGPS poses: 0 of 56):

| back-end | aligned ATE | as scored | kf with its poses | aligned | corrected (first) |
|---|---|---|---|---|---|
| dr | 3.06 m | (no map) | 68 of 90 | | |
| ekf | 1.71 m | 24 of 57 | 30 of 58 | 27 | 20 |
| ukf | 1.61 m | 14 of 53 | 19 of 57 | 11 | 22 |
| isam2 | 1.99 m | 23 of 55 | 33 of 56 | 32 | 21 |
| submap | 2.21 m | 35 of 98 | 36 of 60 | 47 | 26 |

The kf mapper makes as many ghosts as each pose back-end (more, in fact) once it is given that
back-end's poses: the marina ghosts are what the pose error makes (walls drawn more than the
1 m match threshold from where they are, by poses 1.6-2.2 m off), not clutter accepted by the
back-ends' association. The "clutter" associator (association.method, tentative lines) left
them where they were on the same seed (ekf 23 of 52, isam2 15 of 52). Neither one global
alignment nor each line's pose error at one step removes them: a SLAM line is the fusion of
views from many poses with different errors.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from linesam.backends import create
from linesam.evaluation.experiment import context_of
from linesam.evaluation.marina import MarinaRunConfig, evaluate_marina, trajectory_scores
from linesam.evaluation.runner import run_backend
from linesam.geometry import transforms as T
from linesam.metrics.maps import score_map
from linesam.metrics.trajectory import se2_align


def _moved(lines: np.ndarray, extents: np.ndarray, est: np.ndarray, true: np.ndarray
           ) -> tuple[np.ndarray, np.ndarray]:
    """Lines (K, 2) and extents (K, 2, 2) seen from poses ``est`` (K, 3), put in the map frame
    from poses ``true`` (K, 3) instead."""
    if not len(lines):
        return lines, extents
    v = T.h(est, lines).line
    out = T.g(true, v).line
    ext = np.stack([T.transform_point_to_map(true[i], T.transform_point_to_vehicle(
        est[i], extents[i])) for i in range(len(lines))])
    return out, ext


def moved_steps(steps: list, poses: np.ndarray) -> list:
    """The steps with their measurements placed in the map frame from ``poses`` (K, 3)
    instead of the true ones (and ``poses`` as their true pose)."""
    out = []
    for st, p in zip(steps, poses, strict=True):
        m = st.measurements
        tm = T.g(p, m.z_vehicle)
        R = tm.J_line @ m.R_vehicle @ np.swapaxes(tm.J_line, -1, -2)
        out.append(dataclasses.replace(st, true_pose=p, measurements=dataclasses.replace(
            m, z_map=tm.line, R_map=R)))
    return out


def _kf_map_with(steps: list, poses: np.ndarray, kf_config: dict, context):
    """The kf mapper's final map from ``steps`` with each step's measurements placed in the
    map frame from ``poses`` (K, 3) instead of the true ones."""
    trace = run_backend(create("kf", kf_config, context), moved_steps(steps, poses))
    return trace.estimates[-1].map


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nav", required=True, help="folder of the marina navigation logs")
    ap.add_argument("--seed", type=int, default=100000, help="sonar seed (default 100000)")
    ap.add_argument("--backends", default="ekf,ukf,isam2,submap")
    ap.add_argument("--out", required=True, help="scratch folder (simulated sonar log)")
    args = ap.parse_args()
    cfg = MarinaRunConfig.load(None)
    cfg = dataclasses.replace(cfg, sonar_sim=dataclasses.replace(cfg.sonar_sim, seed=args.seed))
    backends = args.backends.split(",")
    ev = evaluate_marina(None, Path(args.nav), True, backends, Path(args.out), cfg, quiet=True)
    scen = ev.run.scenario
    truth, ecfg = scen.truth, cfg.evaluation
    seen = {lm.index for lm in truth.landmarks}
    true = np.array([s.true_pose for s in scen.steps], float)
    rows = {}
    for b in backends:
        br = ev.run.backends[b]
        final = br.estimates[-1].map
        est = np.array([e.pose for e in br.estimates], float)
        first, last = {}, {}
        prev: dict[int, np.ndarray] = {}
        for k, e in enumerate(br.estimates):
            for i, line in zip(e.map.ids.tolist(), e.map.lines, strict=True):
                first.setdefault(i, k)
                if i not in prev or not np.allclose(prev[i], line):
                    last[i] = k
                prev[i] = line
        ids = final.ids.tolist()
        out = {"as scored": score_map(final.lines, truth, seen, ecfg, final.extents)}
        _, rot, t = se2_align(est[:, :2], true[:, :2])
        c, s = np.cos(rot), np.sin(rot)
        shift = np.array([t[0], t[1], rot])
        kmap = _kf_map_with(scen.steps, est, cfg.backends.get("kf", {}), context_of(scen))
        out["kf with these poses"] = score_map(kmap.lines, truth, seen, ecfg, kmap.extents)
        R = np.array([[c, -s], [s, c]])
        lines_a = T.g(shift, final.lines).line
        ext_a = final.extents @ R.T + np.asarray(t)
        out["aligned"] = score_map(lines_a, truth, seen, ecfg, ext_a)
        for name, when in (("pose-corrected (first in map)", first),
                           ("pose-corrected (last change)", last)):
            ks = np.array([when[i] for i in ids], int)
            lines_c, ext_c = _moved(final.lines, final.extents, est[ks], true[ks])
            out[name] = score_map(lines_c, truth, seen, ecfg, ext_c)
        rows[b] = {k: {"lines": v.n_lines, "walls": v.found, "duplicates": v.duplicates,
                       "ghosts": v.spurious} for k, v in out.items()}
        rows[b]["aligned ATE m"] = trajectory_scores(est[:, :2], true[:, :2])["ate_aligned_m"]
    print(f"sonar seed {args.seed}: lines / walls / duplicates / ghosts")
    for b, r in rows.items():
        print(b)
        for k, v in r.items():
            print(f"  {k:32s} {v}")
    Path(args.out, "diag_marina_ghosts.json").write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
