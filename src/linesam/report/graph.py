"""Outputs of re-solving an exported factor graph (``linesam solve-graph``), from the solution
(:func:`linesam.evaluation.graph.solve_graph`): ``trajectory.tum``, ``map.csv``, optionally
``report.md`` / ``report.html`` with a figure of the solution, and ``solve.json`` (last).

Poses ``(x, y, psi)`` [m, m, rad] and lines ``(rho, theta)`` [m, rad] are in the graph's map
frame; a graph file stores no observed extents, so the figure draws each line across the
trajectory's surroundings, not as a segment.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from linesam.evaluation.graph import GraphSolution
from linesam.io import ensure_writable_dir, write_json, write_text
from linesam.metrics.trajectory import tum_text

#: human labels of the solve's diagnostics, in the report's order (other keys follow as named)
_INFO_LABELS = {
    "graph": "graph file", "optimizer": "optimiser", "poses": "poses", "lines": "lines",
    "iterations": "iterations", "converged": "converged", "stop_reason": "stopped by",
    "initial_error": "initial error (sum of squared whitened residuals)",
    "final_error": "final error (sum of squared whitened residuals)",
    "time_s": "solve time (s)",
}
#: the margin [m] around the trajectory over which the figure draws the map lines
_MARGIN_M = 5.0


def _solution_figure(sol: GraphSolution, path: Path) -> None:
    """The solved trajectory and map lines in the map frame (metres)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from linesam.geometry.lines import direction, foot_point
    from linesam.io import save_figure

    poses = np.asarray(sol.poses, dtype=float).reshape(-1, 3)
    fig, ax = plt.subplots(figsize=(7, 6))
    if len(poses):
        lo, hi = poses[:, :2].min(axis=0) - _MARGIN_M, poses[:, :2].max(axis=0) + _MARGIN_M
    else:
        lo, hi = np.full(2, -_MARGIN_M), np.full(2, _MARGIN_M)
    reach = float(np.hypot(*(hi - lo))) + float(np.abs(np.concatenate([lo, hi])).max())
    for j, ln in enumerate(np.asarray(sol.lines, dtype=float).reshape(-1, 2)):
        p0, d = foot_point(ln), direction(ln[1])
        seg = np.array([p0 - reach * d, p0 + reach * d])
        ax.plot(seg[:, 0], seg[:, 1], "-", color="tab:red", lw=1.0, alpha=0.8,
                label="map lines (infinite; the graph stores no extents)" if j == 0 else None)
    if len(poses):
        ax.plot(poses[:, 0], poses[:, 1], "-", color="tab:blue", lw=1.4, marker=".", ms=3,
                label="solved trajectory")
        ax.plot(*poses[0, :2], "k^", ms=8, ls="none", label="first pose")
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)
    ax.set_title(f"Solved graph: {len(poses)} poses, {len(sol.lines)} lines")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=2, fontsize=8)
    save_figure(fig, path)


def graph_report(sol: GraphSolution, figure: str | None) -> str:
    """``report.md`` of a solved graph: its diagnostics as a table, the figure ``figure``
    (a file name beside the report, or ``None``) and the files written."""
    info = sol.info
    keys = [k for k in _INFO_LABELS if k in info] + [k for k in info if k not in _INFO_LABELS]

    def cell(v: Any) -> str:
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.6g}"
        return str(v).replace("|", "\\|")

    lines = ["# linesam: re-solved factor graph", "",
             f"Graph file `{info.get('graph', '?')}`, solved in batch "
             "(`linesam solve-graph`). Poses and lines are in the graph's map frame (metres, "
             "radians; lines in normal form).", "",
             "| quantity | value |", "|---|---|",
             *(f"| {_INFO_LABELS.get(k, k)} | {cell(info[k])} |" for k in keys), ""]
    if not info.get("converged", True):
        lines += ["**The optimiser stopped before converging**: the solution is the last "
                  "iterate.", ""]
    if figure is not None:
        cap = ("The solved trajectory and map lines (map frame); the lines are drawn across "
               f"the trajectory's surroundings ({_MARGIN_M:g} m margin), since a graph file "
               "stores no observed extents.")
        lines += [f"![{cap}]({figure})", "", f"*{cap}*", ""]
    lines += ["Files: `trajectory.tum` (pose k at time k), `map.csv` (rho_m, theta_rad), "
              "`solve.json` (the diagnostics above).", ""]
    return "\n".join(lines)


def write_graph_solution(sol: GraphSolution, out: str | Path, report: bool = False
                         ) -> dict[str, Any]:
    """``trajectory.tum``, ``map.csv``, with ``report`` also ``fig_graph.png``, ``report.md``
    and ``report.html``, and ``solve.json`` (last) into ``out``; returns the solve's
    diagnostics."""
    from linesam.report.html import write_report

    out = ensure_writable_dir(out)
    poses, lines = sol.poses, sol.lines
    write_text(out / "trajectory.tum", tum_text(np.arange(len(poses), dtype=float), poses))
    rows = ["id,rho_m,theta_rad"] + [f"{j},{ln[0]:.6f},{ln[1]:.6f}" for j, ln in
                                     enumerate(lines)]
    write_text(out / "map.csv", "\n".join(rows) + "\n")
    if report:
        _solution_figure(sol, out / "fig_graph.png")
        write_report(out, graph_report(sol, "fig_graph.png"))
    write_json(out / "solve.json", sol.info)
    return sol.info
