"""Passive vs attentive sensing on the arena: closed-loop runs, scores, paired statistics.

Configuration (TOML, every key optional, unknown keys rejected):

.. code-block:: toml

    seed = 0
    backend = "ekf"          # any pose-estimating back-end (ekf, ukf, submap, isam2, ...)
    [arena.path]             # linesam.datasets.arena.PathConfig
    [arena.sonar]            # linesam.datasets.arena.SonarConfig
    [condition]              # overrides as in `linesam run` conditions (default: "slam")
    [evaluation]             # linesam.metrics.maps.EvaluationConfig
    [backends.ekf]           # the back-end's Config
    [attention]              # linesam.attention.AttentionConfig

Equal ping budget: every policy pings once per step with the same sonar (``beams`` beams over
``fov_deg``, the same range, noise and detection model); a policy chooses only the pan.
Pairing: seed ``s`` gives every policy the same true path and the same odometry noise (the
simulator's path and odometry streams do not depend on the pan); the sonar noise stream is
the same seed's but is consumed differently once the pings differ.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from linesam import source_digest
from linesam.attention import (
    AttentionConfig,
    Decision,
    Pointing,
    Policy,
    SensorLimits,
    create_policy,
    pointed_steps,
    policy_names,
)
from linesam.attention.loop import SteppedSimulator
from linesam.backends import Context, Estimator, backend_class, create, pose_backends
from linesam.config import load_toml
from linesam.datasets.arena import ArenaConfig, ArenaSimulator
from linesam.errors import ConfigError
from linesam.evaluation.executor import make_executor
from linesam.evaluation.experiment import (
    SLAM_CONDITIONS,
    ExperimentConfig,
    score_backend,
)
from linesam.evaluation.runner import BackendTrace, progress_observer, run_backend
from linesam.evaluation.sweep import RunTask, execute, read_results, run_path
from linesam.io import ensure_writable_dir
from linesam.steps import Scenario

DEFAULT_BACKEND = "ekf"
#: the default condition: the SLAM preset's vehicle-frame noise and drifting odometry
DEFAULT_CONDITION: dict[str, Any] = SLAM_CONDITIONS["slam"]
#: the per-seed metrics compared between policies: key -> (label, unit, lower is better)
METRICS: dict[str, tuple[str, str, bool]] = {
    "ate_m": ("ATE (position)", "m", True),
    "walls_found": ("walls found (final map)", "", False),
    "mean_nees": ("mean NEES (pose)", "", True),
    "final_pose_cov_trace": ("final pose covariance trace", "m^2 + rad^2", True),
    "final_pose_cov_logdet": ("final pose covariance log-det", "", True),
    "map_entropy": ("map entropy (sum of line-covariance log-dets)", "", True),
}


@dataclass(frozen=True)
class AttentionExperiment:
    """A validated attention experiment: the experiment config (arena, evaluation, back-end
    sections, the one condition), the back-end and the policy settings."""

    experiment: ExperimentConfig
    backend: str = DEFAULT_BACKEND
    attention: AttentionConfig = field(default_factory=AttentionConfig)

    @property
    def seed(self) -> int:
        return self.experiment.seed

    @property
    def arena(self) -> ArenaConfig:
        return self.experiment.arena_for("attention")

    @staticmethod
    def from_mapping(data: dict[str, Any] | None, backend: str | None = None
                     ) -> AttentionExperiment:
        data = dict(data or {})
        known = {"seed", "backend", "arena", "condition", "evaluation", "backends", "attention"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown key {unknown[0]} (known: {', '.join(sorted(known))})")
        name = backend or data.get("backend", DEFAULT_BACKEND)
        cls = backend_class(name)
        if cls.uses_true_pose or cls.baseline:
            raise ConfigError(f"back-end {name!r} does not estimate the pose from the sonar "
                              f"(pose-estimating: {', '.join(pose_backends())})")
        cond = data.get("condition", copy.deepcopy(DEFAULT_CONDITION))
        if not isinstance(cond, dict):
            raise ConfigError("condition must be a table")
        exp = ExperimentConfig.from_mapping(
            {k: data[k] for k in ("seed", "arena", "evaluation", "backends") if k in data}
            | {"conditions": {"attention": cond}}, "slam", merge_preset=False)
        att = AttentionConfig.from_mapping(data.get("attention", {}), "attention")
        out = AttentionExperiment(exp, name, att)
        sonar = out.arena.sonar
        if abs(sonar.pan_deg) > 0 and abs(att.fixed_pan_deg) == 0:
            att = dataclasses.replace(att, fixed_pan_deg=sonar.pan_deg)
            out = dataclasses.replace(out, attention=att)
        return out

    @staticmethod
    def load(path: str | None, backend: str | None = None) -> AttentionExperiment:
        """From a TOML file (errors name the file and the field)."""
        if not path:
            return AttentionExperiment.from_mapping({}, backend)
        data = load_toml(path)
        try:
            return AttentionExperiment.from_mapping(data, backend)
        except ConfigError as exc:
            raise ConfigError(f"{path}: {exc}") from None

    def to_dict(self) -> dict[str, Any]:
        e = self.experiment.to_dict()
        return {"seed": e["seed"], "backend": self.backend, "arena": e["arena"],
                "condition": e["conditions"]["attention"], "evaluation": e["evaluation"],
                "backends": e["backends"], "attention": self.attention.to_dict()}

    def digest(self, policies: list[str]) -> str:
        d = self.to_dict()
        d.pop("seed")
        d["policies"] = policies
        d["linesam_sources"] = source_digest()  # seed files of other code are never reused
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]

    def limits(self) -> SensorLimits:
        s = self.arena.sonar
        return SensorLimits(np.deg2rad(s.fov_deg), s.max_range, np.deg2rad(s.max_incidence_deg),
                            np.deg2rad(self.attention.pan_limit_deg),
                            np.deg2rad(self.attention.pan_rate_deg))


@dataclass
class LoopRun(BackendTrace):
    """A closed-loop run: the back-end's trace (steps with truth, for scoring only; estimates;
    step times [s]; result) and the policy's: its time per step [s], the pans [rad], its mode
    per step and the decisions kept at ``keep_decisions`` steps."""

    policy_times: list[float] = field(default_factory=list)
    pans: np.ndarray = field(default_factory=lambda: np.zeros(0))
    modes: list[str] = field(default_factory=list)
    decisions: dict[int, Decision] = field(default_factory=dict)


def run_closed_loop(sim: SteppedSimulator, estimator: Estimator, policy: Policy,
                    keep_decisions: tuple[int, ...] = (), progress=None) -> LoopRun:
    """The closed loop to the simulator's end: the run loop
    (:func:`~linesam.evaluation.runner.run_backend`) on the stream
    :func:`~linesam.attention.loop.pointed_steps`, which receives each estimate."""
    pointing = Pointing()
    trace = run_backend(estimator, pointed_steps(sim, policy, pointing, keep_decisions),
                        progress_observer(progress))
    return LoopRun(trace.steps, trace.estimates, trace.times, trace.result,
                   pointing.policy_times, np.array(pointing.pans), pointing.modes,
                   pointing.decisions)


def closed_loop(exp: AttentionExperiment, policy: str, seed: int,
                keep_decisions: tuple[int, ...] = ()) -> tuple[LoopRun, Scenario]:
    """One closed-loop run of ``policy`` with the experiment's back-end on seed ``seed``."""
    arena = exp.arena
    sim = ArenaSimulator(arena, np.random.SeedSequence(seed))
    # the prior on the first pose, as in `linesam run` (linesam.evaluation.experiment)
    ctx = Context(clutter_density=float(sim.metadata()["clutter_density"]),
                  initial_pose=np.asarray(sim.poses[0], float).copy())
    est = create(exp.backend, exp.experiment.backends.get(exp.backend, {}), ctx)
    pol = create_policy(policy, exp.attention, exp.limits(), arena.sonar.noise_cov,
                        ctx.initial_pose,
                        np.random.default_rng(np.random.SeedSequence([seed, 0xA77E])))
    run = run_closed_loop(sim, est, pol, keep_decisions)
    scen = Scenario(f"arena/{policy}", run.steps, sim.truth, sim.metadata())
    return run, scen


def first_detection(steps: list[dict[str, Any]], n_landmarks: int) -> dict[str, int | None]:
    """Per 1-based landmark number, the first step at which the map represents it."""
    out: dict[str, int | None] = {str(i): None for i in range(1, n_landmarks + 1)}
    for row in steps:
        for num in row["represented"]:
            if out.get(str(num)) is None:
                out[str(num)] = int(row["step"])
    return out


def score_run(exp: AttentionExperiment | ExperimentConfig, run: LoopRun, scen: Scenario,
              backend: str | None = None, series_every: int = 0) -> dict[str, Any]:
    """The per-seed scores of one closed-loop run (see :data:`METRICS`); with
    ``series_every`` > 0 also ``"series"``: every that many steps (and the last) the step, the
    position error [m] (unaligned), the pose NEES, walls found, ghost lines and map lines."""
    ecfg = exp.experiment if isinstance(exp, AttentionExperiment) else exp
    name = backend or exp.backend
    br = score_backend(name, scen, run, ecfg)
    s = br.summary
    final = run.estimates[-1]
    P = final.pose_cov
    covs = final.map.covs
    ld = [float(np.linalg.slogdet(0.5 * (c + c.T))[1]) for c in covs]
    extra: dict[str, Any] = {}
    if series_every > 0:
        rows = br.steps
        pick = sorted({*range(0, len(rows), series_every), len(rows) - 1})
        extra["series"] = {
            "step": [int(rows[i]["step"]) for i in pick],
            "pos_err_m": [round(float(rows[i].get("pos_err", np.nan)), 4) for i in pick],
            "nees": [round(float(rows[i].get("nees", np.nan)), 4) for i in pick],
            "found": [int(rows[i]["found"]) for i in pick],
            "spurious": [int(rows[i]["spurious"]) for i in pick],
            "n_lines": [int(rows[i]["n_lines"]) for i in pick]}
    return extra | {
        "ate_m": s["ate_pos_m"],
        "ate_heading_deg": s["ate_heading_deg"],
        "final_pos_err_m": s["final_pos_err_m"],
        "walls_found": s["final_found"],
        "n_landmarks": s["n_landmarks"],
        "final_spurious": s["final_spurious"],
        "final_rmse_dh": s["final_rmse_dh"],
        "mean_nees": s["mean_nees"],
        "final_pose_cov_trace": float(np.trace(P)),
        "final_pose_cov_logdet": float(np.linalg.slogdet(0.5 * (P + P.T))[1]),
        "map_entropy": float(np.sum(ld)) if ld else 0.0,
        "map_lines": len(final.map),
        "first_detection_step": first_detection(br.steps, s["n_landmarks"]),
        "measurements": int(sum(len(st.measurements) for st in scen.steps)),
        "pings": len(scen.steps),
        "beams_per_ping": exp.arena.sonar.beams if isinstance(exp, AttentionExperiment)
        else None,
        "scan_steps": int(sum(m == "scan" for m in run.modes)),
        "mean_policy_ms": 1e3 * float(np.mean(run.policy_times)),
        "mean_backend_ms": 1e3 * float(np.mean(run.times)),
    }


def run_seed(exp: AttentionExperiment, policies: list[str], seed: int,
             keep_decisions: tuple[int, ...] = ()) -> dict[str, Any]:
    """Every policy on seed ``seed``: ``{policy: scores + "pans" [deg] + "modes"}``; with
    ``keep_decisions`` also the ``LoopRun`` objects under ``"_runs"`` (for figures)."""
    out: dict[str, Any] = {}
    runs = {}
    for p in policies:
        run, scen = closed_loop(exp, p, seed, keep_decisions)
        out[p] = {**score_run(exp, run, scen),
                  "pans_deg": [round(float(np.rad2deg(a)), 3) for a in run.pans],
                  "modes": run.modes}
        runs[p] = (run, scen)
    if keep_decisions:
        out["_runs"] = runs
    return out


def rank_biserial(diff: np.ndarray) -> float:
    """Matched-pairs rank-biserial correlation of paired differences (Kerby 2014): the share
    of the rank sum on positive differences minus that on negative ones (zeros dropped);
    in [-1, 1], negative when the policy's values are mostly smaller."""
    d = diff[diff != 0]
    if d.size == 0:
        return 0.0
    r = stats.rankdata(np.abs(d))
    return float((r[d > 0].sum() - r[d < 0].sum()) / r.sum())


def paired(policy_vals: np.ndarray, fixed_vals: np.ndarray, seed: int = 0,
           n_resamples: int = 2000) -> dict[str, Any]:
    """Paired comparison of a policy against a baseline (``fixed``, ``sweep`` or
    ``continuous``) on the same seeds: the Wilcoxon signed-rank test (two-sided, zero
    differences dropped, scipy's default method), the matched-pairs rank-biserial effect size,
    the median difference (policy - baseline) with a
    95 % percentile bootstrap CI (scipy.stats.bootstrap over seeds) and the relative change
    of the medians."""
    a, b = np.asarray(policy_vals, float), np.asarray(fixed_vals, float)
    ok = np.isfinite(a) & np.isfinite(b)
    a, b = a[ok], b[ok]
    d = a - b
    out: dict[str, Any] = {"n": int(d.size), "median_policy": float(np.median(a)) if a.size
                           else None, "median_baseline": float(np.median(b)) if b.size else None}
    if d.size == 0:
        return out
    out["median_diff"] = float(np.median(d))
    out["relative_median_change"] = (float((np.median(a) - np.median(b)) / np.median(b))
                                     if np.median(b) != 0 else None)
    out["rank_biserial"] = rank_biserial(d)
    out["wins"] = int((d < 0).sum())
    out["losses"] = int((d > 0).sum())
    out["ties"] = int((d == 0).sum())
    if np.any(d != 0) and d.size >= 2:
        w = stats.wilcoxon(a, b)
        out["wilcoxon_statistic"] = float(w.statistic)
        out["p_value"] = float(w.pvalue)
    else:
        out["wilcoxon_statistic"] = None
        out["p_value"] = 1.0
    if d.size >= 3 and np.ptp(d) > 0:
        bs = stats.bootstrap((d,), np.median, n_resamples=n_resamples, confidence_level=0.95,
                             method="percentile", random_state=np.random.default_rng(seed))
        out["median_diff_ci95"] = [float(bs.confidence_interval.low),
                                   float(bs.confidence_interval.high)]
    else:
        out["median_diff_ci95"] = [float(np.median(d))] * 2
    return out


def comparisons(per_seed: dict[str, list[dict[str, Any]]], baseline: str = "fixed",
                metrics: dict[str, tuple[str, str, bool]] | None = None
                ) -> dict[str, dict[str, Any]]:
    """Every policy against the ``baseline``, every metric of ``metrics`` (default
    :data:`METRICS`)."""
    base = per_seed[baseline]
    out = {}
    for p, rows in per_seed.items():
        if p == baseline:
            continue
        out[p] = {m: paired(np.array([r[m] for r in rows], float),
                            np.array([r[m] for r in base], float))
                  for m in (metrics or METRICS)}
    return out


#: the issue's goal for the attentive policies
GOAL = {"ate_reduction": 0.20, "p_value": 0.01}


def goal_check(comp: dict[str, dict[str, Any]], per_seed: dict[str, list[dict]],
               baseline: str = "fixed") -> dict[str, dict[str, Any]]:
    """Per attentive policy (:func:`~linesam.attention.policies.is_attentive`): median ATE at
    least 20 % below the baseline's with p < 0.01, and walls found at least as many (median
    walls found not below the baseline's)."""
    from linesam.attention.policies import is_attentive

    out = {}
    for p in comp:
        if not is_attentive(p):
            continue
        a = comp[p]["ate_m"]
        w = comp[p]["walls_found"]
        rel = a.get("relative_median_change")
        ate_ok = rel is not None and rel <= -GOAL["ate_reduction"] and \
            a.get("p_value", 1.0) < GOAL["p_value"]
        walls_ok = w["median_policy"] >= w["median_baseline"]
        out[p] = {"ate_relative_change": rel, "ate_p_value": a.get("p_value"),
                  "ate_met": bool(ate_ok), "walls_median_policy": w["median_policy"],
                  "walls_median_baseline": w["median_baseline"],
                  "walls_mean_policy": float(np.mean([r["walls_found"] for r in per_seed[p]])),
                  "walls_mean_baseline": float(np.mean([r["walls_found"]
                                                     for r in per_seed[baseline]])),
                  "walls_met": bool(walls_ok), "met": bool(ate_ok and walls_ok)}
    return out


# ----------------------------------------------------------------------------- marina

#: the marina's baseline: the continuous 360 deg scan of the recorded set-up
MARINA_BASELINE = "continuous"
#: the marina's metrics: the arena's and the ghost lines (final map lines matching no wall)
MARINA_METRICS: dict[str, tuple[str, str, bool]] = METRICS | {
    "final_spurious": ("ghost lines (final map)", "", True)}
#: issue 28's goal on the whole mission, for the best attentive policy: median aligned ATE and
#: median ghosts not above the continuous scan's, median (over seeds) mean pose NEES <= 6
MISSION_GOAL = {"nees_max": 6.0}


def mission_goal_check(per_seed: dict[str, list[dict[str, Any]]],
                       baseline: str = MARINA_BASELINE) -> dict[str, Any]:
    """Issue 28's whole-mission goal (:data:`MISSION_GOAL`) per attentive policy, and which
    attentive policy is the best (lowest median ATE) with whether it meets the goal. The
    medians are over seeds; the paired tests are in :func:`comparisons`."""
    from linesam.attention.policies import is_attentive

    def med(p: str, k: str) -> float:
        return float(np.median([r[k] for r in per_seed[p]]))

    out: dict[str, Any] = {"policies": {}}
    for p in per_seed:
        if not is_attentive(p):
            continue
        ate, gh, nees = med(p, "ate_m"), med(p, "final_spurious"), med(p, "mean_nees")
        g = {"ate_median": ate, "ate_median_baseline": med(baseline, "ate_m"),
             "ghosts_median": gh, "ghosts_median_baseline": med(baseline, "final_spurious"),
             "nees_median": nees}
        g["ate_met"] = bool(ate <= g["ate_median_baseline"])
        g["ghosts_met"] = bool(gh <= g["ghosts_median_baseline"])
        g["nees_met"] = bool(nees <= MISSION_GOAL["nees_max"])
        g["met"] = g["ate_met"] and g["ghosts_met"] and g["nees_met"]
        out["policies"][p] = g
    if out["policies"]:
        best = min(out["policies"], key=lambda p: out["policies"][p]["ate_median"])
        out["best"] = best
        out["met"] = out["policies"][best]["met"]
    return out


#: ``joint``'s explore weight on the marina (only ``joint`` reads it; the arena keeps its
#: default 3, :data:`linesam.attention.policies.POLICY_DEFAULTS`), chosen on the tuning sonar
#: seeds 100000-100011 only (whole mission, EKF, scripts/diag_marina_explore.py): median aligned
#: ATE 2.91 / 3.00 / 2.29 / 2.25 / 2.16 / 2.15 m at weights 3 / 5 / 10 / 20 / 40 / 80 against
#: the continuous scan's 2.38 m; median ghost lines 23.5 / 26.5 / 22.5 / 21 / 18.5 / 24
#: (continuous 18.5); 40 over 80 for its ghosts (no difference between 20, 40 and 80 is
#: significant on 12 seeds: 40 vs 20 0.96x, p 0.62)
MARINA_EXPLORE_WEIGHT = 40.0


@dataclass(frozen=True)
class MarinaAttention:
    """Sector scanning on the marina (:mod:`linesam.datasets.marina.sector_sim`): the
    navigation logs' folder, steps per run (0: the whole mission), the sector width [deg],
    the back-end and the policy settings (grid spacing 2 m: the range is 30 m; no
    coverage-triggered rescans: walls do not surround the vehicle in a marina; ``joint``'s
    :data:`MARINA_EXPLORE_WEIGHT`)."""

    nav: str
    steps: int = 150
    sector_deg: float = 90.0
    backend: str = DEFAULT_BACKEND
    attention: AttentionConfig = field(default_factory=lambda: AttentionConfig(
        grid_spacing=2.0, min_coverage=0.0, explore_weight=MARINA_EXPLORE_WEIGHT))

    def to_dict(self) -> dict[str, Any]:
        return {"nav": self.nav, "steps": self.steps, "sector_deg": self.sector_deg,
                "backend": self.backend, "attention": self.attention.to_dict()}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> MarinaAttention:
        return MarinaAttention(d["nav"], d["steps"], d["sector_deg"], d["backend"],
                               AttentionConfig.from_mapping(d["attention"], "attention"))

    def digest(self, policies: list[str]) -> str:
        d = self.to_dict() | {"policies": policies, "linesam_sources": source_digest()}
        d.pop("nav")
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


class _Continuous:
    """The sector simulator driven as the continuous 360 deg scan (the pan is ignored)."""

    def __init__(self, sim) -> None:
        self.sim = sim

    @property
    def done(self) -> bool:
        return self.sim.done

    @property
    def odometry(self):
        return self.sim.odometry

    def step(self, pan=None):
        return self.sim.step(None)


def marina_closed_loop(cfg: MarinaAttention, policy: str, seed: int, logs=None, walls=None
                       ) -> tuple[LoopRun, Scenario]:
    """One policy on the marina with the sonar simulator's noise seed ``seed``: ``continuous``
    is the 360 deg scan, any other policy chooses the sector each step. ``logs`` / ``walls``:
    already loaded navigation logs and wall map (default: loaded from ``cfg.nav``)."""
    from linesam.datasets.marina.logs import load_logs
    from linesam.datasets.marina.scenario import MarinaConfig
    from linesam.datasets.marina.sector_sim import SectorScanSimulator
    from linesam.datasets.marina.sonar_sim import SonarSimConfig
    from linesam.datasets.marina.walls import load_walls

    logs = load_logs(Path(cfg.nav)) if logs is None else logs
    walls = load_walls() if walls is None else walls
    mc = MarinaConfig()
    R = np.diag([mc.extra_line_std[0] ** 2, np.deg2rad(mc.extra_line_std[1]) ** 2])
    sim = SectorScanSimulator(logs, walls, mc, SonarSimConfig(seed=seed), seed,
                              np.deg2rad(cfg.sector_deg), cfg.steps)
    ctx = Context(initial_pose=np.asarray(sim.initial_pose, float).copy())
    est = create(cfg.backend, {}, ctx)
    lim = SensorLimits(np.deg2rad(cfg.sector_deg), mc.beams.max_range,
                       np.deg2rad(mc.voting.max_incidence_deg), np.pi,
                       mc.step_beams * logs.setup.step)
    pol = create_policy("fixed" if policy == MARINA_BASELINE else policy, cfg.attention, lim,
                        R, ctx.initial_pose,
                        np.random.default_rng(np.random.SeedSequence([seed, 0xA77E])))
    run = run_closed_loop(_Continuous(sim) if policy == MARINA_BASELINE else sim, est, pol)
    return run, Scenario(f"marina/{policy}", run.steps, sim.truth, sim.metadata())


def marina_seed(cfg: MarinaAttention, policies: list[str], seed: int) -> dict[str, Any]:
    """Every policy on the marina with the sonar simulator's noise seed ``seed``
    (:func:`marina_closed_loop`), scored."""
    from linesam.datasets.marina.logs import load_logs
    from linesam.datasets.marina.scenario import MarinaConfig
    from linesam.datasets.marina.walls import load_walls
    from linesam.metrics.maps import EvaluationConfig

    logs = load_logs(Path(cfg.nav))
    walls = load_walls()
    mc = MarinaConfig()
    exp = ExperimentConfig(evaluation=EvaluationConfig(local_dh=True))
    out = {}
    for p in policies:
        run, scen = marina_closed_loop(cfg, p, seed, logs, walls)
        sc = score_run(exp, run, scen, cfg.backend, series_every=10)
        sc["beams_per_ping"] = mc.step_beams
        sc["beams"] = mc.step_beams * len(run.steps)
        out[p] = sc | {"modes": run.modes,
                       "pans_deg": [round(float(np.rad2deg(a)), 3) for a in run.pans]}
    return out


# ----------------------------------------------------------------------------- seeds


def _arena_seed(cfg: dict, policies: list[str], seed: int) -> dict[str, Any]:
    """One arena seed in a worker: every policy's closed loop, with the run's digest."""
    exp = AttentionExperiment.from_mapping(cfg)
    return {"seed": seed, "config_digest": exp.digest(policies),
            "policies": run_seed(exp, policies, seed)}


def _marina_seed(cfg: dict, policies: list[str], seed: int) -> dict[str, Any]:
    """One marina noise seed in a worker: every policy's re-simulated scan, with the digest."""
    m = MarinaAttention.from_dict(cfg)
    return {"seed": seed, "config_digest": m.digest(policies),
            "policies": marina_seed(m, policies, seed)}


def _run_all(fn, cfg: dict, digest: str, policies: list[str], seeds: list[int], folder: Path,
             jobs: int | None, quiet: bool, desc: str) -> list[dict[str, Any]]:
    """Every seed through the sweep executor (one atomic ``runs/seed-NNNN.json`` each, complete
    ones reused when intact and of this digest, Ctrl-C stops at once); the per-seed results in
    seed order."""
    ensure_writable_dir(folder)
    tasks = [RunTask(run_path(folder, s), digest, cfg, tuple(policies), s) for s in seeds]
    ex = make_executor(None, jobs)
    try:
        execute(tasks, ex, quiet, desc=desc, fn=fn)
    finally:
        ex.close()
    return read_results(tasks)


def run_seeds(exp: AttentionExperiment, policies: list[str], seeds: list[int], out: Path,
              jobs: int | None = None, quiet: bool = False) -> list[dict[str, Any]]:
    """Run (or reuse) every arena seed into ``out/runs/``; the per-seed results in seed
    order."""
    return _run_all(_arena_seed, exp.to_dict(), exp.digest(policies), policies, seeds,
                    out / "runs", jobs, quiet, "seeds")


def marina_seeds(cfg: MarinaAttention, policies: list[str], seeds: list[int], out: Path,
                 jobs: int | None = None, quiet: bool = False) -> list[dict[str, Any]]:
    """Run (or reuse) every marina noise seed into ``out/runs/``; the per-seed results in
    seed order."""
    return _run_all(_marina_seed, cfg.to_dict(), cfg.digest(policies), policies, seeds,
                    out / "runs", jobs, quiet, "marina seeds")


def salience_runs(exp: AttentionExperiment, policies: list[str], seed: int
                  ) -> dict[str, tuple[LoopRun, Scenario]]:
    """The attentive policies among ``policies`` re-run on ``seed`` with every decision kept
    (for the salience-map figures): ``{policy: (run, scenario)}``, empty if none."""
    shown = [p for p in ("salience", "information") if p in policies]
    if not shown:
        return {}
    return run_seed(exp, shown, seed, keep_decisions=tuple(range(exp.arena.path.steps)))["_runs"]


__all__ = [
    "DEFAULT_BACKEND",
    "MARINA_BASELINE",
    "MARINA_METRICS",
    "METRICS",
    "MISSION_GOAL",
    "AttentionExperiment",
    "LoopRun",
    "MarinaAttention",
    "closed_loop",
    "comparisons",
    "goal_check",
    "marina_closed_loop",
    "marina_seed",
    "marina_seeds",
    "mission_goal_check",
    "paired",
    "policy_names",
    "rank_biserial",
    "run_closed_loop",
    "run_seed",
    "run_seeds",
    "salience_runs",
    "score_run",
]
