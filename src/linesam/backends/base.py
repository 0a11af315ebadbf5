"""The one estimator interface that every back-end implements, and its ``@register`` decorator.

A back-end is created from a validated config section and a :class:`Context` (what the dataset
says about its sensors), consumes :class:`~linesam.steps.Step` objects one at a time,
and reports an :class:`Estimate` after each step and a :class:`Result` at the end. The CLI and
the evaluation only ever talk to this interface, so adding a back-end is registering a class
(and declaring it in :data:`linesam.backends.BUILTIN`).
"""

from __future__ import annotations

import abc
import functools
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection
from linesam.steps import Step


@dataclass(frozen=True)
class Context:
    """What an estimator may know about the dataset before the first step.

    ``clutter_density``: expected clutter lines per step per unit of (rho [m], theta [rad])
    measurement space, as declared by the sensor model (0 if none).
    ``initial_pose`` / ``initial_pose_cov``: the prior on the first pose (map frame).
    """

    clutter_density: float = 0.0
    initial_pose: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    initial_pose_cov: NDArray[np.float64] = field(default_factory=lambda: np.diag([1e-6] * 3))


@dataclass(frozen=True)
class MapEstimate:
    """Map lines in the map frame: ``lines`` (K, 2) normal form, ``covs`` (K, 2, 2) in that
    parameterisation, ``weights`` (K,) (1 for methods without weights), ``ids`` (K,) stable
    identities (-1 where a method has none), ``extents`` (K, 2, 2) the two end points [m, map
    frame] of the observed part of each line, on the line as reported (row ``k`` belongs to
    line ``k``): the extremes along it of the measured segment end points the back-end
    attributed to it. NaN only for a line never measured with finite segment ends; the map
    scores count such a line as representing nothing (:mod:`linesam.metrics.maps`)."""

    lines: NDArray[np.float64]
    covs: NDArray[np.float64]
    weights: NDArray[np.float64]
    ids: NDArray[np.int64]
    extents: NDArray[np.float64]

    def __len__(self) -> int:
        return int(self.lines.shape[0])

    @staticmethod
    def empty() -> MapEstimate:
        return MapEstimate(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros(0),
                           np.zeros(0, dtype=np.int64), np.zeros((0, 2, 2)))


@dataclass(frozen=True)
class Estimate:
    """The estimate after one step. ``pose``/``pose_cov`` are ``None`` for mapping-only methods
    (they use the true pose). ``nis``/``nis_dof``: normalised innovation squared of the step's
    update and its degrees of freedom (2 per associated measurement; ``None``/0 if none).
    ``pose_line_cov`` (K, 3, 2): the cross-covariance of the pose (rows, map frame) with each
    map line (columns: the line's ``(rho, theta)`` in the normal form reported in ``map``), for
    the back-ends whose state holds both (ekf and ukf; submap only at the steps its local map
    is empty, when its state is the global map's); ``None`` where there is none."""

    step: int
    map: MapEstimate
    pose: NDArray[np.float64] | None = None
    pose_cov: NDArray[np.float64] | None = None
    nis: float | None = None
    nis_dof: int = 0
    pose_line_cov: NDArray[np.float64] | None = None


@dataclass
class Result:
    """What a back-end leaves at the end: its final estimate, the trajectory it estimated
    online (N, 3) or ``None``, an optional smoothed trajectory, and free-form diagnostics."""

    final: Estimate
    trajectory: NDArray[np.float64] | None = None
    smoothed_trajectory: NDArray[np.float64] | None = None
    smoothed_covariances: NDArray[np.float64] | None = None  # (N, 3, 3) marginals, if known
    diagnostics: dict[str, Any] = field(default_factory=dict)
    exports: dict[str, str] = field(default_factory=dict)  # file suffix -> text (e.g. graph)


class Estimator(abc.ABC):
    """Base class of every back-end.

    Subclasses set ``name``, ``Config`` (a :class:`ConfigSection`) and ``description``, and
    implement :meth:`step` and :meth:`estimate`; every subclass's :meth:`step` is wrapped so
    that it first calls :meth:`Step.validate` (non-finite input: an ``InputError`` naming the
    step). ``uses_true_pose`` marks mapping-only methods;
    ``baseline`` marks a reference that estimates poses without the sonar (dead reckoning).
    Every back-end reports the observed extents of its lines (:class:`MapEstimate`).
    """

    name: ClassVar[str]
    description: ClassVar[str] = ""
    Config: ClassVar[type[ConfigSection]]
    uses_true_pose: ClassVar[bool] = False
    baseline: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        # every back-end's step() first checks its input (Step.validate): a non-finite number
        # is an InputError naming the step, whichever back-end or caller meets it
        super().__init_subclass__(**kwargs)
        fn = cls.__dict__.get("step")
        if fn is not None and not getattr(fn, "_validates", False):
            cls.step = _validating(fn)

    def __init__(self, config: ConfigSection, context: Context) -> None:
        self.config = config
        self.context = context
        self._trajectory: list[NDArray[np.float64]] = []

    @abc.abstractmethod
    def step(self, step: Step) -> None:
        """Consume one step (prediction with its odometry, then its measurements)."""

    @abc.abstractmethod
    def estimate(self) -> Estimate:
        """The current estimate (after the last consumed step)."""

    def result(self) -> Result:
        """The final result; back-ends that smooth override this."""
        traj = np.array(self._trajectory) if self._trajectory else None
        return Result(self.estimate(), traj)


def _validating(fn):
    """Wrap a back-end's ``step(step)`` so that it calls ``step.validate()`` first."""

    @functools.wraps(fn)
    def step(self, step: Step) -> None:
        step.validate()
        return fn(self, step)

    step._validates = True  # type: ignore[attr-defined]
    return step


_REGISTRY: dict[str, type[Estimator]] = {}


def register(cls: type[Estimator]) -> type[Estimator]:
    """Class decorator: make a back-end available by its ``name`` (the built-ins are also
    declared in :data:`linesam.backends.BUILTIN`, so that their names need no import)."""
    if cls.name in _REGISTRY and _REGISTRY[cls.name] is not cls:
        raise ValueError(f"back-end name {cls.name!r} registered twice")
    _REGISTRY[cls.name] = cls
    return cls
