"""The batch back-end."""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np

from linesam.backends.base import Result, register
from linesam.backends.smoothers.frames import pose_marginals_map_frame
from linesam.backends.smoothers.online import _LineSmoother
from linesam.backends.smoothers.realign import realign_segments
from linesam.backends.smoothers.reassociation import reassociate
from linesam.backends.smoothers.records import _circles_of, line_numbering, renumbered
from linesam.backends.smoothers.solve import optimize
from linesam.factors import graph_io
from linesam.factors.graph import (
    X,
    build_graph,
    dead_reckoning_values,
    lines_of,
    poses_of,
)


@register
class BatchSmoother(_LineSmoother):
    name = "batch"
    description = "batch smoothing (LM / GN / Dogleg) of the whole graph, custom line factors"

    def result(self) -> Result:
        r = super().result()
        # the record's graph with its line ids made contiguous (online merges leave gaps)
        rec, online = renumbered(self.rec, self.solver.values(), self.n_poses)
        graph = build_graph(rec, self.config.robust, self.config.robust_k)  # with circles
        e_isam = float(graph.error(online))
        r.diagnostics["isam2_final_error"] = e_isam
        # The ladder: LM from the incremental estimate, then (if that did not converge, or
        # always with "both") from dead reckoning; the lower final error wins (LM never
        # increases the error, so batch <= iSAM2 on this graph).
        solves: dict[str, tuple[gtsam.Values, dict[str, Any]]] = {}
        failures = []
        inits = {"isam2": lambda: online,
                 "dead_reckoning": lambda: dead_reckoning_values(rec, self.n_poses)}
        mode = self.config.batch_init
        chosen = list(inits) if mode in ("both", "ladder") else [mode]
        for init_name in chosen:
            if (mode == "ladder" and init_name == "dead_reckoning" and "isam2" in solves
                    and solves["isam2"][1]["converged"]):
                break  # 150 of 150 solves: dead reckoning was never lower by > 1e-9 relative
            init = inits[init_name]()
            try:
                solves[init_name] = optimize(graph, init, self.config)
            except RuntimeError as exc:
                failures.append(f"from {init_name}: {exc}")
        for init_name, (_, info) in solves.items():
            for key in ("final_error", "stop_reason", "iterations"):
                r.diagnostics[f"batch_from_{init_name}_{key}"] = info[key]
        if not solves:
            r.smoothed_trajectory = self.smoothed_isam2()
            r.diagnostics["batch_warning"] = ("batch solve failed (" + "; ".join(failures)
                                              + "); incremental kept")
            r.exports["graph.txt"] = self.graph_text(r.smoothed_trajectory)
            return r
        best = min(solves, key=lambda n: solves[n][1]["final_error"])
        values, info = solves[best]
        if not info["converged"]:
            r.diagnostics["batch_warning"] = (f"batch solve did not converge in "
                                              f"{info['iterations']} iterations")
        r.diagnostics.update({f"batch_{k}": v for k, v in info.items()})
        r.diagnostics["batch_init"] = best
        r.diagnostics["batch_time_s"] = sum(i["time_s"] for _, i in solves.values())
        dropped = merged = moved = 0
        last = info  # the solve whose values are reported

        def resolve(new_rec, init, what):
            """Solve the changed record from ``init``; the new state, or None if it failed."""
            new_rec, init = renumbered(new_rec, init, self.n_poses)
            new_graph = build_graph(new_rec, self.config.robust, self.config.robust_k)
            try:
                new_values, new_info = optimize(new_graph, init, self.config)
            except RuntimeError as exc:
                r.diagnostics[f"{what}_warning"] = f"re-solve failed ({exc})"
                return None
            r.diagnostics["batch_time_s"] += new_info["time_s"]
            return new_rec, new_graph, new_values, new_info

        # one pass (a second one changed the mean ATE on nonlinear seeds 0-19 by +0.005 m)
        if self.config.realign_heading_std_deg > 0:
            new_id = line_numbering(self.rec)  # rec's ids are renumbered
            retired_at = {new_id[j]: k for j, k in self.retired_at.items() if j in new_id}
            new_rec, init, n_moved = realign_segments(rec, values, self.n_poses, self.config,
                                                      retired_at)
            state = resolve(new_rec, init, "realign") if n_moved else None
            if state is not None:
                rec, graph, values, last = state
                moved = n_moved
        r.diagnostics["batch_realigned_segments"] = moved
        for _ in range(self.config.reassociation_rounds):
            new_rec, counts = reassociate(rec, graph, values, self.config)
            if not (counts["dropped"] or counts["merged"]):
                break
            state = resolve(new_rec, values, "reassociation")
            if state is None:
                break
            rec, graph, values, last = state
            dropped += counts["dropped"]
            merged += counts["merged"]
            r.diagnostics["batch_reassociated_final_error"] = last["final_error"]
        r.diagnostics["batch_reassociation_dropped"] = dropped
        r.diagnostics["batch_reassociation_merged"] = merged
        # the solve of the reported trajectory (the first one unless the graph was changed)
        for key in ("final_error", "converged", "stop_reason", "iterations"):
            r.diagnostics[f"batch_last_{key}"] = last[key]
        if last is not info and not last["converged"]:
            note = (f"the re-solve after re-association did not converge in "
                    f"{last['iterations']} iterations")
            old = r.diagnostics.get("batch_warning")
            r.diagnostics["batch_warning"] = f"{old}; {note}" if old else note
        self.final_record = rec
        r.smoothed_trajectory = poses_of(values, self.n_poses)
        try:  # the exact marginal of each pose at the batch optimum
            marg = gtsam.Marginals(graph, values)
            r.smoothed_covariances = pose_marginals_map_frame(
                np.stack([marg.marginalCovariance(X(k)) for k in range(self.n_poses)]),
                r.smoothed_trajectory)
        except RuntimeError as exc:
            r.diagnostics["batch_marginals_warning"] = f"marginals failed ({exc})"
        self.final_values = values
        # the batch optimum's poses, lines and circles (not the incremental estimate's)
        rec.circle_estimates = _circles_of(values, rec)
        r.exports["graph.txt"] = graph_io.graph_text(
            rec, r.smoothed_trajectory,
            lines_of(values, len(rec.first_seen)) if rec.first_seen else None)
        return r
