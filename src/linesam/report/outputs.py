"""Writing an experiment's outputs from its results: results JSON/CSV, figures, the report.

Single seed: ``results.json``, ``steps.csv``, ``fig_*.png``, ``report.md``.
Many seeds (their ``runs/seed-NNNN.json`` written by :mod:`linesam.evaluation.runs`):
``aggregate.json``, ``summary.csv``, figures, ``report.md``.
Every file is written atomically; ``results.json``/``aggregate.json`` last. Nothing here runs a
back-end: the runs and result documents come from :mod:`linesam.evaluation.runs`.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from linesam.evaluation import stats as S
from linesam.evaluation.experiment import ConditionRun, ExperimentConfig, with_timing
from linesam.evaluation.sweep import Sweep
from linesam.io import write_json, write_text
from linesam.metrics import trajectory as T
from linesam.report import figures as F
from linesam.report.html import write_report
from linesam.report.tables import (
    ALL_COLUMNS,
    COLUMNS,
    COUNTS_NOTE,
    LABELS,
    TRAJ_COLUMNS,
    TRAJ_NOTE,
    aggregate_report,
    single_report,
    table,
)

#: the confidence-interval table's metrics: the paired ones, with the duplicates beside the
#: ghosts (a table that counts ghosts counts duplicates too)
CI_METRICS = tuple(m for p in S.PAIRED_METRICS
                   for m in ((p, "final_duplicates") if p == "final_spurious" else (p,)))

STEP_FIELDS = ["condition", "backend", "step", "rmse_dh", "n_lines", "found", "spurious",
               "duplicates", "missed_seen", "ospa", "time_s", "pos_err", "heading_err_deg",
               "nees", "nis", "nis_dof"]


def _steps_csv(res: dict[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(STEP_FIELDS)
    for cond, data in res["conditions"].items():
        for b, d in data["backends"].items():
            for r in d["steps"]:
                w.writerow([cond, b, *(("" if r.get(k) is None else r[k])
                                       for k in STEP_FIELDS[2:])])
    return buf.getvalue()


def _estimated_trajectories(run: ConditionRun, path: Path) -> None:
    """Trajectories of the pose-estimating back-ends when no true pose is known."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from linesam.io import save_figure

    fig, ax = plt.subplots(figsize=(7, 6))
    for name, br in F.pose_backends(run).items():
        p = np.array([e.pose for e in br.estimates])
        ax.plot(p[:, 0], p[:, 1], lw=1.2, label=name)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    ax.set_title("Estimated trajectories (no ground truth)")
    save_figure(fig, path)


def figures_for(runs: dict[str, ConditionRun], out: Path) -> dict[str, list[tuple[str, str]]]:
    """Draw every condition's figures; returns (file, caption) per condition for the report.
    Without true poses only the estimated trajectories are drawn."""
    map_figs = [
        ("parameter_space", lambda r, p, c: F.parameter_space(r, p, f"Parameter space ({c})"),
         "Measurements of all steps, truth and every back-end's final map in parameter space "
         "({c}); a weighted map's (PHD) marker area is proportional to the weight (thesis "
         "Fig. 4.9 / 4.12)."),
        ("visibility", lambda r, p, c: F.visibility_map(r, p),
         "Landmarks represented per step ({c}; thesis Fig. 4.10)."),
        ("rmse", lambda r, p, c: F.rmse_per_step(r, p),
         "Landmark RMSE of d_h per step ({c}; thesis Fig. 4.11)."),
        ("map", lambda r, p, c: F.final_maps(r, p, f"Final maps over the arena ({c})"),
         "Each back-end's final map ({c}), one panel per back-end: every line drawn as its "
         "observed segment over the true walls and path; lines representing a landmark solid "
         "blue, duplicates dash-dotted purple, ghosts dashed red."),
    ]
    pose_figs = [
        ("trajectories", lambda r, p, c: F.trajectories(r, p),
         "Trajectories, one panel per back-end ({c}): truth, dead reckoning (when run) and the "
         "online estimate with 95 % position ellipses; smoothers also their final trajectory."),
        ("ate", lambda r, p, c: F.error_over_time(r, p),
         "Absolute position error per step ({c})."),
        ("nees", lambda r, p, c: F.nees_over_time(r, p, T.chi2_bounds(3)),
         "Pose NEES per step with its 95 % chi-square bounds (grey band), and the NIS per "
         "degree of freedom ({c})."),
    ]
    figs: dict[str, list[tuple[str, str]]] = {}
    for cond, run in runs.items():
        if run.scenario.steps[0].true_pose is None:
            fname = f"fig_{cond}_trajectories.png"
            _estimated_trajectories(run, out / fname)
            figs[cond] = [(fname, f"Estimated trajectories ({cond}; no ground truth).")]
            continue
        todo = [f for f in map_figs if run.scenario.truth.landmarks
                or f[0] not in ("visibility", "rmse")]
        todo += pose_figs if F.pose_backends(run) else []
        figs[cond] = []
        for key, draw, caption in todo:
            fname = f"fig_{cond}_{key}.png"
            draw(run, out / fname, cond)
            figs[cond].append((fname, caption.format(c=cond)))
    return figs


def export_estimates(runs: dict[str, ConditionRun], out: Path) -> None:
    """Trajectories in TUM format (truth and every pose-estimating back-end; ``_final`` for a
    smoothed trajectory) and final maps as CSV, one file per condition and back-end."""
    for cond, run in runs.items():
        times = np.array([s.time for s in run.scenario.steps])
        if run.scenario.steps[0].true_pose is not None:
            truth = np.array([s.true_pose for s in run.scenario.steps])
            write_text(out / f"traj_{cond}_truth.tum", T.tum_text(times, truth))
        for b, br in run.backends.items():
            write_text(out / f"map_{cond}_{b}.csv", T.map_csv(br.estimates[-1]))
            if br.estimates[-1].pose is not None:
                poses = np.array([e.pose for e in br.estimates])
                write_text(out / f"traj_{cond}_{b}.tum", T.tum_text(times, poses))
            for suffix, text in (br.result.exports if br.result is not None else {}).items():
                write_text(out / f"{suffix.split('.')[0]}_{cond}_{b}.{suffix.split('.', 1)[1]}",
                           text)
            if br.result is not None and br.result.smoothed_trajectory is not None:
                write_text(out / f"traj_{cond}_{b}_final.tum",
                           T.tum_text(times, br.result.smoothed_trajectory))


def write_single(runs: dict[str, ConditionRun], res: dict[str, Any], out: Path
                 ) -> dict[str, Any]:
    """A single seed's outputs from its runs and its ``results.json`` document ``res``
    (:func:`linesam.evaluation.runs.single_run`); returns ``res`` with its step times merged
    back (:func:`~linesam.evaluation.experiment.with_timing`)."""
    timed = with_timing(res)  # scores with their step times, for the CSV and the report
    figs = figures_for(runs, out)
    export_estimates(runs, out)
    write_text(out / "steps.csv", _steps_csv(timed))
    write_report(out, single_report(timed, figs))
    write_json(out / "results.json", res)
    return timed


def _stats(vals: list[Any]) -> dict[str, Any] | None:
    v = np.array([np.nan if x is None else x for x in vals], dtype=float)
    if not np.any(np.isfinite(v)):
        return None
    ci = S.bootstrap_ci(v)
    return {"mean": float(np.nanmean(v)), "std": float(np.nanstd(v)),
            "min": float(np.nanmin(v)), "max": float(np.nanmax(v)), "n": int(np.isfinite(v).sum()),
            "ci95": None if ci is None else list(ci)}


def paired_comparisons(results: list[dict[str, Any]], backends: list[str]
                       ) -> dict[str, dict[str, dict[str, Any]]]:
    """Per condition, per back-end pair ``"a vs b"`` and metric: the Wilcoxon signed-rank
    test and effect size of the per-seed differences (:func:`linesam.evaluation.stats.paired`)."""
    out: dict[str, dict[str, dict[str, Any]]] = {}
    for c in results[0]["conditions"]:
        out[c] = {}
        for i, a in enumerate(backends):
            for b in backends[i + 1:]:
                per = {}
                for m in S.PAIRED_METRICS:
                    va, vb = ([r["conditions"][c]["backends"][x]["summary"].get(m)
                               for r in results] for x in (a, b))
                    if any(v is None for v in va + vb):
                        continue
                    cmp = S.paired(va, vb)
                    if cmp is not None:
                        per[m] = cmp
                if per:
                    out[c][f"{a} vs {b}"] = per
    return out


def stats_report(agg: dict[str, Any]) -> str:
    """Markdown: bootstrap CIs of the main metrics and the paired comparisons."""
    lines = ["## Confidence intervals and paired comparisons", "",
             f"95 % bootstrap confidence intervals of the mean over {agg['n_seeds']} seeds "
             "(scipy.stats.bootstrap, BCa). Paired comparisons use the same seeds (the same "
             "measurement streams) for both back-ends: Wilcoxon signed-rank test of the "
             "per-seed differences a - b (zero differences dropped), effect size the "
             "matched-pairs rank-biserial correlation r in [-1, 1] (negative: a smaller).", ""]
    for c, per_b in agg["conditions"].items():
        shown = [m for m in CI_METRICS if any(
            isinstance(st.get(m), dict) and st[m].get("mean") is not None
            for st in per_b.values())]
        lines += [f"### `{c}`", "", "| back-end | " + " | ".join(LABELS[m] for m in shown)
                  + " |", "|---" * (len(shown) + 1) + "|"]
        for b, st in per_b.items():
            cells = []
            for m in shown:
                x = st.get(m)
                if x is None:
                    cells.append("n/a")
                elif x.get("ci95") is None:
                    cells.append(f"{x['mean']:.3f}")
                else:
                    cells.append(f"{x['mean']:.3f} [{x['ci95'][0]:.3f}, {x['ci95'][1]:.3f}]")
            lines.append(f"| {b} | " + " | ".join(cells) + " |")
        lines.append("")
        if "final_spurious" in shown:
            lines += [COUNTS_NOTE, ""]
        pairs = agg.get("paired", {}).get(c, {})
        if pairs:
            lines += ["| pair | metric | median a - b | a smaller / b smaller / ties | W | p | "
                      "r |", "|---|---|---|---|---|---|---|"]
            for pair, per in pairs.items():
                for m, x in per.items():
                    p_txt = "n/a" if x["p_value"] is None else f"{x['p_value']:.3g}"
                    r_txt = "n/a" if x["rank_biserial"] is None else f"{x['rank_biserial']:+.2f}"
                    w_txt = "n/a" if x["wilcoxon_W"] is None else f"{x['wilcoxon_W']:g}"
                    lines.append(f"| {pair} | {LABELS.get(m, m)} | {x['median_diff']:+.3f} | "
                                 f"{x['a_smaller']} / "
                                 f"{x['b_smaller']} / {x['ties']} | {w_txt} | {p_txt} | "
                                 f"{r_txt} |")
            lines.append("")
    return "\n".join(lines)


def aggregate_findings(results: list[dict[str, Any]]) -> list[str]:
    out = []
    n = len(results)
    def s(r, c, b):
        return r["conditions"][c]["backends"][b]["summary"]
    c0 = results[0]["conditions"]
    if "low_noise" in c0 and {"kf", "phd"} <= set(c0["low_noise"]["backends"]):
        better = sum((s(r, "low_noise", "kf")["mean_rmse_dh"] or np.inf)
                     < (s(r, "low_noise", "phd")["mean_rmse_dh"] or np.inf) for r in results)
        kf_alive = sum(s(r, "low_noise", "kf")["deaths"] == 0 for r in results)
        phd_die = sum(s(r, "low_noise", "phd")["deaths"] > 0 for r in results)
        phd_reb = sum(s(r, "low_noise", "phd")["rebirths"] > 0 for r in results)
        out += [
            f"- Low noise, KF mean RMSE d_h below GM-PHD's: {better} of {n} seeds.",
            f"- Low noise, KF never loses a landmark once seen: {kf_alive} of {n} seeds; "
            f"GM-PHD loses at least one landmark in {phd_die} of {n} seeds and has a landmark "
            f"reborn in {phd_reb} of {n}.",
        ]
    if "heavy_noise" in c0 and {"kf", "phd"} <= set(c0["heavy_noise"]["backends"]):
        found = [s(r, "heavy_noise", "phd")["final_found"] for r in results]
        kf_sp = [s(r, "heavy_noise", "kf")["final_spurious"] for r in results]
        phd_sp = [s(r, "heavy_noise", "phd")["final_spurious"] for r in results]
        hist = np.bincount(found, minlength=6)
        out += [
            f"- Heavy noise and clutter, walls GM-PHD recovers at the final step: mean "
            f"{np.mean(found):.2f} of 5; seeds with 5/4/3/2/1/0 walls: "
            f"{'/'.join(str(hist[k]) for k in range(5, -1, -1))}.",
            f"- Heavy noise and clutter, spurious lines at the final step: KF mean "
            f"{np.mean(kf_sp):.1f} (range {min(kf_sp)}-{max(kf_sp)}), GM-PHD mean "
            f"{np.mean(phd_sp):.1f} (range {min(phd_sp)}-{max(phd_sp)}).",
        ]
    return out


def slam_findings(results: list[dict[str, Any]]) -> list[str]:
    """SLAM comparisons over seeds for every condition with pose-estimating back-ends."""
    out = []
    n = len(results)
    for c, cdata in results[0]["conditions"].items():
        pose_b = [b for b, d in cdata["backends"].items() if "ate_pos_m" in d["summary"]]
        if not pose_b:
            continue
        def summ(b, key, c=c):
            return np.array([r["conditions"][c]["backends"][b]["summary"][key] for r in results],
                            dtype=float)
        ate = {b: summ(b, "ate_pos_m") for b in pose_b}
        parts = [f"{b} {np.mean(ate[b]):.3f} m" for b in pose_b]
        out.append(f"- `{c}`: mean ATE (position RMSE over the online estimates) "
                   + ", ".join(parts) + ".")
        if "dr" in ate:
            better = [f"{b} {int(np.sum(ate[b] < ate['dr']))}/{n}" for b in pose_b if b != "dr"]
            if better:
                out.append(f"- `{c}`: seeds in which the ATE is below dead reckoning's: "
                           + ", ".join(better) + ".")
        if "dr" in pose_b and all("final_pos_err_m" in cdata["backends"][b]["summary"]
                                  for b in pose_b):
            dr_end = summ("dr", "final_pos_err_m")
            div = [f"{b} {int(np.sum(summ(b, 'final_pos_err_m') > 3 * dr_end))}/{n}"
                   for b in pose_b if b != "dr"]
            out.append(f"- `{c}`: seeds diverged (final position error > 3 x dead "
                       "reckoning's): " + ", ".join(div) + ".")
        lo, hi = T.chi2_bounds(3, n)
        for b in pose_b:
            nees = np.array([[st["nees"] for st in r["conditions"][c]["backends"][b]["steps"]]
                             for r in results], dtype=float)
            avg = nees.mean(axis=0)[1:]  # step 0 is the exactly known start
            inside = float(np.mean((avg >= lo) & (avg <= hi)))
            out.append(f"- `{c}`, {b}: average NEES over seeds inside its 95 % bounds "
                       f"[{lo:.2f}, {hi:.2f}] at {100 * inside:.0f} % of the steps; mean "
                       f"{avg.mean():.2f} (3 = consistent).")
        if {"ekf", "ukf"} <= set(ate):
            d = ate["ukf"] - ate["ekf"]
            out.append(f"- `{c}`: UKF ATE below EKF ATE in {int(np.sum(d < 0))}/{n} seeds; mean "
                       f"difference UKF - EKF {np.mean(d):+.4f} m (std {np.std(d):.4f}).")
        finals = {b: summ(b, "ate_final_trajectory_m") for b in pose_b if
                  "ate_final_trajectory_m" in cdata["backends"][b]["summary"]}
        filters = [b for b in pose_b if b not in finals and b != "dr"]
        for s_name, fin in finals.items():
            for f_name in filters:
                out.append(f"- `{c}`: {s_name} final (smoothed) ATE below {f_name}'s "
                           f"trajectory ATE in {int(np.sum(fin < ate[f_name]))}/{n} seeds "
                           f"(means {np.mean(fin):.3f} vs {np.mean(ate[f_name]):.3f} m, ratio "
                           f"{np.mean(fin) / np.mean(ate[f_name]):.3f}).")
        keys = ("diag_batch_final_error", "diag_isam2_final_error")
        if "batch" in pose_b and all(k in cdata["backends"]["batch"]["summary"] for k in keys):
            e_b, e_i = (summ("batch", k) for k in keys)
            rel = (e_b - e_i) / np.maximum(np.abs(e_i), 1e-300)
            out.append(f"- `{c}`: batch final error (LM on the online graph, before any "
                       f"re-association) <= iSAM2's on the same graph in "
                       f"{int(np.sum(e_b <= e_i))}/{n} seeds (largest relative difference "
                       f"batch - iSAM2 {np.max(rel):+.2e}).")
        diffs = [r["conditions"][c].get("final_trajectory_max_diff_m", {}).get("batch-isam2")
                 for r in results]
        diffs = np.array([d for d in diffs if d is not None])
        if len(diffs):
            out.append(f"- `{c}`: largest position difference between the final isam2 and batch "
                       f"trajectories (batch after its hindsight re-association): median "
                       f"{np.median(diffs):.2e} m, max {diffs.max():.2e} m "
                       f"over {len(diffs)} seeds.")
        for b in pose_b:
            if "diag_result_time_s" in cdata["backends"][b]["summary"] and b in finals:
                t = summ(b, "diag_result_time_s")
                out.append(f"- `{c}`: {b}'s `result()` at the end of the run (batch: the final "
                           f"solve, realignment and re-association; both: the final marginals) "
                           f"took {np.mean(t):.2f} s on average, at most {np.max(t):.2f} s.")
        if {"ekf", "submap"} <= set(ate):
            te, ts = summ("ekf", "mean_time_per_step_ms"), summ("submap", "mean_time_per_step_ms")
            out.append(f"- `{c}`: sub-maps vs EKF: mean ATE {np.mean(ate['submap']):.3f} vs "
                       f"{np.mean(ate['ekf']):.3f} m, time per step {np.mean(ts):.2f} vs "
                       f"{np.mean(te):.2f} ms.")
    return out


def aggregate_runs(cfg: ExperimentConfig, backends: list[str], seeds: list[int],
                   results: list[dict[str, Any]], out: Path, seeds_label: str = "") -> dict:
    """``aggregate.json``, ``summary.csv``, figures and ``report.md`` from the per-seed
    results (read back from their files, never recomputed)."""
    from linesam import __version__

    digest = cfg.digest(backends)
    conds = list(results[0]["conditions"])
    agg: dict[str, Any] = {
        "linesam_version": __version__, "dataset": "arena", "seeds": seeds,
        "seeds_label": seeds_label or f"{seeds[0]}-{seeds[-1]}", "n_seeds": len(seeds),
        "config_digest": digest, "config": cfg.to_dict(), "conditions": {},
    }
    rows = []
    figs: dict[str, list[tuple[str, str]]] = {}
    for c in conds:
        agg["conditions"][c] = {}
        series, found = {}, {}
        for b in backends:
            sums = [r["conditions"][c]["backends"][b]["summary"] for r in results]
            agg["conditions"][c][b] = {k: _stats([x.get(k) for x in sums])
                                       for k, _, _ in ALL_COLUMNS}
            agg["conditions"][c][b]["mean_rmse_by_landmark"] = {
                lm: _stats([x["mean_rmse_by_landmark"][lm] for x in sums])
                for lm in sums[0]["mean_rmse_by_landmark"]}
            for r, x in zip(results, sums, strict=True):
                rows.append([r["seed"], c, b, *(x.get(k) for k, _, _ in ALL_COLUMNS)])
            series[b] = np.array([[np.nan if st["rmse_dh"] is None else st["rmse_dh"]
                                   for st in r["conditions"][c]["backends"][b]["steps"]]
                                  for r in results])
            found[b] = np.array([x["final_found"] for x in sums])
        f1, f2 = f"fig_seeds_{c}_rmse.png", f"fig_seeds_{c}_found.png"
        F.seeds_rmse(series, out / f1, f"RMSE of d_h per step over {len(seeds)} seeds ({c})")
        n_lm = results[0]["conditions"][c]["backends"][backends[0]]["summary"]["n_landmarks"]
        F.seeds_found(found, n_lm, out / f2, f"Landmarks found at the final step ({c})")
        figs[c] = [(f1, f"Mean over seeds (line) and 10-90 % band of the seeds (shaded) of the "
                        f"per-step RMSE ({c})."),
                   (f2, f"Landmarks found at the final step, histogram over seeds ({c}).")]
        pose_b = [b for b in backends
                  if "nees" in results[0]["conditions"][c]["backends"][b]["steps"][0]]
        if pose_b:
            def series(key, c=c, pose_b=pose_b):
                return {b: np.array([[st[key] for st in r["conditions"][c]["backends"][b]["steps"]]
                                     for r in results], dtype=float) for b in pose_b}
            f3, f4 = f"fig_seeds_{c}_ate.png", f"fig_seeds_{c}_nees.png"
            F.seeds_series(series("pos_err"), out / f3,
                           f"Position error per step, mean over {len(seeds)} seeds ({c})",
                           "position error (m)")
            F.seeds_series(series("nees"), out / f4,
                           f"Average pose NEES over {len(seeds)} seeds ({c})", "average NEES",
                           T.chi2_bounds(3, len(seeds)), log=True, first_step=1,
                           bounds_label=f"95 % bounds, mean of {len(seeds)} χ²(3)")
            figs[c] += [(f3, f"Mean position error per step over seeds ({c})."),
                        (f4, f"Average NEES per step over seeds, from step 1 (step 0 is the "
                             f"exactly known start), with the 95 % bounds of an average of "
                             f"{len(seeds)} chi-square(3) values ({c}).")]
    agg["findings"] = aggregate_findings(results) + slam_findings(results)
    agg["paired"] = paired_comparisons(results, backends)
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["seed", "condition", "backend", *(k for k, _, _ in ALL_COLUMNS)])
    w.writerows([["" if v is None else v for v in row] for row in rows])
    write_text(out / "summary.csv", buf.getvalue())
    write_report(out, aggregate_report(agg, figs) + "\n" + stats_report(agg) + "\n")
    write_json(out / "aggregate.json", agg)
    return agg


def write_sweep(sweep: Sweep, counts: dict[str, int], results: list[list[dict[str, Any]]],
                out: Path, seeds_label: str = "") -> dict[str, Any]:
    """A sweep's outputs from its per-point, per-seed results
    (:func:`linesam.evaluation.runs.sweep_runs`): each point aggregated in its folder, and
    ``sweep.json``, ``sweep.csv`` and ``report.md`` over the points."""
    from linesam import __version__

    label = seeds_label or f"{sweep.seeds[0]}-{sweep.seeds[-1]}"
    points, rows, cis = [], [], []
    keys = ["mean_rmse_dh", "final_found", "final_spurious", "final_duplicates", "ate_pos_m"]
    for p, point_results in zip(sweep.points, results, strict=True):
        folder = out / "points" / p.digest
        agg = aggregate_runs(p.cfg, p.backends, sweep.seeds, point_results, folder, label)
        points.append({"digest": p.digest, "label": p.label, "overrides": p.overrides,
                       "backends": p.backends, "folder": f"points/{p.digest}"})
        for c, per_b in agg["conditions"].items():
            for b, st in per_b.items():
                rows.append([p.digest, p.label, c, b, *(
                    None if st.get(k) is None else st[k]["mean"] for k in keys)])
                cis.append([None if st.get(k) is None else st[k].get("ci95") for k in keys])
    res = {"linesam_version": __version__, "seeds": sweep.seeds, "n_runs": counts["total"],
           "runs_computed": counts["computed"], "runs_skipped": counts["skipped"],
           "points": points}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["point", "label", "condition", "backend", *(f"{k}_mean" for k in keys)])
    w.writerows([["" if v is None else v for v in row] for row in rows])
    write_text(out / "sweep.csv", buf.getvalue())
    shown = [i for i in range(len(keys)) if any(row[4 + i] is not None for row in rows)]
    lines = [f"# linesam sweep: {len(points)} grid points x {len(sweep.seeds)} seeds ({label})",
             "", f"linesam {__version__}. Each point's runs, aggregate and report are in "
             "`points/<digest>/`; `sweep.csv` has the means below (here with their 95 % bootstrap "
             "confidence intervals over seeds).", "",
             "| point | condition | back-end | " + " | ".join(LABELS[keys[i]] for i in shown)
             + " |", "|---" * (len(shown) + 3) + "|"]
    def cell(v, ci):
        if v is None:
            return "n/a"
        return f"{v:.3f}" + ("" if ci is None else f" [{ci[0]:.3f}, {ci[1]:.3f}]")

    for row, ci in zip(rows, cis, strict=True):
        lines.append(f"| [{row[1]}](points/{row[0]}/report.md) | {row[2]} | {row[3]} | "
                     + " | ".join(cell(row[4 + i], ci[i]) for i in shown) + " |")
    lines += ["", COUNTS_NOTE]
    write_report(out, "\n".join(lines) + "\n")
    write_json(out / "sweep.json", res)
    return res


def write_stream(runs: dict[str, ConditionRun], res: dict[str, Any], out: Path,
                 title: str) -> dict[str, Any]:
    """The outputs of back-ends on one stream (a step-stream file or another dataset) from
    its runs and ``results.json`` document (:func:`linesam.evaluation.runs.stream_run`);
    ``title`` names the input in the report. Returns ``res`` with its step times merged."""
    scen = runs["steps"].scenario
    has_truth = scen.steps[0].true_pose is not None
    timed = with_timing(res)
    figs = figures_for(runs, out)
    export_estimates(runs, out)
    data = timed["conditions"]["steps"]
    sums = {b: d["summary"] for b, d in data["backends"].items()}
    digest = f"input sha256 `{res['input_sha256'][:16]}`; " if "input_sha256" in res else ""
    lines = [f"# linesam on `{title}` ({scen.name})", "",
             f"linesam {res['linesam_version']}; {digest}"
             f"{len(scen.steps)} steps, {sum(data['measurements_per_step'])} line measurements, "
             f"{len(scen.truth.landmarks)} ground-truth landmarks"
             f"{'' if has_truth else ', no true poses (trajectory errors not scored)'}.", ""]
    if scen.truth.landmarks:
        lines += ["Map:", "", table(sums, COLUMNS), "", COUNTS_NOTE, ""]
    traj = {b: s for b, s in sums.items() if "ate_pos_m" in s}
    if traj:
        lines += [f"Trajectory ({TRAJ_NOTE}):", "", table(traj, TRAJ_COLUMNS), ""]
    for fname, caption in figs.get("steps", []):
        lines += [f"![{caption}]({fname})", "", f"*{caption}*", ""]
    write_text(out / "steps.csv", _steps_csv(timed))
    write_report(out, "\n".join(lines))
    write_json(out / "results.json", res)
    return timed
