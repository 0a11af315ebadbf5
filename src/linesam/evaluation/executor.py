"""Executors: where the runs of a multi-seed experiment or a sweep are computed.

One interface, :class:`Executor`: :meth:`~Executor.map_unordered` takes a picklable top-level
function and a list of ``(key, args)`` tasks and yields ``(key, result)`` as runs finish, in any
order; :meth:`~Executor.abort` stops every queued and running task at once (Ctrl-C; the
local executor kills its worker processes and reaps them before it returns). Results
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

import contextlib
import functools
import logging
import os
import signal
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from pathlib import Path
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


#: how long :func:`kill_descendants` waits for killed processes to end [s]
KILL_WAIT_S = 0.3


def _is_tracker(p) -> bool:
    """Whether ``p`` (a ``psutil.Process``) is a resource tracker: it must outlive the
    workers; an ended process is none."""
    import psutil

    try:
        return any("resource_tracker" in a for a in p.cmdline())
    except psutil.Error:
        return False


def descendants(exclude: set[int] = frozenset()) -> list:
    """This process's descendants (``psutil.Process``), recursively, but the pids in
    ``exclude``; resource trackers last."""
    import psutil

    procs = [p for p in psutil.Process().children(recursive=True) if p.pid not in exclude]
    return sorted(procs, key=_is_tracker)


def _gone(p) -> bool:
    """Whether ``p`` has ended (reaped here if it is this process's child)."""
    import psutil

    try:
        if os.waitpid(p.pid, os.WNOHANG)[0] == p.pid:
            return True
    except ChildProcessError:  # not our child (or reaped already): ask the system
        try:
            return not p.is_running() or p.status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True
    return False


def kill_descendants(procs: list, timeout: float = KILL_WAIT_S) -> int:
    """SIGKILL ``procs`` (in order; from :func:`descendants`) and reap them, waiting at most
    ``timeout`` seconds; returns how many are still alive then (0 normally).

    The resource trackers among them are killed too (a tracker would free the pool's named
    semaphores only once every worker is gone, longer than an interrupt may take), so this
    process unlinks those semaphores itself: on Linux they are ``/dev/shm/sem.loky-PID-*``
    with this process's pid, which no other process can own."""
    import psutil

    for p in procs:
        with contextlib.suppress(psutil.Error):
            p.kill()
    deadline = time.monotonic() + timeout
    alive = list(procs)
    while alive:
        alive = [p for p in alive if not _gone(p)]
        if not alive or time.monotonic() > deadline:
            break
        time.sleep(0.002)
    for sem in Path("/dev/shm").glob(f"sem.loky-{os.getpid()}-*"):
        with contextlib.suppress(OSError):
            sem.unlink()
    return len(alive)


@contextlib.contextmanager
def _kill_on_sigint(known: list, exclude: set[int],
                    before: Callable[[], None] | None = None) -> Iterator[None]:
    """While the body runs, Ctrl-C first SIGKILLs the workers in ``known`` (the pool's
    processes as last seen; else looked up, but ``exclude``), without waiting, then raises
    :class:`KeyboardInterrupt`: the caller's abort then only reaps them. ``before`` is called
    first (a Dask nanny told not to restart its worker). Only where Python's default handler
    is installed (the main thread, SIGINT not ignored)."""
    if (threading.current_thread() is not threading.main_thread()
            or signal.getsignal(signal.SIGINT) is not signal.default_int_handler):
        yield
        return

    def handler(signum, frame):
        import psutil

        if before is not None:
            before()
        if not known:  # before the first result: the workers may still be starting
            known.extend(descendants(exclude))
        for p in known:
            if not _is_tracker(p):
                with contextlib.suppress(psutil.Error):
                    p.kill()
        raise KeyboardInterrupt

    signal.signal(signal.SIGINT, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def _stop_resource_tracker() -> None:
    """Stop this process's ``multiprocessing`` resource tracker (started for the Dask
    nannies' worker processes) and wait for it: it unlinks what is still registered with it
    and exits. One is started again if something registers a resource later."""
    from multiprocessing import resource_tracker

    with contextlib.suppress(Exception):
        resource_tracker._resource_tracker._stop()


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
    """Worker processes on this machine (loky's reusable process pool, as joblib uses);
    ``jobs`` defaults to the number of cores. Ctrl-C kills the workers at once, and any
    failure of the caller or a task aborts the pool (:meth:`abort`)."""

    name = "local"

    def __init__(self, jobs: int | None = None, scheduler: str | None = None) -> None:
        if scheduler is not None:
            raise ConfigError("--scheduler applies to --executor dask only")
        self.jobs = jobs or os.cpu_count() or 1
        self._started = False
        self._before: set[int] = set()  # this process's descendants before the pool started
        self._procs: list = []  # the pool's processes (psutil), as last seen

    def map_unordered(self, fn, tasks):
        if not tasks:
            return
        if self.jobs == 1 or len(tasks) == 1:
            yield from SerialExecutor().map_unordered(fn, tasks)
            return
        from concurrent.futures import as_completed

        import psutil
        from joblib.externals.loky import get_reusable_executor

        self._before = {p.pid for p in psutil.Process().children(recursive=True)}
        self._started = True
        pool = get_reusable_executor(max_workers=min(self.jobs, len(tasks)),
                                     # at worker start, before a task can import gtsam
                                     initializer=bayes_tree_patch.enable,
                                     initargs=("a local worker",))
        self._procs = []
        with _kill_on_sigint(self._procs, self._before):
            futures = {pool.submit(_keyed, fn, k, a): k for k, a in tasks}
            try:
                for fut in as_completed(futures):
                    # the pool's processes as of now (workers exist once one result is in):
                    # Ctrl-C then kills them without looking them up
                    self._procs[:] = descendants(self._before)
                    yield fut.result()
            except BaseException:
                self.abort()
                raise

    def abort(self) -> None:
        """Kill the pool's processes (its resource trackers too) and reap them: running
        tasks are lost (their results were not written), and no process outlives the
        command."""
        if not self._started:
            return
        self._started = False
        kill_descendants(self._procs or descendants(self._before))

    def describe(self) -> str:
        return f"local ({self.jobs} processes)"


@register
class DaskExecutor(Executor):
    """A Dask cluster: ``scheduler`` is its address (``tcp://host:8786``), or a
    ``distributed.Client``/``LocalCluster`` object; without either, a local cluster of
    ``jobs`` worker processes is started here (and closed by :meth:`close`).

    Ctrl-C or a failure aborts: queued and running tasks are cancelled; on the local cluster
    started here its nannies are first told not to restart their workers, then the worker
    processes are SIGKILLed and reaped (Dask's own shutdown would ask a busy worker to stop
    and wait 4 s before it kills it), and :meth:`close` then only tears down the in-process
    scheduler and nannies. Workers of a remote cluster are not this process's to kill: their
    tasks are cancelled."""

    name = "dask"
    _local = 0  # local clusters open in this process (they share one resource tracker)

    def __init__(self, jobs: int | None = None, scheduler: Any = None) -> None:
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise ConfigError("--executor dask needs the dask extra: pip install "
                              "'linesam[dask]'") from None
        self._own = not hasattr(scheduler, "submit")
        self._cluster = None  # the LocalCluster started here
        self._before: set[int] = set()
        self._procs: list = []  # the local cluster's processes (psutil), as last seen
        self._aborted = False
        self._counted = False  # counted in _local (until closed)
        if hasattr(scheduler, "submit"):
            self.client = scheduler
        elif scheduler is None:
            import psutil

            self._before = {p.pid for p in psutil.Process().children(recursive=True)}
            try:
                # silence_logs: a failing task's "Compute Failed" traceback is the worker's
                # log, printed beside linesam's own one-line error for the same exception.
                # dashboard_address: the scheduler serves HTTP even without a dashboard, on
                # 8787 unless told; a free local port lets two runs start side by side
                # without Dask's "Port 8787 is already in use" warning
                self._cluster = LocalCluster(n_workers=jobs or os.cpu_count() or 1,
                                             threads_per_worker=1, processes=True,
                                             dashboard_address="127.0.0.1:0",
                                             silence_logs=logging.CRITICAL)
                self.client = Client(self._cluster)
            except BaseException:  # Ctrl-C while it starts: no worker outlives the command
                kill_descendants(descendants(self._before))
                raise
            self._procs = descendants(self._before)
            DaskExecutor._local += 1
            self._counted = True
        else:
            try:
                self.client = Client(scheduler, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise ConfigError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        self._futures: list = []
        # on every worker, now and joining later (one that imported gtsam already keeps GTSAM's)
        self.client.register_worker_callbacks(
            functools.partial(bayes_tree_patch.enable, "a dask worker"))

    def _no_restart(self) -> None:
        """Tell the local cluster's nannies that their workers going away is no failure (so
        they do not start new ones when this process kills them)."""
        if self._cluster is not None:
            for nanny in list(self._cluster.workers.values()):
                with contextlib.suppress(AttributeError):
                    nanny.close_gracefully(reason="linesam: aborted")

    def map_unordered(self, fn, tasks):
        from distributed import as_completed

        keys = {}
        with contextlib.ExitStack() as stack:
            if self._cluster is not None:
                stack.enter_context(_kill_on_sigint(self._procs, self._before, self._no_restart))
            try:
                for key, args in tasks:
                    fut = self.client.submit(fn, *args, pure=False)
                    keys[fut.key] = key
                    self._futures.append(fut)
                for fut in as_completed(self._futures):
                    yield keys[fut.key], fut.result()
            except BaseException:
                self.abort()
                raise
        self._futures = []

    def abort(self) -> None:
        """Cancel the queued and running tasks; on the local cluster started here, kill and
        reap its worker processes too (see the class doc)."""
        if self._cluster is not None and not self._aborted:
            self._aborted = True
            self._no_restart()
            # the scheduler's and nannies' warnings about the lost workers are this abort
            logging.getLogger("distributed").setLevel(logging.CRITICAL)
            # the workers, not the resource tracker: the semaphores of the nannies' queues
            # are still registered with it (stopped in close(), which unlinks them)
            kill_descendants([p for p in descendants(self._before) if not _is_tracker(p)])
        if self._futures:
            if self._cluster is None:  # its workers are gone: nothing to tell them
                self.client.cancel(self._futures, force=True)
            self._futures = []

    def close(self) -> None:
        """Disconnect; a local cluster started here is closed (after an abort, at once: its
        workers are dead, and whatever is left of it is killed)."""
        if not self._own:
            return
        timeout = 1 if self._aborted else None
        with contextlib.suppress(Exception):
            self.client.close(timeout=timeout)
        if self._cluster is not None:
            with contextlib.suppress(Exception):
                self._cluster.close(timeout=timeout)
            DaskExecutor._local -= self._counted
            self._counted = False
            if DaskExecutor._local == 0:  # another's workers still hold the tracker's pipe
                _stop_resource_tracker()
            kill_descendants(descendants(self._before))  # none normally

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
