"""Experiments: one measurement stream per condition, every named back-end run on it, scored.

An :class:`ExperimentConfig` comes from a TOML file (all keys optional, unknown keys rejected):

.. code-block:: toml

    seed = 0
    [arena.path]            # linesam.datasets.arena.PathConfig
    [arena.sonar]           # linesam.datasets.arena.SonarConfig
    [evaluation]            # linesam.evaluation.metrics.EvaluationConfig
    [backends.kf]           # the Config of each back-end, by name
    [conditions.low_noise]  # sonar overrides per condition (run in the order given)
    noise_std = [0.15, 2.0]
    clutter_rate = 0.0
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from linesam.backends import Context, Estimate, backend_class, create
from linesam.config import load_toml
from linesam.datasets.arena import ArenaConfig, SonarConfig, make_arena
from linesam.datasets.scenario import Scenario
from linesam.errors import ConfigError
from linesam.evaluation.metrics import EvaluationConfig, score_map

#: The thesis's two conditions (Sec. 4.5): low noise, then heavy noise with clutter lines.
DEFAULT_CONDITIONS: dict[str, dict[str, Any]] = {
    "low_noise": {"noise_std": [0.15, 2.0], "clutter_rate": 0.0},
    "heavy_noise": {"noise_std": [0.5, 5.0], "clutter_rate": 5.0},
}
DEFAULT_BACKENDS = ("kf", "phd")


@dataclass(frozen=True)
class ExperimentConfig:
    seed: int = 0
    arena: ArenaConfig = field(default_factory=ArenaConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    backends: dict[str, dict[str, Any]] = field(default_factory=dict)
    conditions: dict[str, dict[str, Any]] = field(
        default_factory=lambda: {k: dict(v) for k, v in DEFAULT_CONDITIONS.items()}
    )

    @staticmethod
    def from_mapping(data: dict[str, Any] | None) -> ExperimentConfig:
        data = dict(data or {})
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
            backend_class(name).Config.from_mapping(section, f"backends.{name}")
        conditions = data.get("conditions", DEFAULT_CONDITIONS)
        if not isinstance(conditions, dict) or not conditions:
            raise ConfigError("conditions must be a non-empty table of tables")
        cfg = ExperimentConfig(seed, arena, evaluation, dict(backends),
                               {k: dict(v) for k, v in conditions.items()})
        for name in cfg.conditions:
            cfg.sonar_for(name)
        return cfg

    @staticmethod
    def load(path: str | None) -> ExperimentConfig:
        return ExperimentConfig.from_mapping(load_toml(path) if path else {})

    def sonar_for(self, condition: str) -> SonarConfig:
        over = self.conditions[condition]
        if not isinstance(over, dict):
            raise ConfigError(f"conditions.{condition} must be a table")
        merged = {**self.arena.sonar.to_dict(), **over}
        return SonarConfig.from_mapping(merged, f"conditions.{condition}")

    def arena_for(self, condition: str) -> ArenaConfig:
        return dataclasses.replace(self.arena, sonar=self.sonar_for(condition))

    def to_dict(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "arena": self.arena.to_dict(),
            "evaluation": self.evaluation.to_dict(),
            "backends": self.backends,
            "conditions": self.conditions,
        }

    def digest(self, backends: list[str]) -> str:
        """Hash of everything that determines a run's numbers (seed excluded)."""
        d = self.to_dict()
        d.pop("seed")
        d["run_backends"] = backends
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class BackendRun:
    """One back-end on one condition: per-step scores and estimates."""

    name: str
    steps: list[dict[str, Any]]
    estimates: list[Estimate]
    summary: dict[str, Any]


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
        "final_rmse_dh": None if np.isnan(rmse[-1]) else float(rmse[-1]),
        "mean_rmse_dh": float(np.nanmean(rmse)) if np.any(np.isfinite(rmse)) else None,
        "max_rmse_dh": float(np.nanmax(rmse)) if np.any(np.isfinite(rmse)) else None,
        "final_found": last["found"],
        "final_spurious": last["spurious"],
        "mean_spurious": float(np.mean([s["spurious"] for s in steps])),
        "final_lines": last["n_lines"],
        "final_ospa": last["ospa"],
        "mean_ospa": float(np.mean([s["ospa"] for s in steps])),
        "alive_fraction": float(sum(s["found"] for s in steps) / seen_total) if seen_total
        else None,
        "deaths": deaths,
        "rebirths": rebirths,
        "mean_rmse_by_landmark": by_lm,
        "mean_time_per_step_ms": 1e3 * float(np.mean([s["time_s"] for s in steps])),
        "max_time_per_step_ms": 1e3 * float(np.max([s["time_s"] for s in steps])),
    }


def run_condition(
    scenario: Scenario, backends: list[str], cfg: ExperimentConfig, progress=None
) -> ConditionRun:
    """Run each back-end on the same scenario and score every step."""
    scenario.validate()
    truth = scenario.truth
    context = Context(clutter_density=float(scenario.metadata.get("clutter_density", 0.0)))
    seen_per_step: list[set[int]] = []
    seen: set[int] = set()
    for st in scenario.steps:
        ids = st.measurements.truth_id
        seen |= {int(i) for i in ids if i > 0} if ids is not None else set()
        seen_per_step.append(set(seen))
    runs: dict[str, BackendRun] = {}
    for name in backends:
        est = create(name, cfg.backends.get(name, {}), context)
        rows, snaps = [], []
        for st, seen_k in zip(scenario.steps, seen_per_step, strict=True):
            t0 = time.perf_counter()
            est.step(st)
            dt = time.perf_counter() - t0
            e = est.estimate()
            rows.append({"step": st.index, "time_s": dt,
                         **score_map(e.map.lines, truth, seen_k, cfg.evaluation).to_dict()})
            snaps.append(e)
            if progress is not None:
                progress.update(1)
        runs[name] = BackendRun(name, rows, snaps, summarise(rows, len(truth.landmarks)))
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


def results_dict(
    runs: dict[str, ConditionRun], cfg: ExperimentConfig, backends: list[str], seed: int
) -> dict[str, Any]:
    """The machine-readable result of one seed (``results.json``)."""
    from linesam import __version__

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
                "backends": {b: {"summary": br.summary, "steps": br.steps}
                             for b, br in r.backends.items()},
            }
            for c, r in runs.items()
        },
    }
