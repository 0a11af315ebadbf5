"""Where to point the sonar: policies behind one small interface, and their registry.

A policy chooses the pan [rad, relative to the vehicle x axis] of the next ping from what an
estimator reports, never from the truth: :meth:`Policy.observe` receives each step with its
ground truth removed (:func:`strip_truth`) and the back-end's :class:`Estimate` after it;
:meth:`Policy.choose` receives the odometry of the coming step (known before the ping) and
returns the pan. Every policy makes exactly one ping per step, of the same beams over the same
field of view (the *equal ping budget*): a policy only decides where that ping looks.

* ``fixed``: the passive baseline, always ``fixed_pan`` (forward);
* ``sweep``: continuous scanning, the pan advances by ``min(fov, pan rate)`` each step
  (bouncing between the pan limits when the head cannot turn round);
* ``random``: uniform over the pans reachable within one step;
* ``salience``: points at the most salient grid point of :mod:`linesam.attention.salience`,
  turning at most the pan rate per step;
* ``information``: the same with each segment weighted by its expected pose information.

The attentive policies (salience, information, plan) ask for a deliberate full scan (a sweep
of ``ceil(2 pi / fov)`` pings, within the same budget) when the local map is empty, when
nothing in it is salient, or when its segments cover less than ``min_coverage`` of the
bearings around the vehicle (at most once every ``ceil(n_scan / max_scan_fraction)`` steps).
Their defaults are per policy (:class:`AttentionConfig`), tuned on tuning seeds.
"""

from __future__ import annotations

import abc
import dataclasses
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Annotated, ClassVar, Literal

import numpy as np
from numpy.typing import NDArray

from linesam.attention.local_map import LocalMap, clip_to_circle, local_map
from linesam.attention.salience import (
    SalienceMap,
    SensorLimits,
    grid_points,
    pan_step,
    pose_information,
    salience_map,
)
from linesam.backends.base import Estimate
from linesam.config import ConfigSection, Range, Tunable
from linesam.errors import ConfigError
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import compose
from linesam.steps import LineMeasurements, Odometry, Step

#: the policies that read ``sigma_d`` (the salience map's distance weight; ``plan`` does not),
#: and those that read ``overlap_length`` and the full-scan rule (Tunable ``policies``)
_SALIENCE = ("salience", "information")
_ATTENTIVE = (*_SALIENCE, "plan")


@dataclass(frozen=True)
class AttentionConfig(ConfigSection):
    """Policy settings (``[attention]``); angles in degrees, distances in metres.

    ``grid_spacing`` g_s; ``pan_limit_deg`` (180: continuous rotation); ``pan_rate_deg`` per
    step; ``overlap_length`` l_0 and ``sigma_d`` of the weights; ``fixed_pan_deg`` of the
    passive baseline; full-scan rule ``min_coverage`` (fraction of bearings),
    ``rescan_interval`` (steps, a minimum; default 1: no floor beyond the next rule) and
    ``max_scan_fraction``: a new full scan starts at least ``ceil(n_scan / max_scan_fraction)``
    steps after the last one, ``n_scan`` the pings one full scan takes with this sensor (4 at
    90 deg fov and pan rate, 12 at 30 deg), so at most that share of the pings goes to coverage
    rescans whatever the sensor (at 30 deg a fixed 10-step interval had the attentive policies
    scanning on every ping, 49.8 of 50 on tuning seeds 100000-100019, identical to the sweep).
    Planning (``plan``, ``joint``): ``horizon`` (steps looked ahead) and ``map_weight`` (nats
    of a line's entropy against nats of the pose's); ``explore_weight`` (``joint``: nats of a
    ping along fully stale bearings where the map knows nothing, :mod:`linesam.attention.joint`);
    ``explore`` (``joint``): the staleness kept per map-frame bearing bin ("bearings") or per
    map-frame cell ("coverage", :mod:`linesam.attention.coverage`).
    ``motion`` (``plan``, ``joint``): the relative motion the look-ahead assumes after the
    coming step: "odometry" repeats the coming step's odometry; "plan" takes the vehicle's
    commanded motion of the coming steps when the simulator declares it (:data:`PlanSource`,
    ``planned_motion`` of :class:`~linesam.attention.loop.SteppedSimulator`), and the odometry
    repeated, with a warning, when it does not (:meth:`Policy.planned_motion`); "auto" (joint's
    default) the plan where the simulator declares one and the odometry repeated, without a
    warning, where it does not (the marina's sector simulator). Either way the look-ahead
    starts from the estimated pose.

    **Per-policy defaults.** ``overlap_length``, ``sigma_d``, ``min_coverage``,
    ``max_scan_fraction``, ``horizon``, ``map_weight``, ``explore_weight``, ``motion`` and
    ``explore`` left
    unset (None) take the reading
    policy's default (:meth:`for_policy`: :data:`POLICY_DEFAULTS`, else
    :data:`SHARED_DEFAULTS`); a value set in ``[attention]`` applies to every policy.
    ``salience`` and ``information`` read tuned values: ``linesam tune --policy`` (8 trials of
    seeded TPE, sampler seed 0, trial 0 the shared defaults) on arena tuning seeds
    100000-100019 with the EKF, 50 steps, 90 deg sonar, objective mean ATE [m] + 1 m per wall
    of mean walls found below ``fixed``'s; its best trial (4, the same values for both)
    scored 0.1839 (salience) and 0.1837 (information) against 0.1936 and 0.1858 of the shared
    defaults (``docs/results-tuning-attention.md``). ``plan``'s best trial was the shared
    defaults (0.1787), which it keeps. The shared defaults' origins: ``min_coverage`` 0.8 with a
    10-step interval (which ``max_scan_fraction`` 0.4 gives at 90 deg) was chosen on arena
    seeds 0-59 by walls found (with 0.25 and 20 the arc side never entered the local map);
    ``overlap_length`` 2 m (the support a line fit needs), ``sigma_d`` 1 m, ``horizon`` 3 and
    ``map_weight`` 1 were set a priori (the thesis fixes the weights, not their values).
    """

    grid_spacing: Annotated[float, Range(0.01, 100.0)] = 0.5
    pan_limit_deg: Annotated[float, Range(0.0, 180.0)] = 180.0
    pan_rate_deg: Annotated[float, Range(0.1, 360.0)] = 90.0
    # None: the policy's own default (POLICY_DEFAULTS, else SHARED_DEFAULTS)
    overlap_length: Annotated[float, Range(1e-3, 1000.0),
                              Tunable(0.5, 8.0, "log", policies=_ATTENTIVE)] | None = None
    sigma_d: Annotated[float, Range(1e-3, 1000.0),
                       Tunable(0.25, 4.0, "log", policies=_SALIENCE)] | None = None
    fixed_pan_deg: Annotated[float, Range(-180.0, 180.0)] = 0.0
    min_coverage: Annotated[float, Range(0.0, 1.0),
                            Tunable(0.2, 1.0, policies=_ATTENTIVE)] | None = None
    rescan_interval: Annotated[int, Range(1, 1_000_000)] = 1
    max_scan_fraction: Annotated[float, Range(0.01, 1.0),
                                 Tunable(0.1, 0.8, policies=_ATTENTIVE)] | None = None
    horizon: Annotated[int, Range(1, 10), Tunable(1, 5, policies=("plan",))] | None = None
    map_weight: Annotated[float, Range(0.0, 100.0),
                          Tunable(0.0, 4.0, policies=("plan", "joint"))] | None = None
    explore_weight: Annotated[float, Range(0.0, 1000.0),
                              Tunable(0.1, 10.0, "log", policies=("joint",))] | None = None
    motion: Literal["odometry", "plan", "auto"] | None = None
    explore: Literal["bearings", "coverage"] | None = None

    def validate(self, where: str) -> None:
        if abs(self.fixed_pan_deg) > self.pan_limit_deg:
            raise ConfigError(f"{where}.fixed_pan_deg {self.fixed_pan_deg} is beyond "
                              f"pan_limit_deg {self.pan_limit_deg}")

    def for_policy(self, name: str) -> AttentionConfig:
        """This configuration as policy ``name`` reads it: every field left unset (None)
        replaced by the policy's default (:data:`POLICY_DEFAULTS`, else
        :data:`SHARED_DEFAULTS`)."""
        own = POLICY_DEFAULTS.get(name, {})
        return dataclasses.replace(self, **{k: own.get(k, v) for k, v in SHARED_DEFAULTS.items()
                                            if getattr(self, k) is None})


#: the defaults of the per-policy fields of :class:`AttentionConfig` that a policy without an
#: entry in :data:`POLICY_DEFAULTS` reads (module docstring: where they come from)
SHARED_DEFAULTS: dict[str, float | int | str] = {
    "overlap_length": 2.0, "sigma_d": 1.0, "min_coverage": 0.8, "max_scan_fraction": 0.4,
    "horizon": 3, "map_weight": 1.0, "explore_weight": 1.0, "motion": "odometry",
    "explore": "bearings"}

#: per attentive policy, its defaults that differ from :data:`SHARED_DEFAULTS`: the best trial
#: of ``linesam tune --policy`` on arena tuning seeds 100000-100019 where it beat the shared
#: defaults there (:class:`AttentionConfig`); ``plan`` kept the shared ones
_TUNED_SALIENCE: dict[str, float | int | str] = {
    "overlap_length": 7.301127915259496, "sigma_d": 1.1399171694513264,
    "min_coverage": 0.9781474879719074, "max_scan_fraction": 0.6003711955720553}
#: ``joint`` (:mod:`linesam.attention.joint`): a small grid on the narrow-sector arena
#: (``docs/attention-narrow.toml``) tuning seeds 100000-100019, EKF, 50 steps, by median ATE
#: [m] (sweep 0.266) and mean walls found (sweep 4.95): explore_weight 0.3 / 1 / 3 / 10 with
#: map_weight 0 gave 0.292 / 0.245 / 0.245 / 0.284 m and 4.30 / 4.50 / 4.90 / 4.90 walls;
#: map_weight 0.3 (at 3) 0.246 m, 4.90; horizon 10 (at 3) 0.244 m, 4.75; the horizon stays
#: the shared 3 (extended to reach_steps, 7 at 30 deg per step). motion "auto" (the
#: simulator's commanded motion, as "plan"; the odometry repeated where none is declared): on
#: tuning seeds 100000-100039 (scripts/diag_attention_ceiling.py) median ATE 0.246 m = 0.89x
#: the sweep's 0.276, "odometry" 0.255 = 0.92x, the true future motion (joint_truepose) 0.249
#: = 0.90x. explore "bearings" stays the default: on tuning seeds 100000-100119
#: (scripts/diag_attention_ceiling.py) "coverage" with explore_weight 3 gave median ATE 0.241 m
#: = 0.91x the sweep's 0.265 (bins 0.225 = 0.85x; coverage against bins p 0.12), walls fewer
#: than the sweep's on 7 seeds and more on 13 (bins 19 and 10); explore_weight 10 (100000-100039)
#: 0.272 m; explore_weight 1 (100040-100119) 0.220 m = 0.87x the sweep's 0.254, but mean walls
#: 4.05 against the sweep's 4.86
_JOINT: dict[str, float | int | str] = {"map_weight": 0.0, "explore_weight": 3.0,
                                       "motion": "auto"}
POLICY_DEFAULTS: dict[str, dict[str, float | int | str]] = {
    "salience": _TUNED_SALIENCE, "information": _TUNED_SALIENCE, "joint": _JOINT}


#: the vehicle's commanded motion of the coming steps, as a simulator declares it
#: (:class:`~linesam.attention.loop.SteppedSimulator`): ``plan(H)`` -> up to ``H`` odometry-like
#: entries, the first for the coming step (the interval of its odometry), each with the
#: commanded relative motion (vehicle frame of the step's start) and the covariance the
#: odometry of that step will have; fewer near the end of the run
PlanSource = Callable[[int], Sequence[Odometry]]


def strip_truth(step: Step) -> Step:
    """The step as a policy may see it: no true pose, no map-frame measurements (they were
    made with the true pose), no truth ids."""
    m = step.measurements
    return dataclasses.replace(
        step, true_pose=None,
        measurements=LineMeasurements(m.z_vehicle, m.R_vehicle, m.segments_vehicle))


@dataclass
class Decision:
    """One choice: the pan [rad], the mode ("fixed", "scan", "salience", ...), the predicted
    pose (map frame), and for the attentive policies the local map and salience map used."""

    pan: float
    mode: str
    pose: NDArray[np.float64]
    local_map: LocalMap | None = None
    salience: SalienceMap | None = None


class Policy(abc.ABC):
    """Base class: keeps the estimate, the predicted pose and the current pan."""

    name: ClassVar[str]
    description: ClassVar[str] = ""
    #: chooses where to look from the estimate (the goals of the reports are checked for it)
    attentive: ClassVar[bool] = False

    def __init__(self, cfg: AttentionConfig, limits: SensorLimits, meas_cov: NDArray,
                 initial_pose: NDArray, rng: np.random.Generator) -> None:
        self.cfg = cfg.for_policy(self.name)  # the policy's own defaults where cfg sets none
        self.limits = limits
        self.meas_cov = np.asarray(meas_cov, float)
        self.rng = rng
        self.pan = float(np.deg2rad(cfg.fixed_pan_deg))
        self.estimate: Estimate | None = None
        self._pose = np.asarray(initial_pose, float).copy()
        self.k = 0
        self.last: Decision | None = None
        self._plan: PlanSource | None = None
        self._warned_no_plan = False

    def base_pose(self) -> NDArray[np.float64]:
        """The estimated pose after the last step (map frame; the initial pose before any)."""
        e = self.estimate
        return (self._pose if e is None or e.pose is None else np.asarray(e.pose, float)).copy()

    def predicted_pose(self, odometry: Odometry | None) -> NDArray[np.float64]:
        """The estimated pose composed with the coming step's odometry (map frame)."""
        base = self.base_pose()
        return base if odometry is None else compose(base, odometry.delta)

    def planned_motion(self, H: int) -> list[Odometry] | None:
        """The commanded motion of the coming ``H`` steps (:data:`PlanSource`) when the config
        asks for it (``motion = "plan"``) and the simulator declared a plan, else ``None``.
        With ``motion = "plan"`` on a simulator that declares none (the marina's sector
        simulator) the look-ahead falls back to the coming odometry repeated and a
        ``UserWarning`` says so, once per policy; ``motion = "auto"`` falls back silently."""
        if self.cfg.motion not in ("plan", "auto"):
            return None
        if self._plan is None:
            if self.cfg.motion == "plan" and not self._warned_no_plan:
                self._warned_no_plan = True
                warnings.warn(f"attention.motion = 'plan' but the simulator declares no "
                              f"planned_motion: {self.name} repeats the coming odometry",
                              UserWarning, stacklevel=2)
            return None
        return list(self._plan(H))[:H] or None

    def observe(self, step: Step, estimate: Estimate) -> None:
        """Take in the step just measured (truth removed) and the estimate after it."""
        if step.true_pose is not None or step.measurements.truth_id is not None:
            raise ValueError("a policy must not see the truth: pass strip_truth(step)")
        self.estimate = estimate
        if estimate.pose is not None:
            self._pose = np.asarray(estimate.pose, float)

    def choose(self, odometry: Odometry | None, plan: PlanSource | None = None) -> float:
        """The pan [rad] of the coming step's ping; ``plan``: the simulator's commanded motion
        of the coming steps, if it declares one (read by :meth:`planned_motion`)."""
        self._plan = plan
        d = self._decide(self.predicted_pose(odometry))
        self.pan = self._clip(d.pan)
        d.pan = self.pan
        self.last = d
        self.k += 1
        return self.pan

    @abc.abstractmethod
    def _decide(self, pose: NDArray) -> Decision: ...

    def _clip(self, target: float) -> float:
        """Move towards ``target`` by at most the pan rate, inside the pan limits."""
        lim = self.limits
        move = float(np.clip(pan_step(lim, self.pan, target), -lim.pan_rate, lim.pan_rate))
        new = self.pan + move
        if lim.continuous:
            return float(wrap_angle(new))
        return float(np.clip(new, -lim.pan_limit, lim.pan_limit))


class FixedPolicy(Policy):
    name = "fixed"
    description = "passive baseline: always the fixed pan (forward)"

    def _decide(self, pose):
        return Decision(float(np.deg2rad(self.cfg.fixed_pan_deg)), "fixed", pose)


class _Scanner:
    """Sweep state: advance by min(fov, rate) per step, bouncing at the pan limits."""

    def __init__(self) -> None:
        self.direction = 1.0

    def next(self, policy: Policy) -> float:
        lim = policy.limits
        inc = min(lim.fov, lim.pan_rate)
        if lim.continuous:
            return float(wrap_angle(policy.pan + inc))
        nxt = policy.pan + self.direction * inc
        if abs(nxt) > lim.pan_limit:
            self.direction = -self.direction
            nxt = policy.pan + self.direction * inc
        return float(np.clip(nxt, -lim.pan_limit, lim.pan_limit))


class SweepPolicy(Policy):
    name = "sweep"
    description = "continuous scanning: the pan advances by one field of view per step"

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._scan = _Scanner()

    def _decide(self, pose):
        return Decision(self._scan.next(self), "sweep", pose)


class RandomPolicy(Policy):
    name = "random"
    description = "a pan drawn uniformly among those reachable within one step"

    def _decide(self, pose):
        lim = self.limits
        if lim.continuous and lim.pan_rate >= np.pi:
            return Decision(float(self.rng.uniform(-np.pi, np.pi)), "random", pose)
        lo, hi = self.pan - lim.pan_rate, self.pan + lim.pan_rate
        if not lim.continuous:
            lo, hi = max(lo, -lim.pan_limit), min(hi, lim.pan_limit)
        return Decision(float(self.rng.uniform(lo, hi)), "random", pose)


class SaliencePolicy(Policy):
    name = "salience"
    description = "point at the most salient grid point (thesis Sec. 5.1), within the pan rate"
    attentive = True

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.points = grid_points(self.cfg.grid_spacing, self.limits.max_range)
        self._scan = _Scanner()
        self._scan_left = 0
        self._last_scan = -10**9

    def segment_gain(self, lmap: LocalMap) -> NDArray | None:
        return None

    def coverage(self, lmap: LocalMap, bins: int = 72) -> float:
        """Fraction of the bearings around the vehicle (``bins`` sectors) on which some local
        map segment lies within range."""
        seg, ok = clip_to_circle(lmap.segments, self.limits.max_range)
        if not np.any(ok):
            return 0.0
        b = 2 * np.pi * (np.arange(bins) + 0.5) / bins - np.pi
        seg = seg[ok]
        a0 = np.arctan2(seg[:, 0, 1], seg[:, 0, 0])
        span = wrap_angle(np.arctan2(seg[:, 1, 1], seg[:, 1, 0]) - a0)
        rel = wrap_angle(b[:, None] - a0[None, :])
        rel_s = np.where(span[None, :] >= 0, rel, -rel)
        inside = (rel_s >= 0) & (rel_s <= np.abs(span)[None, :])
        return float(np.mean(np.any(inside, axis=1)))

    def _decide(self, pose):
        lmap = local_map(self.estimate, pose, self.limits.max_range)
        if self._scan_left > 0:
            self._scan_left -= 1
            return Decision(self._scan.next(self), "scan", pose, lmap)
        sal = salience_map(self.points, lmap, self.limits, self.pan, self.cfg.overlap_length,
                           self.cfg.sigma_d, self.segment_gain(lmap))
        best = sal.best()
        if self.segment_gain is not SaliencePolicy.segment_gain and best < 0 and len(lmap):
            sal = salience_map(self.points, lmap, self.limits, self.pan,
                               self.cfg.overlap_length, self.cfg.sigma_d)  # no information
            best = sal.best()
        if self._full_scan_due(best >= 0, lmap):
            return self._start_scan(pose, lmap, sal)
        return Decision(float(sal.bearing[best]), self.name, pose, lmap, sal)

    def scan_length(self) -> int:
        """Pings of one deliberate full scan with this sensor."""
        lim = self.limits
        inc = min(lim.fov, lim.pan_rate)
        if lim.continuous:
            return int(np.ceil(2 * np.pi / inc - 1e-9))
        return int(np.ceil(2 * lim.pan_limit / inc)) + 1

    def rescan_interval(self) -> int:
        """Steps from one coverage-triggered full scan to the next, at least (see the config)."""
        return max(self.cfg.rescan_interval,
                   int(np.ceil(self.scan_length() / self.cfg.max_scan_fraction - 1e-9)))

    def _full_scan_due(self, anything_salient: bool, lmap: LocalMap) -> bool:
        if not anything_salient:
            return True
        # the coverage only when a rescan may start (it costs ~1/3 of plan's step)
        return (self.cfg.min_coverage > 0 and self.k - self._last_scan >= self.rescan_interval()
                and self.coverage(lmap) < self.cfg.min_coverage)

    def _start_scan(self, pose: NDArray, lmap: LocalMap, sal: SalienceMap | None) -> Decision:
        self._scan_left = self.scan_length() - 1
        self._last_scan = self.k
        return Decision(self._scan.next(self), "scan", pose, lmap, sal)


class InformationPolicy(SaliencePolicy):
    name = "information"
    description = ("salience with each segment weighted by the expected reduction of the pose "
                   "covariance's log-determinant from observing it")

    def segment_gain(self, lmap: LocalMap) -> NDArray | None:
        e = self.estimate
        if e is None or e.pose_cov is None or len(lmap) == 0:
            return None
        return pose_information(lmap.pose, e.pose_cov, lmap.lines_map, lmap.covs,
                                self.meas_cov)


_POLICIES: dict[str, type[Policy]] = {}


def register_policy(cls: type[Policy]) -> type[Policy]:
    """Make a policy available by its ``name``."""
    if cls.name in _POLICIES and _POLICIES[cls.name] is not cls:
        raise ValueError(f"policy name {cls.name!r} registered twice")
    _POLICIES[cls.name] = cls
    return cls


for _cls in (FixedPolicy, SweepPolicy, RandomPolicy, SaliencePolicy, InformationPolicy):
    register_policy(_cls)


def is_attentive(name: str) -> bool:
    """Whether the registered policy ``name`` chooses where to look from the estimate."""
    cls = _POLICIES.get(name)
    return bool(cls is not None and cls.attentive)


def available_policies() -> list[str]:
    """Registered policy names, in registration order (``fixed`` first: the baseline)."""
    return list(_POLICIES)


def create_policy(name: str, cfg: AttentionConfig, limits: SensorLimits, meas_cov: NDArray,
                  initial_pose: NDArray, rng: np.random.Generator) -> Policy:
    try:
        cls = _POLICIES[name]
    except KeyError:
        raise ConfigError(f"unknown policy {name!r} (available: "
                          f"{', '.join(_POLICIES)})") from None
    return cls(cfg, limits, meas_cov, initial_pose, rng)


__all__ = ["AttentionConfig", "Decision", "PlanSource", "Policy", "available_policies",
           "create_policy", "is_attentive", "register_policy", "strip_truth"]


def policy_names(text: str | None) -> list[str]:
    """``--policies``: comma-separated registered names (default: all); ``fixed`` is always
    run (the baseline of the paired comparisons) and put first."""
    names = available_policies() if text is None else \
        [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise ConfigError("--policies needs at least one name")
    for n in names:
        if n not in available_policies():
            raise ConfigError(f"unknown policy {n!r} (available: "
                              f"{', '.join(available_policies())})")
    if len(set(names)) != len(names):
        raise ConfigError(f"--policies {text!r} names a policy twice")
    return ["fixed", *[n for n in names if n != "fixed"]]
