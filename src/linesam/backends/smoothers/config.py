"""The smoothers' settings."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from linesam.backends.slam_common import SLAMConfig
from linesam.config import Range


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
