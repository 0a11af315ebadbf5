"""The policy's half of the closed loop: a step stream whose pings point where a policy says.

Per step ``k``: the policy predicts the pose of ping ``k`` from the estimate after step
``k - 1`` and step ``k``'s odometry and chooses the pan; the simulator pings with that pan and
the stream yields the step; the back-end's estimate after it is sent back into the stream
(``generator.send``, as :func:`linesam.evaluation.runner.run_backend` does), and the policy
observes the step *with the truth removed* (:func:`~linesam.attention.policies.strip_truth`)
and that estimate before it chooses the next pan. The back-end itself is run (and timed) by
the evaluation's run loop, not here.
The simulator is any object with ``done``, ``odometry`` (of the next step) and ``step(pan)``
(e.g. :class:`linesam.datasets.arena.ArenaSimulator`), and optionally ``planned_motion(H)``:
the vehicle's commanded motion of the coming steps (what its planner and controller know, not
a sensor reading; :data:`~linesam.attention.policies.PlanSource`), which is handed to the
policy with the odometry (a policy reads it only with ``[attention] motion = "plan"`` or
"auto"). This module imports no dataset: the data flow is simulator -> loop -> policy.
"""

from __future__ import annotations

import time
from collections.abc import Generator
from dataclasses import dataclass, field
from typing import Protocol

from linesam.attention.policies import Decision, PlanSource, Policy, strip_truth
from linesam.backends.base import Estimate
from linesam.steps import Odometry, Step


class SteppedSimulator(Protocol):
    """What the loop needs of a simulator; it may also offer ``planned_motion`` (a
    :data:`~linesam.attention.policies.PlanSource`, see the module docstring), looked up with
    :func:`plan_source` since a protocol cannot declare an optional method."""

    @property
    def done(self) -> bool: ...

    @property
    def odometry(self) -> Odometry | None: ...

    def step(self, pan: float | None = None) -> Step: ...


@dataclass
class Pointing:
    """What the policy did in a closed-loop run: its time per step [s], the pan of each ping
    [rad, vehicle frame], its mode per step and the decisions kept at the requested steps."""

    policy_times: list[float] = field(default_factory=list)
    pans: list[float] = field(default_factory=list)
    modes: list[str] = field(default_factory=list)
    decisions: dict[int, Decision] = field(default_factory=dict)


def plan_source(sim: SteppedSimulator) -> PlanSource | None:
    """The simulator's ``planned_motion`` if it declares one, else ``None``."""
    plan = getattr(sim, "planned_motion", None)
    return plan if callable(plan) else None


def pointed_steps(sim: SteppedSimulator, policy: Policy, record: Pointing,
                  keep_decisions: tuple[int, ...] = ()) -> Generator[Step, Estimate, None]:
    """The simulator's steps to its end, each pinged where ``policy`` chooses (see the module
    docstring); every step's estimate must be sent back. ``record`` is filled on the way."""
    plan = plan_source(sim)
    while not sim.done:
        t0 = time.perf_counter()
        pan = policy.choose(sim.odometry, plan)
        record.policy_times.append(time.perf_counter() - t0)
        step = sim.step(pan)
        step.validate()
        est = yield step
        if est is None:
            raise ValueError("pointed_steps: send each step's estimate back (generator.send)")
        policy.observe(strip_truth(step), est)
        record.pans.append(pan)
        record.modes.append(policy.last.mode if policy.last is not None else "")
        if step.index in keep_decisions and policy.last is not None:
            record.decisions[step.index] = policy.last


__all__ = ["Pointing", "SteppedSimulator", "plan_source", "pointed_steps"]
