"""Executors: where the runs of a multi-seed experiment or a sweep are computed.

One interface, :class:`Executor`: :meth:`~Executor.map_unordered` takes a picklable top-level
function and a list of ``(key, args)`` tasks and yields ``(key, result)`` as runs finish, in any
order; :meth:`~Executor.abort` stops every queued and running task at once (Ctrl-C). Results
travel back to the caller, which writes them (so workers need no shared file system). Because a
run's numbers depend only on its configuration and seed, every executor gives the same results.

Worker processes enable the Bayes-tree destructor patch when they start, as the ``linesam``
command does in its own (:func:`linesam.bayes_tree_patch.enable`).

* ``serial``: in this process, one after another (``--jobs 1``).
* ``local`` (default): worker processes on this machine (joblib's loky back-end).
* ``dask``: a Dask cluster (``--scheduler tcp://HOST:8786``; a ``distributed.Client`` or an
  in-process cluster may also be passed); needs the ``linesam[dask]`` extra.

A new executor is one class here with ``@register``.
"""

from __future__ import annotations

import functools
import os
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from typing import Any

from linesam import bayes_tree_patch
from linesam.errors import ConfigError

Task = tuple[Any, tuple]

EXECUTORS: dict[str, type[Executor]] = {}


def register(cls: type[Executor]) -> type[Executor]:
    EXECUTORS[cls.name] = cls
    return cls


class Executor(ABC):
    name: str = ""

    @abstractmethod
    def map_unordered(self, fn: Callable, tasks: list[Task]) -> Iterator[tuple[Any, Any]]:
        """Yield ``(key, fn(*args))`` for every task as it completes."""

    def abort(self) -> None:
        """Stop queued and running tasks now (called on Ctrl-C)."""
        return None

    def close(self) -> None:
        """Release workers and connections."""
        return None

    def describe(self) -> str:
        return self.name


def _keyed(fn: Callable, key: Any, args: tuple) -> tuple[Any, Any]:
    return key, fn(*args)


@register
class SerialExecutor(Executor):
    name = "serial"

    def map_unordered(self, fn, tasks):
        for key, args in tasks:
            yield key, fn(*args)


@register
class LocalExecutor(Executor):
    """Worker processes on this machine (joblib, loky back-end); ``jobs`` defaults to the
    number of cores."""

    name = "local"

    def __init__(self, jobs: int | None = None, scheduler: str | None = None) -> None:
        if scheduler is not None:
            raise ConfigError("--scheduler applies to --executor dask only")
        self.jobs = jobs or os.cpu_count() or 1
        self._parallel = None

    def map_unordered(self, fn, tasks):
        if not tasks:
            return
        if self.jobs == 1 or len(tasks) == 1:
            yield from SerialExecutor().map_unordered(fn, tasks)
            return
        from joblib import Parallel, delayed

        self._parallel = Parallel(n_jobs=min(self.jobs, len(tasks)), backend="loky",
                                  return_as="generator_unordered", pre_dispatch="n_jobs",
                                  # at worker start, before a task can import gtsam
                                  initializer=bayes_tree_patch.enable,
                                  initargs=("a local worker",))
        yield from self._parallel(delayed(_keyed)(fn, k, a) for k, a in tasks)

    def abort(self) -> None:
        # kill the loky workers now: running tasks are lost (their results were not written)
        from joblib.externals.loky import get_reusable_executor

        if self._parallel is not None:
            get_reusable_executor().shutdown(wait=False, kill_workers=True)
            self._parallel = None

    def describe(self) -> str:
        return f"local ({self.jobs} processes)"


@register
class DaskExecutor(Executor):
    """A Dask cluster: ``scheduler`` is its address (``tcp://host:8786``), or a
    ``distributed.Client``/``LocalCluster`` object; without either, a local cluster is
    started."""

    name = "dask"

    def __init__(self, jobs: int | None = None, scheduler: Any = None) -> None:
        try:
            from distributed import Client
        except ImportError:
            raise ConfigError("--executor dask needs the dask extra: pip install "
                              "'linesam[dask]'") from None
        self._own = not hasattr(scheduler, "submit")
        if hasattr(scheduler, "submit"):
            self.client = scheduler
        elif scheduler is None:
            self.client = Client(n_workers=jobs or os.cpu_count() or 1, threads_per_worker=1,
                                 processes=True, dashboard_address=None)
        else:
            try:
                self.client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        self._futures: list = []
        # on every worker, now and joining later (one that imported gtsam already keeps GTSAM's)
        self.client.register_worker_callbacks(
            functools.partial(bayes_tree_patch.enable, "a dask worker"))

    def map_unordered(self, fn, tasks):
        from distributed import as_completed

        keys = {}
        for key, args in tasks:
            fut = self.client.submit(fn, *args, pure=False)
            keys[fut.key] = key
            self._futures.append(fut)
        for fut in as_completed(self._futures):
            yield keys[fut.key], fut.result()
        self._futures = []

    def abort(self) -> None:
        if self._futures:
            self.client.cancel(self._futures, force=True)
            self._futures = []

    def close(self) -> None:
        if self._own:
            self.client.close()

    def describe(self) -> str:
        return f"dask ({self.client.scheduler.address})"


def make_executor(name: str | None, jobs: int | None = None,
                  scheduler: Any = None) -> Executor:
    """The executor called ``name`` (default: ``local``, or ``serial`` for ``jobs == 1``)."""
    if name is None:
        name = "serial" if jobs == 1 and scheduler is None else "local"
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r} (available: {', '.join(EXECUTORS)})")
    if name == "serial":
        if scheduler is not None:
            raise ConfigError("--scheduler applies to --executor dask only")
        return SerialExecutor()
    return EXECUTORS[name](jobs, scheduler)
