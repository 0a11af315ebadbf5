"""The step model: what every dataset produces and every estimator consumes.

A :class:`Scenario` is a time-ordered list of :class:`Step` objects plus what is known of the
ground truth. A step carries the odometry since the previous step, the line measurements taken
at the step's pose and, when known, the true pose. Frames and units follow
:mod:`linesam.geometry`: metres, radians, poses ``(x, y, psi)`` in the map frame, lines
``(rho, theta)`` in normal form.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from linesam.errors import InputError
from linesam.geometry.footprint import SensorView
from linesam.geometry.segments import Arc, segment_lines


@dataclass(frozen=True)
class Odometry:
    """Motion since the previous step, in the previous vehicle frame: ``(dx, dy, dpsi)``.

    ``cov`` is its 3x3 covariance (m^2, rad^2).
    """

    delta: NDArray[np.float64]
    cov: NDArray[np.float64]


@dataclass(frozen=True)
class LineMeasurements:
    """The line measurements of one step (M lines; M may be 0).

    ``z_vehicle`` (M, 2) and ``R_vehicle`` (M, 2, 2): lines in the vehicle frame, normal form.
    ``z_map`` and ``R_map``: the same measurements taken to the map frame with the true pose
    (``None`` when the pose is not known, e.g. real data). ``segments_vehicle`` (M, 2, 2): the
    observed end points in the vehicle frame (NaN where unknown, e.g. clutter).
    ``truth_id`` (M,): index of the ground-truth landmark that produced each line, -1 for
    clutter; for evaluation and debugging only, never used by an estimator.
    ``R_joint`` (2M, 2M) or ``None``: the joint covariance of the step's vehicle-frame lines
    (rows ``2i, 2i + 1`` are line ``i``), when they share an error (a scanning sonar's motion
    correction); its diagonal blocks equal ``R_vehicle``. ``None``: independent lines.
    """

    z_vehicle: NDArray[np.float64]
    R_vehicle: NDArray[np.float64]
    segments_vehicle: NDArray[np.float64]
    z_map: NDArray[np.float64] | None = None
    R_map: NDArray[np.float64] | None = None
    truth_id: NDArray[np.int64] | None = None
    R_joint: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.z_vehicle.shape[0])

    @staticmethod
    def empty(with_map: bool = True) -> LineMeasurements:
        z = np.zeros((0, 2))
        r = np.zeros((0, 2, 2))
        return LineMeasurements(
            z, r, np.zeros((0, 2, 2)), z.copy() if with_map else None,
            r.copy() if with_map else None, np.zeros(0, dtype=np.int64),
        )


@dataclass(frozen=True)
class SweptView(SensorView):
    """A scanning sonar's view of one step. ``pan``/``fov``: the sector (vehicle frame) in which
    the head *completed* sweeping since the previous step (the beams of this step, shifted back
    by the front-end's acceptance margin): a line whose seen part ends there is extracted at
    this step. ``direction``: +1 head turning anticlockwise, -1 clockwise. ``lookahead`` [rad]:
    the sector after it in which a line still being swept would show. ``buffer`` [rad]: the
    sector behind the end of ``pan + fov / 2`` whose returns the front-end holds. ``min_span``
    [rad]: the least head rotation over which a line must be seen to be extracted (the
    extractor's minimum votes, one per beam)."""

    direction: float = 1.0
    lookahead: float = 2.0 * np.pi / 3.0
    buffer: float = np.pi
    min_span: float = 0.0


@dataclass(frozen=True)
class Step:
    """One time step. ``odometry`` is ``None`` for the first step."""

    index: int
    time: float
    odometry: Odometry | None
    measurements: LineMeasurements
    view: SensorView | None = None
    true_pose: NDArray[np.float64] | None = None
    heading: tuple[float, float] | None = None  # compass (psi [rad], std [rad]) if any

    def validate(self) -> None:
        """Raise :class:`InputError` naming this step when any number is non-finite or a
        covariance (odometry, line measurements) is not symmetric positive semi-definite."""
        checks: dict[str, Any] = {"time": self.time}
        if self.odometry is not None:
            checks["odometry.delta"] = self.odometry.delta
            checks["odometry.cov"] = self.odometry.cov
        m = self.measurements
        checks["measurements.z_vehicle"] = m.z_vehicle
        checks["measurements.R_vehicle"] = m.R_vehicle
        if m.R_joint is not None:
            checks["measurements.R_joint"] = m.R_joint
        if m.z_map is not None:
            checks["measurements.z_map"] = m.z_map
            checks["measurements.R_map"] = m.R_map
        if self.true_pose is not None:
            checks["true_pose"] = self.true_pose
        for name, value in checks.items():
            if not np.all(np.isfinite(np.asarray(value, dtype=float))):
                raise InputError(f"step {self.index}: non-finite value in {name}")
        for name in ("odometry.cov", "measurements.R_vehicle", "measurements.R_map"):
            if name in checks and not _symmetric_psd(checks[name]):
                raise InputError(f"step {self.index}: {name} is not a symmetric positive "
                                 "semi-definite covariance")


def _symmetric_psd(cov: Any, rtol: float = 1e-9) -> bool:
    """True when every matrix of ``cov`` (..., n, n) is symmetric and PSD up to ``rtol`` of
    its largest entry (rounding of a computed covariance such as ``J R J^T`` passes)."""
    c = np.asarray(cov, dtype=float)
    if c.size == 0:
        return True
    scale = np.maximum(np.abs(c).max(axis=(-2, -1)), 1e-300)
    ct = np.swapaxes(c, -1, -2)
    if np.any(np.abs(c - ct).max(axis=(-2, -1)) > rtol * scale):
        return False
    return bool(np.all(np.linalg.eigvalsh(0.5 * (c + ct)).min(axis=-1) >= -rtol * scale))


@dataclass(frozen=True)
class Landmark:
    """A ground-truth landmark: a straight wall (``segment`` (2, 2)) or an arc."""

    index: int  # 1-based, as in the thesis's figures
    name: str
    segment: NDArray[np.float64] | None = None
    arc: Arc | None = None

    @property
    def is_arc(self) -> bool:
        return self.arc is not None

    def line(self) -> NDArray[np.float64]:
        """The normal-form map line of a straight wall (arcs have no single line)."""
        if self.segment is None:
            raise ValueError(f"landmark {self.index} is an arc: use closest_line()")
        return segment_lines(self.segment)

    def closest_line(self, lines: NDArray, h: float, local: bool = False
                     ) -> tuple[NDArray, NDArray]:
        """The landmark's line closest in ``d_h`` to each of ``lines`` (the arc: its closest
        tangent) and that distance. ``local``: for a wall, measure ``d_h`` with both lines
        written in a frame at the wall's midpoint (same axes), so that an angular error is not
        amplified into a rho error by the distance of the wall from the map origin."""
        from linesam.geometry.lines import d_h

        if self.arc is not None:
            return self.arc.closest_tangent(lines, h)
        ln = np.broadcast_to(self.line(), np.shape(lines)).copy()
        if local:
            mid = self.segment.mean(axis=0)

            def shift(a):
                a = np.array(a, dtype=float, copy=True)
                a[..., 0] -= mid[0] * np.cos(a[..., 1]) + mid[1] * np.sin(a[..., 1])
                return a

            return ln, d_h(shift(lines), shift(ln), h)
        return ln, d_h(lines, ln, h)


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth landmarks (walls and arcs) of a scenario, in the map frame."""

    landmarks: tuple[Landmark, ...]

    def distance_matrix(self, lines: NDArray, h: float, local: bool = False
                        ) -> NDArray[np.float64]:
        """``d_h`` from each of ``lines`` (N, 2) to each landmark (arc: closest tangent): (N, L);
        ``local``: see :meth:`Landmark.closest_line`."""
        lines = np.asarray(lines, dtype=float).reshape(-1, 2)
        if len(lines) == 0:
            return np.zeros((0, len(self.landmarks)))
        return np.stack([lm.closest_line(lines, h, local)[1] for lm in self.landmarks], axis=1)


@dataclass
class Scenario:
    """A dataset instance: steps, ground truth and the metadata needed to reproduce it."""

    name: str
    steps: list[Step]
    truth: GroundTruth | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.steps)

    def validate(self) -> None:
        """:meth:`Step.validate` on every step, unless ``steps`` is a stream whose
        ``prevalidated`` attribute says its reader already checked each step it yields (a
        lazy file stream, :class:`linesam.datasets.steps_file.StepStream`)."""
        if getattr(self.steps, "prevalidated", False):
            return
        for step in self.steps:
            step.validate()
