"""Figures and the Markdown report of a marina run."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from linesam.evaluation.marina import MarinaEvaluation, results_document
from linesam.geometry.lines import direction, foot_point
from linesam.io import save_figure, write_json
from linesam.report import figures as F
from linesam.report.html import write_report
from linesam.report.outputs import export_estimates
from linesam.report.tables import COUNTS_NOTE, with_values


def _draw_line(ax, line, centre, half, **kw):
    p0 = foot_point(line)
    d = direction(line[1])
    s0 = float((np.asarray(centre) - p0) @ d)
    seg = np.array([p0 + (s0 - half) * d, p0 + (s0 + half) * d])
    ax.plot(seg[:, 0], seg[:, 1], **kw)


def _walls(ax, walls, label=True) -> None:
    if walls is None:
        return
    for k, w in enumerate(walls):
        ax.plot(w[:, 0], w[:, 1], "-", color="0.7", lw=1.2,
                label="walls (SYNTHETIC)" if k == 0 and label else None)


def scan_figure(k: int, pts: np.ndarray, w: np.ndarray, lines: np.ndarray, path: Path) -> None:
    """One scan in the vehicle frame [m]: the returns ``pts`` (P, 2) coloured by echo
    intensity ``w`` (P,), the extracted ``lines`` (L, 2; rho [m], theta [rad]) and the
    vehicle; the title is the figure's, over the axes and the colour bar together."""
    fig, ax = plt.subplots(figsize=(6.5, 6))
    sc = ax.scatter(pts[:, 0], pts[:, 1], c=w, s=4, cmap="viridis")
    fig.colorbar(sc, ax=ax, label="echo intensity (counts, 0-255)")
    for j, z in enumerate(lines):
        _draw_line(ax, z, (0.0, 0.0), 25.0, color="r", lw=1.5,
                   label="extracted lines" if j == 0 else None)
    ax.plot(0, 0, "k^", ms=8, ls="none", label="vehicle")
    ax.set_aspect("equal")
    lim = max(10.0, float(np.abs(pts).max()) if len(pts) else 10.0)
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_xlabel("x vehicle (m)")
    ax.set_ylabel("y vehicle (m)")
    ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2)
    fig.suptitle(f"Returns of the half-turn buffer at step {k}\nand the lines extracted")
    save_figure(fig, path)


def figures(run, fe, walls, out: Path) -> list[tuple[str, str]]:
    """Every marina figure into ``out`` (the run, the front-end's statistics with its kept
    scans, the synthetic walls or ``None``); returns (file, caption) for the report."""
    figs = []
    steps = run.scenario.steps
    ref = np.array([s.true_pose for s in steps])
    t = np.array([s.time for s in steps]) - steps[0].time
    poses = F.pose_backends(run)
    # one panel per pose back-end (dead reckoning in each, not a panel of its own, unless it
    # is the only one): nothing drawn under another back-end's series
    panels = {k: v for k, v in poses.items() if k != "dr"} or poses
    dr = poses.get("dr") if "dr" not in panels else None
    n = max(1, len(panels))
    cols = min(4, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 5.6 * rows + 0.6),
                             squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[n:]:
        ax.remove()
    for ax, (name, br) in zip(axes.ravel(), panels.items(), strict=False):
        _walls(ax, walls)
        ax.plot(ref[:, 0], ref[:, 1], zorder=3, **{**F.TRUTH_STYLE, "label": "DGPS"})
        if dr is not None:
            q = np.array([e.pose for e in dr.estimates])
            ax.plot(q[:, 0], q[:, 1], zorder=2, **F.DR_STYLE)
        p = np.array([e.pose for e in br.estimates])
        ax.plot(p[:, 0], p[:, 1], zorder=4, **{**F.ONLINE_STYLE, "lw": 1.1})
        sm = br.result.smoothed_trajectory if br.result is not None else None
        if sm is not None:
            ax.plot(sm[:, 0], sm[:, 1], zorder=5, **{**F.SMOOTHED_STYLE, "lw": 1.6})
        ax.set_aspect("equal")
        ax.set_title(name)
        ax.set_xlabel("East (m)")
        ax.set_ylabel("North (m)")
        ax.tick_params(labelbottom=True, labelleft=True, labelsize=7)
    F.figure_legend(fig, axes.ravel()[:n], ncol=5)
    fig.suptitle("Trajectories against DGPS over the (synthetic) wall map, one panel per "
                 "back-end")
    fig.tight_layout()
    save_figure(fig, out / "fig_marina_trajectories.png")
    figs.append(("fig_marina_trajectories.png", "Trajectories against DGPS (black dashed), "
                 "one panel per back-end: dead reckoning (grey dotted), the online estimate "
                 "(blue) and, for the smoothers, the final smoothed trajectory (red dotted)."))
    n_err = max(1, len(poses))  # every pose back-end, dead reckoning too
    fig, axes = plt.subplots(n_err, 1, figsize=(8, 1.6 * n_err + 0.8), sharex=True,
                             squeeze=False)
    for i, (ax, (name, br)) in enumerate(zip(axes[:, 0], poses.items(), strict=False)):
        color, _ = F.style(name, i + 2)
        ax.plot(t, [r["pos_err"] for r in br.steps], "-", color=color, lw=1,
                label=f"{name} online")
        sm = br.result.smoothed_trajectory if br.result is not None else None
        if sm is not None:
            ax.plot(t, np.hypot(*(sm[:, :2] - ref[:, :2]).T), ":", color="tab:red", lw=1.4,
                    label=f"{name} smoothed (final)")
        ax.set_ylabel("error (m)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("mission time (s)")
    fig.suptitle("Raw position error against DGPS (no alignment), one panel per back-end")
    save_figure(fig, out / "fig_marina_error.png")
    figs.append(("fig_marina_error.png", "Raw position error against DGPS over time, one "
                 "panel per back-end (online solid, smoothed final trajectory red dotted)."))
    maps = {name: br for name, br in run.backends.items()
            if name not in poses and br.steps and "found" in br.steps[0]}
    if maps:
        fig, ax = plt.subplots(figsize=(8, 3.2))
        for i, (name, br) in enumerate(maps.items()):
            color, _ = F.style(name, i + 2)
            ls = ("-", "--", "-.", ":")[i % 4]
            ax.plot(t, [r["found"] for r in br.steps], ls, color=color, lw=1.2,
                    label=f"{name}: walls found")
        ax.set_xlabel("mission time (s)")
        ax.set_ylabel("walls found (count)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
        ax.set_title("Mapping with the DGPS poses: walls in the map over time")
        save_figure(fig, out / "fig_marina_walls_found.png")
        figs.append(("fig_marina_walls_found.png", "Walls found over time by the mapping "
                     "back-ends (DGPS poses): kf, the field-of-view-aware GM-PHD and the "
                     "constant-p_D GM-PHD."))
    F.final_maps(run, out / "fig_marina_final_maps.png",
                 "Final maps over the (synthetic) walls, one panel per back-end" if walls
                 is not None else "Final maps, one panel per back-end", walls,
                 ("East (m)", "North (m)"), cols=4, noun="walls", panel=(3.3, 5.0),
                 path_label="DGPS track", numbers=False)
    figs.append(("fig_marina_final_maps.png", "Each back-end's final map, one panel per "
                 "back-end: every line drawn as its observed segment over the true walls and "
                 "the DGPS track; lines representing a wall solid blue, duplicates "
                 "dash-dotted purple, ghosts dashed red (pose back-ends map in their own "
                 "estimated frame)."))
    if fe.scans:
        k, pts, w, lines = fe.scans[0]
        scan_figure(k, pts, w, lines.z, out / "fig_marina_scan.png")
        figs.append(("fig_marina_scan.png", f"Accumulated sonar returns of one scan (step {k}, "
                     "vehicle frame, motion-corrected) with the extracted lines in red."))
    return figs


def map_explanations(res: dict[str, Any]) -> list[str]:
    """One sentence per back-end whose map is empty or lost most of its walls: what died and
    why, from its per-step scores."""
    out = []
    # a map that finds less than half of the best back-end's walls has failed too
    best = max([d["summary"].get("final_found") or 0 for d in res["backends"].values()] + [0])
    for name, d in res["backends"].items():
        s, rows = d["summary"], d["steps"]
        if name == "dr":
            out.append("dr: dead reckoning builds no map (by design), so its map is empty.")
            continue
        if not rows or "found" not in rows[0]:
            continue
        found = np.array([r["found"] for r in rows])
        lines = np.array([r["n_lines"] for r in rows])
        k = int(np.argmax(found))
        final = int(found[-1])
        if final >= 0.8 * found.max() and lines[-1] > 0 and final >= 0.5 * best:
            continue
        what = (f"{name}: its final map has {int(lines[-1])} lines ({final} walls found, "
                f"against {best} for the best map), after at most {int(found.max())} walls "
                f"(step {rows[k]['step']})")
        if name.startswith("phd"):
            why = ("the GM-PHD multiplies every component the update counts as detectable "
                   "but not re-detected by (1 - p_D); ")
            if name == "phd_const_pd":
                why += ("with the thesis's constant p_D every wall is 'detectable' at every "
                        "update, while a scanning sonar re-detects a wall at most once per "
                        "head turn, so each wall's weight falls below the extraction threshold "
                        "between two looks and it leaves the map")
            else:
                why += ("walls missed in consecutive head turns (the voting front-end extracts "
                        "a wall in 50-85 % of the turns that see it) decay")
            out.append(f"{what}: {why}.")
        elif lines[-1] == 0:
            out.append(f"{what}: it lost every line.")
        else:
            out.append(f"{what}: walls were lost or merged into wrong lines "
                       f"({int(s.get('final_spurious', 0))} spurious lines at the end).")
    return out


COLS = [
    ("online_ate_raw_m", "ATE raw (m)", "{:.2f}"),
    ("online_ate_aligned_m", "ATE SE(2)-aligned (m)", "{:.2f}"),
    ("online_final_err_raw_m", "final error raw (m)", "{:.2f}"),
    ("online_error_per_10m_pct", "error per 10 m (%)", "{:.1f}"),
    ("final_ate_raw_m", "final-trajectory ATE raw (m)", "{:.2f}"),
    ("final_ate_aligned_m", "final-trajectory ATE aligned (m)", "{:.2f}"),
    ("mean_nees", "mean NEES", "{:.1f}"),
    ("final_rmse_dh", "map RMSE d_h (m)", "{:.2f}"),
    ("final_found", "walls found", "{}"),
    ("final_duplicates", "duplicates", "{}"),
    ("final_spurious", "ghosts", "{}"),
    ("final_lines", "map lines", "{}"),
    ("mean_time_per_step_ms", "time/step (ms)", "{:.2f}"),
    ("real_time_factor", "real-time factor", "{:.0f}"),
]


def _f(v, fmt):
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else fmt.format(v)


#: the columns that score a map against the walls (meaningless without a wall map)
_MAP_SCORES = ("final_rmse_dh", "final_found", "final_duplicates", "final_spurious")


def report(res: dict[str, Any], figs) -> str:
    """The marina ``report.md`` from the results ``res`` and the figures ``figs`` (file,
    caption). Map scores (walls found, duplicates, ghosts) are shown only against a wall map
    (a simulated sonar); columns without a value are dropped."""
    fe = res["front_end"]
    scored = "SYNTHETIC" in res["sonar"]
    cols = with_values([c for c in COLS if scored or c[0] not in _MAP_SCORES],
                       [d["summary"] for d in res["backends"].values()])
    lines = [
        "# linesam: St. Pere Pescador marina"
        + (" (SYNTHETIC mission)" if "SYNTHETIC" in res.get("navigation", "") else ""),
        "",
        *([f"Navigation logs: **{res['navigation']}**.", ""]
          if "SYNTHETIC" in res.get("navigation", "") else []),
        f"Sonar: **{res['sonar']}**. {res['steps']} steps over {res['mission_s']:.0f} s of "
        "mission. Trajectory errors are against DGPS at the step times: *raw* in the map frame "
        "(every back-end starts at the first DGPS fix with the MTi heading), *aligned* after the "
        "least-squares SE(2) alignment onto DGPS. 'final-trajectory' is a smoother's own final "
        "trajectory. kf and phd map with the DGPS poses (no trajectory of their own).",
        "",
        f"Front-end: {fe['beams']} beams, {fe['returns']} returns, {fe['lines']} lines in "
        f"{fe['seconds']:.1f} s ({fe['beams_per_s']:.0f} beams/s, real-time factor "
        f"{fe['real_time_factor']:.0f}).",
        "",
        "| back-end | " + " | ".join(c[1] for c in cols) + " |",
        "|---" * (len(cols) + 1) + "|",
    ]
    for b, d in res["backends"].items():
        s = d["summary"]
        lines.append(f"| {b} | " + " | ".join(_f(s.get(k), f) for k, _, f in cols) + " |")
    if scored:
        lines += ["", COUNTS_NOTE.replace("landmark", "wall")]
    drs = res["backends"].get("dr", {}).get("summary", {})
    for key, what in (("online_ate_raw_m", "raw ATE"), ("online_ate_aligned_m", "aligned ATE")):
        if drs.get(key) is None:
            continue
        worse = [b for b, d in res["backends"].items()
                 if d["summary"].get(key) is not None and b != "dr"
                 and d["summary"][key] >= drs[key]]
        lines += ["", (f"Every SLAM back-end beats dead reckoning ({what}, {drs[key]:.2f} m)."
                       if not worse else f"Not better than dead reckoning ({what} "
                       f"{drs[key]:.2f} m): {', '.join(worse)}.")]
    expl = map_explanations(res)
    if expl:
        lines += ["", "Empty or failed maps:", ""] + [f"- {e}" for e in expl]
    kf = res["backends"].get("kf", {}).get("summary", {})
    phd = res["backends"].get("phd", {}).get("summary", {})
    const = res["backends"].get("phd_const_pd", {}).get("summary", {})
    if kf and phd:
        ghosts = phd["final_spurious"] / max(phd["final_lines"], 1)
        lines += ["", f"GM-PHD with the scanning sonar's field of view (p_D only inside the "
                  f"sector swept since the last update, per head turn): {phd['final_found']} "
                  f"walls, {100 * phd['final_found'] / max(kf['final_found'], 1):.0f} % of the "
                  f"{kf['final_found']} that kf finds with the same poses, "
                  f"{phd['final_spurious']} spurious of {phd['final_lines']} lines "
                  f"({100 * ghosts:.0f} % ghosts)"
                  + (f"; the thesis's constant p_D with the same settings: "
                     f"{const['final_found']} walls." if const else ".")]
    if "SYNTHETIC" in res["sonar"]:
        track = "synthetic" if "SYNTHETIC" in res.get("navigation", "") else "recorded"
        lines += ["", "The wall map and the sonar log are SYNTHETIC (simulated along the "
                  f"{track} trajectory); map errors are against that synthetic map."]
    lines += ["", "Log lines parsed: " + "; ".join(
        f"{k}: {v['data']} data, {v['comments']} comment, {v['blank']} blank"
        + (f" ({v['invalid_bottom']} rows with invalid bottom velocity, {v['invalid_water']} "
           "with invalid water velocity, kept and flagged)" if "invalid_bottom" in v else "")
        for k, v in res["log_lines"].items()) + ".", ""]
    for fname, cap in figs:
        lines += [f"![{cap}]({fname})", "", f"*{cap}*", ""]
    return "\n".join(lines)


def write_marina(ev: MarinaEvaluation, out: Path) -> dict[str, Any]:
    """A marina run's outputs (:func:`linesam.evaluation.marina.evaluate_marina`): figures,
    exported estimates, ``report.md`` and ``results.json`` (last) in ``out``; returns the
    results with their timings."""
    figs = figures(ev.run, ev.front_end, ev.walls, out)
    export_estimates({"marina": ev.run}, out)
    write_report(out, report(ev.result, figs))
    write_json(out / "results.json", results_document(ev.result))
    return ev.result


def make_wall_map(nav: Path, out_json: Path, figure: Path | None = None) -> dict[str, Any]:
    """Regenerate the synthetic wall map from the DGPS track in ``nav``: the JSON document
    (``out_json``, written atomically) and, optionally, a figure of the walls over the track."""
    from linesam.evaluation.marina import wall_map

    walls, track, doc = wall_map(nav)
    if figure is not None:
        n_piers = doc["parameters"]["n_piers"]
        fig, ax = plt.subplots(figsize=(6.5, 9))
        ax.plot(track[:, 0], track[:, 1], "-", color="tab:blue", lw=1, label="DGPS track")
        for k, w in enumerate(walls):
            pier = k >= len(walls) - n_piers
            ax.plot(w[:, 0], w[:, 1], "-", color="tab:red" if pier else "k", lw=2,
                    label=("piers" if pier else "walls (SYNTHETIC)")
                    if k in (0, len(walls) - n_piers) else None)
        ax.set_aspect("equal")
        ax.set_xlabel("East (m)")
        ax.set_ylabel("North (m)")
        ax.set_title(f"Synthetic marina: {len(walls)} walls around the free water of the track")
        ax.legend(fontsize=8, loc="upper right", bbox_to_anchor=(1.0, -0.06), ncol=3)
        save_figure(fig, figure)
    write_json(out_json, doc)
    return {"walls": len(walls), "json": str(out_json),
            "figure": str(figure) if figure is not None else None}
