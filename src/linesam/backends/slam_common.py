"""Pieces shared by the back-ends that estimate the vehicle pose (dr, ekf, ukf, submap)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.association import Assignment, LineHypothesiser
from linesam.backends.base import Estimate, MapEstimate
from linesam.backends.slam_association import (
    Extents,
    Scene,
    SLAMAssociationConfig,
    associate_scan,
    grown,
    merge_pairs,
)
from linesam.config import ConfigSection, Range
from linesam.errors import InputError
from linesam.geometry.angles import wrap_angle
from linesam.geometry.footprint import merge_extent
from linesam.geometry.lines import flip_covariance, normalise
from linesam.steps import Step


@dataclass(frozen=True)
class SLAMConfig(ConfigSection):
    """``association``: the association settings (``[backends.NAME.association]``); in
    ``[backends.NAME]``: ``use_heading``, use a step's compass heading where the dataset has
    one; the online merge of duplicate lines (:class:`OnlineMerge`; the smoothers tie them
    instead): ``online_merge_probability`` (<= 0.5, the default: off; 0.99 is the measured
    choice when on), ``online_merge_max_heading_std``
    [deg]."""

    association: SLAMAssociationConfig = field(default_factory=SLAMAssociationConfig)
    use_heading: bool = True
    online_merge_probability: Annotated[float, Range(0.0, 1 - 1e-12)] = 0.0  # off
    online_merge_max_heading_std: Annotated[float, Range(0.0, 180.0)] = 8.0  # deg


class OnlineMerge:
    """Online merge of duplicate lines in a :class:`~linesam.backends.line_ekf.LineEKF`-shaped
    filter and its :class:`Extents` (both indexed as the filter's state).

    Before a step's lines are processed (:meth:`apply`), when the predicted heading std is at
    most ``online_merge_max_heading_std``: two lines that are the same line within the
    ``online_merge_probability`` gate of their joint covariance, never measured in one scan,
    with overlapping observed extents and neither split off a curve
    (:func:`~linesam.backends.slam_association.merge_pairs`) are merged: the filter conditions
    on their equality and drops the later one (:meth:`LineEKF.merge`), the earlier one's
    extent absorbs it. The extent check splits a straight wall whose two ends are first seen
    apart; once both pieces cover the wall, nearest-neighbour association shares its
    measurements between them like two k-means centres, which drives them apart and makes both
    overconfident (see :class:`~linesam.backends.smoothers.SmootherConfig`).

    **Off by default** (chosen in-sample, linesam.evaluation.seed_roles). On 2,000-step runs
    with the arc it changed which tail events a run
    survives: ``linesam run --preset slam --backends ekf,isam2 --steps 2000 --seeds 0-7``, gate
    0.99 against off, isam2 mean ATE on ``slam`` 0.525 -> 0.932 m (seed 0 0.26 -> 4.1: at step
    594 a measurement of the merged bottom wall was 10.4 from it, beyond the 9.21 gate, where
    one of the two unmerged pieces took it; two steps without an update, a 6.5-deg heading
    std and new wrong lines, which the EKF survived and iSAM2 did not; seed 4 0.26 -> 0.57,
    seed 7 2.57 -> 1.70), on ``slam_no_arc`` 0.489 -> 0.469 m (lines 5.2 -> 4.2); ekf 0.536 ->
    0.532 and 0.492 -> 0.470. On the 50 seeds of ``--preset slam`` (short runs) it helps a
    little everywhere (benchmarks/RESULTS.md). Gate 0.99, the batch's hindsight merge gate,
    is the one to use: with the new-landmark gate's 0.9999 the
    simulated marina (``linesam marina --simulate-sonar``, ekf) merged three pairs of distinct
    walls (adjacent walls 15 deg apart, far from the origin, the later line's rho std 2-15 m,
    d2 15-17) and its aligned ATE went from 1.47 to 3.14 m; at 0.99 it merges none there.
    Every pair of lines is tested at every step, so an irreversible merge needs a strict gate.
    The d2 logged for a second pair merged in one step uses the difference after the
    first merge and its covariance before it.
    :meth:`observe` after each processed scan records which lines it measured together (from
    the scan's assignment).
    """

    def __init__(self, cfg: SLAMConfig) -> None:
        self.probability = cfg.online_merge_probability
        self.max_heading_var = float(np.deg2rad(cfg.online_merge_max_heading_std)) ** 2
        self.extent_check = cfg.association.extent_tolerance >= 0
        self.together = np.zeros((0, 0), dtype=bool)
        self.merged: list[tuple[int, int, int, float]] = []  # (step, kept id, merged id, d2)

    def reset(self) -> None:
        """A new (empty) map: nothing measured together; the log of merges is kept."""
        self.together = np.zeros((0, 0), dtype=bool)

    def apply(self, filt, extents: Extents, heading_var: float, step_index: int) -> None:
        """Merge the filter's duplicate lines (``heading_var`` [rad^2]: the predicted
        heading variance)."""
        n = filt.n_lines
        if self.probability <= 0.5 or n < 2 or heading_var > self.max_heading_var:
            return
        self.together = grown(self.together, n)
        lines = filt.x[3:].reshape(-1, 2)
        pairs = merge_pairs(lines, filt.P[3:, 3:], np.ones(n, dtype=bool), self.together,
                            extents if self.extent_check else None, 0.0, self.probability)
        for a, b, S in sorted(pairs, key=lambda p: -p[1]):  # later indices first
            d = lines[b] - lines[a]
            d[1] = wrap_angle(d[1])
            self.merged.append((step_index, int(filt.ids[a]), int(filt.ids[b]),
                                float(d @ np.linalg.solve(S, d))))
            extents.absorb(a, b, filt.x[3:])
            extents.remove(b)
            filt.merge(a, b)
            t = self.together  # what was measured with b was measured with a
            t[a] |= t[b]
            t[:, a] |= t[:, b]
            self.together = np.delete(np.delete(t, b, axis=0), b, axis=1)
            lines = filt.x[3:].reshape(-1, 2)

    def observe(self, asg: Assignment | None, n_before: int, n_lines: int) -> None:
        """After a processed scan (its assignment ``asg``; ``n_before`` lines before it,
        ``n_lines`` after): the lines it measured (associated or new) were measured together
        (kept only while the merge is on)."""
        if self.probability <= 0.5 or asg is None:
            return
        self.together = grown(self.together, n_lines)
        assigned = asg.landmark
        seen = np.concatenate([assigned[assigned >= 0], np.arange(n_before, n_lines)])
        self.together[np.ix_(seen, seen)] = True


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


def map_estimate(lines_signed: NDArray, covs: NDArray, ids: NDArray, ends: NDArray
                 ) -> MapEstimate:
    """Normal-form map lines from signed-chart lines and their covariances, with their
    observed extents: ``ends`` (K, 2, 2) measured end points of each line [m, map frame] (NaN
    where unknown; e.g. :attr:`Extents.ends`), projected onto the reported line."""
    lines_signed = lines_signed.reshape(-1, 2)
    flipped = lines_signed[:, 0] < 0
    k = len(lines_signed)
    lines = normalise(lines_signed)
    return MapEstimate(lines, flip_covariance(covs, flipped), np.ones(k), ids.copy(),
                       merge_extent(lines, np.asarray(ends, float).reshape(k, 2, 2)))


def line_blocks(P: NDArray, offset: int = 3) -> NDArray:
    """The (L, 2, 2) diagonal line blocks of a state covariance."""
    n = (P.shape[0] - offset) // 2
    idx = offset + 2 * np.arange(n)
    return np.stack([P[i:i + 2, i:i + 2] for i in idx]) if n else np.zeros((0, 2, 2))


def pose_estimate(step: int, x: NDArray, P: NDArray, ids: NDArray, ends: NDArray, nis=None,
                  dof=0) -> Estimate:
    """The estimate of a state ``x = (pose, signed-chart lines)`` with covariance ``P``, the
    lines' ``ids`` and measured end points ``ends`` (:func:`map_estimate`), and the pose-line
    cross-covariances in the reported chart (a line reported with its rho negated has its
    rho column negated)."""
    k = (len(x) - 3) // 2
    cross = P[:3, 3:3 + 2 * k].reshape(3, k, 2).transpose(1, 0, 2).copy()
    cross[:, :, 0] *= np.where(x[3:3 + 2 * k:2] < 0, -1.0, 1.0)[:, None]
    return Estimate(step, map_estimate(x[3:], line_blocks(P), ids, ends), x[:3].copy(),
                    P[:3, :3].copy(), nis, dof, cross)


def process_with_extents(filt, extents: Extents, step: Step, cfg: SLAMAssociationConfig
                         ) -> tuple[float | None, int, Assignment | None]:
    """Associate a scan with the lines of ``filt`` (a :class:`~linesam.backends.line_ekf.
    LineEKF`) and update it, with extent-aware association: pairs whose segments do not
    overlap a landmark's observed extent are masked out of the hypotheses
    (:meth:`Extents.check`); with the curvature test on, pairs that would make a landmark
    curved are masked too, and the pairs' covariances get the curvature model error
    (:meth:`Extents.model_error`; in the update also :meth:`Extents.rotation_error`). The
    hypotheses use the step's joint line covariance (if any), as does the update. Then the
    extents of the associated and new landmarks are widened by their measured segments (taken
    to the filter's frame with the updated pose), also with the extent check off, so that the
    estimate reports them (the check then finds no curvature statistics and no split to
    record, and neither the association nor the online merge reads the extents). Returns
    ``(nis, dof, assignment)`` (``assignment`` ``None`` for a scan with no line)."""
    z, R = vehicle_measurements(step)
    seg = step.measurements.segments_vehicle
    n_before = filt.n_lines
    test = cfg.curvature_test()
    lines, pose, heading_var = filt.x[3:], filt.x[:3], float(filt.P[2, 2])
    check = extents.check(lines, pose, seg, cfg.extent_tolerance, z, R, test, heading_var)
    if len(z) == 0:
        extents.add(filt.n_lines - len(extents))
        return None, 0, None
    model_error = extents.model_error(lines, pose, z, seg, test)
    update_error = extents.rotation_error(lines, pose, z, seg, test)
    hyp = LineHypothesiser(cfg.gate_probability, cfg.new_landmark_probability).hypothesise(
        filt.x, filt.P, z, R, scan_covariance(step), model_error, check.allowed)
    asg = associate_scan(hyp, cfg, heading_var, Scene(pose, filt.P[:3, :3], lines.reshape(-1, 2),
                                                      extents, z, R, seg, step.view))
    nis, dof = filt.process(hyp, asg, z, R, step.index, update_error)
    extents.add(filt.n_lines - len(extents))
    born = [(int(i), n_before + k) for k, i in enumerate(np.flatnonzero(asg.new))]
    extents.record_splits(born, hyp.individual <= hyp.ic_gate, check)
    extents.widen(filt.x[3:], filt.x[:3], seg, asg.pairs + born, check.observed)
    return nis, dof, asg
