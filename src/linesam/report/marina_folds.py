"""The report of ``linesam marina-folds`` (linesam.evaluation.marina_folds): the two-fold table
(per back-end, each half scored with the other half's fitted settings and with the in-sample
whole-mission settings), the fitted values against the in-sample ones, the fitting grids, and
one figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from linesam.evaluation.marina_folds import FOLDS, MOUNTING_KEYS, FoldsResult
from linesam.io import save_figure, write_json, write_text
from linesam.report.marina import write_marina

FIGURE = "fig_marina_folds.png"


def _num(v: Any, fmt: str) -> str:
    if v is None or (isinstance(v, float) and not np.isfinite(v)):
        return "n/a"
    return format(v, fmt)


def _window_text(score: dict[str, Any]) -> str:
    a, b = score["window"]["mission_s"]
    return f"mission seconds {a:.0f}-{b:.0f}, {score['steps']} steps"


def scores_table(res: dict[str, Any], half: str) -> list[str]:
    """Markdown rows: per back-end, the ``half`` scored with the fold's and the in-sample
    settings."""
    fold, ins = res["scores"][f"{half}/fold"], res["scores"][f"{half}/in-sample"]
    rows = ["| back-end | aligned ATE (m) fold | in-sample | mean NEES fold | in-sample | "
            "walls found fold | in-sample | ghosts fold | in-sample |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name in fold["backends"]:
        f, s = fold["backends"][name], ins["backends"].get(name, {})
        cells = []
        for key, fmt in (("ate_aligned_m", ".2f"), ("mean_nees", ".1f"),
                         ("walls_found", "d"), ("ghosts", "d")):
            cells += [_num(f.get(key), fmt), _num(s.get(key), fmt)]
        rows.append(f"| {name} | " + " | ".join(cells) + " |")
    return rows


def comparison(res: dict[str, Any], half: str) -> str:
    """One sentence: on ``half``, how the fold's aligned ATE compares with the in-sample one
    per pose back-end, and whether both runs saw the same simulated sonar log."""
    fold, ins = res["scores"][f"{half}/fold"], res["scores"][f"{half}/in-sample"]
    d = {n: f["ate_aligned_m"] - ins["backends"][n]["ate_aligned_m"]
         for n, f in fold["backends"].items()
         if f.get("ate_aligned_m") is not None
         and ins["backends"].get(n, {}).get("ate_aligned_m") is not None}
    same = fold["sonar_log_sha256"] == ins["sonar_log_sha256"]
    if not d:
        return ""
    worse = sorted(n for n, v in d.items() if v > 0.005)
    better = sorted(n for n, v in d.items() if v < -0.005)
    return (f"Aligned ATE out of sample minus in-sample: mean {np.mean(list(d.values())):+.2f} m "
            f"over {len(d)} pose back-ends (range {min(d.values()):+.2f} to "
            f"{max(d.values()):+.2f} m); higher for {', '.join(worse) or 'none'}, lower for "
            f"{', '.join(better) or 'none'} (|change| <= 0.005 m counted as equal). Both runs "
            f"of this half {'saw the same' if same else 'saw DIFFERENT'} simulated sonar log "
            f"(sha256 {fold['sonar_log_sha256'][:12]}"
            f"{'' if same else ' / ' + ins['sonar_log_sha256'][:12]}).")


def fitted_table(res: dict[str, Any]) -> list[str]:
    """Markdown rows: each fitted value per fold against the in-sample default and the same
    mounting fit on the whole mission."""
    f1, f2 = (res["fits"][h] for h, _ in FOLDS)
    ins, whole = res["in_sample"], res["whole_mission_fit"]
    rows = [f"| setting | fitted on the {FOLDS[0][0]} (fold 1) | fitted on the {FOLDS[1][0]} "
            "(fold 2) | in-sample default | same fit on the whole mission |",
            "|---|---|---|---|---|"]

    def fmt(v: Any) -> str:
        return str(v).lower() if isinstance(v, bool) else (f"{v:.3f}" if isinstance(v, float)
                                                           else str(v))

    for k in MOUNTING_KEYS:
        rows.append(f"| mounting {k} | {fmt(f1['mounting'][k])} | {fmt(f2['mounting'][k])} | "
                    f"{fmt(ins['mounting'][k])} | {fmt(whole[k])} |")
    rows.append(f"| dead-reckoning RMSE on the fitting span (m) | "
                f"{fmt(f1['mounting_fit']['dr_rmse_m'])} | {fmt(f2['mounting_fit']['dr_rmse_m'])}"
                f" | n/a | {fmt(whole['dr_rmse_m'])} |")
    for k, label in (("p_detect", "phd / rbphd p_detect"), ("join_method", "submap join_method"),
                     ("curvature_inflation", "submap curvature_inflation")):
        rows.append(f"| {label} | {fmt(f1[k])} | {fmt(f2[k])} | {fmt(ins[k])} | n/a |")
    return rows


def grid_tables(fit: dict[str, Any]) -> list[str]:
    phd = ["| p_detect | walls found | ghosts |", "|---|---|---|"]
    phd += [f"| {r['p_detect']:g} | {r['walls_found']:.1f} | {r['ghosts']:.1f} |"
            for r in fit["phd_grid"]]
    curv = sorted({r["curvature_inflation"] for r in fit["submap_grid"]})
    sub = ["| join_method | " + " | ".join(f"curvature_inflation {c:g}" for c in curv) + " |",
           "|---" * (len(curv) + 1) + "|"]
    for j in dict.fromkeys(r["join_method"] for r in fit["submap_grid"]):
        by = {r["curvature_inflation"]: r["ate_aligned_m"] for r in fit["submap_grid"]
              if r["join_method"] == j}
        sub.append(f"| {j} | " + " | ".join(_num(by[c], ".2f") for c in curv) + " |")
    return phd + [""] + sub


def folds_figure(res: dict[str, Any], path: Path) -> None:
    """Aligned ATE [m] of each pose back-end and walls found [count] of each back-end, per
    scored half, fold against in-sample settings."""
    halves = [h for _, h in FOLDS]
    names = list(res["scores"][f"{halves[0]}/fold"]["backends"])
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.2))
    series = [(h, k) for h in halves for k in ("fold", "in-sample")]
    width = 0.8 / len(series)
    colors = {"fold": ("tab:blue", "tab:orange"), "in-sample": ("lightsteelblue", "navajowhite")}
    for ax, key, unit in ((axes[0], "ate_aligned_m", "aligned ATE (m)"),
                          (axes[1], "walls_found", "walls found (count)")):
        shown = [n for n in names if any(
            res["scores"][f"{h}/{k}"]["backends"].get(n, {}).get(key) is not None
            for h, k in series)]
        x = np.arange(len(shown))
        for i, (h, k) in enumerate(series):
            v = [res["scores"][f"{h}/{k}"]["backends"].get(n, {}).get(key) for n in shown]
            v = [np.nan if a is None else a for a in v]
            ax.bar(x + (i - (len(series) - 1) / 2) * width, v, width,
                   color=colors[k][halves.index(h)],
                   label=f"{h} scored, {'other half' if k == 'fold' else 'whole-mission'} "
                         f"settings")
        ax.set_xticks(x, shown, rotation=30, fontsize=8)
        ax.set_xlabel("back-end")
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    axes[0].set_title("Trajectory error against DGPS (SE(2)-aligned)")
    axes[1].set_title("Walls of the synthetic map found (final map)")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="upper center", bbox_to_anchor=(0.5, 0.0), ncol=2,
               fontsize=8)
    fig.tight_layout()
    save_figure(fig, path)


def report(res: dict[str, Any]) -> str:
    seeds = ", ".join(map(str, res["config"]["fit_seeds"]))
    lines = [
        "# linesam: the marina out of sample (two folds by time)", "",
        "Every marina default that was chosen by looking at results on this one mission "
        "(the mounting and the odometry walk against the DGPS that scores the trajectories, "
        "the PHD p_detect by walls found, the sub-map join method and curvature model error "
        "by aligned ATE) fitted again on one half of the mission only and scored on the other "
        f"half (`linesam.evaluation.marina_folds`). Fitting runs: simulated sonar on tuning "
        f"seed(s) {seeds}; scoring runs: evaluation sonar seed {res['score_seed']}. "
        "*In-sample* = today's whole-mission defaults scored on the same half (the same "
        "simulated sonar log: every run of a half shares the whole-mission compass offset as "
        "its reference heading and simulated world). The sonar log and the wall map are "
        "SYNTHETIC (simulated along the recorded trajectory).", "",
        "Halves: the span that the navigation logs and the sonar beam times all cover, split at "
        "its midpoint; each run starts at "
        "the DGPS position at the start of its half (the first DVL / MTi / DGPS rows in it) and "
        "every metric is over its half's steps only. ghosts = map lines that represent no "
        "wall; mean NEES = the pose NEES (3 dof) averaged over steps; kf and phd map with the "
        "DGPS poses (no trajectory).", ""]
    for i, (fit_half, score_half) in enumerate(FOLDS, start=1):
        sc = res["scores"][f"{score_half}/fold"]
        lines += [f"## Fold {i}: fitted on the {fit_half}, scored on the {score_half}", "",
                  f"Scored: {_window_text(sc)}; settings `{res['fits'][fit_half]['toml']}` "
                  f"(configuration digest of the scoring run `{sc['config_digest']}`, "
                  f"in-sample run `{res['scores'][f'{score_half}/in-sample']['config_digest']}`"
                  ").", "", *scores_table(res, score_half), "", comparison(res, score_half),
                  ""]
    lines += ["## Fitted values against the in-sample values", "", *fitted_table(res), "",
              "The last column is the same mounting fit (`linesam marina-mounting`) on the whole "
              "mission: the in-sample position_walk_std 0.15 m/sqrt(s) came from another "
              "analysis (the steps' odometry error against DGPS, "
              "linesam.datasets.marina.navigation), so the fold values compare with that "
              "column.", ""]
    for i, (fit_half, _) in enumerate(FOLDS, start=1):
        fit = res["fits"][fit_half]
        lines += [f"### Fold {i} fitting grids ({fit_half}, tuning sonar seed(s) {seeds})", "",
                  "PHD (p_survival 1): walls found and ghosts at the end of the half; sub-map: "
                  "online aligned ATE (m).", "", *grid_tables(fit), ""]
    lines += [f"![Aligned ATE and walls found per back-end, each half scored with the other "
              f"half's settings and with the whole-mission settings.]({FIGURE})", "",
              "*Aligned ATE (left) and walls found (right) per back-end: each half scored with "
              "the settings fitted on the other half (dark) and with the whole-mission "
              "in-sample settings (light).*", ""]
    return "\n".join(lines)


def write_folds(fr: FoldsResult, out: Path) -> dict[str, Any]:
    """Each scoring run's own outputs (``linesam marina``'s, in its subfolder), the figure,
    ``report.md`` and ``folds.json`` (last) in ``out``."""
    for (half, kind), ev in fr.runs.items():
        write_marina(ev, out / f"score-{half}-{kind}")
    folds_figure(fr.result, out / FIGURE)
    write_text(out / "report.md", report(fr.result))
    write_json(out / "folds.json", fr.result)
    return fr.result
