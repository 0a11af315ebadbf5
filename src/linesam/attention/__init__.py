"""Sonar focus of attention (thesis Ch. 5, Sec. 5.1): where to point the sonar next.

Layer: above the back-ends (reads their :class:`~linesam.backends.Estimate`), below the
evaluation; imports back-ends, steps and geometry only, and never sees the truth.

* :mod:`~linesam.attention.local_map`: the estimate's segments in the predicted vehicle frame;
* :mod:`~linesam.attention.salience`: the salience map and the information weight;
* :mod:`~linesam.attention.policies`: fixed, sweep, random, salience, information (a registry);
* :mod:`~linesam.attention.planning`: ``plan``, a look-ahead over the pan-rate limit that
  maximises the expected entropy reduction of the pose and of the lines;
* :mod:`~linesam.attention.joint`: ``joint``, the look-ahead on the joint pose-line covariance
  with lines visible by ray casting and an exploration value in place of full scans;
* :mod:`~linesam.attention.loop`: the policy's half of the closed loop, a step stream pinged
  where the policy points (the evaluation's run loop runs the back-end on it).
"""

from linesam.attention.joint import JointPlanningPolicy
from linesam.attention.local_map import LocalMap, keep_in_range, local_map
from linesam.attention.loop import Pointing, pointed_steps
from linesam.attention.planning import PlanningPolicy
from linesam.attention.policies import (
    AttentionConfig,
    Decision,
    Policy,
    available_policies,
    create_policy,
    policy_names,
    register_policy,
    strip_truth,
)
from linesam.attention.salience import (
    SalienceMap,
    SensorLimits,
    grid_points,
    pose_information,
    salience_map,
)

__all__ = [
    "AttentionConfig",
    "Decision",
    "JointPlanningPolicy",
    "LocalMap",
    "PlanningPolicy",
    "Pointing",
    "Policy",
    "SalienceMap",
    "SensorLimits",
    "available_policies",
    "create_policy",
    "grid_points",
    "keep_in_range",
    "local_map",
    "pointed_steps",
    "policy_names",
    "pose_information",
    "register_policy",
    "salience_map",
    "strip_truth",
]
