"""Diagnostics (read-only, uses the truth): why does rbphd's marina map find fewer walls than
the kf mapper given the same poses?

Runs the marina front-end on one simulated sonar seed (default 100000, a tuning seed:
linesam.evaluation.seed_roles), then rbphd (with the marina's settings and any ``--set``
overrides) keeping the estimator, the particles' ancestral trajectories and every online map,
and scores, against the SYNTHETIC walls with the marina's scoring settings:

* ``rbphd as scored``: the reported map (the best particle's components above
  ``extract_threshold``);
* ``kf / phd with the mean poses``: the kf mapper and the phd mapper (occlusion on and off)
  fed the reported (weighted-mean) online poses; ``... best trajectory``: fed the final best
  particle's own ancestral trajectory, the one its map is conditioned on;
* ``best particle, any weight``: all of the best particle's components (is a wall there but
  below the extraction threshold?); ``weighted mixture``: every particle's components weighted
  by the particle weight, merged (``phd``'s merge rule) and extracted at ``extract_threshold``
  (is the wall lost to the best-particle choice?).

Per wall the kf with the best trajectory finds and rbphd does not, it prints where the wall is
lost: the largest weight of a best-particle component representing it, the weighted mixture's
weight there, the steps at which the online map reported it (first, last) and the phd
mappers' verdicts with the same poses (occlusion on / off).

    PYTHONPATH=src .venv/bin/python scripts/diag_rbphd_marina_walls.py \
        --nav /work/shared/datasets/stpere-marina --seed 100000 --out /tmp/diag_rbphd_walls \
        [--set occlusion=true]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

import linesam.backends.rbphd as rb
from linesam.backends import create
from linesam.backends.gmphd_map import prune_merge_cap
from linesam.evaluation.experiment import ExperimentConfig, context_of, score_backend
from linesam.evaluation.marina import MarinaRunConfig, evaluate_marina, trajectory_scores
from linesam.evaluation.runner import run_backend
from linesam.geometry.lines import normalise
from linesam.metrics.maps import associate, overlaps, score_map

sys.path.insert(0, str(Path(__file__).resolve().parent))
from diag_marina_ghosts import moved_steps  # scripts/: the same placement of the measurements


def _rep(lines, extents, truth, ecfg) -> np.ndarray:
    """(N, L) whether each line represents each wall (the map score's rule)."""
    lines = np.asarray(lines, float).reshape(-1, 2)
    if not len(lines):
        return np.zeros((0, len(truth.landmarks)), bool)
    _, _, D = associate(lines, truth, ecfg.h, ecfg.local_dh)
    return (D <= ecfg.match_threshold) & overlaps(lines, extents, truth, ecfg.overlap_tolerance,
                                                  ecfg.h)


def _parse_set(items: list[str]) -> dict:
    out = {}
    for it in items:
        k, v = it.split("=", 1)
        out[k] = json.loads(v)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--nav", required=True, help="folder of the marina navigation logs")
    ap.add_argument("--seed", type=int, default=100000, help="sonar seed (default 100000)")
    ap.add_argument("--out", required=True, help="scratch folder (simulated sonar log)")
    ap.add_argument("--set", action="append", default=[],
                    help="rbphd override KEY=JSON (repeatable), e.g. occlusion=true")
    args = ap.parse_args()
    cfg = MarinaRunConfig.load(None)
    cfg = dataclasses.replace(cfg, sonar_sim=dataclasses.replace(cfg.sonar_sim, seed=args.seed))
    ev = evaluate_marina(None, Path(args.nav), True, ["kf"], Path(args.out), cfg, quiet=True)
    scen = ev.run.scenario
    truth, ecfg = scen.truth, cfg.evaluation
    seen = {lm.index for lm in truth.landmarks}
    numbers = [lm.index for lm in truth.landmarks]
    true = np.array([s.true_pose for s in scen.steps], float)
    ctx = context_of(scen)
    rcfg = {**cfg.backends.get("rbphd", {}), **_parse_set(args.set)}
    est = create("rbphd", rcfg, ctx)
    n, K = est.config.particles, len(scen.steps)
    traj = np.zeros((n, K, 3))
    drawn: list = []
    orig = rb.systematic_resample

    def recording(w, u):
        idx = orig(w, u)
        drawn.append(idx)
        return idx

    rb.systematic_resample = recording
    online: dict[int, list[int]] = {}  # wall number -> steps at which the online map had it
    count = [0]

    def observer(step, e, dt):
        k = count[0]
        count[0] += 1
        while drawn:  # this step resampled: the ancestors' trajectories follow
            traj[:, :k] = traj[drawn.pop(0), :k]
        traj[:, k] = est.poses
        rep = _rep(e.map.lines, e.map.extents, truth, ecfg).any(axis=0)
        for j in np.flatnonzero(rep):
            online.setdefault(numbers[j], []).append(k)

    t0 = time.process_time()
    trace = run_backend(est, scen.steps, observer)
    cpu = time.process_time() - t0
    rb.systematic_resample = orig
    mean_poses = np.array([e.pose for e in trace.estimates], float)
    w = est.weights()
    best = int(np.argmax(est.logw)) if np.ptp(est.logw) > 0 else est._best
    best_traj = traj[best]
    mission = scen.steps[-1].time - scen.steps[0].time
    print(f"sonar seed {args.seed}, rbphd {rcfg}: {K} steps, rbphd CPU {cpu:.1f} s "
          f"(real-time factor {mission / cpu:.0f}), resamples {est.resamples}")
    ate = {k: trajectory_scores(p[:, :2], true[:, :2])["ate_aligned_m"]
           for k, p in (("mean", mean_poses), ("best", best_traj))}
    exp = ExperimentConfig(evaluation=ecfg, backends=cfg.backends)
    nees = score_backend("rbphd", scen, trace, exp).summary["mean_nees"]
    print(f"  aligned ATE: mean poses {ate['mean']:.2f} m, best particle's trajectory "
          f"{ate['best']:.2f} m; mean NEES {nees:.1f}")
    maps: dict[str, tuple] = {}
    final = trace.estimates[-1].map
    maps["rbphd as scored"] = (final.lines, final.extents, final.weights)
    sel = est.mix.take(est.group == best)
    maps["best particle, any weight"] = (normalise(sel.m), sel.extent, sel.w)
    wm = est.mix.take(slice(None))
    wm.w = wm.w * w[est.group]
    merged = prune_merge_cap(wm, 1e-5, est.config.merge_threshold, 100_000)
    maps["weighted mixture, all"] = (normalise(merged.m), merged.extent, merged.w)
    ext = merged.take(merged.w > est.config.extract_threshold)
    maps["weighted mixture, extracted"] = (normalise(ext.m), ext.extent, ext.w)
    phd_cfg = cfg.backends.get("phd", {})
    for label, poses in (("mean poses", mean_poses), ("best trajectory", best_traj)):
        moved = moved_steps(scen.steps, poses)
        kf = create("kf", cfg.backends.get("kf", {}), ctx)
        kmap = run_backend(kf, moved).estimates[-1].map
        maps[f"kf with the {label}"] = (kmap.lines, kmap.extents, kmap.weights)
        for occ in (True, False):
            pm = run_backend(create("phd", {**phd_cfg, "occlusion": occ}, ctx),
                             moved).estimates[-1].map
            maps[f"phd (occlusion {'on' if occ else 'off'}) with the {label}"] = (
                pm.lines, pm.extents, pm.weights)
    print("map: lines / walls / duplicates / ghosts")
    found: dict[str, set] = {}
    wmax: dict[str, np.ndarray] = {}
    for name, (lines, extents, weights) in maps.items():
        s = score_map(lines, truth, seen, ecfg, extents)
        found[name] = set(s.represented)
        rep = _rep(lines, extents, truth, ecfg)
        wmax[name] = np.where(rep, np.asarray(weights)[:, None], 0.0).max(axis=0) \
            if len(rep) else np.zeros(len(numbers))
        print(f"  {name:42s} {s.n_lines:3d} / {s.found:2d} / {s.duplicates:2d} / {s.spurious:2d}")
    ref = found["kf with the best trajectory"]
    missing = sorted(ref - found["rbphd as scored"])
    print(f"walls the kf finds with the best trajectory and rbphd does not: {len(missing)}")
    cats: dict[str, int] = {}
    print("  wall | best-particle max w | mixture max w | online first-last | "
          "phd occl on / off (best traj)")
    for num in missing:
        j = numbers.index(num)
        wb, wx = wmax["best particle, any weight"][j], wmax["weighted mixture, all"][j]
        st = online.get(num, [])
        on = num in found["phd (occlusion on) with the best trajectory"]
        off = num in found["phd (occlusion off) with the best trajectory"]
        if wb > est.config.extract_threshold:
            cat = "in the best particle above extraction (lost to duplicates)"
        elif wb > 0:
            cat = "in the best particle below extraction"
        elif wx > 0:
            cat = "not in the best particle, in other particles"
        else:
            cat = "in no particle at the end"
        cat += ", in the online map before" if st else ", never in the online map"
        cats[cat] = cats.get(cat, 0) + 1
        print(f"  {num:4d} | {wb:.3f} | {wx:.3f} | "
              f"{(str(st[0]) + '-' + str(st[-1])) if st else 'never':>10s} | "
              f"{'found' if on else '-'} / {'found' if off else '-'}")
    print("where they are lost:")
    for k, v in sorted(cats.items(), key=lambda kv: -kv[1]):
        print(f"  {v:3d}  {k}")
    on_only = sorted(found["phd (occlusion on) with the best trajectory"]
                     - found["phd (occlusion off) with the best trajectory"])
    print(f"phd with the best trajectory: walls found only with occlusion on: {on_only}")


if __name__ == "__main__":
    main()
