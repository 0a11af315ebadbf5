"""The one run loop: a back-end over a step stream, each step timed as users run it.

:func:`run_backend` feeds every step of a stream to an :class:`~linesam.backends.base.Estimator`
and records, per step, the estimate and the wall-clock time of ``step()`` plus ``estimate()``
[s] (the timing contract of every linesam result: "time per step"); after the stream it calls
``result()`` once, timed apart (``result.diagnostics["result_time_s"]`` [s]: a batch smoother
solves there).

A stream is any iterable of :class:`~linesam.steps.Step`. A closed loop, where the next step
depends on the estimate (a policy pointing the sonar, beams placed from the SLAM pose), is a
generator: the loop sends it each step's estimate (``generator.send(estimate)``) and takes the
next step from that call, so the generator sees every estimate, the last one included, before
it stops. A plain iterator is advanced with ``next()``. The loop knows no metric and no dataset;
what a caller records beyond steps, estimates and times it does in ``observer``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

from linesam.backends import Estimate, Estimator, Result
from linesam.steps import Step

#: called after each timed step with the step, its estimate and its time [s]
Observer = Callable[[Step, Estimate, float], None]


@dataclass
class BackendTrace:
    """What a back-end left on a stream: the steps it consumed, its estimate after each, the
    time of each ``step()`` + ``estimate()`` [s] and its final result."""

    steps: list[Step]
    estimates: list[Estimate]
    times: list[float]
    result: Result


def timed_step(estimator: Estimator, step: Step) -> tuple[Estimate, float]:
    """``estimator.step(step)`` then ``estimator.estimate()``: the estimate and the wall-clock
    seconds of both calls together."""
    t0 = time.perf_counter()
    estimator.step(step)
    est = estimator.estimate()
    return est, time.perf_counter() - t0


def run_backend(estimator: Estimator, stream: Iterable[Step],
                observer: Observer | None = None) -> BackendTrace:
    """Run ``estimator`` over ``stream`` to its end (see the module docstring); ``observer``
    is called after every step."""
    it = iter(stream)
    send = getattr(it, "send", None)  # a generator receives each estimate
    steps: list[Step] = []
    estimates: list[Estimate] = []
    times: list[float] = []
    while True:
        try:
            step = next(it) if send is None or not estimates else send(estimates[-1])
        except StopIteration:
            break
        est, dt = timed_step(estimator, step)
        steps.append(step)
        estimates.append(est)
        times.append(dt)
        if observer is not None:
            observer(step, est, dt)
    t0 = time.perf_counter()
    result = estimator.result()
    result.diagnostics["result_time_s"] = time.perf_counter() - t0
    return BackendTrace(steps, estimates, times, result)


def progress_observer(progress) -> Observer | None:
    """An observer advancing a tqdm-like ``progress`` bar by one per step (``None``: none)."""
    if progress is None:
        return None
    return lambda step, est, dt: progress.update(1)


__all__ = ["BackendTrace", "Observer", "progress_observer", "run_backend", "timed_step"]
