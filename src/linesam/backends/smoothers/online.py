"""The online smoother (:class:`_LineSmoother`) and the ``isam2`` back-end
(:class:`ISAM2Smoother`).

One step adds the pose ``X(k)`` with its odometry factor (the first pose a prior), the compass
factor, and the scan: its measurements are associated
(:func:`~linesam.backends.smoothers.online_association.associate_scan`) at the predicted pose
with the joint marginal of the last refresh propagated through the odometry, and the associated
ones enter as one scan factor on the lines' current variables (with each pairing's curvature
model error added to its noise; with a robust kernel as one factor per line, so that the kernel
weighs each line alone: :func:`~linesam.factors.line_factor.line_factors`); new lines are
initialised through ``g``. Then the incremental
solver updates (:class:`~linesam.backends.smoothers.solvers.IncrementalSolver`) and one joint
query gives the new pose, the live lines and circles and their joint marginal: the step's
estimate, rotated into the map frame (:mod:`~linesam.backends.smoothers.frames`). No marginal of
an older pose is computed until the end. Every factor added is also kept in the record
(:attr:`_LineSmoother.rec`), from which ``batch`` and graph files rebuild the graph.

Full iSAM2 also: renews the lines' and circles' variables every ``line_copy_steps`` poses,
merges duplicate lines online (``online_merge_probability``) and finds circle landmarks every
``circle_check_steps`` poses (a circle takes its lines over: they keep their factors and stay in
the map but take no more measurements). Indices: line ``j`` is row ``j`` of :attr:`lines`
(rho, theta), of :attr:`extents` (its measured end points, map frame: widened at each refresh
by the step's segments at the refreshed pose, taken by the line a merge keeps, frozen once a
circle takes the line over; renewed copies keep the row) and rows ``3 + 2j, 4 + 2j`` of
:attr:`joint_cov` (the pose's three rows first);
circle ``c`` is row ``c`` of :attr:`circles` (cx, cy, r). ``isam2``'s final trajectory is its last
estimate of all poses, with iSAM2's marginals.
"""

from __future__ import annotations

import copy

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam import bayes_tree_patch
from linesam.association.base import gate
from linesam.association.hypothesiser import block_diagonal
from linesam.backends.base import Context, Estimate, Estimator, Result, register
from linesam.backends.circle_map import (
    BearingExtent,
    C,
    find_circle,
    orient,
    tangent_to,
)
from linesam.backends.motion import motion
from linesam.backends.slam_association import (
    Extents,
    Observed,
    clutter_intensity,
    grown,
    merge_pairs,
    segments_to_map,
)
from linesam.backends.slam_common import (
    line_blocks,
    map_estimate,
    odometry_of,
    scan_covariance,
    vehicle_measurements,
)
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.frames import _body_to_map
from linesam.backends.smoothers.hypotheses import (
    TERMS,
    Hypotheses,
    association_terms,
    dropped_cost,
    duplicates_of_paired,
    expected_detection,
    held_terms,
    paired_lines,
)
from linesam.backends.smoothers.online_association import associate_scan
from linesam.backends.smoothers.records import renumbered
from linesam.backends.smoothers.solvers import IncrementalSolver, make_solver
from linesam.errors import EstimationError
from linesam.factors import graph_io
from linesam.factors.circle_factor import circle_factor
from linesam.factors.graph import (
    GraphRecord,
    L,
    X,
    build_graph,
    circle_graph,
)
from linesam.factors.line_factor import (
    heading_factor,
    line_factors,
    odometry_factor,
    pose_prior,
    scan_factor,
)
from linesam.geometry.angles import wrap_angle
from linesam.geometry.lines import align_to
from linesam.geometry.transforms import g
from linesam.steps import Step

#: Measurements a line needs before a known circle may take it over (not a setting)
CIRCLE_ABSORB_MEASUREMENTS = 3


class _LineSmoother(Estimator):
    Config = SmootherConfig

    def __init__(self, config: SmootherConfig, context: Context) -> None:
        super().__init__(config, context)
        self.solver: IncrementalSolver = make_solver(config)
        self.rec = GraphRecord()
        self.n_poses = 0
        self.n_lines = 0
        self.pose = np.asarray(context.initial_pose, float).copy()
        self.pose_cov = np.asarray(context.initial_pose_cov, float).copy()
        self.lines = np.zeros((0, 2))
        self.line_covs = np.zeros((0, 2, 2))
        self.joint_cov = self.pose_cov.copy()  # (pose, lines) of the last refresh
        self.extents = Extents()
        self._pending: list[tuple[int, int]] = []  # (measurement, line) for the extents
        self._observed: Observed | None = None  # their curvature observations (the check's)
        self._segments = np.zeros((0, 2, 2))
        self._view = None
        self._nis: tuple[float | None, int] = (None, 0)
        self._step = -1
        self.dropped = 0
        self.held_factors = 0  # detections held back while tentative, added at confirmation
        self.held_rejected = 0  # held detections outside held_gate_probability's gate
        self._motion_jacobian = np.eye(3)  # of the last prediction (map frame)
        self._held: list[tuple[int, int, int, NDArray, NDArray]] = []  # (pose, row, line, z, R)
        self.alive = np.zeros(0, dtype=bool)  # lines not merged into another
        self._together = np.zeros((0, 0), dtype=bool)  # measured in one scan
        self.merged: list[tuple[int, int, int, float]] = []  # (step, kept, merged, d2)
        self._online_merge = (config.online_merge_probability > 0.5
                              and not config.fixed_lag_steps)
        # circle landmarks (SmootherConfig.circle_landmarks; full iSAM2 only)
        self._circles_on = config.circle_landmarks and not config.fixed_lag_steps
        self.retired = np.zeros(0, dtype=bool)  # lines a circle replaced (kept in the map)
        self.retired_at: dict[int, int] = {}  # line -> the pose at which a circle took it
        self._viewpoints = np.zeros((0, 2))  # predicted vehicle position at each line's birth
        self._n_measured = np.zeros(0, dtype=np.int64)  # measurements of each line
        self.circles = np.zeros((0, 3))
        self.circle_covs = np.zeros((0, 3, 3))
        self.circle_extent = BearingExtent()
        self.circle_members: list[list[int]] = []
        self.circle_inside: list[bool] = []
        self.circle_found: list[int] = []  # the step each circle was found
        # the record holds the circles' priors (circle, mean, cov) and observations (k, c, z,
        # R, mid), so that build_graph and graph.txt have them
        self.circle_priors = self.rec.circle_priors
        self.circle_obs = self.rec.circle_obs
        self._full_cov: NDArray | None = None  # (pose, lines, circles) of the last refresh
        self._circle_pending: list[tuple[int, int]] = []
        # multiple hypotheses at weak heading steps (SmootherConfig.hypotheses; full iSAM2)
        self._rotation = 0.0  # [rad] added to the next prediction's heading (a hypothesis's)
        self._mode_var = 0.0  # [rad^2] > 0: the next prediction's heading held to it (a mode's)
        self._mh = (Hypotheses(config) if config.hypotheses > 1 and not config.fixed_lag_steps
                    else None)
        # the scans' hypotheses.association_terms, summed over the steps at which several
        # hypotheses live or branch (``_scored``, set by the manager; before a branch the terms
        # are common to all its hypotheses, so the scores' differences are the same)
        self.assoc_terms = np.zeros(len(TERMS))
        self._scored = False
        # this hypothesis's branches from the first: (pose, copy id) per copy made
        # (hypotheses.parted: the pose at which two hypotheses parted)
        self._lineage: tuple[tuple[int, int], ...] = ()
        # with held-back factors: each dropped measurement's -2 log(kappa + beta) by (pose,
        # row), so that a held detection that becomes a factor leaves the dropped term
        self._keep_drop_costs = bool(self._mh is not None and config.held_back_factors)
        self._drop_costs: dict[tuple[int, int], float] = {}

    # -- one step ---------------------------------------------------------------------------
    def step(self, step: Step) -> None:
        """One step (:meth:`advance`); with multiple hypotheses on, every live hypothesis
        takes it and the best is this smoother's state
        (:class:`~linesam.backends.smoothers.hypotheses.Hypotheses`)."""
        if self._mh is None:
            self.advance(step)
        else:
            self._mh.step(self, step)

    def advance(self, step: Step) -> None:
        """Add the step's pose, odometry (or the first pose's prior), compass reading and scan
        to the graph, update the solver and refresh the estimate; order: predict, online merge,
        copies, heading, scan, circle search, update."""
        k = self.n_poses
        self._step = step.index
        graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pred, P_pred = self._predict(step, k, graph)
        vals.insert(X(k), gtsam.Pose2(*pred))
        if (self._online_merge and self.alive.sum() > 1
                and P_pred[2, 2] <= np.deg2rad(self.config.online_merge_max_heading_std) ** 2):
            self._merge(graph)
        every = self.config.line_copy_steps
        if every and k % every == 0 and self.n_lines and not self.config.fixed_lag_steps:
            self._renew(graph, vals)
        if step.heading is not None and self.config.use_heading:
            psi, sigma = step.heading
            self.rec.headings.append((k, float(psi), float(sigma)))
            graph.add(heading_factor(X(k), psi, sigma))
        ids = self._add_scan(step, k, pred, P_pred, graph, vals)
        if self._circles_on and k and k % self.config.circle_check_steps == 0:
            # after the association: the lines a circle takes over take this step's
            # measurements, and the circle (in ``graph`` with its prior) takes the next ones
            self._find_circle(graph, vals, float(P_pred[2, 2]))
        stamps = {X(k): float(k), **{L(j): float(k) for j in ids}}
        if self._circle_pending:
            stamps.update({C(c): float(k) for _, c in self._circle_pending})
        try:
            self.solver.update(graph, vals, stamps)
        except RuntimeError as exc:  # e.g. an indeterminant linear system
            raise EstimationError(f"step {step.index}: iSAM2 update failed: {exc}") from None
        self.n_poses += 1
        try:
            self._refresh()
        except RuntimeError as exc:  # the joint query of an indeterminate system (QR)
            raise EstimationError(f"step {step.index}: iSAM2 update failed: {exc}") from None
        self._trajectory.append(self.pose.copy())

    def _predict(self, step: Step, k: int, graph) -> tuple[NDArray, NDArray]:
        """Pose ``k``'s prediction and the predicted joint covariance (pose, lines, circles; map
        frame). The first pose gets a prior (``min_prior_variance`` floors its variances), every
        other one the step's odometry factor, and the last joint marginal is propagated through
        the odometry like an EKF prediction."""
        odo = odometry_of(step)
        if k == 0:
            cov = np.maximum(self.pose_cov, np.diag([self.config.min_prior_variance] * 3)) \
                if np.all(np.diag(self.pose_cov) < self.config.min_prior_variance) else \
                self.pose_cov + np.eye(3) * self.config.min_prior_variance
            T = _body_to_map(self.pose[2])
            cov = T.T @ cov @ T  # map-frame prior covariance into the Pose2 tangent
            self.rec.prior = (self.pose.copy(), cov)
            graph.add(pose_prior(X(0), self.pose, cov))
            return self.pose.copy(), cov
        if odo is None:
            raise EstimationError(f"step {step.index}: the smoothers need odometry between "
                                  "consecutive steps")
        u, Q = odo
        self.rec.odometry.append((k, u.copy(), Q.copy()))
        graph.add(odometry_factor(X(k - 1), X(k), u, Q))
        pred, F, G = motion(self.pose, u)
        self._motion_jacobian = F  # for the held detections' gate (_gate_held)
        if self._rotation:  # a hypothesis's heading, rotated about the predicted position
            pred[2] = wrap_angle(pred[2] + self._rotation)
        # the joint (pose, lines) marginal propagated like an EKF prediction (with circles,
        # the joint (pose, lines, circles) one)
        P_pred = (self._full_cov if len(self.circles) else self.joint_cov).copy()
        P_pred[:3, :] = F @ P_pred[:3, :]
        P_pred[:, :3] = P_pred[:, :3] @ F.T
        P_pred[:3, :3] += G @ Q @ G.T
        if self._mode_var:  # a hypothesis's mode: conditioned on heading = pred's, var _mode_var
            P_pred -= np.outer(P_pred[:, 2], P_pred[2, :]) / (P_pred[2, 2] + self._mode_var)
            P_pred = 0.5 * (P_pred + P_pred.T)
        return pred, P_pred

    def clone(self) -> _LineSmoother:
        """An independent copy of this smoother (its own iSAM2: ``solver.clone()``); config and
        context are shared, the hypotheses' manager is not copied."""
        solver, mh = self.solver, self._mh
        self.solver = self._mh = None  # type: ignore[assignment]
        try:
            twin = copy.deepcopy(self, {id(self.config): self.config,
                                        id(self.context): self.context})
        finally:
            self.solver, self._mh = solver, mh
        twin.solver = solver.clone()
        return twin

    def _renew(self, graph, vals) -> None:
        """New copies of the live lines and of the circles (full iSAM2, every
        ``line_copy_steps`` poses)."""
        live = np.flatnonzero(self.alive & ~self.retired)
        self.solver.renew(live, self.lines[live], self.line_covs[live], graph, vals)
        if len(self.circles):  # (a circle found at a step joins the joint at its refresh)
            c = np.arange(len(self.circles))
            self.solver.renew(c, self.circles[c], self.circle_covs[c], graph, vals, "c")
        for j in np.flatnonzero(self.retired & self.alive):
            # lines a circle took over are not in the step's joint query; their estimates
            # (still moved by their old factors) are refreshed here; their covariances stay
            # those of the step they were taken over, an upper bound (docs/design-smoothers.md)
            self.lines[j] = self.solver.vector(L(int(j)))

    def _add_scan(self, step: Step, k: int, pred: NDArray, P_pred: NDArray, graph, vals
                  ) -> list[int]:
        """Associate the step's scan and add its factors: one scan factor for the lines'
        measurements (with their curvature model error), a circle factor per circle measured.
        Returns the lines the scan measured."""
        z, R = vehicle_measurements(step)
        self._nis = (None, 0)
        self._circle_pending = []
        if not len(z):
            return []
        self._segments = step.measurements.segments_vehicle
        self._view = step.view  # the clutter model's field of view (association only)
        Rj = scan_covariance(step)
        ids, keep, on_circles, model_error = self._associate(pred, P_pred, z, R, Rj, vals)
        for held in self._held:
            self._add_held(*held, graph)
        for c in sorted({c for _, c in on_circles}):
            rows = [i for i, cc in on_circles if cc == c]
            mids = self._segments[rows].mean(axis=1)
            self.circle_obs.append((k, c, z[rows].copy(), R[rows].copy(), mids))
            graph.add(circle_factor(X(k), self.solver.key(C(c)), z[rows], R[rows], mids))
        self._circle_pending = on_circles
        if not ids:
            return ids
        zk, Rk = z[keep].copy(), (R + model_error)[keep]  # + curvature error
        self.rec.scans.append((k, ids, zk, Rk))
        self.rec.measurement_rows[k] = np.flatnonzero(keep)
        if np.any(model_error[keep]):
            self.rec.model_errors[k] = model_error[keep].copy()
        if Rj is not None:  # the kept lines' joint covariance
            rows = np.ravel([[2 * i, 2 * i + 1] for i in np.flatnonzero(keep)])
            Rk = self.rec.scan_covs[k] = (Rj[np.ix_(rows, rows)]
                                          + block_diagonal(model_error[keep]))
        if self._online_merge:  # what the merge test needs, only when it is on
            self._together = grown(self._together, self.n_lines)
            self._together[np.ix_(ids, ids)] = True
        if self.config.robust == "none":  # one factor; with a kernel one per line
            graph.add(scan_factor(X(k), self.solver.line_keys(ids), zk, Rk))
        else:
            for f in line_factors(X(k), self.solver.line_keys(ids), zk, Rk, self.config.robust,
                                  self.config.robust_k):
                graph.add(f)
        return ids

    def _associate(self, pred, P_pred, z, R, R_joint, vals
                   ) -> tuple[list[int], NDArray, list[tuple[int, int]], NDArray]:
        """Associate the scan (:func:`~linesam.backends.smoothers.online_association.
        associate_scan`) and keep the books: line index per kept measurement, the mask of
        measurements kept for lines (associated or new; the others are ambiguous and dropped,
        or associated with a circle), the ``(measurement, circle)`` pairs and each
        measurement's curvature model error (m, 2, 2). Starts the new lines (inserted into
        ``vals``). ``P_pred``: joint covariance of the predicted pose and
        the lines (and the circles, after them, when there are any); ``R_joint``: the scan's
        joint covariance (``None``: none)."""
        n = self.n_lines
        usable = np.array([bool(self.alive[j] and not self.retired[j]
                                and self.solver.active(L(j))) for j in range(n)], dtype=bool)
        a = associate_scan(pred, P_pred, z, R, R_joint, self._segments, self.lines, usable,
                           self.circles, self.circle_extent, self.extents,
                           self.config.association, self._view, self.n_poses)
        self._observed = a.check.observed  # for the extents, once the lines are solved
        self._nis = a.nis
        on_circles = [(int(i), int(a.circle[i])) for i in np.flatnonzero(a.circle >= 0)]
        ids, keep, born = [], np.zeros(len(z), dtype=bool), []
        self._held = []
        for i in range(len(z)):
            if a.line[i] >= 0:
                ids.append(int(a.line[i]))
            elif a.new[i]:
                j = self._new_line(pred, z[i], vals)
                born.append((i, j))
                ids.append(j)
                if self.config.held_back_factors:
                    held = [(d.stamp, d.row, j, d.z, d.R) for d in a.held.get(i, [])
                            if 0 <= d.stamp < self.n_poses and self.solver.active(X(d.stamp))]
                    if held and self.config.held_gate_probability > 0:
                        held = self._gate_held(pred, P_pred[:3, :3], z[i], R[i], held)
                    self._held += held
            else:
                continue
            keep[i] = True
            self._pending.append((i, ids[-1]))
            self._n_measured[ids[-1]] += 1
        dropped = int((~keep).sum()) - len(on_circles)
        self.dropped += dropped
        if self._keep_drop_costs:  # what each dropped measurement costs, should it be held
            cost = dropped_cost(clutter_intensity(self.config.association,
                                                  self.extents.tentative),
                                self.config.association.birth_intensity)
            off = a.circle < 0
            self._drop_costs.update({(self.n_poses, int(i)): cost
                                     for i in np.flatnonzero(~keep & off)})
        if self._scored:
            self.assoc_terms += self._association_terms(a, pred, float(P_pred[2, 2]), usable,
                                                        dropped, len(on_circles))
        self.extents.record_splits(born, a.gated, a.check)
        return ids, keep, on_circles, a.model_error

    def _association_terms(self, a, pred: NDArray, heading_var: float, usable: NDArray,
                           dropped: int, circle_pairs: int) -> NDArray:
        """The scan's :func:`~linesam.backends.smoothers.hypotheses.association_terms` (the
        hypotheses' score), with each usable line's field-of-view aware ``p_D`` at the
        predicted pose ``pred`` (with ``hypothesis_detection_heading``: averaged over its
        heading, variance ``heading_var`` [rad^2], :func:`~linesam.backends.smoothers.
        hypotheses.expected_detection`) and the association's clutter and birth intensities."""
        a_cfg = self.config.association
        n = len(usable)
        ends = np.full((n, 2, 2), np.nan)
        k = min(n, len(self.extents))
        ends[:k] = self.extents.ends[:k]
        p = expected_detection(self.lines[:n], ends, pred,
                               heading_var if self.config.hypothesis_detection_heading else 0.0,
                               self._view, a_cfg.p_detect, a_cfg.p_detect_outside,
                               a_cfg.min_visible_length)
        if self.config.hypothesis_twin_rho_m > 0:  # a paired wall's duplicate: not missed
            usable = usable & ~duplicates_of_paired(
                self.lines[:n], paired_lines(a.line, n), self.config.hypothesis_twin_rho_m,
                np.deg2rad(self.config.hypothesis_twin_deg))
        return association_terms(a.line, a.new & (a.line < 0), dropped, circle_pairs,
                                a.log_det, usable, p, a_cfg.p_detect,
                                clutter_intensity(a_cfg, self.extents.tentative),
                                a_cfg.birth_intensity)

    def _gate_held(self, pred: NDArray, P_pose: NDArray, z: NDArray, R: NDArray,
                   held: list[tuple[int, int, int, NDArray, NDArray]]
                   ) -> list[tuple[int, int, int, NDArray, NDArray]]:
        """The held detections ``held`` ((pose, row, line, z, R), vehicle frame) of a line
        confirmed by measurement ``z``, ``R`` (vehicle frame) at the predicted pose ``pred``
        (map-frame covariance ``P_pose``) that agree with it. Both are taken to the map frame
        (``g``, signed chart, the detection aligned to the confirming line's), the detection at
        its pose's current estimate; the difference's covariance holds both measurement
        covariances and the joint marginal of the detection's pose and the predicted pose (the
        last pose's joint with it, carried through this step's motion Jacobian), so the drift
        the two poses share cancels. Kept when the squared Mahalanobis distance is within the
        chi-square(2) ``held_gate_probability`` quantile; the rest are counted in
        :attr:`held_rejected` and add no factor."""
        limit = gate(self.config.held_gate_probability)
        last = self.n_poses - 1
        F = self._motion_jacobian
        t0 = g(pred, z[None], signed=True)
        l0, J0, Jz0 = t0.line[0], t0.J_pose[0], t0.J_line[0]
        base = J0 @ P_pose @ J0.T + Jz0 @ R @ Jz0.T
        T_last = _body_to_map(self.solver.pose(X(last))[2])
        kept = []
        for h in held:
            k, zk, Rk = h[0], h[3], h[4]
            xk = self.solver.pose(X(k))
            Tk = _body_to_map(xk[2])
            if k == last:
                P_kk = Tk @ self.solver.cov(X(k)) @ Tk.T
                P_kl = P_kk
            else:
                J = self.solver.joint([X(k), X(last)])
                P_kk = Tk @ J[:3, :3] @ Tk.T
                P_kl = Tk @ J[:3, 3:] @ T_last.T
            P_k0 = P_kl @ F.T  # the detection's pose with the predicted pose
            tk = g(xk, zk[None], signed=True)
            lk, flip = align_to(l0, tk.line[0])
            D = np.diag([-1.0 if flip else 1.0, 1.0])  # the twin's Jacobian
            Jk, Jzk = D @ tk.J_pose[0], D @ tk.J_line[0]
            S = (base + Jk @ P_kk @ Jk.T + Jzk @ Rk @ Jzk.T
                 - Jk @ P_k0 @ J0.T - J0 @ P_k0.T @ Jk.T)
            nu = lk - l0
            try:
                d2 = float(nu @ np.linalg.solve(0.5 * (S + S.T), nu))
            except np.linalg.LinAlgError:
                d2 = np.inf
            if d2 <= limit:
                kept.append(h)
            else:
                self.held_rejected += 1
        return kept

    def _add_held(self, k: int, row: int, j: int, z: NDArray, R: NDArray, graph) -> None:
        """A detection of line ``j`` held back while it was tentative (pose ``k``, the
        measurement's ``row`` in its step, vehicle-frame ``z`` (2,), ``R`` (2, 2)): one factor
        in ``graph``, and in the record one more measurement of pose ``k``'s scan (a scan of its
        own where ``k`` kept none; its joint covariance, where it has one, grows by the block
        ``R``: the held detection's correlation with the scan's other lines is not kept)."""
        if self.config.robust == "none":
            graph.add(scan_factor(X(k), self.solver.line_keys([j]), z[None], R[None]))
        else:
            for f in line_factors(X(k), self.solver.line_keys([j]), z[None], R[None],
                                  self.config.robust, self.config.robust_k):
                graph.add(f)
        scans = self.rec.scans
        at = next((s for s in range(len(scans) - 1, -1, -1) if scans[s][0] <= k), -1)
        if at >= 0 and scans[at][0] == k:
            _, ids, zs, Rs = scans[at]
            scans[at] = (k, [*ids, j], np.vstack([zs, z[None]]), np.concatenate([Rs, R[None]]))
            if k in self.rec.scan_covs:
                Rj = self.rec.scan_covs[k]
                grown_cov = np.zeros((len(Rj) + 2,) * 2)
                grown_cov[:-2, :-2], grown_cov[-2:, -2:] = Rj, R
                self.rec.scan_covs[k] = grown_cov
            if k in self.rec.model_errors:
                self.rec.model_errors[k] = np.concatenate([self.rec.model_errors[k],
                                                           np.zeros((1, 2, 2))])
        else:
            scans.insert(at + 1, (k, [j], z[None].copy(), R[None].copy()))
            at += 1
        if self._online_merge:  # measured with the pose's other lines: never merged with them
            seen = scans[at][1]
            self._together = grown(self._together, self.n_lines)
            self._together[np.ix_(seen, seen)] = True
        if self.rec.first_seen.get(j, (k + 1,))[0] > k:  # the line's first measurement is now k's
            self.rec.first_seen[j] = (k, z.copy())
        rows = self.rec.measurement_rows
        rows[k] = np.append(rows.get(k, np.zeros(0, dtype=np.int64)), row).astype(np.int64)
        self._n_measured[j] += 1
        self.held_factors += 1
        self.dropped -= 1  # counted as dropped at its scan; it is used now
        cost = self._drop_costs.pop((k, row), None)
        if self._scored and cost is not None:  # in the score as a detection now, not dropped
            self.assoc_terms += held_terms(cost, R, self.config.association.p_detect)

    def _new_line(self, pred: NDArray, z: NDArray, vals) -> int:
        """Start line ``n_lines`` from measurement ``z`` at the predicted pose (through ``g``,
        inserted into ``vals``); returns its index."""
        j = self.n_lines
        vals.insert(L(j), g(pred, z).line)
        self.rec.first_seen[j] = (self.n_poses, z.copy())
        self.n_lines += 1
        self.extents.add()
        self.alive = np.append(self.alive, True)
        self.retired = np.append(self.retired, False)
        self._viewpoints = np.vstack([self._viewpoints, pred[:2]])
        self._n_measured = np.append(self._n_measured, 0)
        return j

    def _find_circle(self, graph, vals, heading_var: float) -> None:
        """Look for a circle among the lines the curvature test found curved
        (:func:`~linesam.backends.circle_map.find_circle`) at the last refreshed estimate; a
        found circle enters ``graph`` with a prior of its fit (covariance times
        ``circle_prior_inflation``) and replaces its lines, which keep their measurements and
        stay in the map but take no more (:class:`SmootherConfig`)."""
        test = self.config.association.curvature_test()
        if test is None or heading_var > test.max_heading_var or not self.n_lines:
            return
        taking = np.flatnonzero(self.alive & ~self.retired
                                & (self._n_measured >= CIRCLE_ABSORB_MEASUREMENTS))
        # lines born at this step have no estimate yet (they join at its refresh); with held
        # back factors a line can be born with enough measurements
        taking = taking[taking < len(self.lines)]
        for c in range(len(self.circles)):  # lines of a known circle's wall born since
            ok = tangent_to(self.circles[c], self.circle_covs[c], self.circle_inside[c],
                            self.lines[taking], self.line_covs[taking],
                            self.extents.tangent_ends[taking], self._viewpoints[taking],
                            extent=(self.circle_extent, c,
                                    self.config.association.extent_tolerance))
            for j in taking[ok]:
                self._retire(int(j), c)
            taking = taking[~ok]
        kappa, _ = self.extents.curvature(self.lines, test)
        kappa = np.maximum(kappa, self.extents.kappa[:len(kappa)])
        cand = taking[(kappa[taking] > 0)
                      & (self._n_measured[taking] >= self.config.circle_min_measurements)]
        if len(cand) < self.config.circle_min_lines:
            return
        found = find_circle(self.lines[cand], self.line_covs[cand],
                            self.extents.tangent_ends[cand], self._viewpoints[cand],
                            self.config.circle_min_lines)
        if found is None:
            return
        members = cand[found.members]
        c = len(self.circles)
        cov = found.cov * self.config.circle_prior_inflation
        vals.insert(C(c), found.circle)
        graph.add(gtsam.PriorFactorVector(C(c), found.circle,
                                          gtsam.noiseModel.Gaussian.Covariance(cov)))
        self.circle_priors.append((c, found.circle.copy(), cov))
        self.circles = np.vstack([self.circles, found.circle])
        self.circle_covs = np.concatenate([self.circle_covs, cov[None]])
        ln, _ = orient(self.lines[members], self._viewpoints[members], found.inside)
        touch = found.circle[:2] + found.circle[2] * np.stack([np.cos(ln[:, 1]),
                                                               np.sin(ln[:, 1])], axis=-1)
        self.circle_extent.add(found.circle, np.concatenate(
            [self.extents.tangent_ends[members].reshape(-1, 2), touch]))
        self.circle_members.append([])
        self.circle_inside.append(found.inside)
        self.circle_found.append(self._step)
        for j in members:
            self._retire(int(j), c)

    def _retire(self, j: int, c: int) -> None:
        """Circle ``c`` takes over line ``j``: its extent widens by the line's, and the line
        takes no more measurements."""
        self.circle_extent.extend(c, self.circles[c], self.extents.tangent_ends[j])
        self.circle_members[c].append(j)
        self.retired[j] = True
        self.retired_at[j] = self.n_poses  # the step's pose (before its update)
        self.solver.retire(L(j))

    def circle_graph(self) -> gtsam.NonlinearFactorGraph:
        """The circle landmarks' priors and observation factors (keys ``C(c)``)."""
        return circle_graph(self.rec)

    def _merge(self, graph) -> None:
        """The online merge (:class:`SmootherConfig`) at the last refreshed estimate: ties in
        ``graph``, the merged lines' extents absorbed and the lines marked merged."""
        a_cfg = self.config.association
        self._together = grown(self._together, self.n_lines)
        pairs = merge_pairs(self.lines, self.joint_cov[3:, 3:], self.alive & ~self.retired,
                            self._together,
                            self.extents if a_cfg.extent_tolerance >= 0 else None,
                            0.0, self.config.online_merge_probability)
        for a, b, S in pairs:
            d = self.lines[b] - self.lines[a]
            d[1] = wrap_angle(d[1])
            self.solver.merge(a, b, S, graph)
            self.extents.absorb(a, b, self.lines)
            self._together[a] |= self._together[b]  # what was measured with b was with a
            self._together[:, a] |= self._together[:, b]
            # the record holds the merged graph: b's measurements are a's
            for _, ids, _, _ in self.rec.scans:
                ids[:] = [a if j == b else j for j in ids]
            self.rec.first_seen.pop(b, None)
            self.alive[b] = False
            self.merged.append((self._step, a, b, float(d @ np.linalg.solve(S, d))))

    def _refresh(self) -> None:
        """The current pose and the live lines with their joint marginal covariance (one
        Bayes-tree query per step; no marginal and no estimate of any older pose: see the
        module docstring). A merged line keeps its last estimate and covariance, uncorrelated
        (it takes no measurement)."""
        k = self.n_poses - 1
        taking = self.alive & ~self.retired
        live = np.flatnonzero(taking)
        nc = len(self.circles)
        keys = [L(int(j)) for j in live] + [C(c) for c in range(nc)]
        self.pose, lines, Pl = self.solver.current(X(k), keys)
        if nc:  # the flat vector of the lines, then the circles
            self.circles = lines[2 * len(live):].reshape(nc, 3)
            lines = lines[:2 * len(live)].reshape(-1, 2)
        if len(live) < self.n_lines or nc:
            n2 = 3 + 2 * self.n_lines
            rows = np.concatenate([[0, 1, 2], (3 + 2 * live[:, None] + np.arange(2)).ravel(),
                                   n2 + np.arange(3 * nc)])
            P = np.zeros((n2 + 3 * nc,) * 2)
            for j in np.flatnonzero(~taking):
                P[3 + 2 * j:5 + 2 * j, 3 + 2 * j:5 + 2 * j] = self.line_covs[j]
            P[np.ix_(rows, rows)] = Pl
            full = np.zeros((self.n_lines, 2))
            full[:len(self.lines)] = self.lines  # lines born this step are live
            full[live] = lines
            lines = full
        else:
            P = Pl
        # GTSAM's Pose2 marginal is in the body-frame tangent (retract applies (dx, dy) in the
        # vehicle frame); the estimate's convention (and the association's) is map-frame
        # (x, y, psi): rotate the pose rows and columns by the heading.
        T = _body_to_map(self.pose[2])
        P[:3, :] = T @ P[:3, :]
        P[:, :3] = P[:, :3] @ T.T
        P = 0.5 * (P + P.T)
        if nc:
            n2 = 3 + 2 * self.n_lines
            self._full_cov = P
            self.circle_covs = np.stack([P[n2 + 3 * c:n2 + 3 * c + 3, n2 + 3 * c:n2 + 3 * c + 3]
                                         for c in range(nc)])
            P = P[:n2, :n2].copy()
            for i, c in self._circle_pending:
                pts = segments_to_map(self.pose, self._segments[i:i + 1]).mean(axis=1)
                self.circle_extent.extend(c, self.circles[c], pts)
        self._circle_pending = []
        self.joint_cov = P
        self.pose_cov = self.joint_cov[:3, :3].copy()
        if self.n_lines:
            self.lines = lines
            self.line_covs = line_blocks(self.joint_cov)
        if self._pending:  # (extent check off: no curvature statistics, ends only)
            self.extents.widen(self.lines, self.pose, self._segments, self._pending,
                               self._observed)
        self._pending = []
        self._observed = None

    def estimate(self) -> Estimate:
        live = np.flatnonzero(self.alive)
        m = map_estimate(self.lines[live], self.line_covs[live], live, self.extents.ends[live])
        cov = self.pose_cov.copy() if self._mh is None else self._mh.pose_cov(self)
        return Estimate(self._step, m, self.pose.copy(), cov, *self._nis)

    def graph_text(self, poses: NDArray | None) -> str:
        rec, _ = renumbered(self.rec, None, self.n_poses)  # merged lines leave gaps
        rec.circle_estimates = {c: self.circles[c].copy() for c in range(len(self.circles))}
        used = sorted({j for _, ids, _, _ in self.rec.scans for j in ids})
        return graph_io.graph_text(rec, poses, self.lines[used] if used else None)

    def smoothed_isam2(self) -> NDArray:
        return self.solver.all_poses(self.n_poses)

    def result(self) -> Result:
        """The diagnostics both smoothers report; each adds its own. With multiple hypotheses
        the best one is kept first (its state, record and estimate are reported)."""
        if self._mh is not None:
            self._mh.finish(self)
        r = super().result()
        if self._mh is not None:
            r.diagnostics.update(self._mh.diagnostics())
        elif self.config.hypotheses > 1:
            r.diagnostics["hypotheses_note"] = ("one hypothesis: the fixed-lag smoother "
                                                "cannot copy its state (full iSAM2 can)")
        r.diagnostics["online_merges"] = len(self.merged)
        r.diagnostics["held_back_factors"] = self.held_factors
        r.diagnostics["held_back_rejected"] = self.held_rejected
        if self.config.circle_landmarks and not self._circles_on:
            r.diagnostics["circle_note"] = ("no circle landmarks: the fixed-lag smoother "
                                            "cannot hold them (full iSAM2 can)")
        if self.circle_priors:
            r.diagnostics["circles"] = [
                {"found_at_step": int(f), "circle": [float(v) for v in c],
                 "replaced_lines": m}
                for f, c, m in zip(self.circle_found, self.circles, self.circle_members,
                                   strict=True)]
            r.diagnostics["circle_measurements"] = int(sum(len(o[2]) for o in self.circle_obs))
        r.diagnostics["bayes_tree_destructor"] = bayes_tree_patch.status()
        return r


@register
class ISAM2Smoother(_LineSmoother):
    name = "isam2"
    description = "iSAM2 incremental smoothing with custom line factors"

    def result(self) -> Result:
        r = super().result()
        r.smoothed_trajectory = self.smoothed_isam2()
        r.smoothed_covariances = self.solver.pose_marginals(self.n_poses, r.smoothed_trajectory)
        r.diagnostics["dropped_measurements"] = self.dropped
        graph = build_graph(self.rec, self.config.robust, self.config.robust_k)  # with circles
        r.diagnostics["final_error"] = float(graph.error(self.solver.values()))
        r.exports["graph.txt"] = self.graph_text(r.smoothed_trajectory)
        return r
