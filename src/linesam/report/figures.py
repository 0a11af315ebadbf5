"""Figures of an arena experiment (matplotlib, Agg backend; PNG files written atomically).

Reproduces the thesis's Figures 4.9/4.12 (parameter space), 4.10 (visibility map) and 4.11
(landmark RMSE per step), plus a map view of the arena, for any set of back-ends.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.ticker import MaxNLocator

from linesam.evaluation.experiment import ConditionRun
from linesam.geometry.lines import direction, foot_point
from linesam.io import save_figure
from linesam.metrics.maps import DUPLICATE, GHOST, LANDMARK
from linesam.steps import GroundTruth

_COLOURS = ["tab:blue", "tab:red", "0.45", "tab:green", "tab:purple", "tab:orange",
            "tab:brown", "tab:cyan", "tab:pink", "tab:olive"]
_MARKERS = ["s", "o", "x", "^", "v", "D", "P", "*", "<", ">"]
_LINESTYLES = ["-", "--", ":", "-."]
_N_MARKS = 12  # markers per per-step curve, at offsets that differ between back-ends


def style(name: str, i: int = 0) -> tuple[str, str]:
    """Colour and marker of a back-end, fixed by its place in the registry (unregistered
    names by ``i``), so every figure draws a back-end the same way."""
    k = _index(name, i)
    return _COLOURS[k % len(_COLOURS)], _MARKERS[k % len(_MARKERS)]


def _index(name: str, i: int = 0) -> int:
    from linesam.backends import available

    names = list(available())
    return names.index(name) if name in names else len(names) + i


def line_style(name: str, i: int, n_points: int) -> dict:
    """Plot keywords of a back-end's per-step curve: its colour, a line style and a hollow
    marker every ``n_points / 12`` points from the registry order, with the markers of
    different back-ends at different steps, so a curve equal to another stays visible (batch's
    online estimates are iSAM2's)."""
    color, marker = style(name, i)
    k = _index(name, i)
    every = max(1, n_points // _N_MARKS)
    j = k % len(_LINESTYLES)
    # solid curves wider and below the broken ones, whose gaps then show the curve beneath
    return {"color": color, "ls": _LINESTYLES[j], "lw": 2.0 if j == 0 else 1.2,
            "zorder": 2.0 + 0.1 * j, "marker": marker,
            "markevery": ((k * max(1, every // 3)) % every, every), "ms": 5, "mfc": "none"}


def legend_outside(ax, **kw) -> None:
    """The legend to the right of the axes, off the data (``save_figure`` crops tightly)."""
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0,
                  fontsize=8, **kw)


def _truth_param(ax, truth: GroundTruth) -> None:
    first = True
    for lm in truth.landmarks:
        lab = "True" if first else None
        if lm.arc is not None:
            tl = lm.arc.tangent(lm.arc.start + np.linspace(0, lm.arc.span, 200))
            ax.plot(tl[:, 0], np.rad2deg(tl[:, 1]), "k-", lw=2, label=lab)
            mid = tl[100]
        else:
            mid = lm.line()
            ax.plot(mid[0], np.rad2deg(mid[1]), "k*", ms=14, label=lab)
        ax.annotate(str(lm.index), (mid[0], np.rad2deg(mid[1])), textcoords="offset points",
                    xytext=(8, 8), fontsize=11, weight="bold")
        first = False


def parameter_space(run: ConditionRun, path: Path, title: str) -> None:
    """Measurements (all steps), truth and every back-end's final map in (rho [m], theta
    [deg]): like is compared with like. Back-ends whose lines carry weights other than 1 (PHD)
    are drawn with marker area proportional to the weight (said in their legend entry)."""
    fig, ax = plt.subplots(figsize=(8, 6))
    z = np.concatenate([s.measurements.z_map for s in run.scenario.steps])
    ax.scatter(z[:, 0], np.rad2deg(z[:, 1]), s=6, c="0.6", label="Measurement (all steps)",
               zorder=1)
    _truth_param(ax, run.scenario.truth)
    for i, (name, br) in enumerate(run.backends.items()):
        color, marker = style(name, i)
        final = br.estimates[-1].map
        if not len(final):  # an empty map (dr) gets no legend entry without points
            continue
        weighted = any(np.any(np.abs(e.map.weights - 1.0) > 1e-9) for e in br.estimates)
        # hollow, larger the earlier drawn: equal final maps (batch, iSAM2) both show
        size = 140.0 - 20 * (i % 5)
        paint = {"c": color} if marker == "x" else {"facecolors": "none", "edgecolors": color}
        label = f"{name.upper()} (final)"
        if weighted:
            size = size * final.weights
            label = f"{name.upper()} (final; marker area ∝ weight)"
        ax.scatter(final.lines[:, 0], np.rad2deg(final.lines[:, 1]), s=size, marker=marker,
                   linewidths=1.5, label=label, zorder=4 + i, **paint)
    ax.set_xlabel("ρ (m)")
    ax.set_ylabel("θ (°)")
    ax.set_ylim(-200, 200)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


def visibility_map(run: ConditionRun, path: Path) -> None:
    """Which ground-truth landmark each back-end represents at each step (thesis Fig. 4.10)."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    n = len(run.backends)
    for i, (name, br) in enumerate(run.backends.items()):
        color, marker = style(name, i)
        off = (i - (n - 1) / 2) * 0.18
        xs, ys = [], []
        for row in br.steps:
            for lm in row["represented"]:
                xs.append(row["step"])
                ys.append(lm + off)
        ax.scatter(xs, ys, s=14, c=color, marker=marker, label=name.upper())
    nl = len(run.scenario.truth.landmarks)
    ax.set_yticks(range(1, nl + 1))
    ax.set_ylim(0.5, nl + 0.5)
    ax.set_xlabel("Steps")
    ax.set_ylabel("Landmark index")
    ax.set_title(f"Landmark visibility ({run.name})")
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


def rmse_per_step(run: ConditionRun, path: Path) -> None:
    """Landmark RMSE of d_h per step for each back-end (thesis Fig. 4.11)."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (name, br) in enumerate(run.backends.items()):
        y = [np.nan if r["rmse_dh"] is None else r["rmse_dh"] for r in br.steps]
        ax.plot([r["step"] for r in br.steps], y, label=name.upper(),
                **line_style(name, i, len(y)))
    ax.set_xlabel("Steps")
    ax.set_ylabel("RMSE of $d_h$ (m)")
    ax.set_title(f"Landmark RMSE per step ({run.name})")
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


#: how :func:`final_maps` draws a map line of each status (:mod:`linesam.metrics.maps`)
STATUS_STYLE = {
    LANDMARK: {"color": "tab:blue", "ls": "-", "lw": 2.2, "label": "line representing a landmark"},
    DUPLICATE: {"color": "tab:purple", "ls": "-.", "lw": 2.0,
                "label": "duplicate (landmark already represented)"},
    GHOST: {"color": "tab:red", "ls": (0, (3, 1.5)), "lw": 1.6,
            "label": "ghost (represents no landmark)"},
}


#: a line with no observed extent (it represents nothing): the whole line, thin and faint
NO_EXTENT_STYLE = {"color": "lightcoral", "ls": ":", "lw": 0.9,
                   "label": "ghost without observed extent (whole line)"}
#: the margin around the walls, the path and the drawn segments in :func:`final_maps`
_MAP_MARGIN = 0.08


def _map_box(run: ConditionRun, walls: np.ndarray | None, maps: dict) -> np.ndarray:
    """(2, 2) lower and upper corner [m] of what :func:`final_maps` must show: the true walls,
    the path and every observed segment, with a margin of ``_MAP_MARGIN`` of the span."""
    pts = [lm.arc.polyline() if lm.arc is not None else lm.segment
           for lm in run.scenario.truth.landmarks]
    if walls is not None:
        pts.append(np.asarray(walls, dtype=float).reshape(-1, 2))
    pts += [np.array([s.true_pose[:2]]) for s in run.scenario.steps if s.true_pose is not None]
    for br in maps.values():
        e = br.estimates[-1].map.extents.reshape(-1, 2)
        pts.append(e[np.all(np.isfinite(e), axis=1)])
    allp = np.concatenate([np.zeros((0, 2)), *pts])
    if not len(allp):
        return np.array([[-1.0, -1.0], [1.0, 1.0]])
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    pad = _MAP_MARGIN * max(float(np.max(hi - lo)), 1.0)
    return np.array([lo - pad, hi + pad])


def _truth_walls(ax, truth: GroundTruth, walls: np.ndarray | None, label: str,
                 numbers: bool = False) -> None:
    """The true walls (and arcs), wide and light, below everything else; ``numbers``: each
    landmark's number (as in the visibility figure) beside its middle."""
    shapes = [lm.arc.polyline() if lm.arc is not None else lm.segment for lm in truth.landmarks]
    if not shapes and walls is not None:
        shapes = list(walls)
    for k, pts in enumerate(shapes):
        ax.plot(pts[:, 0], pts[:, 1], "-", color="0.72", lw=4.5, zorder=1,
                solid_capstyle="butt", label=label if k == 0 else None)
    if numbers:
        for lm in truth.landmarks:
            pts = lm.arc.polyline() if lm.arc is not None else lm.segment
            mid = pts[len(pts) // 2] if lm.arc is not None else pts.mean(axis=0)
            ax.annotate(str(lm.index), mid, xytext=(4, 4), textcoords="offset points",
                        fontsize=8, weight="bold", color="0.3")


def final_maps(run: ConditionRun, path: Path, title: str, walls: np.ndarray | None = None,
               axis_labels: tuple[str, str] = ("X (m)", "Y (m)"), cols: int = 4,
               noun: str = "landmarks", panel: tuple[float, float] = (3.9, 3.5),
               path_label: str = "true path", numbers: bool = True) -> None:
    """Each back-end's final map in its own panel (map frame, metres): every line drawn as its
    observed segment (``MapEstimate.extents``) over the true walls and the true path, coloured
    by what it represents (a wall, a duplicate of one, or a ghost: ``BackendRun.final_status``).
    A line with no observed extent (it represents nothing: a ghost) is drawn whole, thin and
    faint; each panel's title counts the lines of each kind and those. ``walls``
    (W, 2, 2): the walls to draw when the scenario's truth has no landmarks; ``noun`` names
    the landmarks in the panel titles; ``panel``: one panel's size (inches); ``path_label``:
    the legend's name of the reference path; ``numbers``: label each landmark with its
    number."""
    maps = {n: b for n, b in run.backends.items() if len(b.estimates[-1].map)}
    empty = [n for n in run.backends if n not in maps]
    n = max(1, len(maps))
    cols = min(cols, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows + 0.6),
                             squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[n:]:
        ax.remove()
    poses = [s.true_pose for s in run.scenario.steps if s.true_pose is not None]
    one = noun[:-1] if noun.endswith("s") else noun  # "walls" -> "wall" in the legend
    box = _map_box(run, walls, maps)
    reach = 2.0 * float(np.hypot(*(box[1] - box[0]))) + float(np.abs(box).max())
    for ax, (name, br) in zip(axes.ravel(), maps.items(), strict=False):
        _truth_walls(ax, run.scenario.truth, walls, "true walls", numbers)
        if poses:
            p = np.array(poses)
            ax.plot(p[:, 0], p[:, 1], "-", color="0.35", lw=0.7, zorder=2, label=path_label)
        m = br.estimates[-1].map
        status = br.final_status if len(br.final_status) == len(m) else (None,) * len(m)
        unknown = 0
        for ln, ext, kind in zip(m.lines, m.extents, status, strict=True):
            if not np.all(np.isfinite(ext)):  # no segment to draw: the whole line, faint
                unknown += 1
                p0, d = foot_point(ln), direction(ln[1])
                ext = np.array([p0 - reach * d, p0 + reach * d])
                ax.plot(ext[:, 0], ext[:, 1], zorder=2.5, **NO_EXTENT_STYLE)
                continue
            sty = dict(STATUS_STYLE.get(kind, {"color": "k", "ls": "-", "lw": 1.5,
                                               "label": "map line (not scored)"}))
            sty["label"] = sty["label"].replace("landmark", one)
            ax.plot(ext[:, 0], ext[:, 1], zorder=4 if kind == GHOST else 3,
                    solid_capstyle="round", **sty)
        head = f"{name}: {len(m)} lines"
        if len(status) and status[0] is not None:
            head += (f"\n{status.count(LANDMARK)} {noun}, {status.count(DUPLICATE)} "
                     f"duplicates, {status.count(GHOST)} ghosts")
        if unknown:
            head += f"\n({unknown} without observed extent, drawn whole)"
        ax.set_title(head, fontsize=9)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel(axis_labels[0])
        ax.set_ylabel(axis_labels[1])
        ax.tick_params(labelbottom=True, labelleft=True, labelsize=7)
        ax.grid(alpha=0.25)
    figure_legend(fig, axes.ravel()[:n], ncol=5, order=(
        ["true walls", path_label]
        + [v["label"].replace("landmark", one) for v in STATUS_STYLE.values()]
        + [NO_EXTENT_STYLE["label"]]))
    axes[0, 0].set_xlim(box[0, 0], box[1, 0])
    axes[0, 0].set_ylim(box[0, 1], box[1, 1])
    fig.suptitle(title + (f" (empty maps: {', '.join(empty)})" if empty else ""))
    fig.tight_layout()
    save_figure(fig, path)


def seeds_rmse(series: dict[str, np.ndarray], path: Path, title: str) -> None:
    """Mean and 10-90 % band over seeds of the per-step RMSE, per back-end."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (name, arr) in enumerate(series.items()):
        color, _ = style(name, i)
        steps = np.arange(arr.shape[1])
        with warnings.catch_warnings():  # steps where every seed's map is empty
            warnings.simplefilter("ignore", RuntimeWarning)
            ax.plot(steps, np.nanmean(arr, 0), label=f"{name.upper()} mean",
                    **line_style(name, i, len(steps)))
            ax.fill_between(steps, np.nanpercentile(arr, 10, 0), np.nanpercentile(arr, 90, 0),
                            color=color, alpha=0.2, label=f"{name.upper()} 10-90 % of seeds")
    ax.set_xlabel("Steps")
    ax.set_ylabel("RMSE of $d_h$ (m)")
    ax.set_title(title)
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


def seeds_found(found: dict[str, np.ndarray], n_landmarks: int, path: Path, title: str) -> None:
    """Histogram over seeds of the number of landmarks found at the final step."""
    fig, ax = plt.subplots(figsize=(6, 3.5))
    width = 0.8 / max(len(found), 1)
    for i, (name, arr) in enumerate(found.items()):
        color, _ = style(name, i)
        counts = np.bincount(arr.astype(int), minlength=n_landmarks + 1)
        ax.bar(np.arange(n_landmarks + 1) + (i - (len(found) - 1) / 2) * width, counts,
               width=width, color=color, label=name.upper())
    ax.set_xlabel(f"Landmarks found at the final step (of {n_landmarks})")
    ax.set_ylabel("Seeds (count)")
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title)
    legend_outside(ax)
    save_figure(fig, path)


def _ellipse(mean: np.ndarray, cov: np.ndarray, k: float = 2.4477) -> np.ndarray:
    """95 % (chi-square 2 dof) position ellipse as a (100, 2) polyline."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    t = np.linspace(0, 2 * np.pi, 100)
    circle = np.stack([np.cos(t), np.sin(t)], 1) * (k * np.sqrt(np.clip(w, 0, None)))
    return mean + circle @ V.T


def pose_backends(run: ConditionRun) -> dict:
    return {n: b for n, b in run.backends.items() if b.estimates and b.estimates[-1].pose
            is not None}


#: the fixed styles of the trajectory panels (one back-end per panel, named in its title)
TRUTH_STYLE = {"color": "k", "ls": "--", "lw": 1.2, "label": "truth"}
DR_STYLE = {"color": "0.5", "ls": ":", "lw": 1.6, "label": "dead reckoning (dr)"}
ONLINE_STYLE = {"color": "tab:blue", "ls": "-", "lw": 1.4, "label": "online estimate"}
SMOOTHED_STYLE = {"color": "tab:red", "ls": (0, (1, 1)), "lw": 2.2,
                  "label": "final (smoothed) trajectory"}


def figure_legend(fig, axes, ncol: int = 3, order: list[str] | None = None) -> None:
    """One legend for all panels, below them (off the data): each label once, those in
    ``order`` first and in that order."""
    handles: dict[str, object] = {}
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    first = [k for k in order or [] if k in handles]
    labels = first + [k for k in handles if k not in first]
    if labels:
        fig.legend([handles[k] for k in labels], labels, loc="upper center",
                   bbox_to_anchor=(0.5, 0.0), ncol=min(ncol, len(labels)), fontsize=8)


def trajectories(run: ConditionRun, path: Path, every: int = 5, cols: int = 3) -> None:
    """One panel per pose-estimating back-end (map frame, metres) over the arena walls: the
    truth, dead reckoning (when ``dr`` ran) and the back-end's online trajectory with its 95 %
    position ellipses every ``every`` steps, plus a smoother's final trajectory."""
    poses = pose_backends(run)
    dr = poses.pop("dr", None)
    n = max(1, len(poses))
    cols = min(cols, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.6 * rows + 0.6),
                             squeeze=False, sharex=True, sharey=True)
    for ax in axes.ravel()[n:]:
        ax.remove()
    truth = np.array([s.true_pose for s in run.scenario.steps])
    for ax, (name, br) in zip(axes.ravel(), poses.items(), strict=False):
        _truth_walls(ax, run.scenario.truth, None, "walls")
        ax.plot(truth[:, 0], truth[:, 1], zorder=3, **TRUTH_STYLE)
        if dr is not None:
            q = np.array([e.pose for e in dr.estimates])
            ax.plot(q[:, 0], q[:, 1], zorder=2, **DR_STYLE)
        p = np.array([e.pose for e in br.estimates])
        ax.plot(p[:, 0], p[:, 1], zorder=4, **ONLINE_STYLE)
        for k, e in enumerate(br.estimates[::every]):
            el = _ellipse(e.pose[:2], e.pose_cov[:2, :2])
            ax.plot(el[:, 0], el[:, 1], "-", color=ONLINE_STYLE["color"], lw=0.6, alpha=0.7,
                    zorder=4, label=f"95 % ellipse every {every} steps" if k == 0 else None)
        if br.result is not None and br.result.smoothed_trajectory is not None:
            sm = br.result.smoothed_trajectory
            ax.plot(sm[:, 0], sm[:, 1], alpha=0.8, zorder=5, **SMOOTHED_STYLE)
        ax.set_title(name)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("X (m)")
        ax.set_ylabel("Y (m)")
        ax.tick_params(labelbottom=True, labelleft=True, labelsize=7)
        ax.grid(alpha=0.25)
    figure_legend(fig, axes.ravel()[:n])
    fig.suptitle(f"Trajectories, one panel per back-end ({run.name})")
    fig.tight_layout()
    save_figure(fig, path)


def error_over_time(run: ConditionRun, path: Path) -> None:
    """Position error per step of each pose-estimating back-end."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (name, br) in enumerate(pose_backends(run).items()):
        ax.plot([r["step"] for r in br.steps], [r["pos_err"] for r in br.steps], label=name,
                **line_style(name, i + 2, len(br.steps)))
    ax.set_xlabel("Steps")
    ax.set_ylabel("position error (m)")
    ax.set_title(f"Absolute position error per step ({run.name})")
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)


def bound_band(ax, bounds: tuple[float, float], label: str, hatch: str | None = None) -> None:
    """Consistency bounds as a labelled band (grey fill, or an unfilled hatch for a second
    band), below the curves: no line style a back-end's curve uses."""
    lo, hi = sorted(bounds)
    if hatch is None:
        ax.axhspan(lo, hi, facecolor="0.6", alpha=0.22, lw=0, zorder=0.5, label=label)
    else:
        ax.axhspan(lo, hi, facecolor="none", edgecolor="0.6", hatch=hatch, lw=0.5,
                   zorder=0.6, label=label)


def nees_over_time(run: ConditionRun, path: Path, bounds: tuple[float, float]) -> None:
    """Pose NEES per step with the 95 % chi-square bounds (3 dof), and the update's NIS per
    degree of freedom with the 95 % bounds of chi-square(dof) / dof (log scales)."""
    from scipy.stats import chi2

    fig, (ax, ax2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for i, (name, br) in enumerate(pose_backends(run).items()):
        shown = [r for r in br.steps if r["nees"] > 0]  # the exactly known start has NEES 0
        ax.semilogy([r["step"] for r in shown], [r["nees"] for r in shown], label=name,
                    **line_style(name, i + 2, len(shown)))
        rows = [r for r in br.steps if r.get("nis") is not None and r.get("nis_dof")]
        if rows:
            ax2.semilogy([r["step"] for r in rows], [r["nis"] / r["nis_dof"] for r in rows],
                         label=name, **line_style(name, i + 2, len(rows)))
    bound_band(ax, bounds, "95 % bounds, χ²(3)")
    for dof, hatch in ((2, None), (6, "//")):
        bound_band(ax2, (chi2.ppf(0.025, dof) / dof, chi2.ppf(0.975, dof) / dof),
                   f"95 % bounds, χ²({dof}) / {dof}", hatch)
    ax.set_ylabel("pose NEES")
    ax.set_title(f"Pose NEES with its 95 % bounds (3 dof) and NIS per dof ({run.name})")
    ax2.set_ylabel("NIS / dof")
    ax2.set_xlabel("Steps")
    ax2.set_title("NIS per dof; 95 % bounds for 2 dof (grey band) and 6 dof (hatched)",
                  fontsize=9)
    for a in (ax, ax2):
        a.grid(alpha=0.3, which="both")
        legend_outside(a)
    save_figure(fig, path)


def seeds_series(series: dict[str, np.ndarray], path: Path, title: str, ylabel: str,
                 bounds: tuple[float, float] | None = None, log: bool = False,
                 first_step: int = 0, bounds_label: str = "95 % bounds") -> None:
    """Mean over seeds per step of a per-step quantity, per back-end (optional bounds), from
    step ``first_step`` on (e.g. 1 for NEES: step 0 is the exactly known start, whose near-zero
    NEES would squash a log axis)."""
    fig, ax = plt.subplots(figsize=(8, 3.5))
    for i, (name, arr) in enumerate(series.items()):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            steps = np.arange(first_step, arr.shape[1])
            ax.plot(steps, np.nanmean(arr[:, first_step:], 0), label=name,
                    **line_style(name, i + 2, len(steps)))
    if bounds:
        bound_band(ax, bounds, bounds_label)
    if log:
        ax.set_yscale("log")
    ax.set_xlabel("Steps")
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    legend_outside(ax)
    save_figure(fig, path)
