"""Outputs of re-solving an exported factor graph (``linesam solve-graph``), from the solution
(:func:`linesam.evaluation.graph.solve_graph`)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from linesam.evaluation.graph import GraphSolution
from linesam.io import ensure_writable_dir, write_json, write_text
from linesam.metrics.trajectory import tum_text


def write_graph_solution(sol: GraphSolution, out: str | Path) -> dict[str, Any]:
    """``trajectory.tum``, ``map.csv`` and ``solve.json`` (last) into ``out``; returns the
    solve's diagnostics."""
    out = ensure_writable_dir(out)
    poses, lines = sol.poses, sol.lines
    write_text(out / "trajectory.tum", tum_text(np.arange(len(poses), dtype=float), poses))
    rows = ["id,rho_m,theta_rad"] + [f"{j},{ln[0]:.6f},{ln[1]:.6f}" for j, ln in
                                     enumerate(lines)]
    write_text(out / "map.csv", "\n".join(rows) + "\n")
    write_json(out / "solve.json", sol.info)
    return sol.info
