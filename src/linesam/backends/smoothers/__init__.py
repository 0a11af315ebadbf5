"""Factor-graph smoothing back-ends: ``isam2`` (incremental) and ``batch`` (full smoothing).

Both build the same graph online, one step at a time: a prior on the first pose,
``BetweenFactorPose2`` odometry, a heading factor where the step has a compass reading, one
:func:`~linesam.factors.line_factor.scan_factor` per scan holding all of its line observations
(the custom factor with the piecewise model; with a robust kernel, ``robust != "none"``, one
factor per line instead, :func:`~linesam.factors.line_factor.line_factors`, so a kernel weighs
each line, with the scan's joint covariance decorrelated by its Cholesky factor) and, for a
curved wall, circle factors. With ``optimizer = "gnc"`` the batch re-solves with graduated
non-convexity and drops what it rejects (:func:`~linesam.backends.smoothers.solve.gnc`). Each scan
is associated at the current estimate with the *joint* marginal covariance of the current pose
and the landmarks (one Bayes-tree query per step). After every step the iSAM2 estimate and that
marginal are the back-end's estimate. At the end ``isam2`` reports its last estimate of every
pose with iSAM2's marginals; ``batch`` solves the whole graph again, realigns and re-associates
with hindsight, and reports that optimum with its exact marginals.

Variables and frames (keys of :mod:`linesam.factors.graph`):

* pose ``X(k)``, ``k`` = 0.. the step's index among the steps seen: a ``gtsam.Pose2``, x, y [m]
  and heading psi [rad] of the vehicle in the map frame. GTSAM's Pose2 tangent (``retract``,
  every marginal it returns) is in the *body* frame; every estimate and covariance this package
  hands out is rotated into the map frame (x, y, psi), as every other back-end's
  (:mod:`~linesam.backends.smoothers.frames`).
* line ``L(j)``: a ``Vector2`` (rho [m], theta [rad]) in normal form in the map frame, ``j`` the
  line's index in order of birth (online merges leave gaps; a record is
  :func:`~linesam.backends.smoothers.records.renumbered` before a batch solve or a graph file).
* circle ``C(c)``: a ``Vector3`` (centre x, y, radius [m]) in the map frame.
* full iSAM2 only: line and circle copies (``m``/``n`` symbols), hidden behind ``L``/``C``
  (:mod:`~linesam.backends.smoothers.solvers`).

A scan's measurements are in the vehicle frame (rho, theta with (2, 2) covariances); the
:class:`~linesam.factors.graph.GraphRecord` holds everything added to the graph, so a batch
solve, a hindsight step or a graph file rebuilds the same graph (``build_graph``). GTSAM's error
is ``0.5 * sum of squared whitened residuals``; chi-square costs are twice that.

Modules:

* :mod:`~linesam.backends.smoothers.config`: :class:`SmootherConfig` (no GTSAM import).
* :mod:`~linesam.backends.smoothers.solvers`: full iSAM2 and the fixed-lag smoother behind
  :class:`IncrementalSolver`.
* :mod:`~linesam.backends.smoothers.online`: the online smoother and the ``isam2`` back-end.
* :mod:`~linesam.backends.smoothers.online_association`: one scan's association.
* :mod:`~linesam.backends.smoothers.batch`: the ``batch`` back-end and its ladder.
* :mod:`~linesam.backends.smoothers.realign`: hindsight realignment.
* :mod:`~linesam.backends.smoothers.reassociation`: hindsight re-association.
* :mod:`~linesam.backends.smoothers.records`: graph-record helpers.
* :mod:`~linesam.backends.smoothers.solve`: the batch solve (LM, GN, Dogleg).
* :mod:`~linesam.backends.smoothers.frames`: Pose2 tangent to map frame.
* :mod:`~linesam.backends.smoothers.graph_file`: :func:`solve_graph_file`.

Why it is built this way, with the measurements: docs/design-smoothers.md.

Importing this package imports none of its modules (so importing
:mod:`~linesam.backends.smoothers.config` loads no GTSAM): each name below is imported from its
module when first asked for. The back-ends register (``@register``) when their modules are
imported: :mod:`linesam.backends` does so when a back-end is asked for (its ``BUILTIN`` table
names ``batch`` and ``online``, and this package's ``config`` for validating a configuration).
"""

from __future__ import annotations

import importlib
from typing import Any

#: every public name and the module that defines it
_EXPORTS = {
    "BatchSmoother": "batch",
    "CIRCLE_ABSORB_MEASUREMENTS": "online",
    "COPY_FRACTION": "solvers",
    "ISAM2Smoother": "online",
    "IncrementalSolver": "solvers",
    "REALIGN_TIE": "realign",
    "ScanAssociation": "online_association",
    "SmootherConfig": "config",
    "associate_scan": "online_association",
    "circle_measurement_d2": "reassociation",
    "greedy_by_row": "realign",
    "line_numbering": "records",
    "make_solver": "solvers",
    "measurement_d2": "reassociation",
    "merge_candidates": "reassociation",
    "optimize": "solve",
    "pose_marginals_map_frame": "frames",
    "realign_segments": "realign",
    "reassociate": "reassociation",
    "renumbered": "records",
    "solve_graph_file": "graph_file",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
