"""The smoothers under clutter: iSAM2 online / final, the batch with LM and with GNC, and where
the clutter went (run: python benchmarks/robust_clutter.py --help).

For each seed and condition (the ``run`` command's arena: ``SeedSequence(seed)``, the conditions
of ``--preset slam`` plus those of ``--config``) one ``batch`` run with the given online settings
gives iSAM2's online estimate, iSAM2's final trajectory (``smoothed_isam2``) and the batch's
final solve; its ``result()`` is called once per batch solver asked for (``--gnc`` adds one GNC
solve per inlier probability), from the same online graph. Per method: ATE online / final [m],
mean pose NEES online / final, the final map's ghosts and walls found (iSAM2: its online map;
batch: the lines of its last graph at its optimum, each with the extent of its measured
segments at the final poses), and the clutter accounting: line measurements in the graph that
are clutter (``truth_id`` -1) online and at the end, clutter and true measurements GNC
rejected. Measurements are matched to their step's rows by their exact ``z`` (a record keeps
copies), so this runs on any linesam revision. The table is printed as markdown; ``--out``
writes every run's numbers as JSON (atomically).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from typing import Any

import numpy as np

from linesam.backends import create
from linesam.backends.slam_common import map_estimate
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import (
    ExperimentConfig,
    context_of,
    score_backend,
    seen_landmarks,
    summarise_trajectory,
)
from linesam.evaluation.runner import run_backend
from linesam.factors.graph import L, X
from linesam.io import write_json
from linesam.metrics.maps import score_map


def _rows_of(step, z: np.ndarray) -> list[int]:
    """The row of each measurement ``z`` (m, 2) in ``step``'s measurements (exact match)."""
    zv = step.measurements.z_vehicle
    out = []
    for zz in z:
        hit = np.flatnonzero(np.all(zv == zz, axis=1))
        out.append(int(hit[0]) if len(hit) else -1)
    return out


def clutter_in(rec, steps) -> tuple[int, int]:
    """(line measurements, of which clutter) in a record's scans."""
    n = c = 0
    for k, _, z, _ in rec.scans:
        truth = steps[k].measurements.truth_id
        for r in _rows_of(steps[k], z):
            n += 1
            c += int(r >= 0 and truth[r] < 0)
    return n, c


def line_truths(rec, steps) -> tuple[dict[tuple[int, int], int], dict[int, int]]:
    """The line of each measurement ``(pose, row)`` of a record, and each line's majority
    ``truth_id`` among its measurements (-1: clutter, or no true measurement)."""
    line_of: dict[tuple[int, int], int] = {}
    votes: dict[int, list[int]] = {}
    for k, ids, z, _ in rec.scans:
        truth = steps[k].measurements.truth_id
        for j, r in zip(ids, _rows_of(steps[k], z), strict=True):
            line_of[(k, r)] = j
            votes.setdefault(j, []).append(int(truth[r]) if r >= 0 else -1)
    major = {}
    for j, v in votes.items():
        vals, counts = np.unique(v, return_counts=True)
        major[j] = int(vals[np.argmax(counts)])
    return line_of, major


def batch_map(est, steps) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Normal-form lines (K, 2) of the batch's last graph at its optimum, their extents
    (K, 2, 2): the end points of their measured segments taken to the map frame at the final
    poses, projected on the line (:func:`~linesam.backends.slam_common.map_estimate`), and the
    number of measurements of each (K,)."""
    rec, values = est.final_record, est.final_values
    used = sorted({j for _, ids, _, _ in rec.scans for j in ids})
    pts: dict[int, list[np.ndarray]] = {j: [] for j in used}
    for k, ids, z, _ in rec.scans:
        p = values.atPose2(X(k))
        c, s = math.cos(p.theta()), math.sin(p.theta())
        Rm = np.array([[c, -s], [s, c]])
        for j, r in zip(ids, _rows_of(steps[k], z), strict=True):
            if r >= 0:
                seg = steps[k].measurements.segments_vehicle[r]
                pts[j].extend(seg @ Rm.T + [p.x(), p.y()])
    lines = np.array([values.atVector(L(j)) for j in used]).reshape(-1, 2)
    ends = np.full((len(used), 2, 2), np.nan)
    for n, j in enumerate(used):
        if pts[j]:
            P = np.array(pts[j])
            d = np.array([-math.sin(lines[n, 1]), math.cos(lines[n, 1])])
            t = P @ d
            ends[n] = [P[np.argmin(t)], P[np.argmax(t)]]
    m = map_estimate(lines, np.stack([np.eye(2)] * len(used)) if used else np.zeros((0, 2, 2)),
                     np.arange(len(used)), ends)
    count = np.array([sum(ids.count(j) for _, ids, _, _ in rec.scans) for j in used])
    return m.lines, m.extents, count


def run_one(cfg: ExperimentConfig, cond: str, seed: int, online: dict[str, Any],
            solvers: list[tuple[str, dict[str, Any]]]) -> dict[str, Any]:
    sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
    sc.name = cond
    steps = sc.steps
    context = context_of(sc)
    seen = seen_landmarks(sc)
    est = create("batch", {**cfg.backends.get("batch", {}), **online}, context)
    trace = run_backend(est, steps)
    run = score_backend("batch", sc, trace, cfg, seen)
    s = run.summary
    true = np.array([st.true_pose for st in steps])
    rows = run.steps
    n_on, c_on = clutter_in(est.rec, steps)
    out: dict[str, Any] = {"condition": cond, "seed": seed, "online_measurements": n_on,
                           "online_clutter_measurements": c_on}
    isam = summarise_trajectory(rows, np.array([e.pose for e in trace.estimates]), true,
                                est.smoothed_isam2(), None)
    out["isam2"] = {"ate_online": s["ate_pos_m"], "ate_final": isam["ate_final_trajectory_m"],
                    "nees_online": s["mean_nees"], "ghosts": s["final_spurious"],
                    "found": s["final_found"]}
    base = est.config
    for name, over in solvers:
        est.config = dataclasses.replace(base, **over)
        res = est.result()
        t = summarise_trajectory(rows, np.array([e.pose for e in trace.estimates]), true,
                                 res.smoothed_trajectory, res.smoothed_covariances)
        lines, ends, count = batch_map(est, steps)
        ms = score_map(lines, sc.truth, seen[-1], cfg.evaluation, ends)
        # lines measured more than once (a line measured once fits its one measurement
        # exactly, whatever the poses: it cannot move a pose, and no residual can judge it)
        multi = count >= 2
        mm = score_map(lines[multi], sc.truth, seen[-1], cfg.evaluation, ends[multi])
        n_fin, c_fin = clutter_in(est.final_record, steps)
        d = res.diagnostics
        row = {"ate_final": t["ate_final_trajectory_m"],
               "nees_final": t.get("mean_nees_final_trajectory"),
               "ghosts": ms.spurious, "found": ms.found, "lines": ms.n_lines,
               "ghosts_multi": mm.spurious, "found_multi": mm.found,
               "final_measurements": n_fin, "final_clutter_measurements": c_fin,
               "reassociation_dropped": d.get("batch_reassociation_dropped")}
        if "gnc_rejected" in d:
            rej = d["gnc_rejected_measurements"]
            clutter_rej = sum(int(steps[k].measurements.truth_id[r] < 0) for k, r in rej)
            line_of, major = line_truths(est.rec, steps)
            # true measurements GNC rejected that were on a line of another landmark (or a
            # clutter line): wrongly associated online
            wrong = sum(int(steps[k].measurements.truth_id[r] >= 0
                            and major[line_of[(k, r)]] != steps[k].measurements.truth_id[r])
                        for k, r in rej)
            row.update(gnc_inliers=d["gnc_inliers"], gnc_rejected=d["gnc_rejected"],
                       gnc_rejected_clutter=clutter_rej, gnc_rejected_true_wrong_line=wrong,
                       gnc_rejected_true=d["gnc_rejected"] - clutter_rej,
                       gnc_removed_lines=d["gnc_removed_lines"],
                       gnc_stop=d["gnc_stop_reason"])
        out[name] = row
    est.config = base
    return out


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b or a) + 1))
    return out


def table(runs: list[dict[str, Any]]) -> str:
    """Means over the runs per condition and method (markdown)."""
    keys = ["ate_online", "ate_final", "nees_online", "nees_final", "ghosts", "found",
            "ghosts_multi", "found_multi",
            "gnc_inliers", "gnc_rejected", "gnc_rejected_clutter", "gnc_rejected_true",
            "gnc_rejected_true_wrong_line",
            "gnc_removed_lines", "final_clutter_measurements"]
    lines = ["| condition | method | runs | " + " | ".join(keys) + " |",
             "|" + "---|" * (len(keys) + 3)]
    for cond in dict.fromkeys(r["condition"] for r in runs):
        rs = [r for r in runs if r["condition"] == cond]
        c_on = np.mean([r["online_clutter_measurements"] for r in rs])
        n_on = np.mean([r["online_measurements"] for r in rs])
        lines.append(f"| {cond} | online graph | {len(rs)} | line measurements {n_on:.1f}, "
                     f"of which clutter {c_on:.1f} |" + " |" * (len(keys) - 1))
        methods = [m for m in rs[0] if isinstance(rs[0][m], dict)]
        for m in methods:
            cells = []
            for k in keys:
                vals = [r[m].get(k) for r in rs]
                vals = [v for v in vals if isinstance(v, (int, float)) and v is not None]
                cells.append(f"{np.mean(vals):.3f}" if vals else "")
            lines.append(f"| {cond} | {m} | {len(rs)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", help="TOML with [conditions.X] (as for linesam run --config)")
    ap.add_argument("--conditions", default="slam,slam_clutter,slam_heavy")
    ap.add_argument("--seeds", default="1000-1019")
    ap.add_argument("--steps", type=int, default=50)
    ap.add_argument("--robust", default="none", help="online kernel: none, huber, cauchy")
    ap.add_argument("--robust-k", type=float, default=1.345)
    ap.add_argument("--gnc", default="0.99", help="GNC inlier probabilities ('' for none)")
    ap.add_argument("--gnc-loss", default="tls")
    ap.add_argument("--no-lm", action="store_true", help="skip the LM batch solve")
    ap.add_argument("--out", help="JSON of every run")
    args = ap.parse_args()
    cfg = ExperimentConfig.load(args.config, "slam")
    cfg = dataclasses.replace(cfg, arena=dataclasses.replace(
        cfg.arena, path=dataclasses.replace(cfg.arena.path, steps=args.steps)))
    online = {} if args.robust == "none" else {"robust": args.robust,
                                               "robust_k": args.robust_k}
    solvers: list[tuple[str, dict[str, Any]]] = [] if args.no_lm else [("batch_lm", {})]
    for p in filter(None, args.gnc.split(",")):
        solvers.append((f"batch_gnc_{p}", {"optimizer": "gnc", "gnc_loss": args.gnc_loss,
                                           "gnc_inlier_probability": float(p)}))
    runs = [run_one(cfg, c, s, online, solvers) for c in args.conditions.split(",")
            for s in _seeds(args.seeds)]
    print(table(runs))
    if args.out:
        write_json(args.out, runs)


if __name__ == "__main__":
    main()
