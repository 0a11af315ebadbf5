"""What ``linesam run`` and ``linesam sweep`` compute: the runs and their result documents.

Single seed: every condition's scenario, every back-end on it (:func:`single_run`). Many seeds
and sweeps: one task per seed (and grid point) through an executor, each writing its atomic
``runs/seed-NNNN.json`` (complete ones reused: intact, of this seed and config digest;
:func:`many_runs`, :func:`sweep_runs`). Any other dataset: one scenario, every back-end on it
(:func:`stream_run`).
Rendering these (figures, CSV, report) is :mod:`linesam.report.outputs`'s; it never runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
from pathlib import Path
from typing import Any

from tqdm import tqdm

from linesam.backends import available, pose_backends
from linesam.errors import InputError
from linesam.evaluation.executor import Executor, make_executor
from linesam.evaluation.experiment import (
    ConditionRun,
    ExperimentConfig,
    results_dict,
    run_condition,
    run_experiment,
    with_timing,
)
from linesam.evaluation.sweep import (
    RunTask,
    Sweep,
    execute,
    read_results,
    run_path,
    sweep_tasks,
)
from linesam.io import ensure_writable_dir
from linesam.steps import Scenario


def single_run(cfg: ExperimentConfig, backends: list[str], seed: int, quiet: bool = False
               ) -> tuple[dict[str, ConditionRun], dict[str, Any]]:
    """Every condition of ``cfg`` on ``seed`` with ``backends``: the runs (for figures and
    exports) and the ``results.json`` document."""
    total = len(cfg.conditions) * len(backends) * cfg.arena.path.steps
    with tqdm(total=total, desc=f"seed {seed}", unit="step", disable=quiet,
              leave=False) as bar:
        runs = run_experiment(cfg, backends, seed, bar)
    return runs, results_dict(runs, cfg, backends, seed)


def _executed(tasks: list[RunTask], executor: str | Executor | None, jobs: int | None,
              scheduler: Any, quiet: bool, desc: str) -> dict[str, int]:
    """Every task through ``executor`` (a name: made here and closed after)."""
    ex = executor if isinstance(executor, Executor) else make_executor(executor, jobs, scheduler)
    try:
        return execute(tasks, ex, quiet, desc=desc)
    finally:
        if not isinstance(executor, Executor):
            ex.close()


def many_runs(cfg: ExperimentConfig, backends: list[str], seeds: list[int], out: Path,
              jobs: int | None = None, quiet: bool = False,
              executor: str | Executor | None = None, scheduler: Any = None
              ) -> list[dict[str, Any]]:
    """Every seed through an executor, one ``out/runs/seed-NNNN.json`` each (complete ones
    skipped); the per-seed results read back from their files (verified: only files of this
    configuration are ever aggregated), step times merged back in
    (:func:`~linesam.evaluation.experiment.with_timing`), in seed order."""
    ensure_writable_dir(out / "runs")
    digest = cfg.digest(backends)
    tasks = [RunTask(run_path(out / "runs", s), digest, cfg.to_dict(), tuple(backends), s)
             for s in seeds]
    _executed(tasks, executor, jobs, scheduler, quiet, "seeds")
    return [with_timing(doc) for doc in read_results(tasks)]


def sweep_runs(sweep: Sweep, out: Path, executor: str | Executor | None = None,
               jobs: int | None = None, scheduler: Any = None, quiet: bool = False
               ) -> tuple[dict[str, int], list[list[dict[str, Any]]]]:
    """Every point x seed of ``sweep`` through an executor (``out/points/<digest>/runs/``,
    complete files skipped): the task counts (``total``, ``computed``, ``skipped``) and, per
    point, its per-seed results in seed order."""
    ensure_writable_dir(out)
    tasks = sweep_tasks(sweep, out)
    counts = _executed(tasks, executor, jobs, scheduler, quiet, "sweep")
    docs = iter(read_results(tasks))  # point-major, seeds in order (sweep_tasks)
    return counts, [[next(docs) for _ in sweep.seeds] for _ in sweep.points]


def stream_backends(scen: Scenario, backends: list[str] | None, label: str) -> list[str]:
    """The back-ends to run on a single-stream dataset: ``backends``, by default every
    registered one if it has true poses, else the pose-estimating ones (mapping-only back-ends
    need the true pose; asking for one then is an :class:`InputError`)."""
    has_truth = scen.steps[0].true_pose is not None
    if backends is None:
        backends = list(available()) if has_truth else list(pose_backends())
    if not has_truth:
        need = [b for b in backends if b not in pose_backends()]
        if need:
            raise InputError(f"{label}: back-end {need[0]} needs the true pose ('truth' on every "
                             "step); this file has none")
    return backends


def stream_run(scen: Scenario, cfg: ExperimentConfig, backends: list[str], dataset: str,
               input_file: Path | None = None, quiet: bool = False
               ) -> tuple[dict[str, ConditionRun], dict[str, Any]]:
    """``backends`` on one scenario (condition ``"steps"``): the runs and the ``results.json``
    document, labelled ``dataset`` (with the ``input_sha256`` of ``input_file`` if given)."""
    cfg = dataclasses.replace(cfg, conditions={"steps": {}})
    desc = input_file.name if input_file is not None else dataset
    with tqdm(total=len(backends) * len(scen.steps), desc=desc, unit="step",
              disable=quiet) as bar:
        run = run_condition(scen, backends, cfg, bar)
    runs = {"steps": run}
    res = results_dict(runs, cfg, backends, 0)
    res.pop("seed")
    res["config"].pop("seed")
    timing = res.pop("timing", None)
    res["dataset"] = dataset
    if input_file is not None:
        with open(input_file, "rb") as fh:  # streamed: a step file can be gigabytes
            res["input_sha256"] = hashlib.file_digest(fh, "sha256").hexdigest()
    res.update(name=scen.name, n_steps=len(scen.steps), n_landmarks=len(scen.truth.landmarks))
    if timing is not None:
        res["timing"] = timing  # wall-clock times stay apart, last
    return runs, res


__all__ = ["many_runs", "single_run", "stream_backends", "stream_run", "sweep_runs"]
