"""Markdown reports of arena experiments (one seed, or many seeds aggregated)."""

from __future__ import annotations

from typing import Any

import numpy as np

D_H_TEXT = (
    "Landmark error is the weighted Euclidean line distance "
    "`d_h(a, b) = min over b' in {b, twin(b)} sqrt((rho_a - rho_b')^2 + (1 m * wrap(theta_a - "
    "theta_b') / h)^2)` with h = {h} deg (an angular error of h weighs like 1 m), each map line "
    "scored against its closest ground-truth landmark (the arc: its closest tangent). "
    "`RMSE d_h` is over all map lines at a step, ghosts included. A line *represents* a landmark "
    "when d_h <= {tau} m **and** its observed extent overlaps the landmark: for a wall, the "
    "extent projected on the wall overlaps the wall segment (within {tol} m); for the arc, the "
    "tangent point of the line's closest tangent lies on the extent (within {tol} m). A clutter "
    "line that is merely near the arc's family of tangents, or on a wall's extension, "
    "represents nothing. Every back-end reports its lines' observed extents (the measured "
    "segment end points it attributed to each line); a line with no observed extent was never "
    "supported by measured points and represents nothing. *Ghosts* represent none. OSPA: "
    "cut-off {c} m, order {p}, against the landmarks measured so far."
)

TRAJ_NOTE = ("ATE and NEES over the online (filtered) estimate of every step, no alignment; "
             "'final trajectory' is the back-end's own final trajectory where it smooths; "
             "NEES 95 % bounds for one run: [0.22, 9.35]")

COLUMNS = [
    ("final_rmse_dh", "final RMSE d_h (m)", "{:.3f}"),
    ("mean_rmse_dh", "mean RMSE d_h (m)", "{:.3f}"),
    ("final_found", "landmarks found", "{}"),
    ("final_spurious", "ghosts (final)", "{}"),
    ("final_duplicates", "duplicates (final)", "{}"),
    ("mean_spurious", "ghosts (mean)", "{:.2f}"),
    ("final_lines", "map lines (final)", "{}"),
    ("final_ospa", "OSPA final (m)", "{:.3f}"),
    ("alive_fraction", "seen landmarks alive", "{:.2f}"),
    ("deaths", "deaths", "{}"),
    ("rebirths", "rebirths", "{}"),
    ("mean_time_per_step_ms", "time/step (ms)", "{:.2f}"),
]


TRAJ_COLUMNS = [
    ("ate_pos_m", "ATE position (m)", "{:.3f}"),
    ("ate_heading_deg", "ATE heading (deg)", "{:.2f}"),
    ("ate_final_trajectory_m", "ATE final trajectory (m)", "{:.3f}"),
    ("final_pos_err_m", "final position error (m)", "{:.3f}"),
    ("rpe_trans_m", "RPE/step (m)", "{:.3f}"),
    ("rpe_rot_deg", "RPE/step (deg)", "{:.2f}"),
    ("mean_nees", "mean NEES (3 dof)", "{:.2f}"),
    ("nees_in_bounds", "NEES in 95 % bounds", "{:.2f}"),
    ("mean_nis_per_dof", "mean NIS/dof", "{:.2f}"),
    ("final_rmse_dh", "map RMSE d_h final (m)", "{:.3f}"),
    ("final_lines", "map lines", "{}"),
    ("mean_time_per_step_ms", "time/step (ms)", "{:.2f}"),
]
ALL_COLUMNS = COLUMNS + [c for c in TRAJ_COLUMNS if c[0] not in {k for k, _, _ in COLUMNS}]
#: the human label (with its unit) of every summary key a table shows
LABELS = {k: label for k, label, _ in ALL_COLUMNS}

#: a sentence under every table that counts ghosts: what the three line counts are
COUNTS_NOTE = ("Map lines = landmarks found + duplicates + ghosts: a *duplicate* represents a "
               "landmark another line already represents more closely, a *ghost* represents "
               "none.")


def _fmt(v: Any, fmt: str) -> str:
    return "n/a" if v is None else fmt.format(v)


def d_h_text(ev: dict[str, Any]) -> str:
    return (D_H_TEXT.replace("{h}", f"{ev['h_deg']:g}")
            .replace("{tau}", f"{ev['match_threshold']:g}")
            .replace("{c}", f"{ev['ospa_cutoff']:g}").replace("{p}", f"{ev['ospa_order']:g}")
            .replace("{tol}", f"{ev.get('overlap_tolerance', 0.5):g}"))


def with_values(columns, summaries: list[dict[str, Any]]) -> list:
    """The ``columns`` (key, label, format) that hold a value in at least one summary (a
    column of n/a says nothing; aggregated summaries hold ``None`` or a ``{"mean": ...}``)."""
    def has(v):
        return v is not None and not (isinstance(v, dict) and v.get("mean") is None) and not (
            isinstance(v, float) and not np.isfinite(v))
    return [c for c in columns if any(has(s.get(c[0])) for s in summaries)]


def table(summaries: dict[str, dict[str, Any]], columns=COLUMNS) -> str:
    """A Markdown table, one row per back-end, of the ``columns`` that hold a value."""
    columns = with_values(columns, list(summaries.values()))
    head = "| back-end | " + " | ".join(c[1] for c in columns) + " |"
    sep = "|---" * (len(columns) + 1) + "|"
    rows = [f"| {b} | " + " | ".join(_fmt(s.get(k), f) for k, _, f in columns) + " |"
            for b, s in summaries.items()]
    return "\n".join([head, sep, *rows])


def single_findings(res: dict[str, Any]) -> list[str]:
    """The thesis's claims checked on this seed (only when both kf and phd ran)."""
    out = []
    conds = res["conditions"]
    low, heavy = conds.get("low_noise"), conds.get("heavy_noise")
    if low and {"kf", "phd"} <= set(low["backends"]):
        k, p = low["backends"]["kf"]["summary"], low["backends"]["phd"]["summary"]
        holds = (k["mean_rmse_dh"] or np.inf) < (p["mean_rmse_dh"] or np.inf)
        out.append(f"- Low noise, KF more accurate than GM-PHD (mean RMSE d_h): "
                   f"**{'holds' if holds else 'does not hold'}** "
                   f"(KF {_fmt(k['mean_rmse_dh'], '{:.3f}')} m, "
                   f"PHD {_fmt(p['mean_rmse_dh'], '{:.3f}')} m).")
        out.append(f"- Low noise, KF keeps every seen landmark: alive fraction "
                   f"{_fmt(k['alive_fraction'], '{:.2f}')}, {k['deaths']} deaths; GM-PHD: alive "
                   f"fraction {_fmt(p['alive_fraction'], '{:.2f}')}, {p['deaths']} deaths and "
                   f"{p['rebirths']} rebirths.")
    if heavy and {"kf", "phd"} <= set(heavy["backends"]):
        k, p = heavy["backends"]["kf"]["summary"], heavy["backends"]["phd"]["summary"]
        out.append(f"- Heavy noise and clutter: GM-PHD finds {p['final_found']} of "
                   f"{p['n_landmarks']} walls with "
                   f"{p['final_spurious']} ghosts at the end; the KF map holds "
                   f"{k['final_lines']} lines of which {k['final_spurious']} are ghosts and "
                   f"{k.get('final_duplicates', 'n/a')} duplicates.")
    return out


def single_report(res: dict[str, Any], figures: dict[str, list[tuple[str, str]]]) -> str:
    cfg = res["config"]
    lines = [
        f"# linesam arena comparison (seed {res['seed']})",
        "",
        f"linesam {res['linesam_version']}; dataset `arena` (simulated five-wall arena, "
        f"{cfg['arena']['path']['steps']} steps); configuration digest `{res['config_digest']}`.",
        "",
        d_h_text(cfg["evaluation"]),
        "",
    ]
    findings = single_findings(res)
    if findings:
        lines += ["## The thesis's findings on this seed", "", *findings, ""]
    for cond, data in res["conditions"].items():
        c = cfg["conditions"][cond]
        lines += [
            f"## Condition `{cond}`",
            "",
            f"Sonar noise std {c.get('noise_std')} (m, deg), clutter rate "
            f"{c.get('clutter_rate')} lines/step; "
            f"{sum(data['measurements_per_step'])} measurements in all.",
            "",
            "Map:",
            "",
            table({b: d["summary"] for b, d in data["backends"].items()}),
            "",
            COUNTS_NOTE,
            "",
            *([f"Trajectory (pose-estimating back-ends; {TRAJ_NOTE}):", "",
               table({b: d["summary"] for b, d in data["backends"].items()
                      if "ate_pos_m" in d["summary"]}, TRAJ_COLUMNS), ""]
              if any("ate_pos_m" in d["summary"] for d in data["backends"].values()) else []),
            *[f"**Warning** ({b}): {v}" + "\n" for b, d in data["backends"].items()
              for k, v in d["summary"].items() if "warning" in k],
            "Mean over steps of the RMSE d_h (m) of the lines associated with each landmark: "
            + "; ".join(f"{b}: " + ", ".join(f"{k}: {_fmt(v, '{:.3f}')}" for k, v in
                                             d["summary"]["mean_rmse_by_landmark"].items())
                        for b, d in data["backends"].items()) + ".",
            "",
        ]
        for fname, caption in figures.get(cond, []):
            lines += [f"![{caption}]({fname})", "", f"*{caption}*", ""]
    return "\n".join(lines)


def aggregate_report(agg: dict[str, Any], figures: dict[str, list[tuple[str, str]]]) -> str:
    lines = [
        f"# linesam arena comparison over {agg['n_seeds']} seeds ({agg['seeds_label']})",
        "",
        f"linesam {agg['linesam_version']}; configuration digest `{agg['config_digest']}`. "
        "Each seed's full result is in `runs/`; `summary.csv` holds one row per seed, condition "
        "and back-end. Values are mean ± standard deviation over seeds [min, max].",
        "",
        d_h_text(agg["config"]["evaluation"]),
        "",
    ]
    if agg.get("findings"):
        lines += ["## The thesis's findings over seeds", "", *agg["findings"], ""]
    for cond, per_backend in agg["conditions"].items():
        lines += [f"## Condition `{cond}`", ""]
        pose = {b: st for b, st in per_backend.items() if st.get("ate_pos_m")}
        for title, columns, backends in (("Map", COLUMNS, per_backend),
                                          ("Trajectory", TRAJ_COLUMNS, pose)):
            if not backends:
                continue
            lines += _agg_table(title, columns, backends)
        lines.append("Mean RMSE d_h (m) of the lines associated with each landmark, mean over "
                     "seeds: " + "; ".join(
                         f"{b}: " + ", ".join(
                             f"{k}: {'n/a' if v is None else format(v['mean'], '.3f')}"
                             for k, v in st["mean_rmse_by_landmark"].items())
                         for b, st in per_backend.items()) + ".")
        lines.append("")
        for fname, caption in figures.get(cond, []):
            lines += [f"![{caption}]({fname})", "", f"*{caption}*", ""]
    return "\n".join(lines)


def _agg_table(title, columns, per_backend) -> list[str]:
    columns = with_values(columns, list(per_backend.values()))
    lines = [f"{title}:", "", "| back-end | " + " | ".join(c[1] for c in columns) + " |",
             "|---" * (len(columns) + 1) + "|"]
    for b, stats in per_backend.items():
        cells = []
        for k, _, f in columns:
            s = stats.get(k)
            if s is None or s["mean"] is None:
                cells.append("n/a")
                continue
            mean = f"{s['mean']:.2f}" if f == "{}" else f.format(s["mean"])
            cells.append(f"{mean} ± {s['std']:.2f} [{s['min']:.3g}, {s['max']:.3g}]")
        lines.append(f"| {b} | " + " | ".join(cells) + " |")
    lines.append("")
    if any(k == "final_spurious" for k, _, _ in columns):
        lines += [COUNTS_NOTE, ""]
    return lines
