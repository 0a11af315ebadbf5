"""The one run loop (linesam.evaluation.runner): timing, observer, closed-loop streams."""

from __future__ import annotations

import time

import numpy as np
import pytest

from linesam.backends import Context, Estimate, Estimator, MapEstimate, Result
from linesam.datasets.arena import ArenaConfig, PathConfig, make_arena
from linesam.evaluation.runner import run_backend, timed_step

STEP_S, ESTIMATE_S, RESULT_S = 0.01, 0.02, 0.05


class _Slow(Estimator):
    """A back-end whose step(), estimate() and result() each sleep a known time."""

    name = "slow-test"

    def __init__(self) -> None:
        super().__init__(None, Context())
        self.seen: list[int] = []

    def step(self, step) -> None:
        time.sleep(STEP_S)
        self.seen.append(step.index)

    def estimate(self) -> Estimate:
        time.sleep(ESTIMATE_S)
        return Estimate(self.seen[-1] if self.seen else -1, MapEstimate.empty(), np.zeros(3),
                        np.eye(3))

    def result(self) -> Result:
        time.sleep(RESULT_S)
        return Result(self.estimate())


@pytest.fixture(scope="module")
def steps():
    cfg = ArenaConfig(path=PathConfig(steps=6))
    return make_arena(cfg, np.random.SeedSequence(3)).steps


def test_each_step_time_covers_step_and_estimate(steps):
    trace = run_backend(_Slow(), steps)
    assert len(trace.times) == len(steps)
    assert min(trace.times) >= STEP_S + ESTIMATE_S
    # result() is timed apart, once, and not inside any step's time
    assert trace.result.diagnostics["result_time_s"] >= RESULT_S
    assert [e.step for e in trace.estimates] == [s.index for s in steps]
    est, dt = timed_step(_Slow(), steps[0])
    assert est.step == steps[0].index and dt >= STEP_S + ESTIMATE_S


def test_the_observer_sees_every_step_in_order(steps):
    seen = []
    trace = run_backend(_Slow(), iter(steps), lambda st, e, dt: seen.append((st, e, dt)))
    assert [s for s, _, _ in seen] == list(steps) == trace.steps
    assert [e for _, e, _ in seen] == trace.estimates
    assert [dt for _, _, dt in seen] == trace.times


def test_a_generator_stream_receives_every_estimate(steps):
    received = []

    def closed_loop():
        for st in steps:
            est = yield st
            received.append(est)

    trace = run_backend(_Slow(), closed_loop())
    assert len(received) == len(steps)  # the last estimate too, before the stream ends
    assert all(a is b for a, b in zip(received, trace.estimates, strict=True))


def test_an_empty_stream_still_gives_a_result():
    trace = run_backend(_Slow(), [])
    assert trace.steps == [] and trace.times == []
    assert trace.result.final.step == -1


def test_create_loads_the_lazily_imported_numerics_before_any_timed_step():
    # the back-ends import scipy where they use it (fast CLI start); a first step that paid the
    # import (about 2 s) would inflate every mean time per step of short runs
    import subprocess
    import sys

    code = ("import sys\nfrom linesam.backends import LAZY_NUMERICS, Context, create\n"
            "create('kf', {}, Context())\n"
            "print(all(m in sys.modules for m in LAZY_NUMERICS))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout.strip()
    assert out == "True"
