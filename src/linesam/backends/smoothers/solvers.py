"""The incremental solvers behind the online smoother: full iSAM2 (:class:`_FullISAM2`) and the
fixed-lag smoother (:class:`_FixedLag`), both behind :class:`IncrementalSolver`.

Keys (``linesam.factors.graph``): ``X(k)`` is pose ``k`` (a ``Pose2``: x, y [m] and psi [rad] in
the map frame; its tangent, and so every GTSAM marginal of it, is in the body frame, see
:mod:`linesam.backends.smoothers.frames`), ``L(j)`` line ``j`` (a ``Vector2`` in normal form:
rho [m], theta [rad], the map frame), ``C(c)`` circle ``c`` (a ``Vector3``: centre x, y and
radius [m]). Full iSAM2 splits each line and circle into a chain of copies
(``m``/``n``-symbols, :func:`_copy_key`); callers only ever see ``L(j)`` and ``C(j)``, which
:meth:`IncrementalSolver.key` maps to the current copy. Why the copies, the tie's covariance and
the ordering with the lines last: docs/design-smoothers.md.
"""

from __future__ import annotations

from typing import Protocol

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.backends.circle_map import C
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.frames import pose_marginals_map_frame
from linesam.errors import EstimationError
from linesam.factors.graph import L, X, poses_of

#: A tie's covariance between consecutive copies of a line, as a fraction of the line's
#: marginal covariance at the renewal (not a setting): ties scaled to each line keep every tie's
#: conditioning against its line's own information at 1e5 (fixed and exact ties failed:
#: docs/design-smoothers.md, section 2.3). With n copies a line's marginal widens by about n
#: times this fraction.
COPY_FRACTION = 1e-5


def _copy_key(j: int, c: int, base: str = "l") -> int:
    """Key of copy ``c`` >= 1 of line ``j`` (copy 0 is ``L(j)``); with ``base`` "c", of circle
    ``j`` (copy 0 is ``C(j)``)."""
    return gtsam.symbol("m" if base == "l" else "n", (j << 24) | c)


_X_CHR, _L_CHR, _C_CHR = ord("x"), ord("l"), ord("c")  # symbol characters of X, L and C


def _copy_index(key: int | None) -> int:
    """``c`` of a copy's key (:func:`_copy_key`); 0 for None (the line's own ``L(j)``)."""
    return 0 if key is None else gtsam.Symbol(key).index() & ((1 << 24) - 1)


class IncrementalSolver(Protocol):
    """What the online smoother (:class:`~linesam.backends.smoothers.online._LineSmoother`)
    calls on its incremental solver, and nothing else. Keys are ``X(k)``, ``L(j)`` and ``C(c)``
    (a solver with copies answers for the current copy); estimates are in the map frame, the
    covariances of :meth:`current` in the Pose2 (body-frame) tangent first.

    Line copies, circles and the online merge exist only in full iSAM2: the back-end never calls
    :meth:`renew` or :meth:`merge` on a fixed-lag solver (which raises) and :meth:`retire` is a
    no-op there.
    """

    def update(self, graph: gtsam.NonlinearFactorGraph, vals: gtsam.Values,
               stamps: dict[int, float]) -> None:
        """Add the step's factors ``graph`` and new variables ``vals`` (``stamps``: the step
        index of each key the step touched, for the fixed lag) and update."""

    def current(self, pose_key: int, keys: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """The pose (x, y, psi), the landmarks ``keys`` (lines only: (n, 2); with circles the
        flat vector, lines then circles) and their joint marginal covariance."""

    def key(self, key: int) -> int:
        """The variable that currently holds ``key`` (``L(j)``, ``C(c)``; itself if no copy)."""

    def line_keys(self, ids: list[int]) -> list[int]:
        """The current variable of each line in ``ids`` (for a new scan factor)."""

    def active(self, key: int) -> bool:
        """Whether ``key`` is still a variable (false once marginalised by the fixed lag)."""

    def vector(self, key: int) -> NDArray:
        """The current estimate of a line or circle."""

    def renew(self, ids: NDArray, lines: NDArray, covs: NDArray, graph: gtsam.NonlinearFactorGraph,
              vals: gtsam.Values, base: str = "l") -> None:
        """Start a new copy of each landmark ``ids`` (``base`` "l": lines, "c": circles)."""

    def retire(self, key: int) -> None:
        """``key`` takes no more measurements."""

    def merge(self, a: int, b: int, cov: NDArray, graph: gtsam.NonlinearFactorGraph) -> None:
        """Tie line ``b`` to line ``a`` (the online merge)."""

    def all_poses(self, n: int) -> NDArray:
        """(n, 3) the last estimate of every pose."""

    def pose_marginals(self, n: int, poses: NDArray) -> NDArray | None:
        """(n, 3, 3) map-frame marginal of every pose, or None where the solver has none."""

    def values(self) -> gtsam.Values:
        """The estimate of every variable of the unsplit graph (``X``, ``L``, ``C`` keys)."""

    def clone(self) -> IncrementalSolver:
        """An independent copy (full iSAM2 only: the multiple hypotheses)."""

    def chi2(self) -> float:
        """Twice the error of every factor at the current estimate (full iSAM2 only)."""


def make_solver(config: SmootherConfig) -> _FullISAM2 | _FixedLag:
    """The solver ``config`` asks for: full iSAM2, or the fixed-lag smoother if
    ``fixed_lag_steps`` > 0, with the configured iSAM2 parameters."""
    p = gtsam.ISAM2Params()
    p.setRelinearizeThreshold(config.relinearize_threshold)
    p.relinearizeSkip = config.relinearize_skip
    p.enablePartialRelinearizationCheck = config.partial_relinearization_check
    p.setFactorization(config.factorization.upper())
    gn = gtsam.ISAM2GaussNewtonParams()
    gn.setWildfireThreshold(config.wildfire_threshold)
    p.setOptimizationParams(gn)
    return (_FixedLag(p, float(config.fixed_lag_steps)) if config.fixed_lag_steps
            else _FullISAM2(p, lines_last=config.lines_last))


class _FullISAM2:
    """The exact iSAM2 solver (every variable kept).

    Line copies (:meth:`renew`, every ``line_copy_steps`` poses): every line starts a new
    variable, tied to its previous one by a ``BetweenFactorVector`` of zero mean whose
    covariance is :data:`COPY_FRACTION` times the line's marginal covariance (a near-equality
    scaled to each line; see there for what failed). New scan factors take the current copies.
    So no variable holds more than ``line_copy_steps`` scan factors and two ties, and no line's
    current variable is older than ``line_copy_steps`` poses. Without copies every pose that
    saw a line holds a factor on it: iSAM2 gathers every factor of every re-eliminated variable
    (``ISAM2::relinearizeAffectedFactors``) and the lines are re-eliminated at every step, so
    its update is O(poses) (docs/design-smoothers.md). Every query by ``L(j)`` answers for line
    ``j``'s current copy, and :meth:`values` holds ``L(j)`` = the current copy and no other
    copy: callers see the unsplit graph's variables only.
    """

    def __init__(self, params: gtsam.ISAM2Params, copy_fraction: float = COPY_FRACTION,
                 lines_last: bool = True) -> None:
        self.isam = gtsam.ISAM2(params)
        self.lp: gtsam.Values | None = None
        self.copy_fraction = copy_fraction
        self._current: dict[int, int] = {}  # L(j) -> key of its current copy (if not L(j))
        self.lines_last = lines_last
        self._at_root: set[int] = set()  # L(j) / C(j) whose current variable is kept at the root

    def renew(self, ids: NDArray, lines: NDArray, covs: NDArray, graph, vals,
              base: str = "l") -> None:
        """Start a new copy of line ``ids[i]`` (initialised at ``lines[i]``, its current
        estimate, and tied to its last copy in ``graph`` with ``copy_fraction`` times
        ``covs[i]``, the line's current (2, 2) marginal covariance) for each ``i``; with
        ``base`` "c", of circles (``lines`` (n, 3), ``covs`` (n, 3, 3))."""
        for i, line in enumerate(lines):
            j = int(ids[i])
            key = L(j) if base == "l" else C(j)
            c = _copy_index(self._current.get(key)) + 1
            if c >= 1 << 24:
                raise EstimationError(f"landmark {j}: more than 2^24 copies")
            new = _copy_key(j, c, base)
            vals.insert(new, np.asarray(line, float))
            graph.add(self._tie(self.key(key), new, covs[i]))
            self._current[key] = new

    def _tie(self, k1: int, k2: int, cov: NDArray) -> gtsam.BetweenFactorVector:
        """``v2 - v1 = 0`` with ``copy_fraction`` times ``cov`` (d, d)."""
        d = len(cov)
        Ct = 0.5 * (cov + cov.T) * self.copy_fraction + np.eye(d) * 1e-15
        return gtsam.BetweenFactorVector(k1, k2, np.zeros(d),
                                         gtsam.noiseModel.Gaussian.Covariance(Ct))

    def clone(self) -> _FullISAM2:
        """An independent copy: GTSAM's ISAM2 copy constructor clones the Bayes tree, the
        linearisation point and the deltas (the factors, immutable, are shared)."""
        twin = _FullISAM2.__new__(_FullISAM2)
        twin.isam = gtsam.ISAM2(self.isam)
        twin.lp = None if self.lp is None else twin.isam.getLinearizationPoint()
        twin.copy_fraction, twin.lines_last = self.copy_fraction, self.lines_last
        twin._current = dict(self._current)
        twin._at_root = set(self._at_root)
        return twin

    def chi2(self) -> float:
        """Twice GTSAM's error of every factor (ties of copies and merges included) at the
        current estimate: a chi-square value (dimensionless)."""
        return 2.0 * float(self.isam.getFactorsUnsafe().error(self.isam.calculateEstimate()))

    def retire(self, key: int) -> None:
        """``key`` (``L(j)``) takes no more measurements: no longer kept at the root."""
        self._at_root.discard(key)

    def merge(self, a: int, b: int, cov: NDArray, graph) -> None:
        """Tie line ``b``'s current variable to line ``a``'s in ``graph`` (``cov``: the (2, 2)
        covariance of ``b - a``): the online merge of :class:`SmootherConfig`."""
        graph.add(self._tie(self.key(L(a)), self.key(L(b)), cov))
        self._at_root.discard(L(b))  # b takes no more measurements: no longer kept at the root

    def line_keys(self, ids: list[int]) -> list[int]:
        """The current variable of each line in ``ids``."""
        return [self.key(L(j)) for j in ids]

    def key(self, key: int) -> int:
        """The current copy of ``key`` (``L(j)`` or ``C(j)``; ``key`` itself before the first
        renewal)."""
        return self._current.get(key, key)

    def update(self, graph, vals, stamps: dict[int, float]) -> None:
        """One ``ISAM2.update``; with :attr:`lines_last` the current variable of every line and
        the new pose are ordered last (``constrainedKeys``) and the lines already in the system
        re-eliminated (``extraReelimKeys``), so they stay at the root (see
        :class:`SmootherConfig`)."""
        if not self.lines_last:
            self.isam.update(graph, vals)
        else:
            # the lines already in the system are re-eliminated too: constrained keys outside
            # the update's affected cliques are dropped by GTSAM, so a line below the root
            # would otherwise stay there until it is measured again (a copy new in ``vals`` is
            # tied to its previous one, which the tie's factor re-eliminates)
            last, again = gtsam.KeyGroupMap(), gtsam.KeyList()
            for key in vals.keys():
                sym = gtsam.Symbol(key)
                if sym.chr() in (_L_CHR, _C_CHR):
                    self._at_root.add(key)
                elif sym.chr() == _X_CHR:
                    last.insert2(key, 1)
            for base in self._at_root:
                key = self.key(base)
                last.insert2(key, 1)
                if not vals.exists(key):
                    again.push_back(key)
            self.isam.update(graph, vals, [], last, None, again)
        if self.lp is None:
            # A Python reference to iSAM2's own linearisation point (theta_, returned by
            # reference): pybind11 then hands the factor callbacks this object instead of a
            # copy of the whole Values (see linesam.factors.solve).
            self.lp = self.isam.getLinearizationPoint()

    def values(self) -> gtsam.Values:
        """The estimate of every pose and line (a line's is its current copy's)."""
        est = self.isam.calculateEstimate()
        for key, cur in self._current.items():
            est.update(key, est.atVector(cur))
            sym = gtsam.Symbol(key)
            for c in range(1, _copy_index(cur) + 1):
                est.erase(_copy_key(sym.index(), c, "l" if sym.chr() == _L_CHR else "c"))
        return est

    def pose_marginals(self, n: int, poses: NDArray) -> NDArray:
        """Map-frame marginal covariance of every pose (one Bayes-tree query each)."""
        return pose_marginals_map_frame(
            np.stack([self.isam.marginalCovariance(X(k)) for k in range(n)]), poses)

    def active(self, key: int) -> bool:
        return True

    def pose(self, key: int) -> NDArray:
        p = self.isam.calculateEstimatePose2(key)
        return np.array([p.x(), p.y(), p.theta()])

    def vector(self, key: int) -> NDArray:
        return self.isam.calculateEstimateVector(self.key(key))

    def cov(self, key: int) -> NDArray:
        return self.isam.marginalCovariance(self.key(key))

    def joint(self, keys: list[int]) -> NDArray:
        """Joint marginal covariance of ``keys`` (in that order), from the Bayes tree."""
        return self.isam.jointMarginalCovariance(
            gtsam.KeyVector([self.key(k) for k in keys])).fullMatrix()

    def current(self, pose_key: int, line_keys: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """Estimate of the pose (x, y, psi), of the lines ((n, 2) rho, theta) and their joint
        marginal covariance (Pose2 tangent first, then the lines), from one joint marginal
        Bayes net of these keys: its mean is their Gauss-Newton step, so iSAM2's whole-tree
        back-substitution (``getDelta``) is not run (docs/design-smoothers.md)."""
        line_keys = [self.key(k) for k in line_keys]
        keys = [pose_key, *line_keys]
        bn = self.isam.jointBayesNet(keys)  # conditionals in the order of ``keys``
        R, d = bn.matrix()
        Ri = np.linalg.inv(R)  # small upper-triangular: (3 + 2n) square
        step = Ri @ d.ravel()
        p = self.lp.atPose2(pose_key).retract(step[:3])
        lines = np.concatenate([self.lp.atVector(k) for k in line_keys]) + step[3:] \
            if line_keys else np.zeros(0)
        if all(gtsam.Symbol(k).chr() in (_L_CHR, ord("m")) for k in line_keys):
            lines = lines.reshape(-1, 2)  # lines only: (n, 2); with circles the flat vector
        return np.array([p.x(), p.y(), p.theta()]), lines, Ri @ Ri.T

    def all_poses(self, n: int) -> NDArray:
        return poses_of(self.isam.calculateEstimate(), n)


class _FixedLag:
    """Fixed-lag iSAM2: variables older than the lag are marginalised; their last estimates and
    covariances are kept for reporting."""

    def __init__(self, params: gtsam.ISAM2Params, lag: float) -> None:
        self.s = gtsam.IncrementalFixedLagSmoother(lag, params)
        self.lp: gtsam.Values | None = None
        self.frozen: dict[int, tuple[NDArray, NDArray | None]] = {}
        self.window: set[int] = set()
        self._last: dict[int, tuple[NDArray, NDArray | None]] = {}

    def line_keys(self, ids: list[int]) -> list[int]:
        """One variable per line (no copies in the fixed-lag smoother)."""
        return [L(j) for j in ids]

    def key(self, key: int) -> int:
        """No copies: every variable is its own."""
        return key

    def renew(self, ids, lines, covs, graph, vals, base: str = "l") -> None:
        raise NotImplementedError("no line copies in the fixed-lag smoother")

    def retire(self, key: int) -> None:
        """Nothing kept at the root: nothing to do."""

    def clone(self) -> _FixedLag:
        raise NotImplementedError("no multiple hypotheses in the fixed-lag smoother")

    def chi2(self) -> float:
        raise NotImplementedError("no multiple hypotheses in the fixed-lag smoother")

    def merge(self, a: int, b: int, cov: NDArray, graph) -> None:
        raise NotImplementedError("no online merge in the fixed-lag smoother")

    def update(self, graph, vals, stamps: dict[int, float]) -> None:
        before = self.window | set(stamps)
        self.s.update(graph, vals, stamps)
        if self.lp is None:  # held reference: no Values copy per callback (see _FullISAM2)
            self.lp = self.s.getLinearizationPoint()
        est = self.s.calculateEstimate()
        now = set(est.keys())
        for key in before - now:  # just marginalised: keep their last values
            if key in self._last:
                self.frozen[key] = self._last[key]
        self.window = now
        self._last = {}
        for key in now:
            sym = gtsam.Symbol(key)
            val = (np.array([est.atPose2(key).x(), est.atPose2(key).y(), est.atPose2(key)
                             .theta()]) if sym.chr() == ord("x") else est.atVector(key))
            self._last[key] = (val, None)

    def active(self, key: int) -> bool:
        return key in self.window

    def pose(self, key: int) -> NDArray:
        return self._last[key][0] if key in self._last else self.frozen[key][0]

    def vector(self, key: int) -> NDArray:
        return self.pose(key)

    def cov(self, key: int) -> NDArray:
        if key in self.window:
            c = self.s.marginalCovariance(key)
            if key in self._last:
                self._last[key] = (self._last[key][0], c)
            return c
        c = self.frozen[key][1]
        return c if c is not None else np.eye(2) * 1e6

    def joint(self, keys: list[int]) -> NDArray:
        """Block-diagonal: the window's marginals and the frozen ones of marginalised keys."""
        return _blockdiag_any([self.cov(k) for k in keys])

    def current(self, pose_key: int, line_keys: list[int]) -> tuple[NDArray, NDArray, NDArray]:
        """Pose, lines ((n, 2)) and their (block-diagonal) joint covariance."""
        lines = np.stack([self.vector(k) for k in line_keys]) if line_keys else np.zeros((0, 2))
        return self.pose(pose_key), lines, self.joint([pose_key, *line_keys])

    def all_poses(self, n: int) -> NDArray:
        return np.array([self.pose(X(k)) for k in range(n)])

    def pose_marginals(self, n: int, poses: NDArray) -> NDArray | None:
        """Marginals of marginalised poses are not kept: none."""
        return None

    def values(self) -> gtsam.Values:
        out = gtsam.Values()
        for key, (val, _) in {**self.frozen, **self._last}.items():
            if gtsam.Symbol(key).chr() == ord("x"):
                out.insert(key, gtsam.Pose2(*val))
            else:
                out.insert(key, np.asarray(val, float))
        return out


def _blockdiag_any(blocks: list[NDArray]) -> NDArray:
    n = sum(b.shape[0] for b in blocks)
    out = np.zeros((n, n))
    o = 0
    for b in blocks:
        d = b.shape[0]
        out[o:o + d, o:o + d] = b
        o += d
    return out
