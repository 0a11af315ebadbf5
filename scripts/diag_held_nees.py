"""Why the held-back factors (``[backends.isam2|batch] held_back_factors``) make the smoothers'
NEES worse (issue 25): the smoother with the factors off, on, and on with only the held
detections of the line's own wall (``pure``: an oracle that drops each held detection whose
``truth_id`` differs from the confirming measurement's: if the NEES comes back, impure held
detections are the cause; ``pure_noarc``: also those of the arc, whose tangents at different
poses are different lines), per condition: mean online NEES, online and final ATE, the final
trajectory's NEES (batch: its exact marginals), walls and ghosts, and the share of held
detections that were not of the confirming measurement's wall.

    python scripts/diag_held_nees.py --config docs/slam-clutter.toml --backend isam2 \\
        --seeds 100000-100009 --conditions slam_clutter,slam_heavy --variants off,on,pure,pure_noarc
"""

from __future__ import annotations

import argparse

import numpy as np

from linesam.backends import create
from linesam.backends.smoothers import online
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of, score_backend
from linesam.evaluation.runner import run_backend

KEYS = ("mean_nees", "ate_pos_m", "ate_final_trajectory_m", "mean_nees_final_trajectory",
        "final_found", "final_spurious")


class Purity:
    """Wraps the smoother's ``_associate``: counts the held detections that are not of the
    confirming measurement's wall and, with ``oracle``, drops them."""

    def __init__(self, steps, oracle: bool, arcs: frozenset[int] = frozenset()) -> None:
        self.steps, self.oracle, self.arcs = steps, oracle, arcs
        self.held = self.impure = 0
        self._orig = online._LineSmoother._associate
        me = self

        def _associate(sm, pred, P_pred, z, R, R_joint, vals):
            out = me._orig(sm, pred, P_pred, z, R, R_joint, vals)
            ids = out[0]
            rows = np.flatnonzero(out[1])
            conf = {j: int(me.steps[sm.n_poses].measurements.truth_id[r])
                    for r, j in zip(rows, ids, strict=True)}
            keep = []
            for h in sm._held:
                k, row, j = h[0], h[1], h[2]
                same = int(me.steps[k].measurements.truth_id[row]) == conf.get(j)
                me.held += 1
                me.impure += not same
                arc = int(me.steps[k].measurements.truth_id[row]) in me.arcs
                if (same and not arc) or not me.oracle:
                    keep.append(h)
            sm._held = keep
            return out

        online._LineSmoother._associate = _associate

    def restore(self) -> None:
        online._LineSmoother._associate = self._orig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--backend", default="isam2")
    ap.add_argument("--seeds", default="100000-100009")
    ap.add_argument("--conditions", default="slam_clutter,slam_heavy")
    ap.add_argument("--variants", default="off,on,pure")
    ap.add_argument("--per-seed", action="store_true")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    for cond in a.conditions.split(","):
        for var in a.variants.split(","):
            bcfg = dict(cfg.backends.get(a.backend, {}))
            bcfg["held_back_factors"] = var != "off"
            rows, held, impure = [], 0, 0
            for seed in parse_seeds(a.seeds):
                sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
                arcs = frozenset(lm.index for lm in sc.truth.landmarks if lm.is_arc)
                pur = Purity(sc.steps, var in ("pure", "pure_noarc"),
                             arcs if var == "pure_noarc" else frozenset())
                try:
                    est = create(a.backend, bcfg, context_of(sc))
                    trace = run_backend(est, sc.steps)
                finally:
                    pur.restore()
                held, impure = held + pur.held, impure + pur.impure
                s = score_backend(a.backend, sc, trace, cfg).summary
                rows.append([np.nan if s.get(k) is None else float(s[k]) for k in KEYS])
                if a.per_seed:
                    print(f"  {cond} {var} seed {seed}: " + ", ".join(
                        f"{k} {v:.3f}" for k, v in zip(KEYS, rows[-1], strict=True)), flush=True)
            m = np.nanmean(np.array(rows), axis=0)
            med = np.nanmedian(np.array(rows), axis=0)
            print(f"{cond:13s} {a.backend} held {var:4s}: " + ", ".join(
                f"{k} {v:.3f}" for k, v in zip(KEYS, m, strict=True))
                + f"; median online NEES {med[0]:.2f}; held detections {held / len(rows):.1f}"
                f"/run, not of the confirming wall {impure / max(held, 1):.3f}", flush=True)


if __name__ == "__main__":
    main()
