"""Factor-graph smoothing back-ends: ``isam2`` (incremental) and ``batch`` (full smoothing).

Both build the same graph online, one step at a time: a prior on the first pose,
``BetweenFactorPose2`` odometry, a heading factor where the step has a compass reading, and one
:func:`~linesam.factors.line_factor.scan_factor` per scan holding all of its line observations
(the custom factor with the piecewise model). Data association uses the current iSAM2 estimate
and the *joint* marginal covariance of the current pose and the lines (one Bayes-tree query per
step, propagated through the odometry like an EKF prediction) with the same gates, extent check
and JCBB option as the filters (:mod:`linesam.backends.slam_association`); new lines are
initialised through ``g``. After every step the iSAM2 estimate and that marginal are the
back-end's estimate; no marginal of an older pose is computed until the end, where every pose's
exact marginal (iSAM2's, or at the batch optimum ``gtsam.Marginals``) is the final trajectory's
covariance. GTSAM's ``Pose2`` marginals are in the body-frame tangent; they are rotated into the
map frame (x, y, psi) of every other back-end. Measured on 10 seeds of ``slam`` (with the arc):
mean pose NEES 10.2 with block-diagonal marginals in the association, 4.4 with the joint one,
5.1 -> 3.4 with the rotation (extent check on). iSAM2's factor callbacks receive a held
reference to its linearisation point, not a copy (see :mod:`linesam.factors`).

Step cost of full iSAM2: the current pose, the lines and their joint marginal come from one
joint marginal Bayes net of those keys (``ISAM2.jointBayesNet``), whose mean is their exact
Gauss-Newton step (equal to a full back-substitution's to 1e-9, tested). The per-key
``calculateEstimate`` used before runs iSAM2's back-substitution of the *whole* tree after every
update: every arena pose's clique has lines in its separator and a re-eliminated clique always
marks its frontals changed, so the wildfire threshold never stops it (1.1 ms CPU per step at
1,000 poses, 7.2 ms at 5,000). iSAM2 still updates the deltas inside every
``relinearize_skip``-th update, to check them (with ``partial_relinearization_check``, the
default, only in the cliques the update touched). CPU ms per step,
``benchmarks/bench_smoothers.py --sections 5000``: 2.25 at 1,000 poses -> 4.89 at 5,000 (2.2x),
per-key estimates 3.36 -> 12.01 (3.6x).
With one variable per line, what still grew was inside ``ISAM2.update``: it gathers every
factor of every re-eliminated variable (``ISAM2::relinearizeAffectedFactors``), the lines are
re-eliminated at every step and every pose that saw a line holds a factor on it, so each step
walks O(poses) factors (arena without the arc: 1.61 ms CPU per step at 1,000 poses, 14.1 ms
at 20,000). Full iSAM2 therefore splits each line into a chain of copies, a new one every
``line_copy_steps`` poses, tied by near-equalities (:class:`_FullISAM2`; solved to convergence,
the split graph's solution is the unsplit graph's optimum to 1e-6, tested): every variable's
factors are bounded, and the step grows much less: 2.0-2.3x from 1,000 to 20,000 poses, 2.07x
and 2.22x (two runs) with the online merge of duplicate lines on at gate 0.99
(:class:`SmootherConfig`, off by default; 10 lines at the end) and 1.85-1.93x with the merge
gate at 0.9999 (5 lines), which merges distinct walls on the marina. ``ISAM2.update`` grows with
the number of lines, and alone still grew 0.23 -> 1.28 ms (5.5x, 5 lines), mostly in the
destructor of the Bayes tree that ``recalculateIncremental`` builds (GTSAM's breadth-first
destructor walks every clique below it, O(poses) per update: 39 % of the samples at 18,000
poses on a machine with slower memory, where the step grew 3.1x). :mod:`linesam.bayes_tree_patch`
replaces that destructor on the gtsam 4.3.0 wheel (same frees, no walk; estimates bit-identical):
``trace_isam2.py 20000 --no-arc`` 2.06 -> 3.13 ms per step (1.52x) against 2.42 -> 7.47 ms
(3.09x) with GTSAM's, the same run and machine (benchmarks/RESULTS.md, session 7); the rest of
the step (association, the joint query) hardly grows. Every line's current variable and the
newest pose are ordered last in every update (``lines_last``), so that query is (nearly) the
root clique's marginal: with GTSAM's ordering a line not measured for a while sinks, and with
the arc (more lines, some seen rarely) the query grew 1.18 -> 19.4 ms from 1,000 to 10,000
poses.
``fixed_lag_steps`` bounds it by marginalising. The online estimate follows another path with
copies (another linearisation point per copy): on 8 seeds of 1,500 steps, no systematic change
of ATE or map size, single seeds up to 0.31 m apart (RESULTS.md). Estimates of the joint Bayes
net query against the per-key one: ``linesam run --preset slam --backends isam2 --seeds 0-4``:
largest relative change of ATE, final error and NEES 6e-7 (50 steps) and 7e-5 (``--steps
1000``), with the same lines found and measurements dropped (before the copies).

``isam2``'s final trajectory is its last estimate of all poses. ``batch`` re-solves the whole
graph at the end with Levenberg-Marquardt (:mod:`linesam.factors.solve`; or GTSAM's
Gauss-Newton / Dogleg) from the iSAM2 estimate and, if that does not converge (or with
``batch_init = "both"``), from dead reckoning with the lines' first observations, keeping the
lower final error: LM is monotone, so the batch error never exceeds iSAM2's on the same graph.
From dead reckoning alone LM stopped in local minima (relative decrease below 1e-5) on
`nonlinear` in 26 of 50 seeds, up to 140x iSAM2's error: the heading drift puts lines and poses
in other basins of the piecewise model; from the iSAM2 estimate it converged in all 150 solves
and dead reckoning was never lower by more than 1e-9 relative. Each solve's final error,
iterations and stopping reason are in the diagnostics. A failed or
non-converged batch solve is reported in the diagnostics (and the report), and the incremental
solution is kept.

``batch`` then re-associates with hindsight (``reassociation_rounds``, :func:`reassociate`): at
the optimum, a measurement whose residual is beyond a chi-square gate is dropped, and two lines
never measured in one scan whose difference is within a gate of their joint marginal are merged
(a wall the online extent check split into two lines, because its two ends were seen apart);
the graph is solved again. Its final trajectory, marginals and ``graph.txt`` are those of the
last graph (``final_record``). On seeds 0-49 of ``--preset slam`` (mean final ATE / EKF online
ATE, the same graph without re-association, i.e. iSAM2's final, -> batch with it): slam 0.794 ->
0.750, slam_no_arc 0.815 -> 0.776, nonlinear 0.967 -> 0.948; mean NEES of the smoothed poses
4.79 -> 4.59, 3.15 -> 3.11, 160 -> 153. Residual tests cannot see a *consistent* wrong
association: on ``nonlinear`` the EKF and the online smoothers lock onto the arena's near
60-degree rotational alias in 15 of 50 seeds, mostly right after a return to the origin (heading
std 18-31 deg). Before the re-association, :func:`realign_segments` tries rotation
hypotheses of the trajectory after each such weak heading step, each re-associated and scored
against the map built before it (not the whole-graph optimum, which has absorbed the wrong
association). ``scripts/diag_alias.py`` measured whether the graph can tell the two apart: in
35 aliased segments of 16 of seeds 0-49 (each judged with the truth's past), the truth's
rotation cost less than the nearer alias (+-60 deg) by more than 5 in 29 with the truth's
association (in 16 with nearest-neighbour association), within 5 in 4 and more in 2 (seed 14
at step 33, seed 22 at step 11: information limits of these costs); with the truth's
rotations the batch's mean ATE would be 0.345 m instead of 0.656. Mean batch final ATE / EKF
ATE on ``nonlinear`` (``linesam run --preset slam --backends ekf,batch,isam2 --seeds 0-49``):
0.869 with rigid rotations within three heading stds scored against the optimum -> 0.783
with the hypotheses (9 seeds better by > 0.1 m, 7 worse; mean NEES of the smoothed poses 131
-> 137); seeds 50-99: 0.735 -> 0.616 (11 better, 2 worse). ``slam`` and ``slam_no_arc`` have
no step above the threshold (0.749, 0.776, unchanged). These numbers were measured without the
curvature test and model error of :mod:`linesam.backends.slam_association` (merged later; they
change the online association, so the EKF's ATE too): ``docs/results-slam.md`` has the
current ones; read the batch's ATE on its own there, not only the ratio. Cost: each weak
segment runs about 14 solves of the graph up to it (the prefix, 1 + ``realign_candidates``
hypotheses times ``realign_rounds``, the kept association), so ``result()`` grows about
quadratically with the run (review, ``nonlinear`` seed 3: 0.8 / 2.5 / 7.1 / 19.4 s at 50 /
100 / 200 / 400 poses; ``--steps 2000 --seed 0``: 13.5 min for the batch back-end alone).
A moved segment does not carry the later poses along: each later segment has to find the
same rotation itself.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import gtsam
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam import bayes_tree_patch
from linesam.backends.association import gate as chi2_gate
from linesam.backends.base import Context, Estimate, Estimator, Result, register
from linesam.backends.circle_map import (
    BearingExtent,
    C,
    circle_compatibility,
    find_circle,
    orient,
    tangent_to,
)
from linesam.backends.line_ekf import LineEKF, _blockdiag
from linesam.backends.motion import motion
from linesam.backends.slam_association import (
    Extents,
    associate,
    grown,
    merge_pairs,
    segments_to_map,
)
from linesam.backends.slam_common import (
    SLAMConfig,
    line_blocks,
    map_estimate,
    odometry_of,
    scan_covariance,
    vehicle_measurements,
)
from linesam.config import Range
from linesam.errors import EstimationError
from linesam.factors import graph_io
from linesam.factors.circle_factor import circle_factor
from linesam.factors.graph import (
    GraphRecord,
    L,
    X,
    build_graph,
    circle_graph,
    dead_reckoning_values,
    lines_of,
    poses_of,
)
from linesam.factors.line_factor import (
    heading_factor,
    line_error,
    odometry_factor,
    pose_prior,
    scan_factor,
)
from linesam.factors.solve import LMSettings, levenberg_marquardt
from linesam.geometry.angles import wrap_angle
from linesam.geometry.circles import circle_residual
from linesam.geometry.lines import TWIN_JACOBIAN, align_to, line_residual
from linesam.geometry.transforms import between, g, h
from linesam.steps import Step


@dataclass(frozen=True)
class SmootherConfig(SLAMConfig):
    """``optimizer`` for the batch solve: "lm", "gn" or "dogleg"; ``max_iterations``;
    iSAM2 ``relinearize_threshold``, ``relinearize_skip`` and ``wildfire_threshold`` (how
    small a change stops the partial back-substitution); ``fixed_lag_steps`` > 0 makes
    ``isam2`` a fixed-lag smoother (``gtsam.IncrementalFixedLagSmoother``): poses older than the
    lag and lines unseen for that long are marginalised, which bounds the step time; a line
    that was marginalised is no longer associated (a re-observation starts a new line);
    ``robust``: "none", "huber" or "cauchy" on the line factors with parameter
    ``robust_k``; ``min_prior_variance``: floor of the first pose's prior variances;
    ``batch_init``: where the batch solve starts: "ladder" (from the iSAM2 estimate; from dead
    reckoning too only if that solve fails or does not converge; the lower final error wins),
    "both" (always both), "isam2" or "dead_reckoning"; ``reassociation_rounds``: rounds of
    hindsight re-association after the batch solve (:func:`reassociate`: measurements whose
    residual at the optimum is beyond the ``outlier_probability`` gate are dropped, only the
    worst of those sharing a line or within ``outlier_window`` poses per round (dropping every
    failing one at once also dropped good neighbours of a gross outlier; on ``nonlinear`` seeds
    0-19 batch / EKF ATE 0.763 that way, 0.771 with a window of 10, 0.770 with 6 rounds), lines that
    are the same line within the ``merge_probability`` gate are merged, then the graph is
    solved again), 0: none; ``realign_heading_std_deg`` > 0: before that, the pieces of the
    trajectory after each odometry step of heading std above it are re-aligned
    (:func:`realign_segments`), 0: off (15 deg: above the per-step heading std of the arena's
    ``nonlinear`` condition, 10 deg, below its returns to the origin, 18-31 deg);
    ``realign_margin``: how much lower a rotation's cost (a sum of squared Mahalanobis
    distances, dimensionless) must be than none's to be taken, beyond :data:`REALIGN_TIE`
    times that cost (0: the least cost wins unless it ties with none);
    ``realign_candidates``: rotation hypotheses tried per segment besides none;
    ``realign_rounds``: association + solve rounds per hypothesis; ``realign_window``: the
    hypotheses are screened with the prefix replaced by its marginal at its optimum
    (:func:`_prefix_prior`: a solve of the segment and the prefix's lines, not of the prefix's
    poses), and the whole graph is solved only for the best rotation, no rotation and the kept
    association, which decide (50-step ``nonlinear`` seeds 0-49: the same final trajectories to
    6e-7 m; seed 3 at 400 poses ``result()`` 16.8 -> 7.7 s CPU; seed 0 at 2,000 poses, where
    some decisions differ: 336 -> 176 s, final ATE 3.19 -> 2.89 m); false: every hypothesis
    solves the whole graph. On ``nonlinear`` seeds 50-99 (mean batch / EKF ATE): off 0.941;
    rigid rotations within three heading stds scored against the whole-graph optimum (the former
    method) 0.735; the hypotheses against the prefix map 0.616 (margin 0, 3 candidates, 3
    rounds; margins 10 and 20 were worse with an earlier variant of the hypotheses: 0.820,
    0.969).

    Full iSAM2's step cost: ``line_copy_steps`` > 0 starts a new variable for every line every
    that many poses, tied to the last one with :data:`COPY_FRACTION` of the line's marginal
    covariance (see :class:`_FullISAM2`), 0: one variable per line; no copies in the fixed-lag
    smoother; ``partial_relinearization_check``: iSAM2 checks the deltas for relinearisation
    only in the cliques its update touched (GTSAM's ``enablePartialRelinearizationCheck``);
    ``factorization``: iSAM2's elimination, "cholesky" or "qr". CPU ms per step on the arena
    without its arc, ``benchmarks/trace_isam2.py 20000 --no-arc`` (benchmarks/RESULTS.md): one
    variable per line 1.61 at 1,000 poses -> 14.12 at 20,000 (8.8x); with copies 2.0-2.3x;
    with copies and the online merge 1.65 -> 3.41 and 1.78 -> 3.95 (2.07x, 2.22x; 10 lines),
    with the merge gate at
    0.9999 1.71 -> 3.30 and 1.76 -> 3.26 (1.93x, 1.85x; 5 lines), the rest being GTSAM's
    O(poses) destructor walk inside ``ISAM2.update``, which :mod:`linesam.bayes_tree_patch`
    removes (1.52x without the merge, session 7). ``lines_last``: full iSAM2 orders the current
    variable of every line and the new pose last in every update (``constrainedKeys``) and
    re-eliminates the lines already there (``extraReelimKeys``: GTSAM drops constrained keys
    outside the update's affected cliques), so the step's joint query (the pose and every
    line) stays at the root: on 240 arena steps all of them in the root clique after 95.8 % of
    the steps and one clique below it after the others (tested). The root is then a dense block
    of 2 x lines + 3 dimensions, re-eliminated at every update. false: GTSAM's default (only
    the update's own keys last), where a line not measured for a while sinks into the tree (22
    cliques deep on those 240 steps) and every query of it walks the path to the root. Measured
    with the arc (``trace_isam2.py``, CPU ms; benchmarks/RESULTS.md, session 8): the joint query
    0.41 at 1,000 poses -> 0.70 at 10,000 (20 -> 29 lines) against 1.18 -> 19.4 (21 -> 37
    lines) without; at 8,000 poses of a run without, a query of the pose and one line took
    0.16-0.22 ms for the three lines in the root clique and 24.7-33.1 ms for 25 of the 31.
    The estimate is another iSAM2 approximation of the same graph (what each update
    re-eliminates changes): on those 240 steps the final error 503.52 against 503.45, poses
    within 2.5 cm (tested).

    ``online_merge_probability`` (<= 0.5: off, the default; of :class:`SLAMConfig`, which the
    filters apply by conditioning, :class:`~linesam.backends.slam_common.OnlineMerge`; here full
    iSAM2 only, not the fixed-lag smoother): before each step whose predicted heading std is at
    most ``online_merge_max_heading_std`` [deg], two live lines that are the same line within
    this chi-square gate of their joint marginal, never measured in one scan, with overlapping
    observed extents and neither split off a curve, are merged: the later one is tied to the
    earlier one (a near-equality of :data:`COPY_FRACTION` times the covariance of their
    difference), its measurements become the earlier one's in the record (so ``batch`` solves
    the merged graph, which iSAM2's tie approximates to that slack) and it takes no more
    measurements (:func:`~linesam.backends.slam_association.merge_pairs`). The default gate
    (0.99) and its effect on the 50 seeds of ``--preset slam``: see
    :class:`~linesam.backends.slam_common.OnlineMerge` and benchmarks/RESULTS.md. Why the
    heading limit and overlapping extents: an earlier variant (extents within
    ``extent_tolerance``, no heading limit) made ``nonlinear`` worse, isam2 ATE 0.761 -> 0.795
    m, NEES 130 -> 143: with the pose that uncertain the extent check and the merge alternate (a
    line born beyond a line's extent at the predicted pose, merged into it at the updated one;
    seed 75: 5 merges and 19 lines in 19 steps, then an indeterminate system). On the
    20,000-pose arena without the arc (seed 0) merges at steps 24 and 56 leave one line per
    wall; the lines that tail odometry errors start later (d2 14.9 at step 4,479, 19.4 at step
    6,851 from their walls) are beyond the gate and are then driven apart as below, so the map
    still grows to 10 lines. The extent check splits a straight wall whose two ends are first
    seen apart; once both pieces cover the wall, nearest-neighbour association shares its
    measurements between them like two k-means centres, which drives them apart and makes both
    overconfident (arena without the arc, seed 0: the two pieces of the bottom wall 0.17 m apart
    with d2 1.7 when their extents first met at step 23, 0.25 m and d2 37 at step 300, 0.27 m
    and d2 3,374 at step 19,750; four walls held by six lines from step 37, ten by step 17,598).

    ``circle_landmarks`` (full iSAM2 only: the fixed-lag smoother runs without circles and says
    so in its ``circle_note`` diagnostic):
    a curved wall becomes one circle landmark (:mod:`linesam.backends.circle_map`,
    :mod:`linesam.factors.circle_factor`). Every ``circle_check_steps`` poses, at a step whose
    predicted heading std is within ``curvature_max_heading_std``, the lines the curvature test
    found curved that have at least ``circle_min_measurements`` measurements are searched for a
    circle tangent to at least ``circle_min_lines`` of them
    (:func:`~linesam.backends.circle_map.find_circle`). A circle found enters the graph as a
    ``Vector3`` ``C(c)`` with a prior of its fit, covariance times ``circle_prior_inflation``
    (the fit reuses measurements of lines that stay in the graph; with 100 the prior let the
    first measurement, of the straight wall next to the arc, into the circle, which turned
    tangent to that wall: seed 1, step 151). It takes those lines over: they keep their factors
    and stay in the map, but take no more measurements; a line born later that is a tangent of
    the circle, at its own tangent points or where it touches the circle inside the circle's
    observed extent, is taken over too. Measurements are then associated with lines and circles
    together (the same gates and GNN; a circle may take several measurements of one scan), a
    circle within its observed extent of tangent-point bearings
    (:class:`~linesam.backends.circle_map.BearingExtent`, widened by ``extent_tolerance``);
    circles get copies like lines. Measured (``scripts/diag_isam2_failure.py --steps 20000
    --seed N circle_landmarks=true``, the arena of ``benchmarks/bench_smoothers.py`` with its
    arc as tangents): seeds 0-3 hold 20,000 steps and seed 4 fails at 3,784 (a -2.66 sd heading
    error at a return move, then a rotated copy of a straight wall); without, seeds 0, 1 and 4
    fail (at 15,048, 16,051 and 2,798); the step time at 20,000 poses is 0.94-1.65x that at
    1,000 (seed 0, four runs; benchmarks/RESULTS.md, session 10); with
    ``association.new_landmark_probability = 0.999999999`` as well all five seeds hold (1.53x
    and 1.56x). ``batch`` solves the graph with its circles (from the iSAM2 estimate first, so
    its final error never exceeds iSAM2's), realigns (the prefix, window and hypothesis
    graphs hold the circles; a circle's measurements keep their circle in every hypothesis)
    and re-associates (a circle measurement beyond the outlier gate is dropped like a line's;
    circles are never merged). On by default: over 50 seeds of ``--preset slam --steps 1000``
    (condition ``slam``; benchmarks/RESULTS.md, session 11) circles were found in 49 runs, the
    mean final-trajectory ATE fell from 0.279 to 0.238 m (isam2; batch 0.281 to 0.238 m) and
    the mean pose NEES from 29.0 to 24.9; the 50-step runs of the preset never reach a circle.
    The record (so ``graph.txt`` and
    ``linesam.backends.smoothers.solve_graph_file``) holds the circles' priors, measurements and
    estimates (:mod:`linesam.factors.graph_io`)."""

    optimizer: Literal["lm", "gn", "dogleg"] = "lm"
    max_iterations: Annotated[int, Range(1, 100_000)] = 100
    relinearize_threshold: Annotated[float, Range(0.0, 10.0)] = 0.1
    relinearize_skip: Annotated[int, Range(1, 1000)] = 10
    robust: Literal["none", "huber", "cauchy"] = "none"
    robust_k: Annotated[float, Range(1e-6, 1e6)] = 1.345
    min_prior_variance: Annotated[float, Range(1e-15, 1.0)] = 1e-9
    wildfire_threshold: Annotated[float, Range(0.0, 10.0)] = 0.001
    fixed_lag_steps: Annotated[int, Range(0, 10_000_000)] = 0
    batch_init: Literal["ladder", "both", "isam2", "dead_reckoning"] = "ladder"
    reassociation_rounds: Annotated[int, Range(0, 100)] = 3
    outlier_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.999
    outlier_window: Annotated[int, Range(0, 10_000_000)] = 10
    merge_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.99
    realign_heading_std_deg: Annotated[float, Range(0.0, 180.0)] = 15.0
    realign_margin: Annotated[float, Range(0.0, 1e6)] = 0.0
    realign_candidates: Annotated[int, Range(1, 144)] = 3
    realign_rounds: Annotated[int, Range(1, 100)] = 3
    realign_window: bool = True
    partial_relinearization_check: bool = True
    factorization: Literal["cholesky", "qr"] = "cholesky"
    line_copy_steps: Annotated[int, Range(0, 10_000_000)] = 200
    lines_last: bool = True
    circle_landmarks: bool = True
    circle_min_lines: Annotated[int, Range(4, 1000)] = 4
    circle_min_measurements: Annotated[int, Range(1, 10_000_000)] = 10
    circle_check_steps: Annotated[int, Range(1, 10_000_000)] = 25
    circle_prior_inflation: Annotated[float, Range(1.0, 1e12)] = 4.0


def optimize(graph, initial, cfg: SmootherConfig) -> tuple[gtsam.Values, dict[str, Any]]:
    """Batch solve; returns the values and diagnostics (iterations, converged, initial and final
    error, stopping reason, time). "lm" is linesam's Levenberg-Marquardt on a Python-owned
    ``Values`` (:mod:`linesam.factors.solve`: no copy of the ``Values`` per factor callback);
    "gn" and "dogleg" are GTSAM's optimisers (their callbacks copy the ``Values``)."""
    if cfg.optimizer == "lm":
        return levenberg_marquardt(graph, initial, LMSettings(max_iterations=cfg.max_iterations))
    if cfg.optimizer == "gn":
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(cfg.max_iterations)
        opt = gtsam.GaussNewtonOptimizer(graph, initial, params)
    else:
        params = gtsam.DoglegParams()
        params.setMaxIterations(cfg.max_iterations)
        opt = gtsam.DoglegOptimizer(graph, initial, params)
    e0 = graph.error(initial)
    t0 = time.perf_counter()
    result = opt.optimize()
    info = {"iterations": int(opt.iterations()), "initial_error": float(e0),
            "final_error": float(graph.error(result)), "time_s": time.perf_counter() - t0}
    info["converged"] = info["iterations"] < cfg.max_iterations
    info["stop_reason"] = "tolerance" if info["converged"] else "max_iterations"
    return result, info


#: A tie's covariance between consecutive copies of a line, as a fraction of the line's
#: marginal covariance at the renewal (not a setting). Ties scaled to each line keep the
#: conditioning of every tie against its line's own information at 1e5. A fixed tie of 1e-4 m
#: and rad failed as indeterminate with Cholesky at the marina's second renewal (step 400; its
#: far lines have rho variances up to 18 m^2), and 1e-5 on the arena; exact
#: ``noiseModel.Constrained`` ties (QR only) failed in the joint marginal query. The tie
#: variances add up along a chain: with n copies a line's marginal widens by about n times
#: this fraction (fixed ties of 1e-4 widened it by 2 % at 79 copies, 6 % at 239).
COPY_FRACTION = 1e-5

#: Measurements a line needs before a known circle may take it over (not a setting)
CIRCLE_ABSORB_MEASUREMENTS = 3

#: Relative cost difference below which a realignment hypothesis ties with no rotation
#: (:func:`realign_segments`; not a setting): the batch LM's relative decrease tolerance.
REALIGN_TIE = LMSettings().relative_tol


def _copy_key(j: int, c: int, base: str = "l") -> int:
    """Key of copy ``c`` >= 1 of line ``j`` (copy 0 is ``L(j)``); with ``base`` "c", of circle
    ``j`` (copy 0 is ``C(j)``)."""
    return gtsam.symbol("m" if base == "l" else "n", (j << 24) | c)


_X_CHR, _L_CHR, _C_CHR = ord("x"), ord("l"), ord("c")  # symbol characters of X, L and C


def _copy_index(key: int | None) -> int:
    """``c`` of a copy's key (:func:`_copy_key`); 0 for None (the line's own ``L(j)``)."""
    return 0 if key is None else gtsam.Symbol(key).index() & ((1 << 24) - 1)


class _FullISAM2:
    """The exact iSAM2 solver (every variable kept).

    Line copies (:meth:`renew`, every ``line_copy_steps`` poses): every line starts a new
    variable, tied to its previous one by a ``BetweenFactorVector`` of zero mean whose
    covariance is :data:`COPY_FRACTION` times the line's marginal covariance (a near-equality
    scaled to each line; see there for what failed). New scan factors take the current copies.
    So no variable holds more than ``line_copy_steps`` scan factors and two ties, and no line's
    current variable is older than ``line_copy_steps`` poses. Without copies every pose that
    saw a line holds a factor on it: iSAM2 gathers every factor of every re-eliminated variable
    (``ISAM2::relinearizeAffectedFactors``) and the lines are re-eliminated at every step, so
    its update is O(poses) (see the module docstring). Every query by ``L(j)`` answers for line
    ``j``'s current copy, and :meth:`values` holds ``L(j)`` = the current copy and no other
    copy: callers see the unsplit graph's variables only.
    """

    def __init__(self, params: gtsam.ISAM2Params, copy_fraction: float = COPY_FRACTION,
                 lines_last: bool = True) -> None:
        self.isam = gtsam.ISAM2(params)
        self.lp: gtsam.Values | None = None
        self.copy_fraction = copy_fraction
        self._current: dict[int, int] = {}  # L(j) -> key of its current copy (if not L(j))
        self.lines_last = lines_last
        self._at_root: set[int] = set()  # L(j) / C(j) whose current variable is kept at the root

    def renew(self, ids: NDArray, lines: NDArray, covs: NDArray, graph, vals,
              base: str = "l") -> None:
        """Start a new copy of line ``ids[i]`` (initialised at ``lines[i]``, its current
        estimate, and tied to its last copy in ``graph`` with ``copy_fraction`` times
        ``covs[i]``, the line's current (2, 2) marginal covariance) for each ``i``; with
        ``base`` "c", of circles (``lines`` (n, 3), ``covs`` (n, 3, 3))."""
        for i, line in enumerate(lines):
            j = int(ids[i])
            key = L(j) if base == "l" else C(j)
            c = _copy_index(self._current.get(key)) + 1
            if c >= 1 << 24:
                raise EstimationError(f"landmark {j}: more than 2^24 copies")
            new = _copy_key(j, c, base)
            vals.insert(new, np.asarray(line, float))
            graph.add(self._tie(self._key(key), new, covs[i]))
            self._current[key] = new

    def _tie(self, k1: int, k2: int, cov: NDArray) -> gtsam.BetweenFactorVector:
        """``v2 - v1 = 0`` with ``copy_fraction`` times ``cov`` (d, d)."""
        d = len(cov)
        Ct = 0.5 * (cov + cov.T) * self.copy_fraction + np.eye(d) * 1e-15
        return gtsam.BetweenFactorVector(k1, k2, np.zeros(d),
                                         gtsam.noiseModel.Gaussian.Covariance(Ct))

    def retire(self, key: int) -> None:
        """``key`` (``L(j)``) takes no more measurements: no longer kept at the root."""
        self._at_root.discard(key)

    def merge(self, a: int, b: int, cov: NDArray, graph) -> None:
        """Tie line ``b``'s current variable to line ``a``'s in ``graph`` (``cov``: the (2, 2)
        covariance of ``b - a``): the online merge of :class:`SmootherConfig`."""
        graph.add(self._tie(self._key(L(a)), self._key(L(b)), cov))
        self._at_root.discard(L(b))  # b takes no more measurements: no longer kept at the root

    def line_keys(self, ids: list[int]) -> list[int]:
        """The current variable of each line in ``ids``."""
        return [self._key(L(j)) for j in ids]

    def _key(self, key: int) -> int:
        return self._current.get(key, key)

    def update(self, graph, vals, stamps: dict[int, float]) -> None:
        """One ``ISAM2.update``; with :attr:`lines_last` the current variable of every line and
        the new pose are ordered last (``constrainedKeys``) and the lines already in the system
        re-eliminated (``extraReelimKeys``), so they stay at the root (see
        :class:`SmootherConfig`)."""
        if not self.lines_last:
            self.isam.update(graph, vals)
        else:
            # the lines already in the system are re-eliminated too: constrained keys outside
            # the update's affected cliques are dropped by GTSAM, so a line below the root
            # would otherwise stay there until it is measured again (a copy new in ``vals`` is
            # tied to its previous one, which the tie's factor re-eliminates)
            last, again = gtsam.KeyGroupMap(), gtsam.KeyList()
            for key in vals.keys():
                sym = gtsam.Symbol(key)
                if sym.chr() in (_L_CHR, _C_CHR):
                    self._at_root.add(key)
                elif sym.chr() == _X_CHR:
                    last.insert2(key, 1)
            for base in self._at_root:
                key = self._key(base)
                last.insert2(key, 1)
                if not vals.exists(key):
                    again.push_back(key)
            self.isam.update(graph, vals, [], last, None, again)
        if self.lp is None:
            # A Python reference to iSAM2's own linearisation point (theta_, returned by
            # reference): pybind11 then hands the factor callbacks this object instead of a
            # copy of the whole Values (see linesam.factors.solve).
            self.lp = self.isam.getLinearizationPoint()

    def values(self) -> gtsam.Values:
        """The estimate of every pose and line (a line's is its current copy's)."""
        est = self.isam.calculateEstimate()
        for key, cur in self._current.items():
            est.update(key, est.atVector(cur))
            sym = gtsam.Symbol(key)
            for c in range(1, _copy_index(cur) + 1):
                est.erase(_copy_key(sym.index(), c, "l" if sym.chr() == _L_CHR else "c"))
        return est

    def pose_marginals(self, n: int, poses: NDArray) -> NDArray:
        """Map-frame marginal covariance of every pose (one Bayes-tree query each)."""
        return pose_marginals_map_frame(
            np.stack([self.isam.marginalCovariance(X(k)) for k in range(n)]), poses)

    def active(self, key: int) -> bool:
        return True

    def pose(self, key: int) -> NDArray:
        p = self.isam.calculateEstimatePose2(key)
        return np.array([p.x(), p.y(), p.theta()])

    def vector(self, key: int) -> NDArray:
        return self.isam.calculateEstimateVector(self._key(key))

    def cov(self, key: int) -> NDArray:
        return self.isam.marginalCovariance(self._key(key))

    def joint(self, keys: list[int]) -> NDArray:
        """Joint marginal covariance of ``keys`` (in that order), from the Bayes tree."""
        return self.isam.jointMarginalCovariance(
            gtsam.KeyVector([self._key(k) for k in keys])).fullMatrix()

    def current(self, pose_key: int, line_keys: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """Estimate of the pose (x, y, psi), of the lines ((n, 2) rho, theta) and their joint
        marginal covariance (Pose2 tangent first, then the lines), from one joint marginal
        Bayes net of these keys: its mean is their Gauss-Newton step, so iSAM2's whole-tree
        back-substitution (``getDelta``) is not run (see the module docstring)."""
        line_keys = [self._key(k) for k in line_keys]
        keys = [pose_key, *line_keys]
        bn = self.isam.jointBayesNet(keys)  # conditionals in the order of ``keys``
        R, d = bn.matrix()
        Ri = np.linalg.inv(R)  # small upper-triangular: (3 + 2n) square
        step = Ri @ d.ravel()
        p = self.lp.atPose2(pose_key).retract(step[:3])
        lines = np.concatenate([self.lp.atVector(k) for k in line_keys]) + step[3:] \
            if line_keys else np.zeros(0)
        if all(gtsam.Symbol(k).chr() in (_L_CHR, ord("m")) for k in line_keys):
            lines = lines.reshape(-1, 2)  # lines only: (n, 2); with circles the flat vector
        return np.array([p.x(), p.y(), p.theta()]), lines, Ri @ Ri.T

    def all_poses(self, n: int) -> NDArray:
        return poses_of(self.isam.calculateEstimate(), n)


class _FixedLag:
    """Fixed-lag iSAM2: variables older than the lag are marginalised; their last estimates and
    covariances are kept for reporting."""

    def __init__(self, params: gtsam.ISAM2Params, lag: float) -> None:
        self.s = gtsam.IncrementalFixedLagSmoother(lag, params)
        self.lp: gtsam.Values | None = None
        self.frozen: dict[int, tuple[NDArray, NDArray | None]] = {}
        self.window: set[int] = set()
        self._last: dict[int, tuple[NDArray, NDArray | None]] = {}

    def line_keys(self, ids: list[int]) -> list[int]:
        """One variable per line (no copies in the fixed-lag smoother)."""
        return [L(j) for j in ids]

    def update(self, graph, vals, stamps: dict[int, float]) -> None:
        before = self.window | set(stamps)
        self.s.update(graph, vals, stamps)
        if self.lp is None:  # held reference: no Values copy per callback (see _FullISAM2)
            self.lp = self.s.getLinearizationPoint()
        est = self.s.calculateEstimate()
        now = set(est.keys())
        for key in before - now:  # just marginalised: keep their last values
            if key in self._last:
                self.frozen[key] = self._last[key]
        self.window = now
        self._last = {}
        for key in now:
            sym = gtsam.Symbol(key)
            val = (np.array([est.atPose2(key).x(), est.atPose2(key).y(), est.atPose2(key)
                             .theta()]) if sym.chr() == ord("x") else est.atVector(key))
            self._last[key] = (val, None)

    def active(self, key: int) -> bool:
        return key in self.window

    def pose(self, key: int) -> NDArray:
        return self._last[key][0] if key in self._last else self.frozen[key][0]

    def vector(self, key: int) -> NDArray:
        return self.pose(key)

    def cov(self, key: int) -> NDArray:
        if key in self.window:
            c = self.s.marginalCovariance(key)
            if key in self._last:
                self._last[key] = (self._last[key][0], c)
            return c
        c = self.frozen[key][1]
        return c if c is not None else np.eye(2) * 1e6

    def joint(self, keys: list[int]) -> NDArray:
        """Block-diagonal: the window's marginals and the frozen ones of marginalised keys."""
        return _blockdiag_any([self.cov(k) for k in keys])

    def current(self, pose_key: int, line_keys: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """Pose, lines ((n, 2)) and their (block-diagonal) joint covariance."""
        lines = np.stack([self.vector(k) for k in line_keys]) if line_keys else np.zeros((0, 2))
        return self.pose(pose_key), lines, self.joint([pose_key, *line_keys])

    def all_poses(self, n: int) -> NDArray:
        return np.array([self.pose(X(k)) for k in range(n)])

    def pose_marginals(self, n: int, poses: NDArray) -> NDArray | None:
        """Marginals of marginalised poses are not kept: none."""
        return None

    def values(self) -> gtsam.Values:
        out = gtsam.Values()
        for key, (val, _) in {**self.frozen, **self._last}.items():
            if gtsam.Symbol(key).chr() == ord("x"):
                out.insert(key, gtsam.Pose2(*val))
            else:
                out.insert(key, np.asarray(val, float))
        return out


def _scan_blocks(rec: GraphRecord, s: int) -> NDArray:
    """(m, 2, 2) covariance blocks of scan ``s``'s measurements (its joint covariance's
    diagonal blocks where it has one)."""
    k, ids, _, R = rec.scans[s]
    Rj = rec.scan_covs.get(k)
    if Rj is None:
        return np.asarray(R, float).reshape(-1, 2, 2)
    return np.stack([Rj[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(len(ids))])


def _keep_in_scan(rec: GraphRecord, s: int, keep: NDArray, ids: list[int]) -> tuple | None:
    """Scan ``s`` restricted to the measurements ``keep`` with line ids ``ids`` (one per kept
    measurement); ``None`` if none is kept. The joint covariance keeps its kept rows."""
    k, _, z, R = rec.scans[s]
    if not keep.any():
        return None
    rows = np.ravel([[2 * i, 2 * i + 1] for i in np.flatnonzero(keep)])
    Rj = rec.scan_covs.get(k)
    return (k, ids, z[keep], R[keep], None if Rj is None else Rj[np.ix_(rows, rows)])


def measurement_d2(rec: GraphRecord, values: gtsam.Values) -> list[NDArray]:
    """Per scan, the squared Mahalanobis distance ``e^T R^-1 e`` (2 dof) of each measurement's
    residual at ``values`` (the piecewise model of :func:`line_error`)."""
    out = []
    for s, (k, ids, z, _) in enumerate(rec.scans):
        p = values.atPose2(X(k))
        lines = np.array([values.atVector(L(j)) for j in ids])
        e, _, _ = line_error(np.array([p.x(), p.y(), p.theta()]), lines, z)
        out.append(np.einsum("mi,mij,mj->m", e, np.linalg.inv(_scan_blocks(rec, s)), e))
    return out


def circle_measurement_d2(rec: GraphRecord, values: gtsam.Values) -> list[NDArray]:
    """Per circle observation of ``rec``, the squared Mahalanobis distance (2 dof) of each
    measured line's residual against its circle's tangent at ``values``
    (:func:`linesam.geometry.circles.circle_residual`)."""
    out = []
    for k, c, z, R, mid in rec.circle_obs:
        p = values.atPose2(X(k))
        res, _, _ = circle_residual(np.array([p.x(), p.y(), p.theta()]),
                                    values.atVector(C(c)), z, mid)
        out.append(np.einsum("mi,mij,mj->m", res, np.linalg.inv(R), res))
    return out


def merge_candidates(rec: GraphRecord, graph, values: gtsam.Values, probability: float
                     ) -> list[tuple[float, int, int]]:
    """Pairs of lines ``(d2, a, b)`` that are the same line within the chi-square gate (2 dof)
    at ``values``: ``d2`` is the squared Mahalanobis distance of their difference (``b`` in
    ``a``'s chart, twinned if needed) under their joint marginal. Lines measured in one scan
    are never the same line (a scan yields one line per landmark). Sorted by ``d2``."""
    lines = sorted({j for _, ids, _, _ in rec.scans for j in ids})
    if len(lines) < 2:
        return []
    together = {(a, b) for _, ids, _, _ in rec.scans for a in ids for b in ids}
    gate = chi2.ppf(probability, 2)
    est = {j: values.atVector(L(j)) for j in lines}
    marg = gtsam.Marginals(graph, values)
    out = []
    for ia, a in enumerate(lines):
        for b in lines[ia + 1:]:
            if (a, b) in together:
                continue
            lb, flip = align_to(est[a], est[b])
            d = lb - est[a]
            if abs(d[0]) > 5.0 or abs(d[1]) > 0.5:  # far apart: no covariance query needed
                continue
            C = marg.jointMarginalCovariance(gtsam.KeyVector([L(a), L(b)])).fullMatrix()
            J = np.hstack([-np.eye(2), TWIN_JACOBIAN if flip else np.eye(2)])
            S = J @ C @ J.T
            d2 = float(d @ np.linalg.solve(S, d))
            if d2 <= gate:
                out.append((d2, a, b))
    return sorted(out)


def reassociate(rec: GraphRecord, graph, values: gtsam.Values, cfg: SmootherConfig
                ) -> tuple[GraphRecord, dict[str, int]]:
    """One round of hindsight re-association at the batch optimum ``values`` of ``graph``
    (built from ``rec``): drop each measurement (of a line or of a circle) whose residual is
    beyond the ``outlier_probability`` gate, and merge line pairs that are the same line within the
    ``merge_probability`` gate (:func:`merge_candidates`; each line in at most one merge per
    round, the most compatible pairs first; the merged line keeps the lower id). Returns the
    new record (line ids unchanged, merged ones no longer used) and the counts."""
    gate = chi2.ppf(cfg.outlier_probability, 2)
    d2 = measurement_d2(rec, values)
    try:
        pairs = merge_candidates(rec, graph, values, cfg.merge_probability)
    except RuntimeError:  # an indeterminant system: no marginals, no merges
        pairs = []
    into: dict[int, int] = {}
    for _, a, b in pairs:
        if a not in into and b not in into and a not in into.values() \
                and b not in into.values():
            into[b] = a
    # One gross outlier pulls its pose and line, so measurements near it fail the gate too: drop
    # only the worst of the failing measurements that share a line or lie within
    # ``outlier_window`` poses of each other (the others are judged again after the re-solve).
    # a circle's measurements are judged alike (the landmark "c" + id: one per round)
    d2c = circle_measurement_d2(rec, values)
    where = [(s, i, rec.scans[s][0], rec.scans[s][1][i], float(d2[s][i]))
             for s in range(len(rec.scans)) for i in np.flatnonzero(d2[s] > gate)]
    where += [(("c", o), i, rec.circle_obs[o][0], ("c", rec.circle_obs[o][1]),
               float(d2c[o][i])) for o in range(len(rec.circle_obs))
              for i in np.flatnonzero(d2c[o] > gate)]
    drop: set[tuple[Any, int]] = set()
    taken: list[tuple[int, Any]] = []  # (pose, landmark) of this round's drops
    for s, i, k, j, _ in sorted(where, key=lambda w: w[4], reverse=True):
        if all(j != jt and abs(k - kt) > cfg.outlier_window for kt, jt in taken):
            drop.add((s, i))
            taken.append((k, j))
    circle_obs = []  # a circle's ids stay; only dropped measurements go
    for o, (k, c, z, R, mid) in enumerate(rec.circle_obs):
        keep = np.array([(("c", o), i) not in drop for i in range(len(z))], dtype=bool)
        if keep.all():
            circle_obs.append(rec.circle_obs[o])
        elif keep.any():
            circle_obs.append((k, c, z[keep], R[keep], mid[keep]))
    new = GraphRecord(rec.prior, rec.odometry, rec.headings, [], {}, {},
                      circle_priors=rec.circle_priors, circle_obs=circle_obs,
                      circle_estimates=dict(rec.circle_estimates))
    dropped = sum(len(o[2]) for o in rec.circle_obs) - sum(len(o[2]) for o in circle_obs)
    for s, (_, ids, _, _) in enumerate(rec.scans):
        keep = np.array([(s, i) not in drop for i in range(len(ids))], dtype=bool)
        dropped += int((~keep).sum())
        scan = _keep_in_scan(rec, s, keep, [into.get(j, j) for j, kp in zip(ids, keep,
                                                                            strict=True) if kp])
        if scan is None:
            continue
        k, kept_ids, z, R, Rj = scan
        new.scans.append((k, kept_ids, z, R))
        if Rj is not None:
            new.scan_covs[k] = Rj
    used = {j for _, ids, _, _ in new.scans for j in ids}
    new.first_seen = {j: v for j, v in rec.first_seen.items() if j in used}
    return new, {"dropped": dropped, "merged": len(into)}


def _rotate_about(P: NDArray, c: NDArray, d: float) -> NDArray:
    """Poses (N, 3) rotated by ``d`` [rad] about the map point ``c``."""
    Rm = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    out = P.copy()
    out[:, :2] = (P[:, :2] - c) @ Rm.T + c
    out[:, 2] = wrap_angle(P[:, 2] + d)
    return out


def _d2_to_lines(pose: NDArray, z: NDArray, R: NDArray, lines: NDArray) -> NDArray:
    """(m, L) squared Mahalanobis distances (measurement covariances ``R`` (m, 2, 2)) of the
    measurements ``z`` (m, 2) from ``pose`` to each of ``lines`` (L, 2)."""
    m, n = len(z), len(lines)
    e, _, _ = line_error(pose, np.tile(lines, (m, 1)), np.repeat(z, n, 0))
    Ri = np.repeat(np.linalg.inv(R), n, 0)
    return np.einsum("mi,mij,mj->m", e, Ri, e).reshape(m, n)


#: (rotation, measurement, line) triples per chunk of :func:`_segment_costs` (about 150 MB
#: with the observation model's Jacobians).
_SCORE_CHUNK = 200_000


def _odometry_d2s(P: NDArray, k: int, u: NDArray, Q: NDArray) -> NDArray:
    """Squared Mahalanobis distance of odometry step ``k`` (pose k-1 to k) in each of a stack
    of trajectories ``P`` (G, N, 3): (G,)."""
    r = between(P[:, k - 1], P[:, k]) - u
    r[:, 2] = wrap_angle(r[:, 2])
    return np.einsum("gi,ij,gj->g", r, np.linalg.inv(Q), r)


def _segment_costs(P: NDArray, a: int, b: int, ds: NDArray, odo: dict, seg: list,
                   ref: NDArray, new_gate: float, headings: NDArray | None = None) -> NDArray:
    """Cost of rotating poses ``a..b-1`` by each angle in ``ds`` (G,) [rad] about pose ``a``
    (see :func:`realign_segments`): (G,) costs, vectorised over the rotations, the segment's
    measurements and ``ref``'s lines. The odometry steps into and out of the segment, the
    compass readings ``headings`` ((n, 3) pose index, psi, sigma [rad]) inside it, and per
    measurement the squared Mahalanobis distance to its nearest ``ref`` line (the lines first
    seen before it), capped at ``new_gate``. ``seg``: the segment's scans as ``(pose index, z,
    R blocks)``."""
    ds = np.asarray(ds, float)
    c, s_ = np.cos(ds), np.sin(ds)
    Rm = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)  # (G, 2, 2)
    Pn = np.repeat(P[None], len(ds), axis=0)
    c0 = P[a, :2]
    Pn[:, a:b, :2] = np.einsum("gij,sj->gsi", Rm, P[a:b, :2] - c0) + c0
    Pn[:, a:b, 2] = wrap_angle(P[a:b, 2][None] + ds[:, None])
    cost = _odometry_d2s(Pn, a, *odo[a]) + (_odometry_d2s(Pn, b, *odo[b]) if b in odo else 0.0)
    if headings is not None and len(headings):
        hd = headings[(headings[:, 0] >= a) & (headings[:, 0] < b)]
        dpsi = wrap_angle(Pn[:, hd[:, 0].astype(int), 2] - hd[:, 1])
        cost = cost + np.sum((dpsi / hd[:, 2]) ** 2, axis=1)
    if seg and len(ref):
        k = np.concatenate([np.full(len(z), kk) for kk, z, _ in seg])
        z = np.concatenate([zz for _, zz, _ in seg]).reshape(-1, 2)
        Ri = np.linalg.inv(np.concatenate([R for _, _, R in seg]).reshape(-1, 2, 2))
        chunk = max(1, _SCORE_CHUNK // (len(ds) * len(ref)))  # bounded memory (G, chunk, L)
        for i in range(0, len(k), chunk):
            sl = slice(i, i + chunk)
            pred = h(Pn[:, k[sl]][:, :, None, :], ref[None, None], signed=True).line
            res, _ = line_residual(z[None, sl, None, :], pred)  # (G, m, L, 2)
            d2 = np.einsum("gmli,mij,gmlj->gml", res, Ri[sl], res)
            cost = cost + np.minimum(d2.min(axis=2), new_gate).sum(axis=1)
    return cost


def _record_until(rec: GraphRecord, stop: int) -> GraphRecord:
    """The factors of ``rec`` on poses ``< stop`` (lines first seen as its kept scans say), and
    every circle's prior (a circle not yet measured is a variable its prior alone fixes)."""
    scans = [sc for sc in rec.scans if sc[0] < stop]
    return _with_first_seen(GraphRecord(
        rec.prior, [o for o in rec.odometry if o[0] < stop],
        [h for h in rec.headings if h[0] < stop], scans, {},
        {k: c for k, c in rec.scan_covs.items() if k < stop},
        circle_priors=rec.circle_priors,
        circle_obs=[o for o in rec.circle_obs if o[0] < stop]))


def _with_first_seen(rec: GraphRecord) -> GraphRecord:
    """``rec`` with ``first_seen`` rebuilt from its scans (each line's first measurement)."""
    first: dict[int, tuple[int, NDArray]] = {}
    for k, ids, z, _ in sorted(rec.scans, key=lambda sc: sc[0]):
        for j, zz in zip(ids, z, strict=True):
            first.setdefault(j, (k, zz.copy()))
    rec.first_seen = {j: first[j] for j in sorted(first)}
    return rec


def _values_of(P: NDArray, lines: dict[int, NDArray], line_ids,
               circles: dict[int, NDArray] | None = None) -> gtsam.Values:
    """Values of the poses ``P`` (N, 3), the lines ``line_ids`` of ``lines`` and the circles
    ``circles`` (c -> (cx, cy, r))."""
    vals = gtsam.Values()
    for k in range(len(P)):
        vals.insert(X(k), gtsam.Pose2(*P[k]))
    for j in line_ids:
        vals.insert(L(j), np.asarray(lines[j], float))
    for c, v in (circles or {}).items():
        vals.insert(C(c), np.asarray(v, float))
    return vals


def _circles_of(values: gtsam.Values, rec: GraphRecord) -> dict[int, NDArray]:
    """The record's circles at ``values``: c -> (cx, cy, r)."""
    return {c: values.atVector(C(c)) for c, _, _ in rec.circle_priors}


def greedy_by_row(D: NDArray, gate: float) -> NDArray[np.int64]:
    """Per row of ``D`` (m, L), the column it takes or -1: rows in order of their smallest
    distance, each taking its nearest column within ``gate`` not taken by an earlier row (unlike
    ``nearest_neighbour(..., "nn")``, which orders all pairs)."""
    out = np.full(len(D), -1, dtype=np.int64)
    if D.size == 0:
        return out
    taken: set[int] = set()
    for i in np.argsort(D.min(axis=1)):
        for jj in np.argsort(D[i]):
            if D[i, jj] > gate:
                break
            if int(jj) not in taken:
                out[i] = jj
                taken.add(int(jj))
                break
    return out


def _nearest_lines(seg: list, blocks: list[NDArray], P: NDArray, lines: dict[int, NDArray],
                   gate: float, next_id: int) -> tuple[list, dict[int, NDArray], int]:
    """Nearest-neighbour association of a segment's scans, in time order, at the poses ``P``:
    each measurement (the closest first) takes the nearest line within ``gate`` (squared
    Mahalanobis distance under its own covariance) not yet taken in its scan, among ``lines``
    and the lines started earlier in the segment; the others start new lines (ids from
    ``next_id``, initialised through ``g``). Returns the scans, all lines and the next id."""
    lines = dict(lines)
    out = []
    for (k, _, z, R), Rb in zip(seg, blocks, strict=True):
        ids_l = list(lines)
        D = _d2_to_lines(P[k], z, Rb, np.array([lines[j] for j in ids_l]).reshape(-1, 2))
        col = greedy_by_row(D, gate)
        new_ids = [ids_l[c] if c >= 0 else -1 for c in col]
        for i in np.flatnonzero(col < 0):
            new_ids[i] = next_id
            lines[next_id] = g(P[k], z[i]).line
            next_id += 1
        out.append((k, new_ids, z, R))
    return out, lines, next_id


def _solved(r: GraphRecord, P0: NDArray, lines0: dict[int, NDArray], a: int, new_gate: float,
            cfg: SmootherConfig, circles0: dict[int, NDArray] | None = None
            ) -> tuple[float, NDArray, dict[int, NDArray], dict[int, NDArray]]:
    """Cost, poses, lines and circles of the optimum of the record ``r`` (poses
    ``0..len(P0)-1``) from ``P0``, ``lines0`` and ``circles0`` (the record's circles): its
    chi-square (twice GTSAM's error; with a robust kernel, twice its robust cost) plus
    ``new_gate`` per line first seen at pose ``a`` or later (see :func:`realign_segments`).
    The graph has the back-end's robust kernel, as the final solve. Without ``circles0`` the
    circles start at their priors."""
    r = _with_first_seen(r)
    if circles0 is None:
        circles0 = {c: mean for c, mean, _ in r.circle_priors}
    v, info = optimize(build_graph(r, cfg.robust, cfg.robust_k),
                       _values_of(P0, lines0, r.first_seen, circles0), cfg)
    n_new = sum(1 for k, _ in r.first_seen.values() if k >= a)
    return (2.0 * info["final_error"] + new_gate * n_new, poses_of(v, len(P0)),
            {j: v.atVector(L(j)) for j in r.first_seen}, _circles_of(v, r))


def _prefix_prior(graph, values: gtsam.Values, a: int, line_ids: list[int],
                  circle_ids: list[int] = ()) -> gtsam.CustomFactor:
    """The prefix (poses ``0..a-1``, its lines and the circles, solved: ``values``) as one
    Gaussian factor on its last pose, its lines and the circles ``circle_ids``: their joint
    marginal information at the prefix optimum (the Schur complement of the other prefix
    poses), as a whitened error ``U d`` with ``U^T U`` that information and ``d`` the Pose2
    tangent of ``x{a-1}`` (local coordinates at the optimum, Jacobian
    ``Pose2.LogmapDerivative``) and the lines' and circles' differences from their optimum."""
    keys = [X(a - 1), *[L(j) for j in line_ids], *[C(c) for c in circle_ids]]
    info = gtsam.Marginals(graph, values).jointMarginalInformation(
        gtsam.KeyVector(keys)).fullMatrix()
    U = np.linalg.cholesky(0.5 * (info + info.T)).T
    x0 = values.atPose2(X(a - 1))
    v0 = [values.atVector(k) for k in keys[1:]]
    blocks, o = [U[:, :3]], 3
    for v_ in v0:
        blocks.append(U[:, o:o + len(v_)])
        o += len(v_)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> NDArray:
        d = np.concatenate([x0.localCoordinates(v.atPose2(keys[0])),
                            *[v.atVector(k) - v0[i] for i, k in enumerate(keys[1:])]])
        if H is not None:
            H[0] = blocks[0] @ gtsam.Pose2.LogmapDerivative(d[:3])
            for i, B in enumerate(blocks[1:], start=1):
                H[i] = B
        return U @ d

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(U)), keys, error)


def _solved_window(scans: list, rec: GraphRecord, prior: gtsam.CustomFactor, prior_error: float,
                   P0: NDArray, lines0: dict[int, NDArray], a: int, b: int,
                   prefix_ids: set[int], new_gate: float, cfg: SmootherConfig,
                   circles0: dict[int, NDArray] | None = None
                   ) -> tuple[float, NDArray, dict[int, NDArray], dict[int, NDArray]]:
    """:func:`_solved` of the prefix + segment graph with the prefix replaced by ``prior``
    (:func:`_prefix_prior`, which holds the circles' priors; ``prior_error``: the prefix's own
    error at its optimum): only the segment's poses ``a-1..b-1``, ``scans``, the lines and the
    circles ``circles0`` are variables, so a solve costs the segment's size, not the whole
    graph's. ``rec``: odometry, compass, scan covariances and circle observations."""
    win = GraphRecord(None, [o for o in rec.odometry if a <= o[0] < b],
                      [hd for hd in rec.headings if a <= hd[0] < b], scans, {}, rec.scan_covs,
                      circle_obs=[o for o in rec.circle_obs if a <= o[0] < b])
    graph = build_graph(win, cfg.robust, cfg.robust_k)
    graph.add(prior)
    ids = sorted(prefix_ids | {j for _, js, _, _ in scans for j in js})
    init = gtsam.Values()
    for k in range(a - 1, b):
        init.insert(X(k), gtsam.Pose2(*P0[k]))
    for j in ids:
        init.insert(L(j), np.asarray(lines0[j], float))
    if circles0 is None:  # at their priors
        circles0 = {c: mean for c, mean, _ in rec.circle_priors}
    for c, v_ in circles0.items():
        init.insert(C(c), np.asarray(v_, float))
    v, info = optimize(graph, init, cfg)
    P = P0.copy()
    P[a - 1:b] = [[v.atPose2(X(k)).x(), v.atPose2(X(k)).y(), v.atPose2(X(k)).theta()]
                  for k in range(a - 1, b)]
    n_new = sum(1 for j in ids if j not in prefix_ids)
    return (2.0 * (info["final_error"] + prior_error) + new_gate * n_new, P,
            {j: v.atVector(L(j)) for j in ids}, {c: v.atVector(C(c)) for c in circles0})


def _without_model_error(seg: list, errors: dict[int, NDArray], scan_covs: dict[int, NDArray]
                         ) -> tuple[list, dict[int, NDArray]]:
    """The scans ``seg`` and their joint covariances with each measurement's curvature model
    error (:attr:`GraphRecord.model_errors`, the error of its online pairing) taken out."""
    out, covs = [], {}
    for k, ids, z, R in seg:
        e = errors.get(k)
        if e is None:
            out.append((k, ids, z, R))
            if k in scan_covs:
                covs[k] = scan_covs[k]
            continue
        out.append((k, ids, z, R - e))
        if k in scan_covs:
            covs[k] = scan_covs[k] - _blockdiag(list(e))
    return out, covs


def _rotation_wins(c_none: float, c_best: float, margin: float) -> bool:
    """Whether a rotation hypothesis of cost ``c_best`` is taken against no rotation's
    ``c_none`` (chi-square costs of :func:`realign_segments`): it must be lower by more than
    ``margin`` plus :data:`REALIGN_TIE` times ``c_none``. Costs closer than the solves' own
    resolution (LM stops at a relative decrease of ``relative_tol``) are one optimum: a
    candidate that converged back to no rotation ties with it, and rounding noise of 1e-13
    once decided such a tie (``nonlinear`` seed 47, benchmarks/RESULTS.md)."""
    return c_none - c_best > margin + REALIGN_TIE * abs(c_none)


def realign_segments(rec: GraphRecord, values: gtsam.Values, n_poses: int,
                     cfg: SmootherConfig, retired_at: dict[int, int] | None = None
                     ) -> tuple[GraphRecord, gtsam.Values, int]:
    """Re-align the trajectory pieces that follow a weak heading link: several rotation
    hypotheses, each re-associated and scored against the map built before the piece.

    An odometry step whose heading std exceeds ``realign_heading_std_deg`` barely fixes the
    heading of what follows; in a scene with a near rotational symmetry (the arena seen from
    its centre) the association can then lock onto a rotated copy of the map, consistently, so
    no residual test sees it, and a whole-graph optimum has absorbed it. Segments (poses from
    one weak step ``a`` to the next ``b``) are taken in time order. The *prefix* (every factor
    on poses before ``a``, with the decisions taken for earlier segments) is solved alone.
    Candidate rotations ``d`` of the segment about its first pose: the ``realign_candidates``
    lowest local minima, beyond two grid steps from none, of a rigid score on a 2.5 deg grid
    round the whole circle (:func:`_segment_costs` against the prefix's lines: no bound on
    ``d``; the odometry term is its prior). Each candidate and no rotation is a hypothesis:
    the segment's measurements are associated by nearest neighbour (:func:`_nearest_lines`)
    against the prefix's lines (or start new lines) at the rotated poses, the prefix + segment
    graph is solved, and the association is redone at the optimum (``realign_rounds`` solves;
    the first at the new-landmark gate, since the rotated guess is rough, the others at the
    association gate: on ``nonlinear`` seeds 50-99 mean batch ATE 0.504 m with the
    association gate throughout, 0.415 so). A hypothesis's cost is the chi-square of its
    optimum (twice GTSAM's error) plus the new-landmark gate per line first seen in the
    segment (the price at which the online association starts a line). The current
    association, solved alone from the prefix's optimum, is the other cost of no rotation;
    the least-cost rotation is taken if it beats both costs of no rotation by more than
    ``realign_margin`` plus :data:`REALIGN_TIE` times that cost (a tie within the solves'
    resolution keeps no rotation). The segment's poses and association then become that hypothesis's
    (later segments keep theirs until judged). Returns the record, the values and the number
    of segments moved. No symmetry of the scene is assumed: the candidates come from the
    prefix's own lines. With ``realign_window`` the hypotheses' rounds (and the first costs)
    are solved against the prefix's marginal (:func:`_solved_window`); if a rotation is best
    there, it, no rotation and the kept association are costed again on the whole graph, and
    those costs decide.

    Circle landmarks: every circle's prior is in every prefix, and a segment's circle
    measurements keep their circle in every hypothesis (only line measurements are re-paired);
    a line a circle took over (``retired_at``: line -> the pose it was taken at) is no
    candidate after that pose, as online. The priors were fitted online, so a circle fitted
    from a misaligned estimate weighs against rotating a segment that sees its wall (not
    measured: no segment with a circle was found misaligned in the runs of
    benchmarks/RESULTS.md, session 11)."""
    limit = np.deg2rad(cfg.realign_heading_std_deg)
    weak = [k for k, _, Q in rec.odometry if np.sqrt(Q[2, 2]) > limit]
    if not weak or not rec.first_seen:
        return rec, values, 0
    gate = chi2.ppf(cfg.association.gate_probability, 2)
    new_gate = chi2.ppf(cfg.association.new_landmark_probability, 2)
    P = poses_of(values, n_poses)
    lines = {j: values.atVector(L(j)) for j in rec.first_seen}
    circles = _circles_of(values, rec)
    odo = {k: (u, Q) for k, u, Q in rec.odometry}
    hd = np.array([(k, psi, sigma) for k, psi, sigma in rec.headings], float).reshape(-1, 3)
    step = np.deg2rad(2.5)
    grid = step * np.arange(-71, 73)  # (-177.5, 180] deg
    NONE = 71  # no rotation
    next_id = max(rec.first_seen) + 1
    cur = _with_first_seen(GraphRecord(rec.prior, list(rec.odometry), list(rec.headings),
                                       list(rec.scans), {}, dict(rec.scan_covs),
                                       circle_priors=rec.circle_priors,
                                       circle_obs=rec.circle_obs))
    moved = 0
    for a, b in zip(weak, [*weak[1:], n_poses], strict=True):
        pre = _record_until(cur, a)
        seg = [sc for sc in cur.scans if a <= sc[0] < b]
        if not pre.first_seen or not seg:
            continue
        pre_graph = build_graph(pre, cfg.robust, cfg.robust_k)
        try:
            pv, pre_info = optimize(pre_graph, _values_of(P[:a], lines, pre.first_seen,
                                                          circles), cfg)
        except RuntimeError:
            continue
        P_pre = poses_of(pv, a)
        L_pre = {j: pv.atVector(L(j)) for j in pre.first_seen}
        C_pre = _circles_of(pv, pre)
        prior = None
        if cfg.realign_window:
            try:
                prior = _prefix_prior(pre_graph, pv, a, list(pre.first_seen), list(C_pre))
            except (RuntimeError, np.linalg.LinAlgError):
                prior = None  # no marginal: the whole prefix is solved with each hypothesis
        # the hypotheses re-pair the segment's measurements: without the model error of
        # their online pairing
        seg, plain_covs = _without_model_error(seg, rec.model_errors, cur.scan_covs)
        blocks = [_scan_blocks(GraphRecord(scans=[sc], scan_covs=plain_covs), 0) for sc in seg]

        head = _record_until(cur, b)
        P0 = P[:b].copy()
        P0[:a] = P_pre
        # candidates: local minima of the rigid score against the prefix's lines
        # a line a circle took over (at pose ``retired_at[j]``) takes no measurement after
        # it, in the hypotheses as online: the circle measures that wall
        ref_ids = [j for j in L_pre if (retired_at or {}).get(j, a) >= a]
        ref = np.array([L_pre[j] for j in ref_ids])
        seg_rigid = [(sc[0], sc[2], bl) for sc, bl in zip(seg, blocks, strict=True)]
        rigid = _segment_costs(P0 if b == n_poses else np.vstack([P0, P[b:]]), a, b, grid,
                               odo, seg_rigid, ref, new_gate, hd)
        is_min = (rigid <= np.roll(rigid, 1)) & (rigid <= np.roll(rigid, -1))
        is_min[np.abs(np.arange(len(grid)) - NONE) <= 2] = False
        cands = sorted(np.flatnonzero(is_min), key=lambda i: rigid[i])[:cfg.realign_candidates]
        hyps = {}
        for i in [NONE, *cands]:
            Pc = _rotate_about(P0, P0[a, :2], float(grid[i]))
            Pc[:a] = P0[:a]
            lines_c, circles_c = dict(L_pre), dict(C_pre)
            try:
                for rnd in range(cfg.realign_rounds):
                    # the rotated guess is rough: the first round gates at the new-landmark
                    # gate, the later ones (at an optimum) at the association gate
                    g_r = new_gate if rnd == 0 else gate
                    scans_c, paired, nid = _nearest_lines(
                        seg, blocks, Pc, {j: lines_c[j] for j in ref_ids}, g_r, next_id)
                    lines_c = {**lines_c, **paired}  # with the prefix lines left out
                    # circle measurements keep their circles (not re-paired)
                    r = GraphRecord(pre.prior, head.odometry, head.headings,
                                    pre.scans + scans_c, {}, {**head.scan_covs, **plain_covs},
                                    circle_priors=head.circle_priors,
                                    circle_obs=head.circle_obs)
                    if prior is None:
                        cost, Pc, lines_c, circles_c = _solved(r, Pc, lines_c, a, new_gate,
                                                               cfg, circles_c)
                    else:
                        cost, Pc, lines_c, circles_c = _solved_window(
                            scans_c, r, prior, pre_info["final_error"], Pc, lines_c, a, b,
                            set(L_pre), new_gate, cfg, circles_c)
            except RuntimeError:
                continue
            hyps[i] = (cost, Pc, lines_c, circles_c, r, nid)
        best = min(hyps, key=lambda i: hyps[i][0], default=NONE)
        if best == NONE:
            continue
        keep_rec = GraphRecord(head.prior, head.odometry, head.headings,
                               [sc for sc in head.scans if sc[0] < a] + seg, {},
                               {**head.scan_covs, **plain_covs},  # costed like the others
                               circle_priors=head.circle_priors, circle_obs=head.circle_obs)
        try:  # the current association, kept unless a rotation beats it and NONE
            c_keep = _solved(keep_rec, P0, {**lines, **L_pre}, a, new_gate, cfg,
                             {**circles, **C_pre})[0]
            if prior is not None:  # the window screened; the whole graph decides
                full = {i: _solved(hyps[i][4], hyps[i][1], hyps[i][2], a, new_gate, cfg,
                                   hyps[i][3])
                        for i in {best, NONE} & set(hyps)}
                hyps.update({i: (*sol, *hyps[i][4:]) for i, sol in full.items()})
        except RuntimeError:
            continue
        c_none = min(c_keep, hyps[NONE][0]) if NONE in hyps else c_keep
        if not _rotation_wins(c_none, hyps[best][0], cfg.realign_margin):
            continue
        _, best_P, best_lines, best_circles, best_rec, best_next = hyps[best]
        next_id = best_next
        cur = _with_first_seen(GraphRecord(
            cur.prior, cur.odometry, cur.headings,
            best_rec.scans + [sc for sc in cur.scans if sc[0] >= b], {},
            {**cur.scan_covs, **plain_covs}, circle_priors=cur.circle_priors,
            circle_obs=cur.circle_obs))
        P[:b] = best_P
        lines.update(best_lines)
        circles.update(best_circles)
        moved += 1
    if not moved:
        return rec, values, 0
    return cur, _values_of(P, lines, cur.first_seen, circles), moved


def line_numbering(rec: GraphRecord) -> dict[int, int]:
    """The new id (0.., in id order) of each line ``rec``'s scans use (see :func:`renumbered`)."""
    return {j: n for n, j in enumerate(sorted({j for _, ids, _, _ in rec.scans for j in ids}))}


def renumbered(rec: GraphRecord, values: gtsam.Values | None, n_poses: int
               ) -> tuple[GraphRecord, gtsam.Values | None]:
    """``rec`` with its used lines numbered 0.. in id order, and ``values`` restricted to the
    poses and those lines (renumbered alike; ``None`` stays ``None``)."""
    new_id = line_numbering(rec)
    used = list(new_id)
    out = GraphRecord(rec.prior, rec.odometry, rec.headings,
                      [(k, [new_id[j] for j in ids], z, R) for k, ids, z, R in rec.scans],
                      {new_id[j]: rec.first_seen[j] for j in used}, dict(rec.scan_covs),
                      dict(rec.model_errors), rec.circle_priors, rec.circle_obs,
                      dict(rec.circle_estimates))
    if values is None:
        return out, None
    vals = gtsam.Values()
    for k in range(n_poses):
        vals.insert(X(k), values.atPose2(X(k)))
    for j in used:
        vals.insert(L(new_id[j]), values.atVector(L(j)))
    for c, _, _ in rec.circle_priors:  # circles keep their ids
        vals.insert(C(c), values.atVector(C(c)))
    return out, vals


def _body_to_map(psi: float) -> NDArray:
    """Jacobian of the map-frame pose (x, y, psi) w.r.t. the Pose2 tangent (dx, dy, dpsi)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def pose_marginals_map_frame(covs_body: NDArray, poses: NDArray) -> NDArray:
    """(N, 3, 3) Pose2 marginals (body-frame tangent) to the map frame, each by its heading."""
    T = np.stack([_body_to_map(p) for p in poses[:, 2]])
    out = T @ covs_body @ np.swapaxes(T, 1, 2)
    return 0.5 * (out + np.swapaxes(out, 1, 2))


def _blockdiag_any(blocks: list[NDArray]) -> NDArray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    o = 0
    for b in blocks:
        d = b.shape[0]
        out[o:o + d, o:o + d] = b
        o += d
    return out


class _LineSmoother(Estimator):
    Config = SmootherConfig

    def __init__(self, config: SmootherConfig, context: Context) -> None:
        super().__init__(config, context)
        p = gtsam.ISAM2Params()
        p.setRelinearizeThreshold(config.relinearize_threshold)
        p.relinearizeSkip = config.relinearize_skip
        p.enablePartialRelinearizationCheck = config.partial_relinearization_check
        p.setFactorization(config.factorization.upper())
        gn = gtsam.ISAM2GaussNewtonParams()
        gn.setWildfireThreshold(config.wildfire_threshold)
        p.setOptimizationParams(gn)
        self.solver = (_FixedLag(p, float(config.fixed_lag_steps)) if config.fixed_lag_steps
                       else _FullISAM2(p, lines_last=config.lines_last))
        self.rec = GraphRecord()
        self.n_poses = 0
        self.n_lines = 0
        self.pose = np.asarray(context.initial_pose, float).copy()
        self.pose_cov = np.asarray(context.initial_pose_cov, float).copy()
        self.lines = np.zeros((0, 2))
        self.line_covs = np.zeros((0, 2, 2))
        self.joint_cov = self.pose_cov.copy()  # (pose, lines) of the last refresh
        self.extents = Extents()
        self._pending: list[tuple[int, int]] = []
        self._segments = np.zeros((0, 2, 2))
        self._nis: tuple[float | None, int] = (None, 0)
        self._step = -1
        self.dropped = 0
        self.alive = np.zeros(0, dtype=bool)  # lines not merged into another
        self._together = np.zeros((0, 0), dtype=bool)  # measured in one scan
        self.merged: list[tuple[int, int, int, float]] = []  # (step, kept, merged, d2)
        self._online_merge = (config.online_merge_probability > 0.5
                              and not config.fixed_lag_steps)
        # circle landmarks (SmootherConfig.circle_landmarks; full iSAM2 only)
        self._circles_on = config.circle_landmarks and not config.fixed_lag_steps
        self.retired = np.zeros(0, dtype=bool)  # lines a circle replaced (kept in the map)
        self.retired_at: dict[int, int] = {}  # line -> the pose at which a circle took it
        self._viewpoints = np.zeros((0, 2))  # predicted vehicle position at each line's birth
        self._n_measured = np.zeros(0, dtype=np.int64)  # measurements of each line
        self.circles = np.zeros((0, 3))
        self.circle_covs = np.zeros((0, 3, 3))
        self.circle_extent = BearingExtent()
        self.circle_members: list[list[int]] = []
        self.circle_inside: list[bool] = []
        self.circle_found: list[int] = []  # the step each circle was found
        # the record holds the circles' priors (circle, mean, cov) and observations (k, c, z,
        # R, mid), so that build_graph and graph.txt have them
        self.circle_priors = self.rec.circle_priors
        self.circle_obs = self.rec.circle_obs
        self._full_cov: NDArray | None = None  # (pose, lines, circles) of the last refresh
        self._circle_pending: list[tuple[int, int]] = []

    # -- one step ---------------------------------------------------------------------------
    def step(self, step: Step) -> None:
        k = self.n_poses
        self._step = step.index
        graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
        odo = odometry_of(step)
        if k == 0:
            cov = np.maximum(self.pose_cov, np.diag([self.config.min_prior_variance] * 3)) \
                if np.all(np.diag(self.pose_cov) < self.config.min_prior_variance) else \
                self.pose_cov + np.eye(3) * self.config.min_prior_variance
            T = _body_to_map(self.pose[2])
            cov = T.T @ cov @ T  # map-frame prior covariance into the Pose2 tangent
            self.rec.prior = (self.pose.copy(), cov)
            graph.add(pose_prior(X(0), self.pose, cov))
            pred, P_pred = self.pose.copy(), cov
        else:
            if odo is None:
                raise EstimationError(f"step {step.index}: the smoothers need odometry between "
                                      "consecutive steps")
            u, Q = odo
            self.rec.odometry.append((k, u.copy(), Q.copy()))
            graph.add(odometry_factor(X(k - 1), X(k), u, Q))
            pred, F, G = motion(self.pose, u)
            # the joint (pose, lines) marginal propagated like an EKF prediction (with circles,
            # the joint (pose, lines, circles) one)
            P_pred = (self._full_cov if len(self.circles) else self.joint_cov).copy()
            P_pred[:3, :] = F @ P_pred[:3, :]
            P_pred[:, :3] = P_pred[:, :3] @ F.T
            P_pred[:3, :3] += G @ Q @ G.T
        vals.insert(X(k), gtsam.Pose2(*pred))
        if (self._online_merge and self.alive.sum() > 1
                and P_pred[2, 2] <= np.deg2rad(self.config.online_merge_max_heading_std) ** 2):
            self._merge(graph)
        every = self.config.line_copy_steps
        if every and k % every == 0 and self.n_lines and not self.config.fixed_lag_steps:
            live = np.flatnonzero(self.alive & ~self.retired)
            self.solver.renew(live, self.lines[live], self.line_covs[live], graph, vals)
            if len(self.circles):  # (a circle found at a step joins the joint at its refresh)
                c = np.arange(len(self.circles))
                self.solver.renew(c, self.circles[c], self.circle_covs[c], graph, vals, "c")
            for j in np.flatnonzero(self.retired & self.alive):
                # lines a circle took over are not in the step's joint query; their estimates
                # (still moved by their old factors) are refreshed here. Their covariances stay
                # those of the step they were taken over, an upper bound (a marginal only
                # shrinks as the graph grows): a marginal of a variable this deep in the Bayes
                # tree cost 25 ms at 20,000 poses, 1.9 ms per step (benchmarks/RESULTS.md)
                self.lines[j] = self.solver.vector(L(int(j)))
        if step.heading is not None and self.config.use_heading:
            psi, sigma = step.heading
            self.rec.headings.append((k, float(psi), float(sigma)))
            graph.add(heading_factor(X(k), psi, sigma))
        z, R = vehicle_measurements(step)
        self._nis = (None, 0)
        self._circle_pending = []
        ids: list[int] = []
        if len(z):
            self._segments = step.measurements.segments_vehicle
            ids, keep, on_circles = self._associate(pred, P_pred, z, R, vals)
            for c in sorted({c for _, c in on_circles}):
                rows = [i for i, cc in on_circles if cc == c]
                mids = self._segments[rows].mean(axis=1)
                self.circle_obs.append((k, c, z[rows].copy(), R[rows].copy(), mids))
                graph.add(circle_factor(X(k), self.solver._key(C(c)), z[rows], R[rows], mids))
            self._circle_pending = on_circles
            if ids:
                zk, Rk = z[keep].copy(), (R + self._model_error)[keep]  # + curvature error
                self.rec.scans.append((k, ids, zk, Rk))
                if np.any(self._model_error[keep]):
                    self.rec.model_errors[k] = self._model_error[keep].copy()
                Rj = scan_covariance(step)
                if Rj is not None:  # the kept lines' joint covariance
                    rows = np.ravel([[2 * i, 2 * i + 1] for i in np.flatnonzero(keep)])
                    Rk = self.rec.scan_covs[k] = (Rj[np.ix_(rows, rows)]
                                                  + _blockdiag(self._model_error[keep]))
                if self._online_merge:  # what the merge test needs, only when it is on
                    self._together = grown(self._together, self.n_lines)
                    self._together[np.ix_(ids, ids)] = True
                rb = None if self.config.robust == "none" else self.config.robust
                graph.add(scan_factor(X(k), self.solver.line_keys(ids), zk, Rk, rb,
                                      self.config.robust_k))
        if self._circles_on and k and k % self.config.circle_check_steps == 0:
            # after the association: the lines a circle takes over take this step's
            # measurements, and the circle (in ``graph`` with its prior) takes the next ones
            self._find_circle(graph, vals, float(P_pred[2, 2]))
        stamps = {X(k): float(k), **{L(j): float(k) for j in ids}}
        if self._circle_pending:
            stamps.update({C(c): float(k) for _, c in self._circle_pending})
        try:
            self.solver.update(graph, vals, stamps)
        except RuntimeError as exc:  # e.g. an indeterminant linear system
            raise EstimationError(f"step {step.index}: iSAM2 update failed: {exc}") from None
        self.n_poses += 1
        try:
            self._refresh()
        except RuntimeError as exc:  # the joint query of an indeterminate system (QR)
            raise EstimationError(f"step {step.index}: iSAM2 update failed: {exc}") from None
        self._trajectory.append(self.pose.copy())

    def _associate(self, pred, P_pred, z, R, vals
                   ) -> tuple[list[int], NDArray, list[tuple[int, int]]]:
        """Line index per kept measurement, the mask of measurements kept for lines (associated
        or new; the others are ambiguous and dropped, or associated with a circle) and the
        ``(measurement, circle)`` pairs. Inserts new lines into ``vals``. ``P_pred``: joint
        covariance of the predicted pose and the lines (and the circles, after them, when
        there are any)."""
        n = self.n_lines
        nc = len(self.circles)  # circles are found after the association
        ekf = LineEKF(pred, P_pred[:3, :3])
        if n:
            ekf.x = np.concatenate([pred, self.lines.ravel()])
            Pl = P_pred[:3 + 2 * n, :3 + 2 * n]
            ekf.P = 0.5 * (Pl + Pl.T)
            inactive = [j for j in range(n) if not (self.alive[j] and not self.retired[j]
                                                    and self.solver.active(L(j)))]
        tol = self.config.association.extent_tolerance
        test = self.config.association.curvature_test()
        allowed = self.extents.allowed(self.lines, pred, self._segments, tol, z, R, test,
                                       float(P_pred[2, 2]))
        ekf.model_error = self.extents.model_error(self.lines, pred, z, self._segments, test)
        ekf.update_error = self.extents.rotation_error(self.lines, pred, z, self._segments, test)
        d2, parts = ekf.individual_compatibility(z, R)
        if n and inactive:
            d2[:, inactive] = np.inf  # marginalised lines can no longer take measurements
        if nc:
            cp = circle_compatibility(pred, P_pred, 3 + 2 * n, self.circles[:nc], z, R,
                                      self._segments.mean(axis=1))
            ok = self.circle_extent.allowed(
                self.circles[:nc], segments_to_map(pred, self._segments).mean(axis=1), tol)
            # a circle may take several measurements of one scan (the tangents of several
            # pieces of its wall) and the assignment one per column: each circle's column is
            # repeated once per measurement (column n + c m + r is circle c)
            m = len(z)
            d2 = np.hstack([d2, np.repeat(np.where(ok, cp.d2, np.inf), m, axis=1)])
            if allowed is not None:
                allowed = np.hstack([allowed, np.ones((m, nc * m), dtype=bool)])
            P_all = 0.5 * (P_pred + P_pred.T)

            def rows(pairs, with_update: bool):
                """Stacked innovation, Jacobian in (pose, lines, circles) and measurement
                covariance of mixed line / circle pairs."""
                H = np.zeros((2 * len(pairs), len(P_all)))
                nu, blocks = [], []
                for r, (i, j) in enumerate(pairs):
                    if j < n:
                        nu.append(parts[0][i, j])
                        H[2 * r:2 * r + 2, :3] = parts[1][i, j]
                        H[2 * r:2 * r + 2, 3 + 2 * j:5 + 2 * j] = parts[2][i, j]
                        cov = (ekf.update_cov if with_update else ekf.pairs_cov)([(i, j)], R)
                        blocks.append(cov)
                    else:
                        c = (j - n) // m
                        nu.append(cp.nu[i, c])
                        H[2 * r:2 * r + 2, :3] = cp.Jp[i, c]
                        o = 3 + 2 * n + 3 * c
                        H[2 * r:2 * r + 2, o:o + 3] = cp.Jc[i, c]
                        blocks.append(R[i])
                return np.concatenate(nu), H, _blockdiag(blocks)

            def joint(pairs) -> float:
                v, H, Rp = rows(pairs, False)
                try:
                    return float(v @ np.linalg.solve(H @ P_all @ H.T + Rp, v))
                except np.linalg.LinAlgError:
                    return np.inf
        else:
            def joint(pairs) -> float:
                return ekf.joint_d2(pairs, parts, R) if parts else 0.0
        assigned, new = associate(d2, joint, self.config.association, allowed,
                                  float(P_pred[2, 2]))
        pairs = [(i, int(j)) for i, j in enumerate(assigned) if j >= 0]
        if pairs and nc:
            nu, H, Rp = rows(pairs, True)
            self._nis = (float(nu @ np.linalg.solve(H @ P_all @ H.T + Rp, nu)), 2 * len(pairs))
        elif pairs:
            nu = np.concatenate([parts[0][i, j] for i, j in pairs])
            H = ekf._H(pairs, parts[1], parts[2])
            S = H @ ekf.P @ H.T + ekf.update_cov(pairs, R)
            self._nis = (float(nu @ np.linalg.solve(S, nu)), 2 * len(pairs))
        on_circles = [(i, (j - n) // len(z)) for i, j in pairs if j >= n]
        pairs = [(i, j) for i, j in pairs if j < n]
        ids, keep, born = [], np.zeros(len(z), dtype=bool), []
        for i in range(len(z)):
            if 0 <= assigned[i] < n:
                ids.append(int(assigned[i]))
            elif assigned[i] < 0 and new[i]:
                j = self.n_lines
                vals.insert(L(j), g(pred, z[i]).line)
                self.rec.first_seen[j] = (self.n_poses, z[i].copy())
                self.n_lines += 1
                self.extents.add()
                self.alive = np.append(self.alive, True)
                self.retired = np.append(self.retired, False)
                self._viewpoints = np.vstack([self._viewpoints, pred[:2]])
                self._n_measured = np.append(self._n_measured, 0)
                born.append((i, j))
                ids.append(j)
            else:
                continue
            keep[i] = True
            self._pending.append((i, ids[-1]))
            self._n_measured[ids[-1]] += 1
        self.dropped += int((~keep).sum()) - len(on_circles)
        gated = d2[:, :n] <= chi2_gate(self.config.association.gate_probability, 2)
        self.extents.note_splits(born, gated)
        self._model_error = np.zeros((len(z), 2, 2))  # of each pair, fixed in its factor
        if ekf.model_error is not None and pairs:
            i_, j_ = np.array(pairs).T
            self._model_error[i_] = ekf.model_error[i_, j_]
            if ekf.update_error is not None:  # the factor's noise; not the gate's
                self._model_error[i_] += ekf.update_error[i_, j_]
        return ids, keep, on_circles

    def _find_circle(self, graph, vals, heading_var: float) -> None:
        """Look for a circle among the lines the curvature test found curved
        (:func:`~linesam.backends.circle_map.find_circle`) at the last refreshed estimate; a
        found circle enters ``graph`` with a prior of its fit (covariance times
        ``circle_prior_inflation``) and replaces its lines, which keep their measurements and
        stay in the map but take no more (:class:`SmootherConfig`)."""
        test = self.config.association.curvature_test()
        if test is None or heading_var > test.max_heading_var or not self.n_lines:
            return
        taking = np.flatnonzero(self.alive & ~self.retired
                                & (self._n_measured >= CIRCLE_ABSORB_MEASUREMENTS))
        for c in range(len(self.circles)):  # lines of a known circle's wall born since
            ok = tangent_to(self.circles[c], self.circle_covs[c], self.circle_inside[c],
                            self.lines[taking], self.line_covs[taking],
                            self.extents.tangent_ends[taking], self._viewpoints[taking],
                            extent=(self.circle_extent, c,
                                    self.config.association.extent_tolerance))
            for j in taking[ok]:
                self._retire(int(j), c)
            taking = taking[~ok]
        kappa, _ = self.extents.curvature(self.lines, test)
        kappa = np.maximum(kappa, self.extents.kappa[:len(kappa)])
        cand = taking[(kappa[taking] > 0)
                      & (self._n_measured[taking] >= self.config.circle_min_measurements)]
        if len(cand) < self.config.circle_min_lines:
            return
        found = find_circle(self.lines[cand], self.line_covs[cand],
                            self.extents.tangent_ends[cand], self._viewpoints[cand],
                            self.config.circle_min_lines)
        if found is None:
            return
        members = cand[found.members]
        c = len(self.circles)
        cov = found.cov * self.config.circle_prior_inflation
        vals.insert(C(c), found.circle)
        graph.add(gtsam.PriorFactorVector(C(c), found.circle,
                                          gtsam.noiseModel.Gaussian.Covariance(cov)))
        self.circle_priors.append((c, found.circle.copy(), cov))
        self.circles = np.vstack([self.circles, found.circle])
        self.circle_covs = np.concatenate([self.circle_covs, cov[None]])
        ln, _ = orient(self.lines[members], self._viewpoints[members], found.inside)
        touch = found.circle[:2] + found.circle[2] * np.stack([np.cos(ln[:, 1]),
                                                               np.sin(ln[:, 1])], axis=-1)
        self.circle_extent.add(found.circle, np.concatenate(
            [self.extents.tangent_ends[members].reshape(-1, 2), touch]))
        self.circle_members.append([])
        self.circle_inside.append(found.inside)
        self.circle_found.append(self._step)
        for j in members:
            self._retire(int(j), c)

    def _retire(self, j: int, c: int) -> None:
        """Circle ``c`` takes over line ``j``: its extent widens by the line's, and the line
        takes no more measurements."""
        self.circle_extent.extend(c, self.circles[c], self.extents.tangent_ends[j])
        self.circle_members[c].append(j)
        self.retired[j] = True
        self.retired_at[j] = self.n_poses  # the step's pose (before its update)
        self.solver.retire(L(j))

    def circle_graph(self) -> gtsam.NonlinearFactorGraph:
        """The circle landmarks' priors and observation factors (keys ``C(c)``)."""
        return circle_graph(self.rec)

    def _merge(self, graph) -> None:
        """The online merge (:class:`SmootherConfig`) at the last refreshed estimate: ties in
        ``graph``, the merged lines' extents absorbed and the lines marked merged."""
        a_cfg = self.config.association
        self._together = grown(self._together, self.n_lines)
        pairs = merge_pairs(self.lines, self.joint_cov[3:, 3:], self.alive & ~self.retired,
                            self._together,
                            self.extents if a_cfg.extent_tolerance >= 0 else None,
                            0.0, self.config.online_merge_probability)
        for a, b, S in pairs:
            d = self.lines[b] - self.lines[a]
            d[1] = wrap_angle(d[1])
            self.solver.merge(a, b, S, graph)
            self.extents.absorb(a, b, self.lines)
            self._together[a] |= self._together[b]  # what was measured with b was with a
            self._together[:, a] |= self._together[:, b]
            # the record holds the merged graph: b's measurements are a's
            for _, ids, _, _ in self.rec.scans:
                ids[:] = [a if j == b else j for j in ids]
            self.rec.first_seen.pop(b, None)
            self.alive[b] = False
            self.merged.append((self._step, a, b, float(d @ np.linalg.solve(S, d))))

    def _refresh(self) -> None:
        """The current pose and the live lines with their joint marginal covariance (one
        Bayes-tree query per step; no marginal and no estimate of any older pose: see the
        module docstring). A merged line keeps its last estimate and covariance, uncorrelated
        (it takes no measurement)."""
        k = self.n_poses - 1
        taking = self.alive & ~self.retired
        live = np.flatnonzero(taking)
        nc = len(self.circles)
        keys = [L(int(j)) for j in live] + [C(c) for c in range(nc)]
        self.pose, lines, Pl = self.solver.current(X(k), keys)
        if nc:  # the flat vector of the lines, then the circles
            self.circles = lines[2 * len(live):].reshape(nc, 3)
            lines = lines[:2 * len(live)].reshape(-1, 2)
        if len(live) < self.n_lines or nc:
            n2 = 3 + 2 * self.n_lines
            rows = np.concatenate([[0, 1, 2], (3 + 2 * live[:, None] + np.arange(2)).ravel(),
                                   n2 + np.arange(3 * nc)])
            P = np.zeros((n2 + 3 * nc,) * 2)
            for j in np.flatnonzero(~taking):
                P[3 + 2 * j:5 + 2 * j, 3 + 2 * j:5 + 2 * j] = self.line_covs[j]
            P[np.ix_(rows, rows)] = Pl
            full = np.zeros((self.n_lines, 2))
            full[:len(self.lines)] = self.lines  # lines born this step are live
            full[live] = lines
            lines = full
        else:
            P = Pl
        # GTSAM's Pose2 marginal is in the body-frame tangent (retract applies (dx, dy) in the
        # vehicle frame); the estimate's convention (and the association's) is map-frame
        # (x, y, psi): rotate the pose rows and columns by the heading.
        T = _body_to_map(self.pose[2])
        P[:3, :] = T @ P[:3, :]
        P[:, :3] = P[:, :3] @ T.T
        P = 0.5 * (P + P.T)
        if nc:
            n2 = 3 + 2 * self.n_lines
            self._full_cov = P
            self.circle_covs = np.stack([P[n2 + 3 * c:n2 + 3 * c + 3, n2 + 3 * c:n2 + 3 * c + 3]
                                         for c in range(nc)])
            P = P[:n2, :n2].copy()
            for i, c in self._circle_pending:
                pts = segments_to_map(self.pose, self._segments[i:i + 1]).mean(axis=1)
                self.circle_extent.extend(c, self.circles[c], pts)
        self._circle_pending = []
        self.joint_cov = P
        self.pose_cov = self.joint_cov[:3, :3].copy()
        if self.n_lines:
            self.lines = lines
            self.line_covs = line_blocks(self.joint_cov)
        if self._pending and self.config.association.extent_tolerance >= 0:
            self.extents.extend(self.lines, self.pose, self._segments, self._pending)
        self._pending = []

    def estimate(self) -> Estimate:
        live = np.flatnonzero(self.alive)
        m = map_estimate(self.lines[live], self.line_covs[live], live)
        return Estimate(self._step, m, self.pose.copy(), self.pose_cov.copy(), *self._nis)

    def graph_text(self, poses: NDArray | None) -> str:
        rec, _ = renumbered(self.rec, None, self.n_poses)  # merged lines leave gaps
        rec.circle_estimates = {c: self.circles[c].copy() for c in range(len(self.circles))}
        used = sorted({j for _, ids, _, _ in self.rec.scans for j in ids})
        return graph_io.graph_text(rec, poses, self.lines[used] if used else None)

    def smoothed_isam2(self) -> NDArray:
        return self.solver.all_poses(self.n_poses)

    def result(self) -> Result:
        """The diagnostics both smoothers report; each adds its own."""
        r = super().result()
        r.diagnostics["online_merges"] = len(self.merged)
        if self.config.circle_landmarks and not self._circles_on:
            r.diagnostics["circle_note"] = ("no circle landmarks: the fixed-lag smoother "
                                            "cannot hold them (full iSAM2 can)")
        if self.circle_priors:
            r.diagnostics["circles"] = [
                {"found_at_step": int(f), "circle": [float(v) for v in c],
                 "replaced_lines": m}
                for f, c, m in zip(self.circle_found, self.circles, self.circle_members,
                                   strict=True)]
            r.diagnostics["circle_measurements"] = int(sum(len(o[2]) for o in self.circle_obs))
        r.diagnostics["bayes_tree_destructor"] = bayes_tree_patch.status()
        return r


@register
class ISAM2Smoother(_LineSmoother):
    name = "isam2"
    description = "iSAM2 incremental smoothing with custom line factors"

    def result(self) -> Result:
        r = super().result()
        r.smoothed_trajectory = self.smoothed_isam2()
        r.smoothed_covariances = self.solver.pose_marginals(self.n_poses, r.smoothed_trajectory)
        r.diagnostics["dropped_measurements"] = self.dropped
        graph = build_graph(self.rec, self.config.robust, self.config.robust_k)  # with circles
        r.diagnostics["final_error"] = float(graph.error(self.solver.values()))
        r.exports["graph.txt"] = self.graph_text(r.smoothed_trajectory)
        return r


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
