"""``linesam attention`` outputs from the per-seed results: ``attention.json``, figures,
``report.md``.

The seeds are run by :mod:`linesam.evaluation.attention` (one JSON file per seed under
``runs/``, reused when its config digest matches; the first seed re-run in the main process
with its decisions kept, for the salience maps); nothing here runs a back-end. Figures (PNG):
the salience map over the arena at a few steps, the pan per step, and the ATE and walls-found
distributions per policy. Every number in the report is computed from the saved per-seed
results; the paired comparisons list every policy and every metric.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from linesam.datasets.marina.synthetic import mission_label
from linesam.evaluation.attention import (
    GOAL,
    MARINA_BASELINE,
    MARINA_METRICS,
    METRICS,
    MISSION_GOAL,
    AttentionExperiment,
    LoopRun,
    MarinaAttention,
    comparisons,
    goal_check,
    mission_goal_check,
)
from linesam.geometry.transforms import transform_point_to_map
from linesam.io import save_figure, write_json
from linesam.report.html import write_report
from linesam.steps import Scenario

_POLICY_COLOURS = {"fixed": "0.35", "sweep": "tab:blue", "random": "tab:orange",
                   "salience": "tab:red", "information": "tab:green"}


def colour(p: str, i: int = 0) -> str:
    return _POLICY_COLOURS.get(p, f"C{(i + 5) % 10}")


# ----------------------------------------------------------------------------- figures


def _draw_arena(ax, truth) -> None:
    for lm in truth.landmarks:
        if lm.arc is not None:
            a = lm.arc.start + np.linspace(0, lm.arc.span, 100)
            c = np.asarray(lm.arc.centre)
            ax.plot(c[0] + lm.arc.radius * np.cos(a), c[1] + lm.arc.radius * np.sin(a),
                    "k-", lw=2)
        else:
            ax.plot(*lm.segment.T, "k-", lw=2)


def fig_salience(run, scen, steps: list[int], path: Path, policy: str) -> list[int]:
    """The salience map over the arena (map frame) at ``steps`` with the local map and the
    chosen direction; steps without a salience map (scans) are skipped."""
    steps = [k for k in steps if k in run.decisions and run.decisions[k].salience is not None]
    if not steps:
        return []
    fig, axes = plt.subplots(1, len(steps), figsize=(4.6 * len(steps), 4.4), squeeze=False)
    for ax, k in zip(axes[0], steps, strict=True):
        d = run.decisions[k]
        sal = d.salience
        pts = transform_point_to_map(d.pose, sal.points)
        vmax = float(sal.salience.max()) or 1.0
        sc = ax.scatter(pts[:, 0], pts[:, 1], c=sal.salience, s=10, cmap="viridis", vmin=0,
                        vmax=vmax, marker="s", linewidths=0)
        _draw_arena(ax, scen.truth)
        seg = transform_point_to_map(d.pose, d.local_map.segments)
        for i, s in enumerate(seg):
            ax.plot(*s.T, "-", color="tab:red", lw=2.5, alpha=0.8,
                    label="local map" if i == 0 else None)
        ax.plot(*d.pose[:2], "wo", mec="k", ms=7, label="predicted pose")
        a = d.pose[2] + d.pan
        ax.annotate("", d.pose[:2] + 4.0 * np.array([np.cos(a), np.sin(a)]), d.pose[:2],
                    arrowprops={"arrowstyle": "->", "color": "magenta", "lw": 2})
        ax.plot([], [], "-", color="magenta", lw=2, label="chosen direction")
        ax.set_aspect("equal")
        ax.set_xlim(-11, 14)
        ax.set_ylim(-10, 10)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        ax.set_title(f"{policy}, step {k}")
        fig.colorbar(sc, ax=ax, shrink=0.8, label="salience (dimensionless)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=9)
    save_figure(fig, path)
    return steps


def fig_pans(seed_res: dict[str, Any], policies: list[str], path: Path, seed: int) -> None:
    """Pan angle per step of every policy on one seed (scan steps marked)."""
    fig, axes = plt.subplots(len(policies), 1, figsize=(8, 1.6 * len(policies) + 0.6),
                             sharex=True, squeeze=False)
    for i, (ax, p) in enumerate(zip(axes[:, 0], policies, strict=True)):
        pans = np.array(seed_res[p]["pans_deg"])
        k = np.arange(len(pans))
        ax.plot(k, pans, ".-", color=colour(p, i), lw=1, ms=4, label=p)
        scan = np.array([m == "scan" for m in seed_res[p]["modes"]])
        if scan.any():
            ax.plot(k[scan], pans[scan], "kx", ms=5, label="full scan")
        ax.set_ylim(-190, 190)
        ax.set_yticks([-180, -90, 0, 90, 180])
        ax.set_ylabel("pan (°)")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    axes[-1, 0].set_xlabel("Steps")
    axes[0, 0].set_title(f"Pan angle per step (seed {seed})")
    fig.tight_layout()
    save_figure(fig, path)


def fig_distribution(per_seed: dict[str, list[dict]], key: str, label: str, unit: str,
                     path: Path) -> None:
    """Box plot per policy with every seed drawn as a point (jittered)."""
    policies = list(per_seed)
    fig, ax = plt.subplots(figsize=(1.5 * len(policies) + 2, 3.8))
    data = [np.array([r[key] for r in per_seed[p]], float) for p in policies]
    ax.boxplot(data, showfliers=False, widths=0.5)
    rng = np.random.default_rng(0)
    for i, (p, v) in enumerate(zip(policies, data, strict=True)):
        jitter = rng.uniform(-0.18, 0.18, len(v))
        ax.plot(i + 1 + jitter, v, "o", color=colour(p, i), alpha=0.6, ms=6, mec="k",
                mew=0.5, zorder=3)
    ax.set_xticks(np.arange(1, len(policies) + 1), policies)
    ax.set_xlabel("policy")
    ax.set_ylabel(f"{label} ({unit or 'count'})")
    if not unit:  # a count
        from matplotlib.ticker import MaxNLocator

        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(f"{label} over {len(data[0])} seeds")
    fig.tight_layout()
    save_figure(fig, path)


# ----------------------------------------------------------------------------- report


def _fmt(x: Any, nd: int = 3) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        if not np.isfinite(x):
            return "n/a"
        return f"{x:.2e}" if (abs(x) < 10**-nd and x != 0) else f"{x:.{nd}f}"
    return str(x)


def _comparison_row(p: str, m: str, c: dict[str, Any]) -> str:
    """One Markdown row of a paired comparison (policy, metric, medians, CI, r, W/T/L, p)."""
    ci = c.get("median_diff_ci95", [None, None])
    return (f"| {p} | {MARINA_METRICS[m][0]} | {_fmt(c['median_baseline'])} | "
            f"{_fmt(c['median_policy'])} | {_fmt(c.get('median_diff'))} "
            f"[{_fmt(ci[0])}, {_fmt(ci[1])}] | {_fmt(c.get('rank_biserial'))} | "
            f"{c.get('wins')}/{c.get('ties')}/{c.get('losses')} | {_fmt(c.get('p_value'))} |")


def report_md(data: dict[str, Any], figs: list[tuple[str, str]]) -> str:
    exp = data["config"]
    base = data.get("baseline", "fixed")
    lines = [
        f"# Sonar focus of attention on the {data['dataset']}: passive vs attentive",
        "",
        data.get("intro", ""),
        "",
        f"Back-end `{data['backend']}`, {data['n_seeds']} seeds ({data['seeds_label']}), "
        f"{data['steps']} steps per run, policies: {', '.join(data['policies'])}. "
        f"Command: `{data['command']}`.",
        "",
        "**Equal ping budget.** " + data["budget"],
        "",
        "**Pairing.** Seed *s* gives every policy the same true path and the same odometry "
        "noise; the comparisons are paired over seeds: Wilcoxon signed-rank test (two-sided, "
        "zero differences dropped), matched-pairs rank-biserial correlation r (negative: the "
        f"policy's values are mostly smaller than {base}'s), median of the paired differences "
        f"(policy - {base}) with a 95 % percentile bootstrap CI (scipy.stats.bootstrap, 2000 "
        "resamples). Every policy and every metric is listed.",
        "",
        "## The goal",
        "",
        f"Median ATE at least {GOAL['ate_reduction']:.0%} below {base}'s with p < "
        f"{GOAL['p_value']}, and walls found at least as many.",
        "",
        "| policy | median ATE change | p (ATE) | ATE goal | walls found: median (mean), "
        f"policy vs {base} | walls goal | met |",
        "|---|---|---|---|---|---|---|",
    ]
    for p, g in data["goal"].items():
        lines.append(
            f"| {p} | {_fmt(100 * g['ate_relative_change'], 1)} % | {_fmt(g['ate_p_value'])} | "
            f"{'yes' if g['ate_met'] else 'no'} | {_fmt(g['walls_median_policy'], 1)} "
            f"({_fmt(g['walls_mean_policy'], 2)}) vs {_fmt(g['walls_median_baseline'], 1)} "
            f"({_fmt(g['walls_mean_baseline'], 2)}) | {'yes' if g['walls_met'] else 'no'} | "
            f"**{'met' if g['met'] else 'NOT met'}** |")
    lines += _mission_goal_md(data)
    lines += ["", "## Per policy (median [10 %, 90 %] over seeds)", ""]
    mets = {k: MARINA_METRICS[k] for k in data.get("metric_keys", list(METRICS))}
    keys = list(mets) + ["measurements", "scan_steps", "mean_policy_ms"]
    lines.append("| policy | " + " | ".join(
        mets[k][0] + (f" [{mets[k][1]}]" if k in mets and mets[k][1] else "")
        if k in mets else {"measurements": "line measurements per run",
                              "scan_steps": "full-scan steps",
                              "mean_policy_ms": "policy time per step [ms]"}[k]
        for k in keys) + " |")
    lines.append("|---" * (len(keys) + 1) + "|")
    for p, st in data["per_policy"].items():
        cells = [f"{_fmt(st[k]['median'])} [{_fmt(st[k]['p10'])}, {_fmt(st[k]['p90'])}]"
                 for k in keys]
        lines.append(f"| {p} | " + " | ".join(cells) + " |")
    lines += ["", f"## Paired comparisons against `{base}`", "",
              f"| policy | metric | median {base} | median policy | median diff [95 % CI] | "
              f"rank-biserial r | seeds policy lower / equal / higher than {base} | "
              "Wilcoxon p |",
              "|---|---|---|---|---|---|---|---|"]
    rows = [(p, m, c) for p, comp in data["comparisons"].items() for m, c in comp.items()]
    extra = data.get("vs_sweep")
    if extra:
        shown = data.get("vs_sweep_metrics", ("ate_m", "walls_found"))
        rows_extra = [(p, m, c) for p, comp in extra.items() for m, c in comp.items()
                      if m in shown]
    lines += [_comparison_row(p, m, c) for p, m, c in rows]
    if extra:
        lines += ["", "## The attentive policies against `sweep` (context, not the goal)", "",
                  "The same paired statistics with `sweep` (continuous scanning, no estimate "
                  f"used) as the reference: how much of the gain over `{base}` the salience "
                  "map adds beyond looking around.", "",
                  "| policy | metric | median sweep | median policy | median diff [95 % CI] | "
                  "rank-biserial r | seeds policy lower / equal / higher than sweep | "
                  "Wilcoxon p |", "|---|---|---|---|---|---|---|---|"]
        lines += [_comparison_row(p, m, c) for p, m, c in rows_extra]
    lines += ["", "## Steps to the first detection of each wall (median over the seeds that "
              "detect it; detected in how many seeds)", "",
              "| policy | " + " | ".join(f"wall {k}" for k in data["first_detection_labels"])
              + " |", "|---" * (len(data["first_detection_labels"]) + 1) + "|"]
    for p, fd in data["first_detection"].items():
        lines.append(f"| {p} | " + " | ".join(
            f"{_fmt(v['median'], 1)} ({v['detected']}/{data['n_seeds']})"
            for v in fd.values()) + " |")
    lines += ["", "## Definitions", "", data["definitions"], "", "## Figures", ""]
    for f, cap in figs:
        lines += [f"![{cap}]({f})", "", cap, ""]
    lines += ["## Configuration", "", "```json", json.dumps(exp, indent=1, sort_keys=True),
              "```", ""]
    return "\n".join(lines)


def _mission_goal_md(data: dict[str, Any]) -> list[str]:
    """The whole-mission goal of issue 28 (marina, ``mission_goal`` in the data), if any."""
    mg = data.get("mission_goal")
    if not mg or not mg.get("policies"):
        return []
    base = data.get("baseline", MARINA_BASELINE)
    comp = data["comparisons"]
    out = ["", "## Issue 28: the whole mission", "",
           f"The best attentive policy (lowest median ATE) must have a median aligned ATE and "
           f"median ghost lines not above `{base}`'s and a median mean pose NEES <= "
           f"{MISSION_GOAL['nees_max']:g}. Best attentive policy: `{mg['best']}`, goal "
           f"**{'met' if mg['met'] else 'NOT met'}**. (The best policy is picked on the "
           "evaluation seeds themselves, as the goal is worded; each policy's row is listed.)",
           "", f"| policy | median ATE [m] (vs {base}) | p (ATE) | median ghosts (vs {base}) "
           f"| p (ghosts) | median mean NEES | ATE | ghosts | NEES | met |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for p, g in mg["policies"].items():
        c = comp.get(p, {})
        out.append(
            f"| {p} | {_fmt(g['ate_median'])} ({_fmt(g['ate_median_baseline'])}) | "
            f"{_fmt(c.get('ate_m', {}).get('p_value'))} | {_fmt(g['ghosts_median'], 1)} "
            f"({_fmt(g['ghosts_median_baseline'], 1)}) | "
            f"{_fmt(c.get('final_spurious', {}).get('p_value'))} | {_fmt(g['nees_median'])} | "
            + " | ".join("yes" if g[k] else "no" for k in ("ate_met", "ghosts_met", "nees_met"))
            + f" | **{'met' if g['met'] else 'NOT met'}** |")
    return out


DEFINITIONS = (
    "ATE: RMSE of the online position estimate against the true path after an SE(2) "
    "alignment (linesam.metrics.trajectory.ate). Walls found: landmarks represented by a map "
    "line within d_h 1 m at the final step (linesam.metrics.maps). Mean NEES: of the pose "
    "(3 dof) over the steps. Final pose covariance trace (m^2 + rad^2, mixed units as the "
    "back-end reports them) and log-determinant. Map entropy: sum over the final map's lines "
    "of log det of the line covariance ((rho, theta), m^2 rad^2); the Gaussian entropy up to "
    "a constant per line, so it also grows with the number of lines. Salience (thesis Sec. "
    "5.1, formulas linesam's): per grid point p and local-map segment s, "
    "w_inc = |cos(beta(p) - theta_s)|, w_ov = min(1, l_vis / l_0) with l_vis the length of s "
    "inside the view pointed at p (range, sector and incidence limit, closed form), "
    "w_d = exp(-d(p, s)^2 / (2 sigma_d^2)); S(p) = reach(p) sum_s w_inc w_ov w_d, reach = 0 "
    "beyond the pan limits, else min(1, pan rate / |turn|). Information weight (linesam's): "
    "each segment's term times the expected reduction of the pose covariance's "
    "log-determinant, 0.5 (log det P - log det(P - P J^T S^-1 J P)), S = J P J^T + "
    "J_l Sigma_l J_l^T + R, pose-landmark cross-covariances neglected (the estimate does not "
    "carry them). Full scan: an attentive policy sweeps ceil(360 deg / fov) pings when the "
    "local map is empty, nothing is salient, or the local map covers less than min_coverage "
    "of the bearings (at most once per rescan_interval steps)."
)


def _pct(v: np.ndarray) -> dict[str, float | None]:
    v = v[np.isfinite(v)]
    if v.size == 0:
        return {"median": None, "p10": None, "p90": None, "mean": None}
    return {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
            "p90": float(np.percentile(v, 90)), "mean": float(np.mean(v))}


def write_attention(exp: AttentionExperiment, policies: list[str], seeds: list[int],
                    results: list[dict[str, Any]],
                    salience: dict[str, tuple[LoopRun, Scenario]], out: Path,
                    seeds_label: str = "", command: str = "linesam attention"
                    ) -> dict[str, Any]:
    """attention.json, figures and report.md from the per-seed ``results``
    (:func:`linesam.evaluation.attention.run_seeds`) and the first seed's runs with their
    decisions (:func:`~linesam.evaluation.attention.salience_runs`); returns attention.json."""
    from linesam import __version__

    per_seed = {p: [r["policies"][p] for r in results] for p in policies}
    comp = comparisons(per_seed)
    goal = goal_check(comp, per_seed)
    from linesam.attention.policies import is_attentive

    att = [p for p in per_seed if is_attentive(p)]
    vs_sweep = comparisons({"sweep": per_seed["sweep"], **{p: per_seed[p] for p in att}},
                           "sweep") if "sweep" in per_seed and att else None
    keys = list(METRICS) + ["measurements", "scan_steps", "mean_policy_ms", "mean_backend_ms"]
    per_policy = {p: {k: _pct(np.array([r[k] for r in rows], float)) for k in keys}
                  for p, rows in per_seed.items()}
    n_lm = per_seed["fixed"][0]["n_landmarks"]
    labels = [str(i) for i in range(1, n_lm + 1)]
    first = {}
    for p, rows in per_seed.items():
        first[p] = {}
        for lab in labels:
            v = np.array([r["first_detection_step"][lab] for r in rows if
                          r["first_detection_step"][lab] is not None], float)
            first[p][lab] = {"median": float(np.median(v)) if v.size else None,
                             "detected": int(v.size)}
    sonar = exp.arena.sonar
    budget = (f"every policy pings once per step: {sonar.beams} beams over {sonar.fov_deg:g} "
              f"deg, range {sonar.max_range:g} m, the same noise and detection model; "
              f"{exp.arena.path.steps} pings per run ({exp.arena.path.steps * sonar.beams} "
              "beams); a policy chooses only the pan (limit "
              f"+-{exp.attention.pan_limit_deg:g} deg, rate {exp.attention.pan_rate_deg:g} "
              "deg per step). Full scans of the attentive policies are pings of this budget.")
    data: dict[str, Any] = {
        "linesam_version": __version__, "dataset": "arena", "backend": exp.backend,
        "policies": policies, "seeds": seeds, "n_seeds": len(seeds),
        "seeds_label": seeds_label or f"{seeds[0]}-{seeds[-1]}",
        "steps": exp.arena.path.steps, "command": command, "budget": budget,
        "config_digest": exp.digest(policies), "config": exp.to_dict(),
        "definitions": DEFINITIONS, "goal": goal, "comparisons": comp, "vs_sweep": vs_sweep,
        "per_policy": per_policy, "first_detection": first,
        "first_detection_labels": labels,
        "per_seed": {p: [{k: v for k, v in r.items()} | {"seed": s}
                         for r, s in zip(rows, seeds, strict=True)]
                     for p, rows in per_seed.items()},
    }
    # figures
    figs: list[tuple[str, str]] = []
    s0 = seeds[0]
    snap = [k for k in (5, exp.arena.path.steps // 2, exp.arena.path.steps - 1)
            if k < exp.arena.path.steps]
    for p, (run, scen) in salience.items():
        cand = [k for k in range(exp.arena.path.steps)
                if k in run.decisions and run.decisions[k].salience is not None]
        pick = sorted({min(cand, key=lambda c, t=t: abs(c - t)) for t in snap}) if cand \
            else []
        name = f"attention_salience_{p}.png"
        drawn = fig_salience(run, scen, pick, out / name, p)
        if drawn:
            figs.append((name, f"Salience map of `{p}` over the arena (seed {s0}) at steps "
                         f"{', '.join(map(str, drawn))}: grid points coloured by salience, "
                         "the local map (red), the predicted pose and the chosen "
                         "direction."))
    r0 = results[0]["policies"]
    fig_pans(r0, policies, out / "attention_pans.png", s0)
    figs.append(("attention_pans.png", f"Pan angle per step of every policy (seed {s0})."))
    for key, fname in (("ate_m", "attention_ate.png"), ("walls_found", "attention_walls.png")):
        label, unit, _ = METRICS[key]
        fig_distribution(per_seed, key, label, unit, out / fname)
        figs.append((fname, f"{label} per policy over {len(seeds)} seeds (box: quartiles; "
                     "points: seeds)."))
    data["figures"] = [f for f, _ in figs]
    write_json(out / "attention.json", data)
    write_report(out, report_md(data, figs))  # report.md and a self-contained report.html
    return data


def write_marina_attention(cfg: MarinaAttention, policies: list[str], seeds: list[int],
                           results: list[dict[str, Any]], out: Path, seeds_label: str = "",
                           command: str = "linesam attention") -> dict[str, Any]:
    """Sector scanning vs the continuous scan on the marina, from the per-seed ``results``
    (:func:`linesam.evaluation.attention.marina_seeds`); same outputs as the arena's."""
    from linesam import __version__
    from linesam.attention.policies import is_attentive

    base = MARINA_BASELINE
    per_seed = {p: [r["policies"][p] for r in results] for p in policies}
    budgets = {p: {r["beams"] for r in rows} for p, rows in per_seed.items()}
    if len({b for v in budgets.values() for b in v}) != 1:  # per seed the same beams
        raise ValueError(f"the policies' beam budgets differ: {budgets}")
    comp = comparisons(per_seed, base, MARINA_METRICS)
    goal = goal_check(comp, per_seed, base)
    att = [p for p in per_seed if is_attentive(p)]
    vs_sweep = comparisons({"sweep": per_seed["sweep"], **{p: per_seed[p] for p in att}},
                           "sweep", MARINA_METRICS) if "sweep" in per_seed and att else None
    steps = per_seed[base][0]["pings"]
    keys = list(MARINA_METRICS) + ["measurements", "scan_steps", "mean_policy_ms",
                                   "mean_backend_ms"]
    per_policy = {p: {k: _pct(np.array([r[k] for r in rows], float)) for k in keys}
                  for p, rows in per_seed.items()}
    n_lm = per_seed[base][0]["n_landmarks"]
    labels = [str(i) for i in range(1, n_lm + 1)]
    first = {p: {lab: {"median": (float(np.median(v)) if (v := np.array(
        [r["first_detection_step"][lab] for r in rows
         if r["first_detection_step"][lab] is not None], float)).size else None),
        "detected": int(v.size)} for lab in labels} for p, rows in per_seed.items()}
    beams = per_seed[base][0]["beams"]
    nav = mission_label(cfg.nav)  # "recorded", or a SYNTHETIC mission
    data: dict[str, Any] = {
        "linesam_version": __version__, "dataset": "marina", "baseline": base,
        "navigation": nav, "backend": cfg.backend, "policies": policies, "seeds": seeds,
        "n_seeds": len(seeds),
        "seeds_label": seeds_label or f"{seeds[0]}-{seeds[-1]}",
        "steps": f"{steps} (the whole mission)" if cfg.steps == 0 else steps,
        "command": command,
        "intro": ("The MSIS is re-simulated beam by beam along the "
                  + ("recorded" if nav == "recorded" else "synthetic") + " track "
                  "(linesam.datasets.marina.sector_sim, the echo model of sonar_sim over "
                  "the SYNTHETIC wall map): `continuous` is the recorded set-up's 360 deg "
                  f"scan; the other policies choose a {cfg.sector_deg:g} deg sector each "
                  "step. Seeds are the sonar simulator's noise (speckle, noise floor, "
                  "spurious returns); "
                  + ("the track and the navigation logs are the recording's." if nav ==
                     "recorded" else f"the track and the navigation logs are a {nav}.")),
        "budget": (f"every policy gets the recording's beams at the recording's beam times: "
                   f"{per_seed[base][0]['beams_per_ping']} beams per step, {beams} beams per "
                   f"run ({steps} steps), the same for every policy (checked); the head steps "
                   "1.8 deg per beam, so a policy chooses only where those beams point."),
        "config_digest": cfg.digest(policies), "config": cfg.to_dict(),
        "definitions": DEFINITIONS,
        "goal": goal, "comparisons": comp, "per_policy": per_policy,
        "metric_keys": list(MARINA_METRICS), "vs_sweep": vs_sweep,
        "vs_sweep_metrics": ["ate_m", "walls_found", "final_spurious", "mean_nees"],
        "mission_goal": mission_goal_check(per_seed, base) if cfg.steps == 0 else None,
        "first_detection": first, "first_detection_labels": labels,
        "per_seed": {p: [r | {"seed": s} for r, s in zip(rows, seeds, strict=True)]
                     for p, rows in per_seed.items()},
    }
    figs: list[tuple[str, str]] = []
    fig_pans(results[0]["policies"], [p for p in policies if p != base],
             out / "attention_pans.png", seeds[0])
    figs.append(("attention_pans.png", f"Sector centre (pan, vehicle frame) per step of the "
                 f"sector-scanning policies (seed {seeds[0]}; `continuous` has none)."))
    for key, fname in (("ate_m", "attention_ate.png"), ("walls_found", "attention_walls.png")):
        label, unit, _ = METRICS[key]
        fig_distribution(per_seed, key, label, unit, out / fname)
        figs.append((fname, f"{label} per policy over {len(seeds)} seeds."))
    data["figures"] = [f for f, _ in figs]
    write_json(out / "attention.json", data)
    write_report(out, report_md(data, figs))
    return data


__all__ = ["write_attention", "write_marina_attention"]
