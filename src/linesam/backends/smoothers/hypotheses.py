"""Multiple hypotheses at weak heading steps for the online smoother (``hypotheses`` > 1 in
:class:`~linesam.backends.smoothers.config.SmootherConfig`; after Hsiao and Kaess, MH-iSAM2,
ICRA 2019, in its simplest form: whole hypotheses, no shared Bayes tree).

An odometry step whose heading std exceeds ``hypothesis_heading_std_deg`` barely fixes the
heading of what follows; in a scene with a near rotational symmetry (the arena: about 60 deg
about its centre) the scan then fits a rotated copy of the map about as well as the truth, and the
single association picks one for good. Here the smoother branches at such a step: besides the
prediction as is, the prediction's heading rotated (about its position) by the best minima of a
rigid score of the step's scan against the map (:func:`candidate_rotations`); each hypothesis is
a copy of the whole smoother (:meth:`~linesam.backends.smoothers.online._LineSmoother.clone`,
its own iSAM2) associated and solved at its own prediction, and every later step goes to every
live hypothesis. Score of a hypothesis (:func:`score`): its graph's chi-square at its estimate
(twice GTSAM's error; odometry, compass, scans, ties) plus ``hypothesis_new_cost`` per
measurement that started a line or was dropped (so a hypothesis cannot gain by explaining less); all
hypotheses hold the same measurements, so the scores compare. After each step a hypothesis
whose score exceeds the best's by more than ``hypothesis_prune`` leaves; ``hypothesis_steps``
poses after the branch, at the next weak step and at the end only the best is kept. The
reported hypothesis is the smoother's own state (its estimate, record and so ``batch``'s
start), the others are held by :class:`Hypotheses`; while several live, another becomes the
smoother's state only when its score is lower by more than ``hypothesis_switch`` (0: the best
always). Angles in radians, map frame, counter-clockwise.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam.errors import EstimationError
from linesam.factors.line_factor import line_error
from linesam.geometry.angles import wrap_angle

if TYPE_CHECKING:  # (online imports this module)
    from linesam.backends.smoothers.config import SmootherConfig
    from linesam.backends.smoothers.online import _LineSmoother
    from linesam.steps import Step

#: The rigid score's grid of rotations [rad]: 2.5 deg steps over (-177.5, 180] deg (realign's)
GRID = np.deg2rad(2.5) * np.arange(-71, 73)


def rigid_costs(pred: NDArray, heading_var: float, pos_cov: NDArray, z: NDArray, R: NDArray,
                lines: NDArray, new_gate: float) -> NDArray:
    """(len(GRID),) the rigid score of the scan ``z`` (m, 2; vehicle frame, covariances ``R``
    (m, 2, 2)) from the predicted pose ``pred`` (x, y, psi) with its heading rotated by each of
    :data:`GRID`: per measurement the squared Mahalanobis distance to its nearest line of
    ``lines`` (n, 2; map frame), capped at ``new_gate``, summed, plus the rotation's prior cost
    ``d^2 / heading_var``. The rho variances are widened by half the trace of the predicted
    position covariance ``pos_cov`` (2, 2) (the position is not rotated)."""
    m, n, g = len(z), len(lines), len(GRID)
    Rw = np.array(R, float)
    Rw[:, 0, 0] += 0.5 * float(np.trace(pos_cov))
    poses = np.repeat(np.asarray(pred, float)[None], g, 0)
    poses[:, 2] = wrap_angle(poses[:, 2] + GRID)
    cost = GRID**2 / heading_var
    Ri = np.linalg.inv(Rw)
    for r in range(g):  # (m n) pairs per rotation: small
        e, _, _ = line_error(poses[r], np.tile(lines, (m, 1)), np.repeat(z, n, 0))
        d2 = np.einsum("ki,kij,kj->k", e, np.repeat(Ri, n, 0), e).reshape(m, n)
        cost[r] += np.minimum(d2.min(axis=1), new_gate).sum()
    return cost


def candidate_rotations(cost: NDArray, k: int, separation: float, margin: float) -> list[float]:
    """Up to ``k`` rotations [rad] of :data:`GRID` at local minima of ``cost`` (circular) other
    than no rotation, the lowest first, each at least ``separation`` [rad] from the others, and
    within ``margin`` of the least cost near no rotation (within ``separation`` / 2). A minimum
    near no rotation is kept: the prediction as is may associate with another basin."""
    near = np.abs(GRID) <= 0.5 * separation
    ref = float(cost[near].min())
    left, right = np.roll(cost, 1), np.roll(cost, -1)
    minima = np.flatnonzero((cost <= left) & (cost <= right) & (cost <= ref + margin))
    out: list[float] = []
    for i in minima[np.argsort(cost[minima], kind="stable")]:
        d = float(GRID[i])
        if d == 0.0 or any(abs(wrap_angle(d - c)) < separation for c in out):
            continue
        out.append(d)
        if len(out) == k:
            break
    return out


def score(h: _LineSmoother, new_cost: float) -> float:
    """A hypothesis's score: its chi-square plus ``new_cost`` per measurement that started a
    line or was dropped (see the module docstring)."""
    return h.solver.chi2() + new_cost * (h.n_lines + h.dropped)


class Hypotheses:
    """The hypotheses besides the smoother's own state (the best), and their books."""

    def __init__(self, config: SmootherConfig) -> None:
        self.cfg = config
        self.alts: list[_LineSmoother] = []
        self.branched_at = 0  # pose index of the live branch
        self.new_gate = float(chi2.ppf(config.association.new_landmark_probability, 2))
        self.new_cost = config.hypothesis_new_cost
        self.branches: list[dict[str, Any]] = []  # per branch: step, rotations [deg], kept
        self.switches = 0  # steps at which another hypothesis became the best
        self.pruned = 0

    def _is_weak(self, host: _LineSmoother, step: Step) -> bool:
        odo = step.odometry
        return bool(host.n_poses and odo is not None and np.sqrt(odo.cov[2, 2])
                    > np.deg2rad(self.cfg.hypothesis_heading_std_deg))

    def step(self, host: _LineSmoother, step: Step) -> None:
        """``step`` to every live hypothesis (at a weak heading step each branches first), then
        the pruning."""
        weak = self._is_weak(host, step)
        if weak and host.n_poses - self.branched_at > self.cfg.hypothesis_steps:
            self._keep_best(host)  # the live set is too old: only the best branches
        if weak and not self.alts:
            self.branched_at = host.n_poses
        parents = [host, *self.alts]
        children = ([self._children(h, step) for h in parents] if weak
                    else [([], [])] * len(parents))
        alive = []
        for h, (rots, kids) in zip(parents, children, strict=True):
            try:
                h.advance(step)
            except EstimationError:
                if h is host:  # the smoother's own state: as without hypotheses
                    raise
                continue
            alive.append(h)
            kept = self._distinct(h, kids)
            alive += kept
            if weak:
                self.branches.append({"step": int(step.index), "kept": len(kept),
                                      "rotations_deg": [round(float(np.rad2deg(d)), 1)
                                                        for d in rots]})
        self.alts = alive[1:]
        if self.alts:
            self._prune(host)

    def _children(self, h: _LineSmoother, step: Step
                  ) -> tuple[list[float], list[_LineSmoother]]:
        """The candidate rotations [rad] (:func:`candidate_rotations`) of ``h``'s prediction at
        the weak step and the copies of ``h`` each at one, associated and solved (before ``h``
        takes the step itself)."""
        cfg = self.cfg
        live = np.flatnonzero(h.alive & ~h.retired)
        z = step.measurements.z_vehicle
        rots: list[float] = []
        if len(live) and len(z):
            u, Q = step.odometry.delta, step.odometry.cov
            pred = h.pose.copy()
            c, s_ = np.cos(pred[2]), np.sin(pred[2])
            pred[:2] += [c * u[0] - s_ * u[1], s_ * u[0] + c * u[1]]
            pred[2] = wrap_angle(pred[2] + u[2])
            cost = rigid_costs(pred, float(h.pose_cov[2, 2] + Q[2, 2]),
                               h.pose_cov[:2, :2] + Q[:2, :2], z,
                               step.measurements.R_vehicle, h.lines[live], self.new_gate)
            rots = candidate_rotations(cost, cfg.hypotheses - 1,
                                       np.deg2rad(cfg.hypothesis_separation_deg),
                                       cfg.hypothesis_prune)
        kids = []
        for d in rots:
            t = h.clone()
            t._rotation = d
            try:
                t.advance(step)
            except EstimationError:
                continue
            finally:
                t._rotation = 0.0
            kids.append(t)
        return rots, kids

    def _distinct(self, h: _LineSmoother, kids: list[_LineSmoother]) -> list[_LineSmoother]:
        """The copies of ``h`` whose solved heading is at least half the separation from
        ``h``'s and from each other's (the others reached the same hypothesis)."""
        half = 0.5 * np.deg2rad(self.cfg.hypothesis_separation_deg)
        kept: list[_LineSmoother] = []
        for t in kids:
            if all(abs(wrap_angle(t.pose[2] - o.pose[2])) >= half for o in [h, *kept]):
                kept.append(t)
        return kept

    def _prune(self, host: _LineSmoother) -> None:
        """Drop the hypotheses beyond ``hypothesis_prune`` of the best and all but the best
        ``hypotheses`` (all but the best ``hypothesis_steps`` poses after the live set's first
        branch); the best becomes the smoother's state."""
        hyps = [host, *self.alts]
        s = np.array([score(h, self.new_cost) for h in hyps])
        best = int(np.argmin(s))
        if host.n_poses - self.branched_at > self.cfg.hypothesis_steps:
            keep = [best]
        else:
            keep = [int(i) for i in np.argsort(s, kind="stable")[:self.cfg.hypotheses]
                    if s[i] - s[best] <= self.cfg.hypothesis_prune]
            if 0 in keep and s[0] - s[best] <= self.cfg.hypothesis_switch:
                best = 0  # the reported hypothesis stays until another beats it clearly
        self.pruned += len(hyps) - len(keep)
        holder = list(hyps)  # holder[i]: the object that holds hypothesis i's state
        if best != 0:
            self._swap(host, hyps[best])  # the host now holds the best, hyps[best] the old host
            holder[0], holder[best] = hyps[best], host
            self.switches += 1
        self.alts = [holder[i] for i in keep if i != best]

    def _swap(self, host: _LineSmoother, other: _LineSmoother) -> None:
        """Exchange the states of ``host`` and ``other``; the host keeps the trajectory it
        reported (its last pose now the new best's) and this manager."""
        reported = host._trajectory
        host.__dict__, other.__dict__ = other.__dict__, host.__dict__
        host._mh, other._mh = self, None
        host._trajectory, other._trajectory = reported, list(reported)  # not shared
        reported[-1] = host.pose.copy()

    def _keep_best(self, host: _LineSmoother) -> None:
        """Only the best hypothesis is kept (the smoother's state after the last pruning)."""
        self.pruned += len(self.alts)
        self.alts = []

    def finish(self, host: _LineSmoother) -> None:
        """At the end: the best hypothesis becomes the smoother's state, the others leave."""
        if self.alts:
            hyps = [host, *self.alts]
            best = int(np.argmin([score(h, self.new_cost) for h in hyps]))
            if best:
                self._swap(host, hyps[best])
                self.switches += 1
            self.pruned += len(self.alts)
            self.alts = []

    def diagnostics(self) -> dict[str, Any]:
        """``mh_*``: weak steps branched, hypotheses kept at them, switches of the best,
        hypotheses pruned, and each branch's step, rotations tried [deg] and copies kept."""
        return {"mh_branches": len(self.branches),
                "mh_hypotheses_kept": int(sum(b["kept"] for b in self.branches)),
                "mh_switches": self.switches, "mh_pruned": self.pruned,
                "mh_branch_log": self.branches}
