"""Pieces shared by the back-ends that estimate the vehicle pose (dr, ekf, ukf, submap)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from linesam.backends.association import gate
from linesam.backends.base import Estimate, MapEstimate
from linesam.backends.slam_association import AssociationConfig, Extents
from linesam.config import ConfigSection
from linesam.errors import InputError
from linesam.geometry.lines import flip_covariance, normalise
from linesam.steps import Step


@dataclass(frozen=True)
class SLAMConfig(ConfigSection):
    """Association settings (``[backends.NAME.association]``)."""

    association: AssociationConfig = field(default_factory=AssociationConfig)
    use_heading: bool = True  # use a step's compass heading where the dataset has one


def odometry_of(step: Step) -> tuple[NDArray, NDArray] | None:
    """The step's odometry ``(u, Q)``, checked finite (error naming the step)."""
    if step.odometry is None:
        return None
    u, Q = step.odometry.delta, step.odometry.cov
    if not (np.all(np.isfinite(u)) and np.all(np.isfinite(Q))):
        raise InputError(f"step {step.index}: non-finite odometry")
    return u, Q


def vehicle_measurements(step: Step) -> tuple[NDArray, NDArray]:
    m = step.measurements
    if not (np.all(np.isfinite(m.z_vehicle)) and np.all(np.isfinite(m.R_vehicle))):
        raise InputError(f"step {step.index}: non-finite line measurement")
    return m.z_vehicle, m.R_vehicle


def scan_covariance(step: Step) -> NDArray | None:
    """The step's joint line covariance (``LineMeasurements.R_joint``) or ``None``."""
    Rj = step.measurements.R_joint
    if Rj is not None and not np.all(np.isfinite(Rj)):
        raise InputError(f"step {step.index}: non-finite joint line covariance")
    return Rj


def map_estimate(lines_signed: NDArray, covs: NDArray, ids: NDArray) -> MapEstimate:
    """Normal-form map lines from signed-chart lines and their covariances."""
    lines_signed = lines_signed.reshape(-1, 2)
    flipped = lines_signed[:, 0] < 0
    k = len(lines_signed)
    return MapEstimate(normalise(lines_signed), flip_covariance(covs, flipped), np.ones(k),
                       ids.copy(), np.full((k, 2, 2), np.nan))


def line_blocks(P: NDArray, offset: int = 3) -> NDArray:
    """The (L, 2, 2) diagonal line blocks of a state covariance."""
    n = (P.shape[0] - offset) // 2
    idx = offset + 2 * np.arange(n)
    return np.stack([P[i:i + 2, i:i + 2] for i in idx]) if n else np.zeros((0, 2, 2))


def pose_estimate(step: int, x: NDArray, P: NDArray, ids: NDArray, nis=None, dof=0) -> Estimate:
    return Estimate(step, map_estimate(x[3:], line_blocks(P), ids), x[:3].copy(),
                    P[:3, :3].copy(), nis, dof)


def process_with_extents(filt, extents: Extents, step: Step, cfg: AssociationConfig) -> tuple:
    """``filt.process`` (a :class:`~linesam.backends.line_ekf.LineEKF`) with extent-aware
    association: pairs whose segments do not overlap a landmark's observed extent are removed
    before association, then the extents of the associated and new landmarks are widened by
    their measured segments (taken to the filter's frame with the updated pose); with the
    curvature test on, pairs that would make a landmark curved are removed too, and the pairs'
    covariances get the curvature model error (:meth:`Extents.model_error`). Returns what
    ``process`` returns, ``(nis, dof)``. The step's joint line covariance (if any) goes to the
    update with them."""
    z, R = vehicle_measurements(step)
    seg = step.measurements.segments_vehicle
    n_before = filt.n_lines
    test = cfg.curvature_test()
    filt.association_mask = extents.allowed(filt.x[3:], filt.x[:3], seg, cfg.extent_tolerance,
                                            z, R, test, float(filt.P[2, 2]))
    filt.model_error = extents.model_error(filt.x[3:], filt.x[:3], z, seg, test)
    filt.last_assignment = None
    try:
        out = filt.process(z, R, cfg, step.index, scan_covariance(step))
    finally:
        filt.association_mask = None
        filt.model_error = None
    extents.add(filt.n_lines - len(extents))
    if filt.last_assignment is not None and cfg.extent_tolerance >= 0:
        assigned, new = filt.last_assignment
        pairs = [(i, int(j)) for i, j in enumerate(assigned) if j >= 0]
        born = [(int(i), n_before + k) for k, i in enumerate(np.flatnonzero(new))]
        extents.note_splits(born, filt.last_d2 <= gate(cfg.gate_probability, 2))
        pairs += born
        extents.extend(filt.x[3:], filt.x[:3], seg, pairs)
    return out
