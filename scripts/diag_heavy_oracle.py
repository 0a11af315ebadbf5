"""Is the ``slam_heavy`` miss (issue 25: walls >= 4.5 of 5, ATE <= 0.6x dead reckoning) a
failure of association or a limit of the data? The smoothers (isam2, batch) run with the
**true association** (an oracle, diagnosis only) beside their own, on the same seeds.

    PYTHONPATH=src python scripts/diag_heavy_oracle.py --seeds 100000-100029 \\
        --conditions slam_heavy --out out/diag/heavy-oracle

The oracle replaces the decision of :func:`~linesam.backends.smoothers.online_association.
associate_scan` (everything else of the smoother is unchanged, the extents and curvature
masks included): a measurement of wall ``w`` (``LineMeasurements.truth_id``, never seen by an
estimator outside this script) updates the line started from ``w``'s first detection, or
starts it; a second detection of a new wall in one scan is dropped; clutter is dropped; a
tangent of the arc (landmark 5) updates the arc line the smoother's own gate and extent
masks allow (its own choice if that is an arc line), else starts one. The map is scored as
``linesam run`` scores it. Runs ``linesam run --executor serial`` in this process twice per
back-end: with the configured association (``--config``) and with the oracle.

Use tuning seeds (100000 and up) when the answer chooses anything.

Finding (tuning seeds 100000-100029; "own" is ``docs/slam-clutter.toml``; the dr ATE 0.739 m;
``--conditions slam,slam_heavy --delay 0 3``, with and without ``--gated``):

    condition   back-end  association               walls  ghosts  ATE online  ATE final  NEES
    slam        batch     own                        4.67   0.10     0.299      0.245     3.71
    slam        batch     oracle                     4.67   0.23     0.346      0.269    16.30
    slam        batch     oracle, gated              4.33   0.83     0.670      0.524    31.12
    slam_heavy  batch     own                        3.97   0.70     0.523      0.495     4.02
    slam_heavy  batch     oracle                     4.20   0.93     0.600      0.429    10.45
    slam_heavy  batch     oracle, gated              4.17   1.07     0.655      0.456    11.68
    slam_heavy  batch     oracle gated, 3 dropped    3.77   0.93     0.663      0.584     8.62
    (isam2 has the same walls, ghosts, online ATE and NEES; its final ATE: slam_heavy own
    0.497, oracle 0.508; the kf mapper with the true poses and every measurement finds 4.63
    walls on slam_heavy, with 42 ghosts)

So the truth's association is no ceiling for these estimators: pairing a measurement the gate
would refuse (a large innovation after a long, noisy odometry step: the arena path's legs
start again at the origin every 11 steps) breaks the linearisation, and online it is worse
than the smoother's own (NEES 10-31). Dropping those measurements instead (``--gated``)
starves the estimate where its pose is worst (seed 100002, slam: ATE 1.135 m against 0.192
m; walls 3 and 4 refused for steps 22-36), where the own association starts a duplicate and
merges it later. On slam_heavy perfect association gives batch's final trajectory 0.58x
dead reckoning (own 0.67x) but still 4.20 walls: 4.5 walls needs nearly the true poses.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
from pathlib import Path

import numpy as np

ARC = 5


class Oracle:
    """The patch: :meth:`enable` wraps ``_LineSmoother._add_scan`` (to see the scan's truth
    ids), the module's ``associate_scan`` (to replace the decision) and ``_new_line`` (to
    book which wall each new line was started from)."""

    def __init__(self, delay: int = 0, gated: bool = False) -> None:
        from linesam.backends.smoothers import online

        self.online, self.delay, self.gated = online, delay, gated
        self.saved = (online.associate_scan, online._LineSmoother._add_scan,
                      online._LineSmoother._new_line)
        self.current = None

    def enable(self) -> None:
        online, oracle = self.online, self
        orig_assoc, orig_add, orig_new = self.saved

        def add_scan(sm, step, *args):
            oracle.current = sm
            sm._oracle_truth = np.asarray(step.measurements.truth_id, dtype=np.int64)
            return orig_add(sm, step, *args)

        def new_line(sm, *args):
            j = orig_new(sm, *args)
            queue = getattr(sm, "_oracle_queue", [])
            sm.__dict__.setdefault("_oracle_of", {})[j] = queue.pop(0) if queue else -1
            return j

        def associate(pred, P_pred, z, R, R_joint, segments, lines, usable, *rest, **kw):
            a = orig_assoc(pred, P_pred, z, R, R_joint, segments, lines, usable, *rest, **kw)
            sm = oracle.current
            truth = sm._oracle_truth
            if len(truth) != len(z):
                raise RuntimeError("oracle: the scan's rows are not the step's measurements")
            of = sm.__dict__.setdefault("_oracle_of", {})  # line index -> wall
            n = len(lines)
            use = np.asarray(usable, bool)[:n]
            latest = {w: j for j, w in sorted(of.items()) if j < n and use[j] and w != ARC}
            line = np.full(len(z), -1, dtype=np.int64)
            new = np.zeros(len(z), dtype=bool)
            queue, born = [], set()
            count = sm.__dict__.setdefault("_oracle_count", {})
            for i, w in enumerate(truth.tolist()):
                if w < 0 or a.circle[i] >= 0:  # clutter; a circle's pair stays the smoother's
                    continue
                count[w] = count.get(w, 0) + 1
                if count[w] <= oracle.delay:  # as if the wall were still tentative
                    continue
                if w == ARC:
                    own = int(a.line[i])
                    arcs = [j for j in np.flatnonzero(a.gated[i, :n] & use) if of.get(j) == ARC]
                    if own >= 0 and of.get(own) == ARC:
                        line[i] = own
                    elif arcs:
                        line[i] = arcs[0]
                    else:
                        new[i] = True
                        queue.append(ARC)
                elif w in latest:
                    if a.gated[i, latest[w]] or not oracle.gated:
                        line[i] = latest[w]
                elif w not in born:
                    new[i] = True
                    born.add(w)
                    queue.append(w)
            sm._oracle_queue = queue
            err = np.where((line == a.line)[:, None, None], a.model_error, 0.0)
            return dataclasses.replace(a, line=line, new=new, model_error=err, held={})

        online.associate_scan = associate
        online._LineSmoother._add_scan = add_scan
        online._LineSmoother._new_line = new_line

    def disable(self) -> None:
        online = self.online
        online.associate_scan, online._LineSmoother._add_scan, online._LineSmoother._new_line \
            = self.saved


def scores(folder: Path) -> dict[tuple[str, str], dict[str, float]]:
    """Mean per (condition, back-end) of the summary's columns that matter here."""
    keys = ("final_found", "final_spurious", "final_duplicates", "final_lines", "ate_pos_m",
            "ate_final_trajectory_m", "mean_nees")
    rows = list(csv.DictReader(open(folder / "summary.csv")))
    out: dict[tuple[str, str], dict[str, float]] = {}
    for c, b in sorted({(r["condition"], r["backend"]) for r in rows}):
        sel = [r for r in rows if r["condition"] == c and r["backend"] == b]
        out[(c, b)] = {k: float(np.mean([float(r[k]) for r in sel if r.get(k)]))
                       if any(r.get(k) for r in sel) else float("nan") for k in keys}
        out[(c, b)]["seeds"] = len(sel)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", default="100000-100029")
    ap.add_argument("--conditions", default="slam_heavy")
    ap.add_argument("--backends", default="isam2,batch")
    ap.add_argument("--config", default="docs/slam-clutter.toml",
                    help="the association of the comparison run (the oracle run ignores it)")
    ap.add_argument("--delay", type=int, nargs="*", default=[0],
                    help="oracle runs in which each landmark's first K detections are dropped "
                         "(the cost of a confirmation that discards them); one run per K")
    ap.add_argument("--gated", action="store_true",
                    help="the oracle pairs a wall's measurement only inside the smoother's "
                         "individual gate (and drops it outside): the truth's association "
                         "without the measurements the gate would reject")
    ap.add_argument("--out", type=Path, required=True)
    a = ap.parse_args()
    from linesam.cli import main as cli

    common = ["run", "--preset", "slam", "--seeds", a.seeds, "--conditions", a.conditions,
              "--executor", "serial", "--quiet"]
    own = a.out / "own"
    if cli([*common, "--backends", "dr," + a.backends, "--config", a.config,
            "--out", str(own)]):
        raise SystemExit("the run with the configured association failed")
    runs = {"own": scores(own)}
    for k in a.delay:
        oracle = Oracle(k, a.gated)
        oracle.enable()
        label = "oracle" if k == 0 else f"oracle, first {k} dropped"
        try:
            folder = a.out / ("oracle" if k == 0 else f"oracle-delay{k}")
            if cli([*common, "--backends", a.backends, "--out", str(folder)]):
                raise SystemExit(f"the oracle run (delay {k}) failed")
        finally:
            oracle.disable()
        runs[label] = scores(folder)
    mine = runs["own"]
    table = {}
    print("| condition | back-end | association | walls found | ghosts | duplicates | ATE online"
          " (m) | ATE final (m) | / dr | mean NEES |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for c, b in sorted(mine):
        dr = mine[(c, "dr")]["ate_pos_m"]
        for label, src in runs.items():
            if (c, b) not in src:
                continue
            t = src[(c, b)]
            ate = t["ate_final_trajectory_m"] if np.isfinite(t["ate_final_trajectory_m"]) \
                else t["ate_pos_m"]
            table[f"{c}/{b}/{label}"] = t
            print(f"| {c} | {b} | {label} | {t['final_found']:.2f} | {t['final_spurious']:.2f} "
                  f"| {t['final_duplicates']:.2f} | {t['ate_pos_m']:.3f} | "
                  f"{t['ate_final_trajectory_m']:.3f} | {ate / dr:.2f}x | {t['mean_nees']:.2f} |")
    (a.out / "oracle.json").write_text(json.dumps(table, indent=1))


if __name__ == "__main__":
    main()
