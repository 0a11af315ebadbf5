"""Are the detections a tentative line holds back the confirmed wall's own? (issue 25: with
``held_back_factors`` the smoothers' NEES grows, 3.29 -> 9.52 on slam_clutter, tuning seeds.)

    PYTHONPATH=src python scripts/diag_held_purity.py --config docs/slam-clutter.toml \\
        --backend isam2 --seeds 100000-100017 --conditions slam,slam_clutter,slam_heavy

Per confirmation of a tentative line (:meth:`~linesam.association.clutter.TentativeLines.
process`, wrapped here; the run is the smoother's own, with ``held_back_factors = true``): the
true landmark of the confirming measurement (``LineMeasurements.truth_id``, diagnosis only)
against those of the detections released with it. Printed per condition: confirmations,
held detections, the share from another landmark or clutter, confirmations with any such,
and confirmations whose confirming measurement is itself clutter. Then, per condition, the
NEES and ATE of the run (mean over seeds). Use tuning seeds (100000 and up).

Finding (isam2, tuning seeds 100000-100017, ``docs/slam-clutter.toml``; mean NEES / mean
online ATE [m] for slam, slam_clutter, slam_heavy):

    held detections                                  slam          slam_clutter  slam_heavy
    not added (--held-off; the default)              3.76 / 0.296  3.29 / 0.311  4.68 / 0.571
    all added                                        4.44 / 0.295  9.52 / 0.397  6.37 / 0.540
    all but another landmark's (--drop-held foreign) 4.44 / 0.295 10.31 / 0.409  3.87 / 0.463
    all but the arc's tangents (--drop-held arc)     4.20 / 0.285  4.60 / 0.312  6.44 / 0.562
    neither (--drop-held both)                       4.20 / 0.285  4.71 / 0.316  3.81 / 0.485
    gated, held_gate_probability 0.99                4.12 / 0.278  6.77 / 0.349  5.08 / 0.517
    gated, 0.9                                       4.14 / 0.280  6.25 / 0.341  4.43 / 0.498

Held detections from another landmark or clutter are 0 %, 3.2 % and 10.9 % of those released.
On slam_clutter the NEES comes from two seeds (100010: 61.9, ATE 1.59 m; 100017: 51.5, 1.28
m; 6.5 and 3.2 without the held factors) and the arc's tangents carry it: tangents of the
curved wall grouped into one tentative line are held, and a held factor has no curvature
model error (``_add_held`` books zeros) where a paired measurement may have one. Which of the
two (the grouping or the missing model error) is not separated. On slam_heavy the foreign
detections carry it. The gate
(:meth:`~linesam.backends.smoothers.online._LineSmoother._gate_held`) removes part of both.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from linesam.association import clutter
from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.metrics import trajectory as T

ARC = 5  # the arena's arc: its tangents are different lines of one landmark


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="docs/slam-clutter.toml")
    ap.add_argument("--backend", default="isam2")
    ap.add_argument("--seeds", default="100000-100017")
    ap.add_argument("--conditions", default="slam,slam_clutter,slam_heavy")
    ap.add_argument("--drop-held", choices=("none", "foreign", "arc", "both"), default="none",
                    help="remove from what a confirmation releases (so no factor is added) the "
                         "held detections of another landmark or clutter, the arc's tangents, "
                         "or both (by the truth: a diagnosis, not an estimator)")
    ap.add_argument("--held-off", action="store_true",
                    help="the same run with held_back_factors = false (the reference)")
    ap.add_argument("--per-seed", action="store_true",
                    help="also a line per seed: foreign held detections, NEES, ATE")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    confirmations: list[tuple[int, list[int]]] = []
    orig = clutter.TentativeLines.process

    scene: dict = {}

    def process(self, *args, **kw):
        out = orig(self, *args, **kw)
        if a.drop_held != "none":
            steps, truth = scene["steps"], scene["truth"]
            for i, dets in list(self.released.items()):
                w = int(truth[i])

                def keep(d, w=w):
                    x = int(steps[d.stamp].measurements.truth_id[d.row])
                    if a.drop_held in ("foreign", "both") and x != w:
                        return False
                    return not (a.drop_held in ("arc", "both") and x == ARC)

                self.released[i] = [d for d in dets if keep(d)]
        confirmations.extend((int(i), [(d.stamp, d.row) for d in dets])
                             for i, dets in self.released.items())
        return out

    clutter.TentativeLines.process = process
    print("| condition | confirmations | held detections | held from another landmark |"
          " held clutter | confirmations with a foreign held detection | confirmed by"
          " clutter | mean NEES | ATE (m) |")
    print("|---|---|---|---|---|---|---|---|---|")
    try:
        for cond in a.conditions.split(","):
            c = Counter()
            nees, ate = [], []
            for seed in parse_seeds(a.seeds):
                before, arc_before = c["foreign"] + c["clutter"], c["arc"]
                sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
                bcfg = dict(cfg.backends.get(a.backend, {}))
                bcfg["held_back_factors"] = not a.held_off
                est = create(a.backend, bcfg, context_of(sc))
                ests = []
                scene["steps"] = sc.steps
                for st in sc.steps:
                    scene["truth"] = st.measurements.truth_id
                    confirmations.clear()
                    est.step(st)
                    ests.append(est.estimate())
                    truth = st.measurements.truth_id
                    for i, held in confirmations:
                        w = int(truth[i])
                        ws = [int(sc.steps[s].measurements.truth_id[r]) for s, r in held]
                        c["conf"] += 1
                        c["held"] += len(ws)
                        c["foreign"] += sum(x != w and x >= 0 for x in ws)
                        c["clutter"] += sum(x < 0 for x in ws)
                        c["any"] += any(x != w for x in ws)
                        c["by_clutter"] += w < 0
                        c["arc"] += sum(x == ARC for x in ws) if w == ARC else 0
                true = np.array([s.true_pose for s in sc.steps])
                est_traj = np.array([e.pose for e in ests])
                nees.append(T.nees_consistency(
                    [T.nees(e.pose, e.pose_cov, t) for e, t in zip(ests, true, strict=True)])[0])
                ate.append(T.ate(est_traj, true)[0])
                if a.per_seed:
                    print(f"  {cond} {seed}: foreign or clutter held "
                          f"{c['foreign'] + c['clutter'] - before}, arc tangents held "
                          f"{c['arc'] - arc_before}, NEES {nees[-1]:.2f}, "
                          f"ATE {ate[-1]:.3f} m")
            h = max(c["held"], 1)
            print(f"| {cond} | {c['conf']} | {c['held']} | {c['foreign'] / h:.1%} | "
                  f"{c['clutter'] / h:.1%} | {c['any']} | {c['by_clutter']} | "
                  f"{np.mean(nees):.2f} | {np.mean(ate):.3f} |")
    finally:
        clutter.TentativeLines.process = orig


if __name__ == "__main__":
    main()
