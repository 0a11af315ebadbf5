"""Sweeps: seeds x configuration grid points (conditions, noise, clutter, back-ends ...), one
result file per run, computed by any :mod:`~linesam.evaluation.executor`.

A run is one seed of one grid point: every condition and back-end of that point on the seed's
measurement streams (so back-ends are compared on the same streams). Its result is written
atomically to ``<folder>/seed-NNNN.json`` by the calling process as soon as it arrives, sealed
with the sha256 of its own content (``content_sha256``, the last key). A file whose seal, seed
and ``config_digest`` match is complete and is skipped when the sweep is run again, so an
interrupted sweep resumes where it stopped; any other (edited, truncated, of another
configuration) is recomputed after a one-line warning. Ctrl-C aborts the executor at once:
finished runs stay, running ones are lost and recomputed next time.

The grid comes from a ``[sweep]`` table in the TOML configuration (the rest of the file is an
ordinary experiment configuration, the base of every point):

.. code-block:: toml

    [sweep]
    seeds = "0-9"                        # as --seeds
    backends = ["kf", "phd"]             # default: the preset's
    conditions = ["heavy_noise"]         # default: every (preset + configured) condition
    [sweep.grid]                         # dotted keys into the configuration; their product
    "conditions.heavy_noise.clutter_rate" = [2.0, 5.0, 10.0]
    "conditions.heavy_noise.noise_std" = [[0.5, 5.0], [1.0, 8.0]]
    backends = [["kf", "phd"], ["kf"]]   # the key ``backends`` sets the point's back-ends
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from linesam.config import keyed_error
from linesam.errors import ConfigError, InputError
from linesam.evaluation.executor import Executor
from linesam.evaluation.experiment import ExperimentConfig, results_dict, run_experiment
from linesam.io import jsonable, keep_on_failure, make_dirs, write_json


def run_seed(cfg_dict: dict[str, Any], backends: list[str], seed: int) -> dict[str, Any]:
    """One run, in a worker: the configuration is rebuilt there (graphs are never pickled)."""
    cfg = ExperimentConfig.from_mapping(cfg_dict, merge_preset=False)
    return results_dict(run_experiment(cfg, backends, seed), cfg, backends, seed)


@dataclass(frozen=True)
class RunTask:
    """One run: its result file, the digest a complete file carries, and its inputs."""

    path: Path
    digest: str
    cfg: dict[str, Any]
    backends: tuple[str, ...]
    seed: int


def run_path(folder: Path, seed: int) -> Path:
    return folder / f"seed-{seed:04d}.json"


#: the key of a seed file that holds the sha256 of the rest of its content (the last key)
SEAL = "content_sha256"


def _content_hash(doc: dict[str, Any]) -> str:
    """sha256 of ``doc`` without its seal, as canonical JSON (sorted keys, no spaces)."""
    body = {k: v for k, v in doc.items() if k != SEAL}
    return hashlib.sha256(json.dumps(jsonable(body), sort_keys=True, separators=(",", ":"),
                                     allow_nan=False).encode()).hexdigest()


def sealed(doc: dict[str, Any]) -> dict[str, Any]:
    """``doc`` with its content hash added as the last key (what a seed file holds)."""
    body = {k: v for k, v in doc.items() if k != SEAL}
    return {**body, SEAL: _content_hash(body)}


def check_run(path: Path, digest: str, seed: int) -> tuple[dict[str, Any] | None, str | None]:
    """A seed file verified for reuse: ``(document without its seal, None)`` if it is intact
    (its content hash matches), of configuration ``digest`` and of ``seed``; else
    ``(None, why)``, where ``why`` is ``None`` for a missing file and one line otherwise."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        return None, None
    except (OSError, UnicodeDecodeError) as exc:
        return None, f"cannot be read ({getattr(exc, 'strerror', None) or exc})"
    try:
        doc = json.loads(text)
    except (ValueError, RecursionError):
        return None, "is not complete JSON (truncated or damaged)"
    if not isinstance(doc, dict):
        return None, "is not a JSON object"
    seal = doc.get(SEAL)
    if not isinstance(seal, str):
        return None, f"has no {SEAL} (written by hand or by an older linesam)"
    try:
        intact = _content_hash(doc) == seal
    except (ValueError, RecursionError):  # NaN or inf: never written by linesam
        intact = False
    if not intact:
        return None, "does not match its content hash (edited or damaged)"
    if doc.get("config_digest") != digest:
        return None, (f"was made with another configuration (digest "
                      f"{doc.get('config_digest')}, this run {digest})")
    if doc.get("seed") != seed:
        return None, f"holds seed {doc.get('seed')!r}, not {seed}"
    del doc[SEAL]
    return doc, None


def is_complete(path: Path, digest: str, seed: int) -> bool:
    """Whether ``path`` is an intact seed file of ``digest`` and ``seed`` (:func:`check_run`)."""
    return check_run(path, digest, seed)[0] is not None


def read_results(tasks: list[RunTask]) -> list[dict[str, Any]]:
    """The verified documents of ``tasks`` (after :func:`execute`), in task order; an
    :class:`InputError` if one changed since (another process wrote into the folder)."""
    docs = []
    for t in tasks:
        doc, why = check_run(t.path, t.digest, t.seed)
        if doc is None:
            raise InputError(f"{t.path}: {why or 'is missing'} after this run wrote it (another "
                             "process writes into this output folder?)")
        docs.append(doc)
    return docs


def execute(tasks: list[RunTask], executor: Executor, quiet: bool = False,
            desc: str = "runs", fn: Callable = run_seed) -> dict[str, int]:
    """Compute every task without a reusable file with ``executor`` and write its file
    (sealed, atomically); a file that exists but fails :func:`check_run` is recomputed after a
    one-line warning on stderr, never trusted.

    Returns counts: ``total``, ``skipped`` (complete before), ``computed``. On Ctrl-C the
    executor is aborted and :class:`KeyboardInterrupt` propagates after a one-line note.
    Written seed files are marked to keep (:func:`linesam.io.keep_on_failure`): an interrupted
    run keeps them, so the same command resumes; a run that fails with an error removes them
    unless started with ``--keep-runs``.
    """
    for f in sorted({t.path.parent for t in tasks}):
        make_dirs(f)
    todo = []
    for t in tasks:
        doc, why = check_run(t.path, t.digest, t.seed)
        if doc is None:
            todo.append(t)
            if why is not None:
                print(f"linesam: warning: {t.path} {why}; recomputing", file=sys.stderr,
                      flush=True)
    done = 0
    with tqdm(total=len(tasks), initial=len(tasks) - len(todo), desc=desc, unit="run",
              disable=quiet) as bar:
        try:
            for i, res in executor.map_unordered(
                    fn, [(i, (t.cfg, list(t.backends), t.seed)) for i, t in enumerate(todo)]):
                t = todo[i]
                if res.get("config_digest") != t.digest:
                    raise ConfigError(f"{t.path}: the worker computed digest "
                                      f"{res.get('config_digest')}, expected {t.digest} "
                                      "(different linesam versions on the workers?)")
                keep_on_failure(t.path)  # first: Ctrl-C may come as soon as it is written
                write_json(t.path, sealed(res))
                done += 1
                bar.update(1)
        except KeyboardInterrupt:
            executor.abort()
            bar.close()
            print(f"linesam: {len(tasks) - len(todo) + done} of {len(tasks)} runs complete; "
                  "the same command resumes", file=sys.stderr, flush=True)
            raise
    return {"total": len(tasks), "skipped": len(tasks) - len(todo), "computed": done}


# --- the grid ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepPoint:
    """One grid point: its overrides (dotted key -> value), configuration and back-ends."""

    overrides: dict[str, Any]
    cfg: ExperimentConfig
    backends: list[str]

    @property
    def digest(self) -> str:
        return self.cfg.digest(self.backends)

    @property
    def label(self) -> str:
        if not self.overrides:
            return "base"
        return ", ".join(f"{k.rsplit('.', 1)[-1] if k != 'backends' else k}="
                         f"{','.join(map(str, v)) if isinstance(v, list) else v}"
                         for k, v in self.overrides.items())


@dataclass(frozen=True)
class Sweep:
    points: list[SweepPoint]
    seeds: list[int]


def _set_dotted(data: dict[str, Any], key: str, value: Any, where: str) -> None:
    parts = key.split(".")
    node = data
    for p in parts[:-1]:
        nxt = node.setdefault(p, {})
        if not isinstance(nxt, dict):
            raise keyed_error(f"sweep.grid.{key}", f"{where}: {key!r}: {p!r} is not a table")
        node = nxt
    node[parts[-1]] = copy.deepcopy(value)


#: most grid points one sweep may declare (each point is a full run per seed)
MAX_POINTS = 10_000


def parse_sweep(data: dict[str, Any], preset: str | None, default_backends: Callable,
                parse_seeds: Callable[[str], list[int]], where: str = "sweep") -> Sweep:
    """The grid of a configuration mapping with a ``[sweep]`` table (see the module doc).

    ``default_backends(cfg)`` gives the back-ends when the table names none; ``parse_seeds``
    reads ``seeds``. Every point's configuration is validated before anything runs."""
    data = copy.deepcopy(data)
    table = data.pop("sweep", None)
    if not isinstance(table, dict):
        raise keyed_error("sweep", f"{where}: the configuration has no [sweep] table")
    unknown = sorted(set(table) - {"seeds", "backends", "grid", "conditions"})
    if unknown:
        raise keyed_error(f"sweep.{unknown[0]}",
                          f"{where}.{unknown[0]}: unknown key (known: backends, conditions, "
                          "grid, seeds)")
    only = table.get("conditions")
    if only is not None and (not isinstance(only, list) or not only
                             or not all(isinstance(c, str) for c in only)):
        raise keyed_error("sweep.conditions",
                          f"{where}.conditions must be a non-empty list of condition names")
    seeds = table.get("seeds", "0")
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = str(seeds)
    if not isinstance(seeds, str):
        raise keyed_error("sweep.seeds", f"{where}.seeds must be a string such as \"0-19\"")
    seed_list = parse_seeds(seeds)
    grid = table.get("grid", {})
    if not isinstance(grid, dict):
        raise keyed_error("sweep.grid", f"{where}.grid must be a table of lists")
    for k, v in grid.items():
        if not isinstance(v, list) or not v:
            raise keyed_error(f"sweep.grid.{k}",
                              f"{where}.grid.{k} must be a non-empty list of values")
    n_points = 1
    for v in grid.values():
        n_points *= len(v)
    if n_points > MAX_POINTS:  # counted before any point's configuration is built
        raise keyed_error("sweep.grid",
                          f"{where}.grid has {n_points} points; at most {MAX_POINTS} per sweep")
    base_backends = table.get("backends")
    points = []
    for combo in itertools.product(*grid.values()):
        over = dict(zip(grid, combo, strict=True))
        d = copy.deepcopy(data)
        backends = over.get("backends", base_backends)
        for k, v in over.items():
            if k != "backends":
                _set_dotted(d, k, v, f"{where}.grid")
        try:
            cfg = ExperimentConfig.from_mapping(d, preset)
        except ConfigError as exc:  # name the grid entry when the bad value came from it
            key = getattr(exc, "key", None) or ""
            hit = next((g for g in over if key == g or key.startswith(g + ".")), None)
            if hit is None:
                raise
            raise keyed_error(f"sweep.grid.{hit}",
                              f"{where}.grid.{hit} = {over[hit]!r}: {exc}") from None
        if only is not None:  # run only these of the (preset + configured) conditions
            missing = [c for c in only if c not in cfg.conditions]
            if missing:
                raise keyed_error("sweep.conditions",
                                  f"{where}.conditions: unknown condition {missing[0]!r} "
                                  f"(configured: {', '.join(cfg.conditions)})")
            cfg = dataclasses.replace(cfg, conditions={c: cfg.conditions[c] for c in only})
        if backends is None:
            backends = default_backends(cfg)
        if not isinstance(backends, list) or not backends or not all(
                isinstance(b, str) for b in backends):
            raise keyed_error("sweep.backends",
                              f"{where}.backends must be a non-empty list of back-end names")
        from linesam.backends import check_name

        for b in backends:
            check_name(b)
        points.append(SweepPoint(over, cfg, list(backends)))
    digests = [p.digest for p in points]
    if len(set(digests)) != len(digests):
        raise keyed_error("sweep.grid",
                          f"{where}.grid: two grid points give the same configuration")
    return Sweep(points, seed_list)


def sweep_tasks(sweep: Sweep, out: Path) -> list[RunTask]:
    """One task per point and seed; point folders are ``points/<digest>``."""
    return [RunTask(run_path(out / "points" / p.digest / "runs", s), p.digest, p.cfg.to_dict(),
                    tuple(p.backends), s)
            for p in sweep.points for s in sweep.seeds]
