"""Re-solving an exported factor graph (``linesam solve-graph``): the batch solve of a graph
file; :mod:`linesam.report.graph` writes its outputs."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from linesam.backends.smoothers import solve_graph_file
from linesam.errors import LinesamError


@dataclass(frozen=True)
class GraphSolution:
    """A solved graph: the poses (N, 3) and lines (K, 2, normal form) in the map frame and the
    solve's diagnostics (``info``: the graph file, iterations, errors, counts)."""

    poses: NDArray[np.float64]
    lines: NDArray[np.float64]
    info: dict[str, Any]


def solve_graph(graph: str | Path, optimizer: str = "lm", max_iterations: int = 100
                ) -> GraphSolution:
    """Solve the graph file ``graph`` in batch (GTSAM's failures, e.g. an indeterminant
    system, become a one-line :class:`LinesamError`)."""
    try:
        poses, lines, info = solve_graph_file(graph, optimizer, max_iterations)
    except RuntimeError as exc:
        raise LinesamError(f"{graph}: optimisation failed: {exc}") from None
    return GraphSolution(poses, lines, {
        "graph": str(graph), **info, "poses": len(poses), "lines": len(lines)})


__all__ = ["GraphSolution", "solve_graph"]
