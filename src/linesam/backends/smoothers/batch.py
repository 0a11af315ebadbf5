"""The ``batch`` back-end: the online smoother (:mod:`~linesam.backends.smoothers.online`), then
at the end a batch solve of the whole graph and two hindsight steps.

``result()`` runs, in this order, one named function each:

1. :func:`ladder_solves`: the graph the online smoother built (its record, line ids made
   contiguous: :func:`~linesam.backends.smoothers.records.renumbered`) solved with the
   configured optimizer (:func:`~linesam.backends.smoothers.solve.optimize`) from iSAM2's
   estimate and, if that solve fails or does not converge (``batch_init = "ladder"``) or always
   (``"both"``), from dead reckoning with the lines' first observations; ``"isam2"`` and
   ``"dead_reckoning"`` run that start alone.
2. :func:`best_solve`: the lower final error wins. With LM (the default) the batch's error never
   exceeds iSAM2's on this graph whenever a solve started from iSAM2's estimate (every mode but
   ``"dead_reckoning"``): linesam's LM only accepts steps that lower the error. Gauss-Newton
   (``"gn"``) has no such guarantee, so with another optimizer a solve ending above iSAM2's
   error is not taken: iSAM2's estimate is kept (``batch_init`` diagnostic
   ``"isam2_estimate"``, and a ``batch_warning``).
   With ``optimizer = "gnc"``, :func:`gnc_step` then runs graduated non-convexity from that
   solve, removes the measurements it rejects (and the lines only they measured) and solves the
   rest again with LM; every later solve is LM's.
3. :func:`realign_step`: hindsight realignment of the trajectory pieces after weak heading
   steps (:mod:`~linesam.backends.smoothers.realign`), re-solved if any moved.
4. :func:`reassociation_rounds`: hindsight re-association
   (:mod:`~linesam.backends.smoothers.reassociation`), re-solved after each round that changed
   the graph.
5. The final trajectory, the exact marginal of every pose at the last optimum
   (``gtsam.Marginals``, rotated into the map frame), the last record (``final_record``) and
   its ``graph.txt``.

Every solve's final error, iterations and stopping reason are in the diagnostics
(``batch_from_*``, ``batch_*`` for the first chosen solve, ``batch_last_*`` for the reported
one). A failed batch solve keeps the incremental solution (``batch_warning``); a failed
re-solve keeps the graph before it (``realign_warning``, ``reassociation_warning``).
Measurements behind the ladder and the hindsight steps: docs/design-smoothers.md.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.backends.base import Result, register
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.frames import pose_marginals_map_frame
from linesam.backends.smoothers.online import _LineSmoother
from linesam.backends.smoothers.realign import realign_segments
from linesam.backends.smoothers.reassociation import reassociate
from linesam.backends.smoothers.records import (
    _circles_of,
    line_numbering,
    renumbered,
    without_measurements,
)
from linesam.backends.smoothers.solve import gnc, optimize
from linesam.factors import graph_io
from linesam.factors.graph import (
    GraphRecord,
    X,
    build_graph,
    dead_reckoning_values,
    lines_of,
    poses_of,
)

Solves = dict[str, tuple[gtsam.Values, dict[str, Any]]]


@dataclass
class Solved:
    """A record, its graph and the values and diagnostics (``info`` of
    :func:`~linesam.backends.smoothers.solve.optimize`) of its last solve."""

    rec: GraphRecord
    graph: gtsam.NonlinearFactorGraph
    values: gtsam.Values
    info: dict[str, Any]


def ladder_solves(graph: gtsam.NonlinearFactorGraph, rec: GraphRecord, online: gtsam.Values,
                  n_poses: int, cfg: SmootherConfig) -> tuple[Solves, list[str]]:
    """The batch solves of ``graph`` (of ``rec``) that ``batch_init`` asks for: from iSAM2's
    estimate ``online``, then (``"ladder"``: only if that one failed or did not converge;
    ``"both"``: always) from dead reckoning. Returns the solves by start and the failures."""
    solves: Solves = {}
    failures = []
    inits = {"isam2": lambda: online,
             "dead_reckoning": lambda: dead_reckoning_values(rec, n_poses)}
    mode = cfg.batch_init
    chosen = list(inits) if mode in ("both", "ladder") else [mode]
    for init_name in chosen:
        if (mode == "ladder" and init_name == "dead_reckoning" and "isam2" in solves
                and solves["isam2"][1]["converged"]):
            break  # 150 of 150 solves: dead reckoning was never lower by > 1e-9 relative
        init = inits[init_name]()
        try:
            solves[init_name] = optimize(graph, init, cfg)
        except RuntimeError as exc:
            failures.append(f"from {init_name}: {exc}")
    return solves, failures


def best_solve(solves: Solves, online: gtsam.Values, e_isam: float, cfg: SmootherConfig
               ) -> tuple[str, gtsam.Values, dict[str, Any]]:
    """The start, values and info of the solve of least final error; with an optimizer other
    than LM, iSAM2's estimate ``online`` (of error ``e_isam``) instead if that error is higher
    (start ``"isam2_estimate"``, no iterations). With LM the solve from iSAM2's estimate never
    ends above it, so nothing is compared (the default path is LM's choice alone; "gnc"'s
    solves are LM's)."""
    best = min(solves, key=lambda n: solves[n][1]["final_error"])
    values, info = solves[best]
    if cfg.optimizer not in ("lm", "gnc") and info["final_error"] > e_isam:
        kept = {"iterations": 0, "initial_error": e_isam, "final_error": e_isam,
                "time_s": 0.0, "converged": True, "stop_reason": "isam2_estimate_kept"}
        return "isam2_estimate", online, kept
    return best, values, info


def resolve(rec: GraphRecord, init: gtsam.Values, n_poses: int, cfg: SmootherConfig, what: str,
            diagnostics: dict[str, Any]) -> Solved | None:
    """Solve the changed record ``rec`` (renumbered) from ``init``; None if the solve failed
    (``{what}_warning``). Its time is added to ``batch_time_s``."""
    rec, init = renumbered(rec, init, n_poses)
    graph = build_graph(rec, cfg.robust, cfg.robust_k)
    try:
        values, info = optimize(graph, init, cfg)
    except RuntimeError as exc:
        diagnostics[f"{what}_warning"] = f"re-solve failed ({exc})"
        return None
    diagnostics["batch_time_s"] += info["time_s"]
    return Solved(rec, graph, values, info)


def gnc_step(state: Solved, n_poses: int, cfg: SmootherConfig, diagnostics: dict[str, Any]
             ) -> tuple[Solved, dict[int, int]]:
    """Graduated non-convexity (:func:`~linesam.backends.smoothers.solve.gnc`) from the first
    solve, then the record without the measurements it rejected (final weight below 0.5; a line
    only they measured leaves the map), solved again with LM. Returns the new state and the new
    id of each line of ``state.rec`` that stays. Sets the ``gnc_*`` diagnostics: the counts of
    candidate (line) measurements, inliers and rejected ones, the rejected ones as
    ``[pose, row]`` (the pose's index among the steps, the measurement's row in its step), the
    lines removed, GNC's iterations and stopping reason. A failed re-solve keeps ``state``
    (``gnc_warning``)."""
    rec = state.rec
    values, weights, info = gnc(rec, state.values, cfg)
    keep = [w >= 0.5 for w in weights]
    rejected = [[int(k), int(rec.measurement_rows[k][i]) if k in rec.measurement_rows else -1]
                for (k, _, _, _), kp in zip(rec.scans, keep, strict=True)
                for i in np.flatnonzero(~kp)]
    n = sum(len(kp) for kp in keep)
    diagnostics.update(gnc_candidates=n, gnc_inliers=n - len(rejected),
                       gnc_rejected=len(rejected), gnc_rejected_measurements=rejected,
                       gnc_iterations=info["iterations"], gnc_stop_reason=info["stop_reason"],
                       gnc_converged=info["converged"])
    diagnostics["batch_time_s"] += info["time_s"]
    before = {j for _, ids, _, _ in rec.scans for j in ids}
    identity = {j: j for j in before}
    if not rejected:
        diagnostics["gnc_removed_lines"] = 0
        return state, identity
    pruned = without_measurements(rec, keep)
    new = resolve(pruned, values, n_poses, cfg, "gnc", diagnostics)
    if new is None:
        diagnostics["gnc_removed_lines"] = 0
        return state, identity
    diagnostics["gnc_removed_lines"] = len(before) - len(pruned.first_seen)
    return new, line_numbering(pruned)


def realign_step(state: Solved, retired_at: dict[int, int], n_poses: int, cfg: SmootherConfig,
                 diagnostics: dict[str, Any]) -> Solved:
    """One pass of :func:`~linesam.backends.smoothers.realign.realign_segments` (a second one
    changed the mean ATE on ``nonlinear`` seeds 0-19 by +0.005 m) and its re-solve, if
    ``realign_heading_std_deg`` > 0; ``retired_at``: the pose at which a circle took each line
    over (``state.rec``'s ids). Sets ``batch_realigned_segments``."""
    moved = 0
    if cfg.realign_heading_std_deg > 0:
        new_rec, init, n_moved = realign_segments(state.rec, state.values, n_poses, cfg,
                                                  retired_at)
        new = resolve(new_rec, init, n_poses, cfg, "realign", diagnostics) if n_moved else None
        if new is not None:
            state = new
            moved = n_moved
    diagnostics["batch_realigned_segments"] = moved
    return state


def reassociation_rounds(state: Solved, n_poses: int, cfg: SmootherConfig,
                         diagnostics: dict[str, Any]) -> Solved:
    """Up to ``reassociation_rounds`` rounds of
    :func:`~linesam.backends.smoothers.reassociation.reassociate`, each re-solved, until one
    changes nothing or its re-solve fails. Sets the ``batch_reassociation_*`` counts."""
    dropped = merged = 0
    for _ in range(cfg.reassociation_rounds):
        new_rec, counts = reassociate(state.rec, state.graph, state.values, cfg)
        if not (counts["dropped"] or counts["merged"]):
            break
        new = resolve(new_rec, state.values, n_poses, cfg, "reassociation", diagnostics)
        if new is None:
            break
        state = new
        dropped += counts["dropped"]
        merged += counts["merged"]
        diagnostics["batch_reassociated_final_error"] = state.info["final_error"]
    diagnostics["batch_reassociation_dropped"] = dropped
    diagnostics["batch_reassociation_merged"] = merged
    return state


def pose_marginals_at(graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, n_poses: int,
                      poses: NDArray) -> NDArray:
    """(n_poses, 3, 3) the exact map-frame marginal of every pose at the optimum ``values``
    (raises GTSAM's RuntimeError for an indeterminate system)."""
    marg = gtsam.Marginals(graph, values)
    return pose_marginals_map_frame(
        np.stack([marg.marginalCovariance(X(k)) for k in range(n_poses)]), poses)


@register
class BatchSmoother(_LineSmoother):
    name = "batch"
    description = "batch smoothing (LM / GN / Dogleg) of the whole graph, custom line factors"

    def result(self) -> Result:
        """The online smoother's result, then the batch solve and the hindsight steps (see
        the module docstring)."""
        r = super().result()
        cfg, diag = self.config, r.diagnostics
        # the record's graph with its line ids made contiguous (online merges leave gaps)
        rec, online = renumbered(self.rec, self.solver.values(), self.n_poses)
        graph = build_graph(rec, cfg.robust, cfg.robust_k)  # with circles
        e_isam = float(graph.error(online))
        diag["isam2_final_error"] = e_isam
        solves, failures = ladder_solves(graph, rec, online, self.n_poses, cfg)
        for init_name, (_, info) in solves.items():
            for key in ("final_error", "stop_reason", "iterations"):
                diag[f"batch_from_{init_name}_{key}"] = info[key]
        if not solves:
            r.smoothed_trajectory = self.smoothed_isam2()
            diag["batch_warning"] = ("batch solve failed (" + "; ".join(failures)
                                     + "); incremental kept")
            r.exports["graph.txt"] = self.graph_text(r.smoothed_trajectory)
            return r
        best, values, info = best_solve(solves, online, e_isam, cfg)
        if best == "isam2_estimate":
            diag["batch_warning"] = (f"the {cfg.optimizer} solve ended above iSAM2's error; "
                                     "iSAM2's estimate kept")
        elif not info["converged"]:
            diag["batch_warning"] = (f"batch solve did not converge in "
                                     f"{info['iterations']} iterations")
        diag.update({f"batch_{k}": v for k, v in info.items()})
        diag["batch_init"] = best
        diag["batch_time_s"] = sum(i["time_s"] for _, i in solves.values())
        first = Solved(rec, graph, values, info)
        new_id = line_numbering(self.rec)  # rec's ids are renumbered
        if cfg.optimizer == "gnc":  # rejected measurements leave; renumbered again
            first, gnc_id = gnc_step(first, self.n_poses, cfg, diag)
            new_id = {j: gnc_id[i] for j, i in new_id.items() if i in gnc_id}
        retired_at = {new_id[j]: k for j, k in self.retired_at.items() if j in new_id}
        state = realign_step(first, retired_at, self.n_poses, cfg, diag)
        state = reassociation_rounds(state, self.n_poses, cfg, diag)
        self._report(r, state, first)
        return r

    def _report(self, r: Result, state: Solved, first: Solved) -> None:
        """The last solve's diagnostics (``batch_last_*``: the first solve unless a hindsight
        step changed the graph), its trajectory, pose marginals and ``graph.txt``."""
        diag, last = r.diagnostics, state.info
        for key in ("final_error", "converged", "stop_reason", "iterations"):
            diag[f"batch_last_{key}"] = last[key]
        if last is not first.info and not last["converged"]:
            note = (f"the re-solve after re-association did not converge in "
                    f"{last['iterations']} iterations")
            old = diag.get("batch_warning")
            diag["batch_warning"] = f"{old}; {note}" if old else note
        rec, values = state.rec, state.values
        self.final_record = rec
        r.smoothed_trajectory = poses_of(values, self.n_poses)
        try:  # the exact marginal of each pose at the batch optimum
            r.smoothed_covariances = pose_marginals_at(state.graph, values, self.n_poses,
                                                       r.smoothed_trajectory)
        except RuntimeError as exc:
            diag["batch_marginals_warning"] = f"marginals failed ({exc})"
        self.final_values = values
        # the batch optimum's poses, lines and circles (not the incremental estimate's)
        rec.circle_estimates = _circles_of(values, rec)
        r.exports["graph.txt"] = graph_io.graph_text(
            rec, r.smoothed_trajectory,
            lines_of(values, len(rec.first_seen)) if rec.first_seen else None)
