"""The settings of ``[backends.isam2]`` and ``[backends.batch]``: :class:`SmootherConfig`.

Plain data, so that a config file is validated (and ``linesam --help`` runs) without GTSAM:
this module imports neither gtsam nor scipy.stats itself (its base :class:`SLAMConfig` comes
from :mod:`linesam.backends.slam_common`). Which module each group of fields configures is
named in the class docstring; why each default is what it is: docs/design-smoothers.md (the
hindsight rules were chosen there in-sample, on arena seeds 0-99: linesam.evaluation.seed_roles).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from linesam.backends.slam_common import SLAMConfig
from linesam.config import Range, Tunable, keyed_error


@dataclass(frozen=True)
class SmootherConfig(SLAMConfig):
    """The smoothers' settings (both back-ends read all of them; ``isam2`` ignores the batch
    ones). Section numbers (§) refer to docs/design-smoothers.md.

    The incremental solver (:mod:`~linesam.backends.smoothers.solvers`):

    * ``relinearize_threshold``, ``relinearize_skip``, ``wildfire_threshold`` (how small a change
      stops the partial back-substitution), ``partial_relinearization_check`` (check the deltas
      for relinearisation only in the cliques the update touched, GTSAM's
      ``enablePartialRelinearizationCheck``), ``factorization`` ("cholesky" or "qr"): iSAM2's.
    * ``fixed_lag_steps`` > 0: ``isam2`` is a fixed-lag smoother
      (``gtsam.IncrementalFixedLagSmoother``): poses older than the lag and lines unseen for that
      long are marginalised, which bounds the step time; a marginalised line is no longer
      associated (a re-observation starts a new line); no copies, online merge or circles (§2.7).
    * ``line_copy_steps`` > 0: full iSAM2 starts a new variable for every line and circle every
      that many poses, tied to the last one with :data:`~linesam.backends.smoothers.solvers.
      COPY_FRACTION` of its marginal covariance; 0: one variable per line. Keeps the step time
      nearly flat with the run's length (§2.2, §2.3).
    * ``held_back_factors``: with a tentative stage in the association (``[backends.NAME.
      association]``, :mod:`linesam.association.clutter`), a line confirmed at a scan gets a
      factor for each of its earlier detections, on the pose that made it (they were held back
      while the line was tentative and are in no other factor); false: the line starts from the
      confirming measurement alone, as in the filters. Off by default, chosen on tuning seeds
      only (isam2, ``docs/slam-clutter.toml``, seeds 100000-100017, on / off): mean final ATE
      slam 0.221 / 0.267 m, slam_no_arc 0.253 / 0.262, slam_clutter 0.382 / 0.257, slam_heavy
      0.492 / 0.543 (mean of the four 0.337 / 0.332), mean NEES worse with it in all four:
      4.44 / 3.76, 3.93 / 3.43, 9.52 / 3.29, 6.37 / 4.68. (At alpha 0.01 / beta 0.1, seeds
      100000-100017: slam 0.268 / 0.346, slam_no_arc 0.271 / 0.303, slam_clutter 0.469 /
      0.291, slam_heavy 0.480 / 0.514.) Why the held detections make the smoother overconfident
      (``scripts/diag_held_purity.py``, same seeds): on slam_clutter the arc's tangents held
      in one tentative line (NEES 9.52 without them 4.60), on slam_heavy the detections of
      another landmark or clutter among the held ones (6.37 without them 3.87).
    * ``held_gate_probability`` (with ``held_back_factors``; 0: off): a held detection adds
      its factor only if it agrees with the confirming measurement, both in the map frame
      (its pose's current estimate and marginal; the predicted pose), within this chi-square(2)
      quantile (:meth:`~linesam.backends.smoothers.online._LineSmoother._gate_held`); the
      others are counted in the diagnostics' ``held_back_rejected``.
    * ``lines_last``: full iSAM2 orders every line's current variable and the new pose last in
      every update and re-eliminates the lines already there, so the step's joint query stays at
      the root clique; false: GTSAM's ordering (§2.5).

    The online smoother (:mod:`~linesam.backends.smoothers.online`):

    * ``robust``: "none", "huber" or "cauchy" on the line factors, parameter ``robust_k`` (a
      Mahalanobis distance; also in every batch solve). With a kernel each line measurement is
      its own factor (:func:`~linesam.factors.line_factor.line_factors`: the scan decorrelated
      by its joint covariance's Cholesky factor), so an outlier line down-weights itself, not
      its scan.
    * ``min_prior_variance``: floor of the first pose's prior variances.
    * ``online_merge_probability``, ``online_merge_max_heading_std`` (of :class:`SLAMConfig`;
      off by default): two live lines that are the same line within this gate are tied; full
      iSAM2 only (§6).
    * ``circle_landmarks`` (full iSAM2 only): a curved wall becomes one circle landmark: every
      ``circle_check_steps`` poses the lines the curvature test found curved with at least
      ``circle_min_measurements`` measurements are searched for a circle tangent to at least
      ``circle_min_lines`` of them (:func:`~linesam.backends.circle_map.find_circle`); a circle
      found enters the graph with a prior of its fit, covariance times
      ``circle_prior_inflation`` (why 4, not 100: §7; chosen in-sample, seed_roles), and takes
      those lines over.

    The batch solve (:mod:`~linesam.backends.smoothers.batch`,
    :mod:`~linesam.backends.smoothers.solve`):

    * ``optimizer``: "lm" (linesam's Levenberg-Marquardt), "gn" or "dogleg" (GTSAM's);
      ``max_iterations``; "gnc": the LM solve, then graduated non-convexity
      (:func:`~linesam.backends.smoothers.solve.gnc`) on the line measurements (the prior,
      odometry, compass and circle factors are known inliers) with the loss ``gnc_loss``
      ("tls" truncated least squares, "gm" Geman-McClure) and the inlier threshold
      ``gnc_inlier_probability`` (a measurement's factor cost ``0.5 d2`` against the chi-square
      quantile, 2 dof); the measurements it rejects leave the graph (and a line only they
      measured, the map) before the hindsight steps, which then solve with LM. 0.9 was chosen
      among 0.9, 0.99 and 0.999 on the tuning seeds 100000-100019 (50 steps, conditions
      ``slam_clutter`` and ``slam_heavy``, TLS) by the mean final ATE over both conditions
      (benchmarks/robust_clutter.py).
    * ``batch_init``: where the batch solve starts: "ladder" (from the iSAM2 estimate; from dead
      reckoning too only if that solve fails or does not converge; the lower final error wins),
      "both" (always both), "isam2" or "dead_reckoning" (§3).

    Hindsight re-association (:mod:`~linesam.backends.smoothers.reassociation`):

    * ``reassociation_rounds`` (0: none): after the batch solve, measurements whose residual at
      the optimum is beyond the ``outlier_probability`` gate are dropped, only the worst of
      those sharing a line or within ``outlier_window`` poses per round (dropping all at once
      also dropped good neighbours of a gross outlier, §4), lines that are the same line within
      the ``merge_probability`` gate are merged, and the graph is solved again.

    Hindsight realignment (:mod:`~linesam.backends.smoothers.realign`; before the
    re-association):

    * ``realign_heading_std_deg`` > 0 (0: off): the pieces of the trajectory after each odometry
      step of heading std above it are re-aligned (15 deg: between the ``nonlinear`` arena's
      per-step heading std and its returns to the origin, §5).
    * ``realign_margin``: how much lower a rotation's cost (a sum of squared Mahalanobis
      distances, dimensionless) must be than none's to be taken, beyond
      :data:`~linesam.backends.smoothers.realign.REALIGN_TIE` times that cost (0: the least
      cost wins unless it ties with none).
    * ``realign_candidates``: rotation hypotheses tried per segment besides none;
      ``realign_rounds``: association + solve rounds per hypothesis.
    * ``realign_window``: the hypotheses are screened with the prefix replaced by its marginal
      at its optimum, and the whole graph is solved only for the best rotation, no rotation and
      the kept association, which decide (about half the time, §5); false: every hypothesis
      solves the whole graph.

    Multiple hypotheses at weak heading steps (:mod:`~linesam.backends.smoothers.hypotheses`;
    full iSAM2 only, after Hsiao and Kaess, MH-iSAM2, ICRA 2019):

    * ``hypotheses`` > 1 (1: off): at an odometry step of heading std above
      ``hypothesis_heading_std_deg`` the smoother branches into up to that many hypotheses:
      the prediction as is and rotated by the best minima of a rigid score of the step's scan
      against the map (at least ``hypothesis_separation_deg`` apart), each associated and
      solved by its own iSAM2 (``hypothesis_mode_std_deg`` > 0: also a copy at the prediction
      itself, and each copy's predicted heading held within that std of its rotation for its
      association). Each is scored (``hypothesis_score`` "likelihood") by twice its negative
      log-likelihood: its graph's chi-square plus its scans' association terms (the clutter
      model's ``log det 2 pi S``, ``-log p_D`` per pair, ``-log(1 - p_D)`` per line in view not
      measured, times ``hypothesis_missed_weight``; with ``hypothesis_detection_heading`` each
      ``p_D`` averaged over the predicted heading's uncertainty; ``-log beta`` per line started,
      ``-log(kappa + beta)`` per measurement dropped), or ("chi2") the chi-square plus
      ``hypothesis_new_cost`` per measurement that started a line or was dropped. One whose
      score exceeds the best's by more than ``hypothesis_prune`` leaves (a sequential
      likelihood-ratio test), as does one ``hypothesis_steps`` poses after it and the best
      parted (the maximum age), and at the end only the best is kept. The estimate, the record
      (and so ``batch``) are the best's; while several live, the reported one changes only for a
      score lower by more than ``hypothesis_switch``, and (``hypothesis_mixture_cov``) the
      reported pose covariance is the hypotheses' mixture's, weighted by their likelihoods. The
      score, the age, the mode std, the missed weight, the heading-averaged ``p_D`` and the
      mixture covariance were chosen on the tuning seeds 100000-100059 (``nonlinear``,
      scripts/diag_mh_lock.py; the hypotheses module's docstring has the numbers).
    * ``hypothesis_sweep_deg`` > 0 (0: off): at a weak step the copies are made at every
      rotation of a grid that many degrees apart within ``hypothesis_sweep_range_deg`` either
      side (none excluded; no odometry-mode copy, ``hypothesis_mode_std_deg`` does not apply;
      at least 1 deg: finer grids cost one iSAM2 copy per grid point) instead of at the rigid
      score's minima, and of the copies that solve
      to one heading (within half the separation) only the lowest-scored is kept. Off: on the
      tuning seeds 100000-100039 (``nonlinear``, hypotheses 3) it makes the truth's basin a
      hypothesis at every locked seed's branch but locks as many seeds (10 of 40 at 30 deg over
      180, 11 at 15 deg, against 9 off), the truth losing on its score afterwards.
    * ``hypothesis_twin_rho_m`` > 0 (0: off): in the score's missed-detection term a line not
      paired that is within that many metres and ``hypothesis_twin_deg`` of a line the scan
      paired is the paired wall's duplicate (a wall gives one detection), not a miss
      (:func:`~linesam.backends.smoothers.hypotheses.duplicates_of_paired`). 1 m and 10 deg, chosen
      on the tuning seeds 100000-100079 (``nonlinear``, hypotheses 3): locked 13 of 80 against 14
      off (none newly locked), mean ATE 0.506 against 0.544 m (8 of the 10 seeds that change
      improve), mean NEES 73.2 against 75.1; 1.5 m and 15 deg: the same on 100000-100039.
    """

    optimizer: Literal["lm", "gn", "dogleg", "gnc"] = "lm"
    gnc_loss: Literal["tls", "gm"] = "tls"
    gnc_inlier_probability: Annotated[float, Range(0.5, 1 - 1e-12)] = 0.9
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
    outlier_probability: Annotated[float, Range(0.5, 1 - 1e-12),
                                   Tunable(0.99, 0.99999, "log1m", ("batch",))] = 0.999
    outlier_window: Annotated[int, Range(0, 10_000_000)] = 10
    merge_probability: Annotated[float, Range(0.5, 1 - 1e-12),
                                 Tunable(0.9, 0.999, "log1m", ("batch",))] = 0.99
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
    circle_prior_inflation: Annotated[float, Range(1.0, 1e12), Tunable(1.0, 100.0, "log")] = 4.0
    hypotheses: Annotated[int, Range(1, 16)] = 1
    held_back_factors: bool = False
    held_gate_probability: Annotated[float, Range(0.0, 0.999999)] = 0.0
    hypothesis_heading_std_deg: Annotated[float, Range(0.0, 180.0)] = 15.0
    hypothesis_separation_deg: Annotated[float, Range(0.0, 180.0)] = 20.0
    hypothesis_prune: Annotated[float, Range(0.0, 1e9)] = 20.0
    hypothesis_steps: Annotated[int, Range(1, 10_000_000)] = 20
    hypothesis_new_cost: Annotated[float, Range(0.0, 1e6)] = 13.8
    hypothesis_switch: Annotated[float, Range(0.0, 1e9)] = 0.0
    hypothesis_score: Literal["likelihood", "chi2"] = "likelihood"
    hypothesis_mode_std_deg: Annotated[float, Range(0.0, 180.0)] = 0.0
    hypothesis_missed_weight: Annotated[float, Range(0.0, 1.0)] = 1.0
    hypothesis_detection_heading: bool = True
    hypothesis_mixture_cov: bool = True
    hypothesis_sweep_deg: Annotated[float, Range(0.0, 180.0)] = 0.0
    hypothesis_sweep_range_deg: Annotated[float, Range(0.0, 180.0)] = 180.0
    hypothesis_twin_rho_m: Annotated[float, Range(0.0, 1e3)] = 1.0
    hypothesis_twin_deg: Annotated[float, Range(0.0, 180.0)] = 10.0

    def validate(self, where: str) -> None:
        super().validate(where)
        if 0.0 < self.hypothesis_sweep_deg < 1.0:
            key = f"{where}.hypothesis_sweep_deg" if where else "hypothesis_sweep_deg"
            raise keyed_error(key, f"{key} = {self.hypothesis_sweep_deg} must be 0 (off) or at "
                                   f"least 1 deg (one iSAM2 copy per grid point)")
