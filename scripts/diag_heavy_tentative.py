"""Why walls seen on ``slam_heavy`` are never confirmed (issue 25, after
``scripts/diag_heavy_walls.py``): for every wall that no confirmed line took, each tentative
line that held its detections, step by step: looks, hits, track score and scans unseen, and at
each look without a hit whether the wall *was* measured at that step (its detection then went
elsewhere: another tentative line, or not a candidate) or not (a miss). Also why it was dropped
(score ``drop`` below its peak, or ``max_unseen``). Tuning seeds only (>= 100000).

    python scripts/diag_heavy_tentative.py --config docs/slam-clutter.toml --backend ekf \\
        --seeds 100000-100029
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

import numpy as np

from linesam.association import clutter
from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of, seen_landmarks


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--backend", default="ekf")
    ap.add_argument("--seeds", default="100000-100029")
    ap.add_argument("--condition", default="slam_heavy")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    orig_keep, orig_process = clutter.TentativeLines._keep, clutter.TentativeLines.process
    tally = Counter()
    for seed in parse_seeds(a.seeds):
        sc = make_arena(cfg.arena_for(a.condition), np.random.SeedSequence(seed))
        state = {"step": 0}
        trace: dict[int, list] = defaultdict(list)  # id(history) -> [(step, hits, looks, ...)]
        lines: dict[int, list] = {}
        confirmed_of: list[list] = []
        drop_rule: dict = {}

        def _keep(tent, keep, state=state, trace=trace, lines=lines):
            for h, hi, lo, s, p, u in zip(tent.history, tent.hits, tent.looks, tent.score,
                                          tent.peak, tent.unseen, strict=True):
                trace[id(h)].append((state["step"], int(hi), int(lo), float(s), float(p),
                                     int(u)))
                lines[id(h)] = h
            return orig_keep(tent, keep)

        def process(tent, *args, state=state, confirmed_of=confirmed_of, drop_rule=drop_rule,
                    **kwargs):
            kwargs["stamp"] = state["step"] if kwargs.get("stamp", -1) < 0 else kwargs["stamp"]
            state.setdefault("step_of", {})[kwargs["stamp"]] = state["step"]
            drop_rule["rule"] = args[6] if len(args) > 6 else kwargs.get("rule")
            out = orig_process(tent, *args, **kwargs)
            for _i, past in tent.released.items():
                confirmed_of.append(past)
            return out

        clutter.TentativeLines._keep, clutter.TentativeLines.process = _keep, process
        try:
            est = create(a.backend, cfg.backends.get(a.backend, {}), context_of(sc))
            for st in sc.steps:
                state["step"] = st.index
                est.step(st)
        finally:
            clutter.TentativeLines._keep, clutter.TentativeLines.process = orig_keep, \
                orig_process
        step_of = state["step_of"]
        truth = {st.index: st.measurements.truth_id for st in sc.steps}
        seen = seen_landmarks(sc.steps)[-1]
        rule = drop_rule["rule"]
        conf_walls = set()
        for past in confirmed_of:
            c = Counter(int(truth[step_of[d.stamp]][d.row]) for d in past)
            conf_walls |= {w for w, n in c.items() if n * 2 >= max(1, len(past))}
        for w in sorted(seen):
            dets = sorted((s, int(r)) for s, ids in truth.items() for r in np.flatnonzero(ids == w))
            mine = [k for k, h in lines.items()
                    if any(int(truth[step_of[d.stamp]][d.row]) == w for d in h)]
            if w in conf_walls or len(dets) < 2 or not mine:
                continue
            print(f"seed {seed} wall {w}: detections at steps {[s for s, _ in dets]}, "
                  f"{len(mine)} tentative lines")
            tally["walls"] += 1
            det_steps = {s for s, _ in dets}
            for k in mine:
                h, tr = lines[k], trace[k]
                own = [step_of[d.stamp] for d in h]
                prev = None
                misses_true = misses_elsewhere = 0
                for step, hi, lo, _s, _p, _u in tr:
                    if prev is not None and lo > prev[2] and hi == prev[1]:
                        if step in det_steps:
                            misses_elsewhere += 1
                        else:
                            misses_true += 1
                    prev = (step, hi, lo)
                last = tr[-1]
                why = ("unseen" if last[5] > rule.max_unseen else
                       "score drop" if last[3] < last[4] - getattr(rule, "drop", np.inf)
                       else "live at end")
                tally["tentative lines"] += 1
                tally["dropped by " + why] += 1
                tally["in-view looks without a hit, wall not measured"] += misses_true
                tally["in-view looks without a hit, wall measured elsewhere"] += misses_elsewhere
                tally["of the wall's detections at steps this line did not take"] += len(
                    det_steps - set(own))
                steps_ = [(s, hi, lo, round(sc_, 1), round(p, 1), u)
                          for s, hi, lo, sc_, p, u in tr]
                print(f"   line: own detections at {own}, truth "
                      f"{[int(truth[step_of[d.stamp]][d.row]) for d in h]}; (step, hits, looks,"
                      f" score, peak, unseen) {steps_}; "
                      f"misses: wall not measured {misses_true}, measured elsewhere "
                      f"{misses_elsewhere}; end: {why}")
    print("== totals:", dict(tally))


if __name__ == "__main__":
    main()
