"""Solving a graph file again (:func:`solve_graph_file`, ``linesam solve-graph``).

A graph file (``graph_*.txt``, :mod:`linesam.factors.graph_io`) holds the Gaussian graph a
smoother built (its record) and its estimates; the back-ends' robust kernel is a solver setting,
not in the file.
"""

from __future__ import annotations

from pathlib import Path

import gtsam

from linesam.backends.circle_map import C
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.solve import optimize
from linesam.factors import graph_io
from linesam.factors.graph import (
    L,
    X,
    build_graph,
    dead_reckoning_values,
    lines_of,
    poses_of,
)


def solve_graph_file(path: str | Path, optimizer: str = "lm", max_iterations: int = 100,
                     robust: str = "none", robust_k: float = 1.345):
    """Re-load a graph file and solve it in batch; the initial values are the file's POSE/LINE
    estimates where complete, else dead reckoning. A graph file holds the Gaussian graph; the
    back-ends' robust kernel (``robust``) is a solver setting.
    Returns ``(poses, lines, info)``."""
    rec, n_poses, poses, lines = graph_io.read_graph(path)
    graph = build_graph(rec, robust, robust_k)
    if len(poses) == n_poses and set(lines) >= set(rec.first_seen):
        init = gtsam.Values()
        for k, pk in poses.items():
            init.insert(X(k), gtsam.Pose2(*pk))
        for j in rec.first_seen:
            init.insert(L(j), lines[j])
        for c, mean, _ in rec.circle_priors:  # at its estimate, else at its prior
            init.insert(C(c), rec.circle_estimates.get(c, mean))
    else:
        init = dead_reckoning_values(rec, n_poses)
    cfg = SmootherConfig(optimizer=optimizer, max_iterations=max_iterations)
    values, info = optimize(graph, init, cfg)
    return poses_of(values, n_poses), lines_of(values, len(rec.first_seen)), info
