"""Where the clutter-aware association's ghosts and missed walls come from (issue 25): per
condition, every line the tentative stage confirmed, by what its detections were in truth
(``LineMeasurements.truth_id``: one wall, clutter only, or clutter mixed with a wall), and how
the confirmed lines end in the final map (a landmark, a duplicate or a ghost); then the walls
seen but not found, and how their detections went (into lines confirmed, into tentative lines
dropped, or paired with other lines).

    python scripts/diag_clutter_confirm.py --config docs/slam-clutter.toml --backend ekf \\
        --seeds 100000-100009 --conditions slam_clutter,slam_heavy

Only the association is observed (``TentativeLines.process`` is wrapped to read what it
confirmed); the estimates are those of ``linesam run`` with the same configuration.
"""

from __future__ import annotations

import argparse
from collections import Counter

import numpy as np

from linesam.association import clutter
from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of, seen_landmarks
from linesam.metrics.maps import GHOST, score_map


class Recorder:
    """Wraps :meth:`TentativeLines.process`: per confirmed line the (step, row) of each of
    its detections, and per dropped line the same."""

    def __init__(self) -> None:
        self.step = 0
        self.confirmed: list[list[tuple[int, int]]] = []
        self.dropped: list[list[tuple[int, int]]] = []
        self._orig = clutter.TentativeLines.process
        rec = self

        def process(tent, *args, **kwargs):
            kwargs["stamp"] = rec.step
            out = rec._orig(tent, *args, **kwargs)
            for i, past in tent.released.items():
                rec.confirmed.append([(d.stamp, d.row) for d in past] + [(rec.step, int(i))])
            rec.dropped += [[(d.stamp, d.row) for d in h] for h in tent.discarded]
            return out

        clutter.TentativeLines.process = process

    def restore(self) -> None:
        clutter.TentativeLines.process = self._orig


def kind(ids: list[int]) -> str:
    """What a line's detections were (``truth_id``: 1-based landmark numbers, -1 clutter)."""
    walls = {i for i in ids if i > 0}
    if not walls:
        return "clutter only"
    if len(walls) > 1:
        return "two walls"
    return "one wall" if min(ids) > 0 else "wall + clutter"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--backend", default="ekf")
    ap.add_argument("--seeds", default="100000-100009")
    ap.add_argument("--conditions", default="slam_clutter,slam_heavy")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    for cond in a.conditions.split(","):
        comp, fate, walls_missed = Counter(), Counter(), Counter()
        n_found, n_ghost, n_runs, n_conf, n_det, ghost_dh = 0, 0, 0, [], [], []
        for seed in parse_seeds(a.seeds):
            sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
            rec = Recorder()
            try:
                est = create(a.backend, cfg.backends.get(a.backend, {}), context_of(sc))
                for st in sc.steps:
                    rec.step = st.index
                    est.step(st)
                e = est.estimate()
            finally:
                rec.restore()
            truth = {st.index: st.measurements.truth_id for st in sc.steps}
            seen = seen_landmarks(sc.steps)[-1]
            score = score_map(e.map.lines, sc.truth, seen, cfg.evaluation, e.map.extents)
            n_runs += 1
            n_found += score.found
            n_ghost += score.spurious
            # the k-th confirmed line is the k-th landmark born (no merge in these runs)
            status = dict(zip(e.map.ids.tolist(), score.status, strict=True))
            numbers = [lm.index for lm in sc.truth.landmarks]
            D = sc.truth.distance_matrix(e.map.lines, cfg.evaluation.h)
            row = {int(i): n for n, i in enumerate(e.map.ids.tolist())}
            for k, dets in enumerate(rec.confirmed):
                ids = [int(truth[s][r]) for s, r in dets]
                c = kind(ids)
                comp[c] += 1
                fate[(c, status.get(k, "gone"))] += 1
                n_conf.append(len(dets))
                if c == "one wall" and status.get(k) == GHOST:  # why a wall's line is a ghost
                    d = float(D[row[k], numbers.index(ids[0])])
                    ghost_dh.append(d)
            for dets in rec.dropped:
                n_det.append(len(dets))
            confirmed_walls = {int(truth[s][r]) for dets in rec.confirmed for s, r in dets}
            for w in sorted(seen):
                if w in score.represented:
                    continue
                got = w in confirmed_walls
                walls_missed["confirmed, not represented at the end" if got
                             else "never confirmed"] += 1
        print(f"== {cond}, {a.backend}, seeds {a.seeds}: {n_runs} runs, mean walls found "
              f"{n_found / n_runs:.2f}, mean ghosts {n_ghost / n_runs:.2f}")
        print("  confirmed lines per run by their detections' truth: "
              + ", ".join(f"{k} {v / n_runs:.2f}" for k, v in comp.most_common()))
        print(f"  detections per confirmed line: mean {np.mean(n_conf):.2f}; per dropped "
              f"tentative line: mean {np.mean(n_det) if n_det else 0:.2f} "
              f"({len(n_det) / n_runs:.1f} dropped per run)")
        print("  fate of the confirmed lines in the final map (per run): "
              + ", ".join(f"{c} -> {s}: {v / n_runs:.2f}" for (c, s), v in sorted(fate.items())))
        ghosts = sum(v for (c, s), v in fate.items() if s == GHOST)
        only = sum(v for (c, s), v in fate.items() if s == GHOST and c == "clutter only")
        print(f"  ghosts at the end (per run): {ghosts / n_runs:.2f}, of which from clutter "
              f"only {only / n_runs:.2f}")
        far = sum(d > cfg.evaluation.match_threshold for d in ghost_dh)
        print(f"  lines of one wall's detections that end as ghosts: {len(ghost_dh)}, d_h to "
              f"their wall median {np.median(ghost_dh) if ghost_dh else float('nan'):.2f} m; "
              f"{far} beyond the {cfg.evaluation.match_threshold} m match threshold, "
              f"{len(ghost_dh) - far} within it (their observed extent misses the wall)")
        print("  walls seen and not found (per run): "
              + ", ".join(f"{k} {v / n_runs:.2f}" for k, v in walls_missed.items()))


if __name__ == "__main__":
    main()
