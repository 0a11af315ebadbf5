"""Experiments: one measurement stream per condition, every named back-end run on it, scored.

An :class:`ExperimentConfig` comes from a TOML file (all keys optional, unknown keys rejected):

.. code-block:: toml

    seed = 0
    [arena]                 # include_arc = true, layout = "five_walls" | "piers"
    [arena.path]            # linesam.datasets.arena.PathConfig
    [arena.sonar]           # linesam.datasets.arena.SonarConfig
    [evaluation]            # linesam.metrics.maps.EvaluationConfig
    [backends.kf]           # the Config of each back-end, by name
    [conditions.low_noise]  # sonar overrides per condition (run in the order given)
    noise_std = [0.15, 2.0]
    clutter_rate = 0.0
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from linesam.backends import (
    Context,
    Estimate,
    Result,
    available,
    config_class,
    create,
    mapping_backends,
)
from linesam.config import load_toml
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.errors import ConfigError
from linesam.evaluation.runner import BackendTrace, progress_observer, run_backend
from linesam.metrics import trajectory as T
from linesam.metrics.maps import EvaluationConfig, score_map
from linesam.steps import Scenario, Step

#: The thesis's two conditions (Sec. 4.5): low noise, then heavy noise with clutter lines.
DEFAULT_CONDITIONS: dict[str, dict[str, Any]] = {
    "low_noise": {"noise_std": [0.15, 2.0], "clutter_rate": 0.0},
    "heavy_noise": {"noise_std": [0.5, 5.0], "clutter_rate": 5.0},
}
#: SLAM conditions: vehicle-frame measurement noise and odometry that drifts visibly; the
#: non-linear variant has large heading noise and turn rates; ``slam_clutter`` and
#: ``slam_heavy`` add clutter lines (2 and 5 per step) to the ``slam`` odometry.
SLAM_CONDITIONS: dict[str, dict[str, Any]] = {
    "slam": {"noise_frame": "vehicle", "noise_std": [0.15, 2.0], "clutter_rate": 0.0,
             "path": {"odometry_std": [0.05, 0.05, 2.0]}},
    "slam_no_arc": {"noise_frame": "vehicle", "noise_std": [0.15, 2.0], "clutter_rate": 0.0,
                    "include_arc": False, "path": {"odometry_std": [0.05, 0.05, 2.0]}},
    "nonlinear": {"noise_frame": "vehicle", "noise_std": [0.15, 2.0], "clutter_rate": 0.0,
                  "path": {"steering_std_deg": 60.0, "odometry_std": [0.1, 0.1, 10.0]}},
    # clutter (issue 25): uniform clutter lines in the vehicle frame's (rho, theta) space
    # (datasets/arena.py), with the ``slam`` odometry
    "slam_clutter": {"noise_frame": "vehicle", "noise_std": [0.15, 2.0], "clutter_rate": 2.0,
                     "path": {"odometry_std": [0.05, 0.05, 2.0]}},
    "slam_heavy": {"noise_frame": "vehicle", "noise_std": [0.5, 5.0], "clutter_rate": 5.0,
                   "path": {"odometry_std": [0.05, 0.05, 2.0]}},
}


def preset_backends(preset: str) -> list[str]:
    """A preset's default back-ends, from the registry: "mapping" runs every mapping-only
    back-end (the thesis's KF vs GM-PHD), "slam" every registered back-end."""
    return mapping_backends() if preset == "mapping" else list(available())


#: name -> default conditions
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "mapping": DEFAULT_CONDITIONS,
    "slam": SLAM_CONDITIONS,
}


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``over``, tables merged recursively (``over``'s new keys last)."""
    out = copy.deepcopy(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) \
            else copy.deepcopy(v)
    return out


@dataclass(frozen=True)
class ExperimentConfig:
    seed: int = 0
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    backends: dict[str, dict[str, Any]] = field(default_factory=dict)
    conditions: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {k: dict(v) for k, v in DEFAULT_CONDITIONS.items()}
    )
    preset: str = "mapping"

    @property
    def default_backends(self) -> list[str]:
        return preset_backends(self.preset)

    @staticmethod
    def from_mapping(data: dict[str, Any] | None, preset: str | None = None,
                     merge_preset: bool = True) -> ExperimentConfig:
        """Build from a TOML mapping; ``preset`` (or the mapping's ``preset`` key) chooses the
        default conditions and back-ends: "mapping" (the thesis's KF vs GM-PHD) or "slam". The
        mapping's ``conditions`` add to or override the preset's (tables merged key by key per
        condition name); ``merge_preset=False`` takes them as the whole set (``to_dict()``)."""
        data = dict(data or {})
        preset = preset or data.get("preset", "mapping")
        if not isinstance(preset, str) or preset not in PRESETS:
            raise ConfigError(f"unknown preset {preset!r} (available: {', '.join(PRESETS)})")
        data.pop("preset", None)
        known = {f.name for f in dataclasses.fields(ExperimentConfig)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"unknown key {unknown[0]} (known: {', '.join(sorted(known))})")
        seed = data.get("seed", 0)
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")
        arena = ArenaConfig.from_mapping(data.get("arena", {}), "arena")
        evaluation = EvaluationConfig.from_mapping(data.get("evaluation", {}), "evaluation")
        backends = data.get("backends", {})
        if not isinstance(backends, dict):
            raise ConfigError("backends must be a table of back-end tables")
        for name, section in backends.items():
            config_class(name).from_mapping(section, f"backends.{name}")
        conditions = data.get("conditions", {})
        if isinstance(conditions, dict) and merge_preset:
            conditions = _merge(PRESETS[preset], conditions)
        if not isinstance(conditions, dict) or not conditions:
            raise ConfigError("conditions must be a non-empty table of tables")
        cfg = ExperimentConfig(seed, arena, evaluation, dict(backends),
                               {k: copy.deepcopy(v) for k, v in conditions.items()}, preset)
        for name in cfg.conditions:
            cfg.arena_for(name)
        return cfg

    @staticmethod
    def load(path: str | None, preset: str | None = None) -> ExperimentConfig:
        return ExperimentConfig.from_mapping(load_toml(path) if path else {}, preset)

    def arena_for(self, condition: str) -> ArenaConfig:
        """The arena configuration of a condition: its sonar keys, its ``path`` table and its
        ``include_arc`` / ``layout`` override the ``[arena]`` sections."""
        over = self.conditions[condition]
        where = f"conditions.{condition}"
        if not isinstance(over, dict):
            raise ConfigError(f"{where} must be a table")
        sonar_over = {k: v for k, v in over.items()
                      if k not in ("path", "include_arc", "layout")}
        path_over = over.get("path", {})
        if not isinstance(path_over, dict):
            raise ConfigError(f"{where}.path must be a table")
        sonar = SonarConfig.from_mapping({**self.arena.sonar.to_dict(), **sonar_over}, where)
        path = PathConfig.from_mapping({**self.arena.path.to_dict(), **path_over},
                                       f"{where}.path")
        include_arc = over.get("include_arc", self.arena.include_arc)
        if not isinstance(include_arc, bool):
            raise ConfigError(f"{where}.include_arc must be true or false")
        top = ArenaConfig.from_mapping({"layout": over.get("layout", self.arena.layout)}, where)
        return ArenaConfig(path=path, sonar=sonar, include_arc=include_arc, layout=top.layout)

    def to_dict(self) -> dict[str, Any]:
        return {
            "preset": self.preset,
            "seed": self.seed,
            "arena": self.arena.to_dict(),
            "evaluation": self.evaluation.to_dict(),
            "backends": self.backends,
            "conditions": self.conditions,
        }

    def digest(self, backends: list[str]) -> str:
        """Hash of everything that determines a run's numbers (seed excluded): the config, the
        back-ends run, the linesam version and a digest of its sources (results of other code
        are never reused)."""
        from linesam import __version__, source_digest

        d = self.to_dict()
        d.pop("seed")
        d["run_backends"] = backends
        d["linesam_version"] = __version__
        d["linesam_sources"] = source_digest()
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class BackendRun:
    """One back-end on one condition: per-step scores and estimates."""

    name: str
    steps: list[dict[str, Any]]
    estimates: list[Estimate]
    summary: dict[str, Any]
    result: Result | None = None
    #: per line of the final map: landmark, duplicate or ghost (:func:`metrics.maps.line_status`)
    final_status: tuple[str, ...] = ()


@dataclass
class ConditionRun:
    name: str
    scenario: Scenario
    backends: dict[str, BackendRun]


def _lifecycle(represented: list[tuple[int, ...]], n_landmarks: int) -> tuple[int, int]:
    """(deaths, rebirths): landmark represented at step k-1 but not at k; represented again
    after a death."""
    deaths = rebirths = 0
    alive = np.zeros(n_landmarks + 1, bool)
    died = np.zeros(n_landmarks + 1, bool)
    for rep in represented:
        now = np.zeros(n_landmarks + 1, bool)
        now[list(rep)] = True
        deaths += int((alive & ~now).sum())
        died |= alive & ~now
        rebirths += int((~alive & now & died).sum())
        alive = now
    return deaths, rebirths


def summarise(steps: list[dict[str, Any]], n_landmarks: int) -> dict[str, Any]:
    rmse = np.array([np.nan if s["rmse_dh"] is None else s["rmse_dh"] for s in steps])
    last = steps[-1]
    deaths, rebirths = _lifecycle([tuple(s["represented"]) for s in steps], n_landmarks)
    seen_total = sum(s["found"] + s["missed_seen"] for s in steps)
    by_lm = {}
    for num in range(1, n_landmarks + 1):
        vals = [s["rmse_by_landmark"][str(num)] for s in steps
                if str(num) in s["rmse_by_landmark"]]
        by_lm[str(num)] = float(np.mean(vals)) if vals else None
    return {
        "n_landmarks": n_landmarks,
        "final_rmse_dh": None if np.isnan(rmse[-1]) else float(rmse[-1]),
        "mean_rmse_dh": float(np.nanmean(rmse)) if np.any(np.isfinite(rmse)) else None,
        "max_rmse_dh": float(np.nanmax(rmse)) if np.any(np.isfinite(rmse)) else None,
        "final_found": last["found"],
        "final_spurious": last["spurious"],
        "mean_spurious": float(np.mean([s["spurious"] for s in steps])),
        "final_duplicates": last["duplicates"],
        "final_lines": last["n_lines"],
        "final_ospa": last["ospa"],
        "mean_ospa": float(np.mean([s["ospa"] for s in steps])) if last["ospa"] is not None
        else None,
        "alive_fraction": float(sum(s["found"] for s in steps) / seen_total) if seen_total
        else None,
        "deaths": deaths,
        "rebirths": rebirths,
        "mean_rmse_by_landmark": by_lm,
        "mean_time_per_step_ms": 1e3 * float(np.mean([s["time_s"] for s in steps])),
        "max_time_per_step_ms": 1e3 * float(np.max([s["time_s"] for s in steps])),
    }


def summarise_trajectory(
    steps: list[dict[str, Any]], est: np.ndarray, true: np.ndarray, final: np.ndarray | None,
    final_covs: np.ndarray | None = None,
) -> dict[str, Any]:
    """Trajectory scores of a pose-estimating back-end (see linesam.metrics.trajectory)."""
    pos, head = T.ate(est, true)
    rpe_t, rpe_r = T.rpe(est, true, 1)
    mean_nees, nees_in_bounds = T.nees_consistency([r["nees"] for r in steps])
    nis = [(r["nis"], r["nis_dof"]) for r in steps if r.get("nis") is not None]
    nis_sum, dof_sum = sum(n for n, _ in nis), sum(d for _, d in nis)
    out = {
        "ate_pos_m": pos,
        "ate_heading_deg": float(np.rad2deg(head)),
        "final_pos_err_m": float(steps[-1]["pos_err"]),
        "rpe_trans_m": rpe_t,
        "rpe_rot_deg": float(np.rad2deg(rpe_r)),
        "mean_nees": mean_nees,
        "nees_in_bounds": nees_in_bounds,
        "mean_nis_per_dof": float(nis_sum / dof_sum) if dof_sum else None,
    }
    if final is not None:
        fpos, fhead = T.ate(final, true)
        out["ate_final_trajectory_m"] = fpos
        out["ate_final_trajectory_heading_deg"] = float(np.rad2deg(fhead))
        if final_covs is not None:  # NEES of each smoothed pose from its own marginal
            out["mean_nees_final_trajectory"] = T.nees_consistency(
                [T.nees(p, c, t) for p, c, t in zip(final, final_covs, true, strict=True)])[0]
    return out


def seen_landmarks(scenario: Scenario | list[Step]) -> list[set[int]]:
    """Per step (of a scenario, or a list of steps), the 1-based landmark numbers measured at
    least once so far."""
    out: list[set[int]] = []
    seen: set[int] = set()
    for st in scenario.steps if isinstance(scenario, Scenario) else scenario:
        ids = st.measurements.truth_id
        seen |= {int(i) for i in ids if i > 0} if ids is not None else set()
        out.append(set(seen))
    return out


def context_of(scenario: Scenario) -> Context:
    """What a back-end may know before the first step: clutter density, initial pose."""
    first = scenario.steps[0].true_pose
    return Context(
        clutter_density=float(scenario.metadata.get("clutter_density", 0.0)),
        initial_pose=np.zeros(3) if first is None else np.asarray(first, float).copy(),
    )


def score_backend(name: str, scenario: Scenario, trace: BackendTrace, cfg: ExperimentConfig,
                  seen_per_step: list[set[int]] | None = None) -> BackendRun:
    """Score one back-end's per-step estimates (and step times) on a scenario."""
    truth = scenario.truth
    estimates, result = trace.estimates, trace.result
    seen_per_step = seen_per_step or seen_landmarks(trace.steps)
    rows = []
    status: tuple[str, ...] = ()
    for st, e, dt, seen_k in zip(trace.steps, estimates, trace.times, seen_per_step,
                                 strict=True):
        score = score_map(e.map.lines, truth, seen_k, cfg.evaluation, e.map.extents)
        status = score.status
        row = {"step": st.index, "time_s": dt, **score.to_dict()}
        if e.pose is not None and st.true_pose is not None:
            err = T.pose_error(e.pose, st.true_pose)
            row.update(pos_err=float(np.hypot(err[0], err[1])),
                       heading_err_deg=float(np.rad2deg(err[2])),
                       nees=T.nees(e.pose, e.pose_cov, st.true_pose),
                       nis=e.nis, nis_dof=e.nis_dof)
        rows.append(row)
    summary = summarise(rows, len(truth.landmarks))
    if estimates[-1].pose is not None and trace.steps[0].true_pose is not None:
        online = np.array([e.pose for e in estimates])
        true_poses = np.array([st.true_pose for st in trace.steps])
        summary.update(summarise_trajectory(rows, online, true_poses,
                                            result.smoothed_trajectory,
                                            result.smoothed_covariances))
        summary.update({f"diag_{k}": v for k, v in result.diagnostics.items()})
    if "result_time_s" in result.diagnostics:  # every back-end's, mapping ones too
        summary["diag_result_time_s"] = result.diagnostics["result_time_s"]
    return BackendRun(name, rows, estimates, summary, result, status)


def run_condition(
    scenario: Scenario, backends: list[str], cfg: ExperimentConfig, progress=None
) -> ConditionRun:
    """Run each back-end on the same scenario (:func:`~linesam.evaluation.runner.run_backend`)
    and score every step."""
    scenario.validate()
    context = context_of(scenario)
    seen_per_step = None  # from the first back-end's steps: a lazy stream is read once more
    runs: dict[str, BackendRun] = {}
    for name in backends:
        est = create(name, cfg.backends.get(name, {}), context)
        trace = run_backend(est, scenario.steps, progress_observer(progress))
        seen_per_step = seen_per_step or seen_landmarks(trace.steps)
        runs[name] = score_backend(name, scenario, trace, cfg, seen_per_step)
    return ConditionRun(scenario.name, scenario, runs)


def run_experiment(
    cfg: ExperimentConfig, backends: list[str], seed: int, progress=None
) -> dict[str, ConditionRun]:
    """All conditions for one seed. Every condition uses ``SeedSequence(seed)``: the same path,
    fresh noise."""
    out = {}
    for cond in cfg.conditions:
        scen = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
        scen.name = cond
        out[cond] = run_condition(scen, backends, cfg, progress)
    return out


def _final_diffs(run: ConditionRun) -> dict[str, float]:
    """Largest position difference between every two back-ends' final (smoothed) trajectories,
    e.g. ``"batch-isam2"``: how closely incremental smoothing matches the batch optimum."""
    finals = {b: br.result.smoothed_trajectory for b, br in run.backends.items()
              if br.result is not None and br.result.smoothed_trajectory is not None}
    names = sorted(finals)
    return {f"{a}-{b}": float(np.max(np.hypot(*(finals[a][:, :2] - finals[b][:, :2]).T)))
            for i, a in enumerate(names) for b in names[i + 1:]}


#: Summary keys that hold wall-clock time (besides every key ending in ``time_s``).
TIMING_KEYS = ("mean_time_per_step_ms", "max_time_per_step_ms")


def is_timing_key(key: str) -> bool:
    """True for a summary or step-row key holding wall-clock time (it varies between runs)."""
    return key in TIMING_KEYS or key.endswith("time_s")


def _split_timing(runs: dict[str, ConditionRun]) -> tuple[dict[str, Any], dict[str, Any]]:
    """Per condition and back-end: the deterministic ``{"summary", "steps"}`` and, apart, the
    wall-clock ``{"summary": {...}, "step_time_s": [...]}``."""
    data: dict[str, Any] = {}
    timing: dict[str, Any] = {}
    for c, r in runs.items():
        data[c], timing[c] = {}, {}
        for b, br in r.backends.items():
            data[c][b] = {
                "summary": {k: v for k, v in br.summary.items() if not is_timing_key(k)},
                "steps": [{k: v for k, v in row.items() if not is_timing_key(k)}
                          for row in br.steps],
            }
            timing[c][b] = {
                "summary": {k: v for k, v in br.summary.items() if is_timing_key(k)},
                "step_time_s": [row["time_s"] for row in br.steps],
            }
    return data, timing


def with_timing(res: dict[str, Any]) -> dict[str, Any]:
    """A copy of a ``results.json`` dict with its ``timing`` block merged back into each
    back-end's summary and step rows (the shape the report and tables read)."""
    out = copy.deepcopy(res)
    for c, per_backend in out.pop("timing", {}).items():
        for b, t in per_backend.items():
            d = out["conditions"][c]["backends"][b]
            d["summary"].update(t["summary"])
            for row, dt in zip(d["steps"], t["step_time_s"], strict=True):
                row["time_s"] = dt
    return out


def results_dict(
    runs: dict[str, ConditionRun], cfg: ExperimentConfig, backends: list[str], seed: int
) -> dict[str, Any]:
    """The machine-readable result of one seed (``results.json``).

    Everything is a function of the seed, the config and the code version except the
    top-level ``timing`` block (wall-clock step times per condition and back-end), which is
    kept apart, last: two runs of one seed and config agree byte for byte without it.
    :func:`with_timing` merges it back for readers that want times beside the scores."""
    from linesam import __version__

    data, timing = _split_timing(runs)
    return {
        "linesam_version": __version__,
        "dataset": "arena",
        "seed": seed,
        "config_digest": cfg.digest(backends),
        "config": {**cfg.to_dict(), "seed": seed},
        "d_h": "sqrt(drho^2 + (1 m * wrap(dtheta) / h)^2), minimised over the (-rho, theta+pi) "
               f"twin, h = {cfg.evaluation.h_deg} deg",
        "conditions": {
            c: {
                "measurements_per_step": [len(s.measurements) for s in r.scenario.steps],
                "final_trajectory_max_diff_m": _final_diffs(r),
                "backends": data[c],
            }
            for c, r in runs.items()
        },
        "timing": timing,
    }
