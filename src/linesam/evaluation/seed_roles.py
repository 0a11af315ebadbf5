"""Seed roles: which seeds tune, which evaluate, and which defaults were chosen in-sample.

A number chosen by looking at results is only honestly evaluated on seeds that chose nothing.
The seeds of every simulated dataset (the arena's paths and noise, the simulated marina sonar's
noise) have declared, disjoint roles:

* **tuning** (:data:`TUNING`): 100000 and up. ``linesam tune`` searches on these (it refuses
  others unless ``--allow-eval-seeds`` is given);
* **evaluation** (:data:`EVALUATION`): 0-199 and 1000-99999. The results documents
  (``scripts/make_results.py``) report on these only.

Defaults that were chosen before these roles existed, by looking at results on seeds or data
that the documents also evaluate, are each one :class:`InSample` record in :data:`IN_SAMPLE`
(what was chosen, its value, the dataset and seeds or recording it was chosen on, the score
looked at, the components it affects); each is also marked "in-sample" in the docstring or
comment beside its default. :func:`check_evaluation` refuses an evaluation whose seeds overlap
the tuning seeds or the seeds of a record that affects what is evaluated; a record chosen on
the one recording itself (``seeds=None``: the marina's DGPS) cannot be avoided by other seeds
and is printed by :func:`roles_markdown` in every document that evaluates it.
"""

from __future__ import annotations

from dataclasses import dataclass

from linesam.errors import ConfigError

#: inclusive seed spans (lo, hi)
Spans = tuple[tuple[int, int], ...]

#: the largest seed (``--seeds`` takes seeds below 2^32)
MAX_SEED = 2**32 - 1
#: seeds that tune: 100000 and up
TUNING: Spans = ((100_000, MAX_SEED),)
#: seeds that evaluate: 0-199 and 1000-99999 (200-999 are held back, neither role)
EVALUATION: Spans = ((0, 199), (1000, 99_999))

#: the pose-estimating back-ends whose association and filter defaults are shared
SLAM = ("ekf", "ukf", "submap", "isam2", "batch")


@dataclass(frozen=True)
class InSample:
    """A default chosen by looking at results: ``what`` (dotted keys and values), ``where`` (the
    module that declares it), ``dataset`` ("arena" or "marina"), ``seeds`` (the seeds it was
    chosen on; None: the dataset's one recording, e.g. the marina's DGPS), ``by`` (the score
    looked at) and ``affects`` (back-end names, or "attention")."""

    what: str
    where: str
    dataset: str
    seeds: Spans | None
    by: str
    affects: tuple[str, ...]


IN_SAMPLE: tuple[InSample, ...] = (
    InSample("attention.min_coverage = 0.8 and max_scan_fraction = 0.4 (a 10-step rescan "
             "interval at the 90 deg sonar) of the plan policy (salience and information: "
             "re-derived on tuning seeds 100000-100019; plan's tuning kept these)",
             "linesam.attention.policies", "arena", ((0, 59),), "walls found (EKF)",
             ("attention",)),
    InSample("association.curvature_max_heading_std = 8 deg", "linesam.backends.slam_association",
             "arena", ((0, 49),), "mean ATE and NEES (--preset slam, EKF)", SLAM),
    InSample("the curvature test's heading-variance weight (curvature_jitter)",
             "linesam.backends.slam_association", "arena", ((0, 19),),
             "mean / median ATE on nonlinear (EKF)", SLAM),
    InSample("association.curvature_rotation_std = 0, curvature_max_error = 180 deg, "
             "unanchored_birth_max_heading_std = 0 (off)", "linesam.backends.slam_association",
             "arena", ((0, 4),), "failures of 20,000-step isam2 runs", SLAM),
    InSample("online_merge_probability = 0 (off)", "linesam.backends.slam_common", "arena",
             ((0, 7),), "mean ATE of 2,000-step ekf / isam2 runs", SLAM),
    InSample("close_on_move = 0", "linesam.backends.submap_slam", "arena", ((0, 49),),
             "ATE at 2,000 steps (seed 0), mean NEES on slam_no_arc", ("submap",)),
    InSample("the smoothers' hindsight rules (outlier_window, realign_*; one realign pass)",
             "linesam.backends.smoothers (docs/design-smoothers.md)", "arena", ((0, 99),),
             "mean ATE (--preset slam)", ("isam2", "batch")),
    InSample("circle_landmarks = true, circle_prior_inflation = 4",
             "linesam.backends.smoothers.config (docs/design-smoothers.md §7)", "arena",
             ((0, 4),), "failures of 20,000-step isam2 runs; seed 1's circle", ("isam2", "batch")),
    InSample("marina detect_min_span_deg = 24 deg (voting front-end)",
             "linesam.datasets.marina.scenario", "marina", ((0, 0),),
             "detections on the simulated sonar log", (*SLAM, "dr", "phd")),
    InSample("marina phd (and rbphd) p_detect = 0.3, p_survival = 1",
             "linesam.evaluation.marina", "marina", ((0, 0),), "walls found", ("phd", "rbphd")),
    InSample("marina submap join_method = gnn, association.curvature_inflation = -1",
             "linesam.evaluation.marina", "marina", ((0, 3),), "aligned ATE", ("submap",)),
    InSample("marina scan_covariance = true", "linesam.datasets.marina.scenario", "marina",
             ((0, 3),), "mean aligned ATE", SLAM),
    InSample("marina compass_offset_deg, dvl_yaw_deg, dvl_flip_y (mounting)",
             "linesam.datasets.marina.navigation", "marina", None,
             "dead-reckoning RMSE against the DGPS that scores the trajectories (fitted on "
             "each half and scored on the other: docs/results-marina-folds.md)",
             (*SLAM, "dr")),
    InSample("voting min_length = 3 m (fragments cut short by a sector edge)",
             "linesam.frontend.msis", "marina", ((0, 3),), "angle errors of extracted lines "
             "against the synthetic walls (scripts/diag_sector_fragments.py; also tuning seeds "
             "100000-100003)", (*SLAM, "dr", "kf", "phd", "rbphd", "attention")),
    InSample("marina position_walk_std = 0.15 m/sqrt(s)", "linesam.datasets.marina.navigation",
             "marina", None, "odometry error against the DGPS that scores the trajectories "
             "(fitted on each half and scored on the other: docs/results-marina-folds.md)",
             (*SLAM, "dr")),
)


def spans_text(spans: Spans) -> str:
    """``((0, 59), (100000, 4294967295))`` -> ``"0-59, 100000 and up"``."""
    return ", ".join(f"{lo} and up" if hi == MAX_SEED else str(lo) if lo == hi else f"{lo}-{hi}"
                     for lo, hi in spans)


def in_spans(seed: int, spans: Spans) -> bool:
    return any(lo <= seed <= hi for lo, hi in spans)


def overlap(seeds: list[int], spans: Spans) -> list[int]:
    """The ``seeds`` that lie in ``spans``, in order."""
    return [s for s in seeds if in_spans(s, spans)]


def affecting(dataset: str, components: set[str]) -> list[InSample]:
    """The records on ``dataset`` that affect one of ``components``."""
    return [r for r in IN_SAMPLE if r.dataset == dataset and components & set(r.affects)]


def _few(seeds: list[int]) -> str:
    return ", ".join(map(str, seeds[:3])) + (f" ... ({len(seeds)} seeds)" if len(seeds) > 3
                                             else "")


def check_evaluation(label: str, dataset: str, seeds: list[int], components: set[str]) -> None:
    """A one-line :class:`ConfigError` naming ``label`` unless every seed of an evaluation of
    ``components`` on ``dataset`` is an evaluation seed that no :class:`InSample` record
    affecting them was chosen on."""
    bad = [s for s in seeds if not in_spans(s, EVALUATION)]
    if bad:
        role = "tuning" if in_spans(bad[0], TUNING) else "held-back"
        raise ConfigError(f"{label}: evaluates {dataset} seeds {_few(bad)}, which are {role} "
                          f"seeds (evaluation seeds: {spans_text(EVALUATION)})")
    for r in affecting(dataset, components):
        hit = overlap(seeds, r.seeds) if r.seeds is not None else []
        if hit:
            raise ConfigError(f"{label}: evaluates {dataset} seeds {_few(hit)}, on which "
                              f"{r.what} was chosen in-sample ({r.where}); evaluate on other "
                              "evaluation seeds")


def roles_markdown(dataset: str, seeds: list[int], components: set[str]) -> str:
    """The seed roles paragraph a results document prints: what tunes, what it evaluates, and
    every in-sample default that affects it (those on the evaluated recording itself
    flagged)."""
    lines = [f"**Seed roles** (`linesam.evaluation.seed_roles`): tuning seeds "
             f"{spans_text(TUNING)} (`linesam tune`), evaluation seeds "
             f"{spans_text(EVALUATION)}; this document evaluates {dataset} seeds "
             f"{spans_text(as_spans(seeds))}."]
    recs = affecting(dataset, components)
    if recs:
        lines.append(" Defaults chosen in-sample that affect it:\n")
        for r in recs:
            on = ("the recording this document evaluates: **in-sample here**" if r.seeds is None
                  else f"{r.dataset} seeds {spans_text(r.seeds)}, not evaluated here")
            lines.append(f"\n* {r.what} ({r.where}), chosen by {r.by} on {on}.")
    return "".join(lines)


def as_spans(seeds: list[int]) -> Spans:
    """Sorted distinct seeds as maximal runs."""
    out: list[tuple[int, int]] = []
    for s in sorted(set(seeds)):
        if out and s == out[-1][1] + 1:
            out[-1] = (out[-1][0], s)
        else:
            out.append((s, s))
    return tuple(out)
