"""``linesam solve-graph``: re-solve an exported factor graph."""

from __future__ import annotations

import argparse
from pathlib import Path

from linesam.cli.common import output_folder, positive_int
from linesam.errors import LinesamError


def cmd_solve_graph(args: argparse.Namespace) -> int:
    positive_int("--max-iterations", args.max_iterations)
    if not Path(args.graph).is_file():  # before gtsam and matplotlib load (~1-2 s)
        raise LinesamError(f"{args.graph}: no such graph file")
    # --out held from here (locked, cleaned of what this command wrote if it fails)
    with output_folder(args.out, "solve-graph") as out:
        from linesam.evaluation.graph import solve_graph
        from linesam.report.graph import write_graph_solution

        sol = solve_graph(args.graph, args.optimizer, args.max_iterations)
        _require_finite(args.graph, sol)
        info = write_graph_solution(sol, out, report=True)
    print(f"{info['poses']} poses, {info['lines']} lines, {info['iterations']} iterations, "
          f"error {info['initial_error']:.4g} -> {info['final_error']:.4g}"
          + ("" if info["converged"] else " (did not converge)"))
    return 0


def _require_finite(graph: str, sol) -> None:
    """A solution with a non-finite error, pose or line is an error, not "converged"."""
    import numpy as np

    for name in ("initial_error", "final_error"):
        if not np.isfinite(sol.info[name]):
            raise LinesamError(f"{graph}: the solve's {name.replace('_', ' ')} is "
                               f"{sol.info[name]} (nothing written)")
    for name, values in (("pose", sol.poses), ("line", sol.lines)):
        bad = [k for k, v in enumerate(values) if not np.all(np.isfinite(v))]
        if bad:
            raise LinesamError(f"{graph}: the solve left {name} {bad[0]} non-finite "
                               "(nothing written)")


def register(sub) -> None:
    s = sub.add_parser("solve-graph", help="re-load an exported factor graph and solve it",
                       description="Solve a graph file written by the isam2/batch back-ends "
                       "(graph_*.txt; format in linesam.factors.graph_io) and write "
                       "trajectory.tum, map.csv and solve.json into --out.")
    s.add_argument("graph", help="graph file")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--optimizer", choices=["lm", "gn", "dogleg"], default="lm")
    s.add_argument("--max-iterations", type=int, default=100)
    s.set_defaults(func=cmd_solve_graph)
