"""The marina out of sample: settings fitted on one half of the mission, scored on the other.

The whole-mission defaults of the marina were chosen by looking at results on the one mission
(linesam.evaluation.seed_roles): the mounting (compass offset, DVL yaw and flip) and the
odometry walk against the DGPS that scores the trajectories, the PHD's ``p_detect`` by walls
found on sonar seed 0, the sub-map filter's ``join_method`` and ``curvature_inflation`` by
aligned ATE on sonar seeds 0-3. Here each is fitted again on one half of the mission only (two
folds by time, :func:`~linesam.datasets.marina.scenario.mission_window`, split at the midpoint
of the navigation logs' common span) and scored on the other half:

* mounting and ``position_walk_std``: :func:`~linesam.datasets.marina.navigation.
  estimate_mounting` on the fitting half's rows (DVL, MTi, DGPS);
* ``p_detect`` of phd and rbphd (``p_survival`` stays 1): the value of
  :data:`P_DETECT_GRID` with the most walls found on the fitting half (ties: fewer ghosts,
  then the grid order), phd with DGPS poses;
* sub-map ``join_method`` (every association method) and ``association.curvature_inflation``
  (:data:`CURVATURE_GRID`): the least online SE(2)-aligned ATE [m] on the fitting half (ties:
  the grid order, the sub-map filter's own default join method first).

The fitting runs simulate the sonar on **tuning** seeds only (100000 and up, refused
otherwise); the scoring runs use the run configuration's ``[sonar_sim] seed`` (an evaluation
seed; ``docs/marina-evaluation.toml``: 1000). Every fitting run and every scoring run of a half
shares one world: the simulated sonar and the reference heading use the whole-mission compass
offset (``[marina] reference_compass_offset_deg``), so a fitted offset changes only what the
estimator believes. A fold's settings are written as a TOML that ``linesam marina --config``
takes (:func:`fold_toml`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from linesam import source_digest
from linesam.association.base import available as association_methods
from linesam.backends import create
from linesam.datasets.marina.logs import PREFIX, load_logs, window_logs
from linesam.datasets.marina.navigation import estimate_mounting
from linesam.datasets.marina.scenario import WINDOWS, build_scenario, mission_window
from linesam.datasets.marina.sonar_sim import write_is_log
from linesam.datasets.marina.walls import load_walls
from linesam.errors import ConfigError, InputError
from linesam.evaluation.experiment import ExperimentConfig, context_of, score_backend
from linesam.evaluation.marina import (
    MarinaEvaluation,
    MarinaRunConfig,
    evaluate_marina,
    trajectory_scores,
)
from linesam.evaluation.runner import run_backend
from linesam.evaluation.seed_roles import TUNING, in_spans, spans_text
from linesam.io import atomic_path, make_dirs

#: PHD detection probabilities tried on the fitting half (by walls found)
P_DETECT_GRID: tuple[float, ...] = (0.2, 0.3, 0.4, 0.6)
#: sub-map curvature model errors tried [standard errors of the slope; -1: off]
CURVATURE_GRID: tuple[float, ...] = (-1.0, 0.0, 1.0)
#: the mounting keys the fit sets (``[marina.mounting]``)
MOUNTING_KEYS = ("compass_offset_deg", "dvl_yaw_deg", "dvl_flip_y", "position_walk_std")
#: the two folds: (fitting half, scoring half)
FOLDS: tuple[tuple[str, str], ...] = ((WINDOWS[0], WINDOWS[1]), (WINDOWS[1], WINDOWS[0]))
#: sonar seed of the fitting runs (a tuning seed)
DEFAULT_FIT_SEEDS: tuple[int, ...] = (100_000,)


def check_fit_seeds(seeds: list[int] | tuple[int, ...], label: str = "--fit-seeds") -> None:
    """A one-line :class:`ConfigError` naming ``label`` unless every seed is a tuning seed
    (the fitting runs choose settings: linesam.evaluation.seed_roles)."""
    if not seeds:
        raise ConfigError(f"{label}: no seeds")
    bad = [s for s in seeds if not in_spans(s, TUNING)]
    if bad:
        raise ConfigError(f"{label}: seed {bad[0]} is not a tuning seed (the fold fits choose "
                          f"settings, so they run on tuning seeds only: {spans_text(TUNING)})")


def _submap_section(base: dict[str, Any], join: str, curvature: float) -> dict[str, Any]:
    return {**base, "join_method": join,
            "association": {**base.get("association", {}), "curvature_inflation": curvature}}


def _choose_p_detect(rows: list[dict[str, Any]]) -> float:
    """Most walls found (mean over seeds), then fewest ghosts, then the grid order."""
    best = min(range(len(rows)), key=lambda i: (-rows[i]["walls_found"], rows[i]["ghosts"], i))
    return float(rows[best]["p_detect"])


def _choose_submap(rows: list[dict[str, Any]]) -> tuple[str, float]:
    """Least mean aligned ATE (rounded to 1 um: closer is numerical noise; NaN last), then the
    grid order (:func:`join_methods`, then :data:`CURVATURE_GRID`)."""
    best = min(range(len(rows)), key=lambda i: (
        np.inf if not np.isfinite(rows[i]["ate_aligned_m"])
        else round(rows[i]["ate_aligned_m"], 6), i))
    return str(rows[best]["join_method"]), float(rows[best]["curvature_inflation"])


def join_methods() -> list[str]:
    """Every association method, the sub-map filter's own default (chosen before any marina
    result) first: the order that breaks ties."""
    from linesam.backends.submap_slam import SubmapConfig

    first = SubmapConfig().join_method
    return [first, *(m for m in association_methods() if m != first)]


def fit_fold(nav: Path, window: str, base: MarinaRunConfig, seeds: list[int], work: Path,
             quiet: bool = True) -> dict[str, Any]:
    """Fit the marina settings on the half ``window`` of the navigation logs in ``nav``
    (module docstring): the mounting fit, then per tuning sonar seed one simulated sonar log
    (in ``work``) and one front-end pass with the fitted mounting, on which every grid point of
    phd and submap runs. Returns the fitted values (``mounting``, ``p_detect``,
    ``join_method``, ``curvature_inflation``) with the grids' scores (means over ``seeds``)."""
    check_fit_seeds(seeds)
    logs = load_logs(nav)
    t0, t1 = mission_window(logs, window)
    half = window_logs(logs, t0, t1)
    fit = estimate_mounting(half)
    mounting = dataclasses.replace(base.marina.mounting,
                                   **{k: fit[k] for k in MOUNTING_KEYS})
    mcfg = dataclasses.replace(
        base.marina, mounting=mounting,
        reference_compass_offset_deg=base.marina.reference_mounting().compass_offset_deg)
    exp = ExperimentConfig(evaluation=base.evaluation, backends=base.backends)
    walls = load_walls()
    grid_phd = {p: [] for p in P_DETECT_GRID}
    joins = join_methods()
    grid_sub: dict[tuple[str, float], list[float]] = {(j, c): [] for j in joins
                                                      for c in CURVATURE_GRID}
    make_dirs(work)
    runs = len(P_DETECT_GRID) + len(grid_sub)
    for seed in seeds:
        is_path = work / f"{PREFIX}IS.log"
        write_is_log(half, walls, is_path, mcfg.reference_mounting(),
                     dataclasses.replace(base.sonar_sim, seed=seed))
        scen, _ = build_scenario(half, is_path, mcfg, walls)
        if len(scen.steps) < 2:
            raise InputError(f"{nav}: fewer than two steps in the {window} of the mission")
        ref = np.array([s.true_pose[:2] for s in scen.steps])
        with tqdm(total=runs, desc=f"fit {window} seed {seed}", unit="run",
                  disable=quiet) as bar:
            for p in P_DETECT_GRID:
                sec = {**base.backends.get("phd", {}), "p_detect": p, "p_survival": 1.0}
                trace = run_backend(create("phd", sec, context_of(scen)), scen.steps)
                s = score_backend("phd", scen, trace, exp).summary
                grid_phd[p].append((s["final_found"], s["final_spurious"]))
                bar.update()
            for (j, c), scores in grid_sub.items():
                sec = _submap_section(base.backends.get("submap", {}), j, c)
                trace = run_backend(create("submap", sec, context_of(scen)), scen.steps)
                est = np.array([e.pose[:2] for e in trace.estimates])
                ok = np.all(np.isfinite(est))
                scores.append(trajectory_scores(est, ref)["ate_aligned_m"] if ok else np.nan)
                bar.update()
        is_path.unlink(missing_ok=True)  # ~100 MB per half; the fit's numbers are kept
    phd_rows = [{"p_detect": p, "walls_found": float(np.mean([f for f, _ in v])),
                 "ghosts": float(np.mean([g for _, g in v]))} for p, v in grid_phd.items()]
    sub_rows = [{"join_method": j, "curvature_inflation": c,
                 "ate_aligned_m": float(np.mean(v))} for (j, c), v in grid_sub.items()]
    join, curv = _choose_submap(sub_rows)
    return {"window": window, "window_unix_s": [t0, t1], "fit_seeds": list(seeds),
            "mounting": {k: fit[k] for k in MOUNTING_KEYS}, "mounting_fit": fit,
            "p_detect": _choose_p_detect(phd_rows), "join_method": join,
            "curvature_inflation": curv, "phd_grid": phd_rows, "submap_grid": sub_rows}


def fold_settings(fit: dict[str, Any], base: MarinaRunConfig) -> dict[str, Any]:
    """The run configuration (TOML tables) of a fold: ``base``'s sonar simulation (its
    scoring seed) with the fitted mounting, PHD and sub-map settings; the reference heading
    stays the whole-mission one. No window: the command line picks the half it scores."""
    sub = _submap_section(base.backends.get("submap", {}), fit["join_method"],
                          fit["curvature_inflation"])
    return {
        "marina": {"reference_compass_offset_deg":
                   base.marina.reference_mounting().compass_offset_deg,
                   "mounting": dict(fit["mounting"])},
        "sonar_sim": base.sonar_sim.to_dict(),
        "backends": {"phd": {"p_detect": fit["p_detect"], "p_survival": 1.0},
                     "rbphd": {"p_detect": fit["p_detect"], "p_survival": 1.0},
                     "submap": sub},
    }


def fold_toml(path: Path, fit: dict[str, Any], base: MarinaRunConfig) -> None:
    """Write the fold's settings (:func:`fold_settings`) as a TOML for
    ``linesam marina --config`` (atomically), headed by what fitted them."""
    import tomli_w

    head = (f"# linesam marina-folds: settings fitted on the {fit['window']} of the mission "
            f"only (tuning sonar seeds {', '.join(map(str, fit['fit_seeds']))}); score on the "
            f"other half with `linesam marina --simulate-sonar --config THIS --window "
            f"{'second-half' if fit['window'] == 'first-half' else 'first-half'}`\n")
    with atomic_path(path) as tmp:
        tmp.write_text(head + tomli_w.dumps(fold_settings(fit, base)), encoding="utf-8")


@dataclass
class FoldsResult:
    """Everything the folds produced: the results document and each scoring run by
    ``(scored half, "fold" | "in-sample")``."""

    result: dict[str, Any]
    runs: dict[tuple[str, str], MarinaEvaluation]


#: the summary numbers the folds table reports, per back-end
SCORES = {"ate_aligned_m": "online_ate_aligned_m", "mean_nees": "mean_nees",
          "walls_found": "final_found", "ghosts": "final_spurious"}


def _scores(ev: MarinaEvaluation) -> dict[str, dict[str, Any]]:
    out = {}
    for name, d in ev.result["backends"].items():
        s = d["summary"]
        out[name] = {k: s.get(v) for k, v in SCORES.items()}
    return out


def _sha256(path: Path) -> str:
    with path.open("rb") as fh:
        return hashlib.file_digest(fh, "sha256").hexdigest()


def run_folds(nav: Path, base: MarinaRunConfig, backends: list[str], out: Path,
              fit_seeds: list[int], config_path: str | None = None,
              quiet: bool = False) -> FoldsResult:
    """Both folds (:data:`FOLDS`): fit on one half (:func:`fit_fold`, its TOML written into
    ``out``), score both halves with the fold's settings loaded back from that TOML (as
    ``linesam marina --config`` loads it) and with ``base`` (the whole-mission, in-sample
    settings), each in its own subfolder of ``out``."""
    check_fit_seeds(fit_seeds)
    out = make_dirs(out)
    fits: dict[str, dict[str, Any]] = {}
    runs: dict[tuple[str, str], MarinaEvaluation] = {}
    for i, (fit_half, score_half) in enumerate(FOLDS, start=1):
        if not quiet:
            print(f"fold {i}: fitting on the {fit_half}", flush=True)
        fit = fit_fold(nav, fit_half, base, fit_seeds, out / f"fold{i}-fit", quiet)
        toml = out / f"fold{i}.toml"
        fold_toml(toml, fit, base)
        fits[fit_half] = {**fit, "toml": toml.name, "scored_on": score_half}
        cfg = MarinaRunConfig.load(str(toml))
        for kind, c in (("fold", cfg), ("in-sample", base)):
            if not quiet:
                print(f"fold {i}: scoring the {score_half} ({kind} settings)", flush=True)
            runs[(score_half, kind)] = evaluate_marina(
                None, nav, True, backends, out / f"score-{score_half}-{kind}", c, quiet=True,
                window=score_half)
    whole = estimate_mounting(load_logs(nav))
    config = {"base": {"marina": base.marina.to_dict(), "sonar_sim": base.sonar_sim.to_dict(),
                       "evaluation": base.evaluation.to_dict(), "backends": base.backends},
              "backends": backends, "fit_seeds": list(fit_seeds),
              "p_detect_grid": list(P_DETECT_GRID), "curvature_grid": list(CURVATURE_GRID),
              "join_methods": join_methods()}
    result = {
        "dataset": "marina", "config_path": config_path,
        "config_digest": hashlib.sha256(json.dumps(
            {"config": config, "linesam_sources": source_digest()}, sort_keys=True,
            default=str).encode()).hexdigest()[:16],
        "config": config,
        "score_seed": base.sonar_sim.seed,
        "in_sample": {"mounting": {k: getattr(base.marina.mounting, k) for k in MOUNTING_KEYS},
                      "p_detect": base.backends["phd"]["p_detect"],
                      "join_method": base.backends["submap"]["join_method"],
                      "curvature_inflation":
                          base.backends["submap"]["association"]["curvature_inflation"]},
        "whole_mission_fit": {k: whole[k] for k in (*MOUNTING_KEYS, "dr_rmse_m")},
        "fits": fits,
        "scores": {f"{half}/{kind}": {"window": ev.result["window"],
                                      "steps": ev.result["steps"],
                                      "config_digest": ev.result["config_digest"],
                                      "sonar_log_sha256": _sha256(
                                          out / f"score-{half}-{kind}" / f"{PREFIX}IS.log"),
                                      "backends": _scores(ev)}
                   for (half, kind), ev in runs.items()},
    }
    return FoldsResult(result, runs)
