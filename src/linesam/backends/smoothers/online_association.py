"""The online smoother's data association of one scan: a pure function of the smoother's
predicted state and the scan, :func:`associate_scan` (it changes nothing of the smoother; the
smoother starts the new lines and keeps the books, :meth:`_LineSmoother._associate
<linesam.backends.smoothers.online._LineSmoother._associate>`).

What it sees: the predicted pose (x, y, psi; map frame) and the *joint* marginal covariance of
that pose, the lines and the circles (rows and columns in that order: 3, 2 per line, 3 per
circle; the map frame), the lines ((n, 2) rho [m], theta [rad]), which of them may still take
a measurement, the circles ((nc, 3) centre and radius [m]) with their observed extents, and the
lines' observed extents (:class:`~linesam.backends.slam_association.Extents`). The scan: its
measured lines ``z`` (m, 2) and covariances ``R`` (m, 2, 2) in the vehicle frame, their joint
covariance ``R_joint`` (2m, 2m) where the scan has one, and the segments they were fitted to
(m, 2, 2), vehicle frame.

The association is the component the filters use (:mod:`linesam.association`): a
:class:`~linesam.association.hypothesiser.LineHypothesiser` at the predicted pose and lines
with their joint marginal and the scan's joint covariance, with the filters' extent and
curvature masks and model error (:class:`~linesam.backends.slam_association.Extents`), then the
configured associator (:func:`~linesam.backends.slam_association.associate_scan`). With circles
each circle's column is repeated once per measurement (a circle may take several tangents of
one scan) and the joint distances are those of the mixed (pose, lines, circles) state.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from linesam.association import Hypotheses, JointModel, LineHypothesiser
from linesam.association.hypothesiser import block_diagonal
from linesam.backends.circle_map import BearingExtent, circle_compatibility
from linesam.backends.slam_association import (
    ExtentCheck,
    Extents,
    Scene,
    SLAMAssociationConfig,
    segments_to_map,
)
from linesam.backends.slam_association import associate_scan as assign


@dataclass(frozen=True)
class ScanAssociation:
    """The decision for each of the scan's ``m`` measurements.

    ``line`` (m,): the existing line it updates, -1 if none; ``circle`` (m,): the circle it
    updates, -1 if none; ``new`` (m,): it starts a new line (neither associated nor ambiguous;
    a measurement with none of the three is dropped); ``nis``: the normalised innovation squared
    of the associated pairs and its degrees of freedom (``(None, 0)`` if none); ``log_det``:
    ``log det(2 pi S)`` of their joint innovation covariance ``S`` (0 if none; with the NIS the
    pairs' Gaussian log-likelihood, :func:`~linesam.backends.smoothers.hypotheses.
    association_terms`); ``model_error``
    (m, 2, 2): the curvature model error of each measurement's line pairing, added to its
    factor's noise (zero where none); ``gated`` (m, n): within the association gate of each
    usable line; ``check``: the scan's extent check (for :meth:`Extents.record_splits` and,
    once the lines are solved, :meth:`Extents.widen`); ``held``: per ``new`` measurement that
    confirmed a tentative line, that line's earlier detections
    (:class:`~linesam.association.clutter.Detection`, stamped with their pose index)."""

    line: NDArray[np.int64]
    circle: NDArray[np.int64]
    new: NDArray[np.bool_]
    nis: tuple[float | None, int]
    log_det: float
    model_error: NDArray[np.float64]
    gated: NDArray[np.bool_]
    check: ExtentCheck
    held: dict = field(default_factory=dict)


def associate_scan(pred: NDArray, P_pred: NDArray, z: NDArray, R: NDArray,
                   R_joint: NDArray | None, segments: NDArray, lines: NDArray,
                   usable: NDArray, circles: NDArray, circle_extent: BearingExtent,
                   extents: Extents, cfg: SLAMAssociationConfig, view=None, stamp: int = -1
                   ) -> ScanAssociation:
    """Associate the scan ``z``, ``R`` (``R_joint``, its ``segments``) with the lines and
    circles at the predicted pose ``pred`` (see the module docstring). ``usable`` (n,): the
    lines that may take a measurement (not merged, not taken over by a circle, not
    marginalised); ``view``: the step's sonar view (the clutter model's field of view;
    ``None``: every line in view); ``stamp``: the scan's pose index (what the tentative lines'
    detections are stamped with). With a tentative stage (``cfg.tentative_stage()``) a
    measurement is ``new`` only when it confirms a tentative line
    (:func:`~linesam.backends.slam_association.associate_scan`): an unconfirmed one adds no
    factor and starts no line."""
    n, nc, m = len(lines), len(circles), len(z)
    heading_var = float(P_pred[2, 2])
    test = cfg.curvature_test()
    check = extents.check(lines, pred, segments, cfg.extent_tolerance, z, R, test, heading_var)
    model_error = extents.model_error(lines, pred, z, segments, test)
    update_error = extents.rotation_error(lines, pred, z, segments, test)
    use = np.broadcast_to(np.asarray(usable, bool)[None, :n], (m, n))
    x = np.concatenate([pred, np.asarray(lines, float).ravel()])
    P_all = 0.5 * (P_pred + P_pred.T)
    hyp = LineHypothesiser(cfg.gate_probability, cfg.new_landmark_probability).hypothesise(
        x, P_all[:3 + 2 * n, :3 + 2 * n], z, R, R_joint, model_error,
        use if check.allowed is None else use & check.allowed)
    gated = (hyp.individual <= hyp.ic_gate) & use
    stacked = _Stacked(hyp, n, m, len(P_all), R, R_joint)
    if nc:  # one column per circle and measurement (a circle may take several of one scan)
        cp = circle_compatibility(pred, P_all, 3 + 2 * n, circles, z, R, segments.mean(axis=1))
        ok = circle_extent.allowed(circles, segments_to_map(pred, segments).mean(axis=1),
                                   cfg.extent_tolerance)
        d2c = np.repeat(np.where(ok, cp.d2, np.inf), m, axis=1)
        stacked = _Stacked(hyp, n, m, len(P_all), R, R_joint, cp)

        def joint_model(pairs: NDArray) -> JointModel:
            v, H = stacked.rows(pairs)
            return JointModel(pairs, v, H @ P_all @ H.T + stacked.cov(pairs))

        log_det = None if hyp.log_det is None else np.hstack(  # circles: unit determinant
            [hyp.log_det, np.zeros_like(d2c)])
        hyp = Hypotheses(np.hstack([hyp.d2, d2c]), np.hstack([hyp.individual, d2c]),
                         hyp.gate_probability, hyp.new_landmark_probability, joint_model,
                         hyp.model, stacked.cov, log_det)
    asg = assign(hyp, cfg, heading_var, Scene(pred, P_all[:3, :3], np.asarray(lines, float),
                                              extents, z, R, segments, view, stamp))
    pairs = asg.pairs
    nis: tuple[float | None, int] = (None, 0)
    log_det = 0.0
    if pairs:
        v, H = stacked.rows(np.array(pairs, dtype=np.int64))
        Rp = stacked.cov(pairs)
        if update_error is not None:  # the factor's noise; not the gate's
            Rp = Rp + block_diagonal([update_error[i, j] if j < n else np.zeros((2, 2))
                                      for i, j in pairs])
        S = H @ P_all @ H.T + Rp
        nis = (float(v @ np.linalg.solve(S, v)), 2 * len(pairs))
        log_det = float(np.linalg.slogdet(2.0 * np.pi * S)[1])
    landmark = asg.landmark
    line = np.where((landmark >= 0) & (landmark < n), landmark, -1)
    circle = np.where(landmark >= n, (landmark - n) // max(m, 1), -1)
    err = np.zeros((m, 2, 2))  # of each line pair, fixed in its factor
    line_pairs = [(i, j) for i, j in pairs if j < n]
    if model_error is not None and line_pairs:
        i_, j_ = np.array(line_pairs).T
        err[i_] = model_error[i_, j_]
        if update_error is not None:
            err[i_] += update_error[i_, j_]
    return ScanAssociation(line, circle, asg.new.copy(), nis, log_det, err, gated, check,
                           asg.held)


class _Stacked:
    """Stacked innovations, Jacobians over the (pose, lines, circles) state and measurement
    covariance of mixed line / circle pairs (column ``n + c m + r`` of a pair is circle
    ``c``): the scan's covariance on every pair (its joint covariance where it has one), the
    model error on line pairs."""

    def __init__(self, hyp: Hypotheses, n: int, m: int, width: int, R: NDArray,
                 R_joint: NDArray | None, cp=None) -> None:
        self.hyp, self.n, self.m, self.width = hyp, n, m, width
        self.R, self.R_joint, self.cp = R, R_joint, cp

    def rows(self, pairs: NDArray) -> tuple[NDArray, NDArray]:
        n, lin, cp = self.n, self.hyp.model, self.cp
        H = np.zeros((2 * len(pairs), self.width))
        nu = []
        for r, (i, j) in enumerate(pairs):
            if j < n:
                nu.append(lin.nu[i, j])
                H[2 * r:2 * r + 2, :3] = lin.Jp[i, j]
                H[2 * r:2 * r + 2, 3 + 2 * j:5 + 2 * j] = lin.Jl[i, j]
            else:
                c = (j - n) // self.m
                nu.append(cp.nu[i, c])
                H[2 * r:2 * r + 2, :3] = cp.Jp[i, c]
                o = 3 + 2 * n + 3 * c
                H[2 * r:2 * r + 2, o:o + 3] = cp.Jc[i, c]
        return np.concatenate(nu), H

    def cov(self, pairs) -> NDArray:
        line = [(int(i), int(j)) for i, j in pairs if j < self.n]
        if len(line) == len(pairs):
            return self.hyp.pairs_cov(line)
        rows = np.ravel([[2 * i, 2 * i + 1] for i, _ in pairs])
        out = (self.R_joint[np.ix_(rows, rows)] if self.R_joint is not None
               else block_diagonal([self.R[i] for i, _ in pairs]))
        at = np.ravel([[2 * r, 2 * r + 1] for r, (_, j) in enumerate(pairs) if j < self.n])
        if len(at):
            out[np.ix_(at, at)] = self.hyp.pairs_cov(line)
        return out
