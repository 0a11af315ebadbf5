"""Hypothesisers: the distances and gates of a scan's line measurements against a prediction.

Every distance is a squared Mahalanobis distance of an innovation computed in the chart aligned
to the landmark (:func:`linesam.geometry.lines.align_to`, :func:`~linesam.geometry.lines.
line_residual`), so a measurement written as the twin ``(-rho, theta + pi)`` of a landmark near
the origin is still recognised as the same line. A hypothesiser returns :class:`Hypotheses`:

* ``d2`` (M, L): per pair, the individual distance (infinite where a mask removed the pair);
* ``ic_gate`` and ``new_gate``: the chi-square (2 dof) gates of individual compatibility and of
  a new landmark (an unpaired measurement beyond it for every landmark starts one);
* :meth:`Hypotheses.joint_d2`: the distance of the stacked innovation of a set of pairs, with
  the joint covariance of the prediction and of the scan's measurements (``R_joint``, the
  covariance between the measurements of one scan, where the scan has one).

:class:`LineHypothesiser` serves the back-ends that estimate the vehicle pose (filters and
smoothers alike: each gives its predicted pose, its signed-chart lines and their joint
covariance); :class:`MapHypothesiser` the map-frame line maps with independent landmarks and a
known pose (``kf``). Masks (extent checks, curvature tests, marginalised lines) and model-error
terms are arguments of a call, never state.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from linesam.association.base import gate, inv2
from linesam.geometry.lines import align_to, flip_covariance, line_residual
from linesam.geometry.transforms import h

if TYPE_CHECKING:
    from linesam.association.clutter import ClutterModel

Pairs = Sequence[tuple[int, int]]


class Linearisation(NamedTuple):
    """Every measurement against every landmark at the predicted state: innovations ``nu``
    (M, L, 2), Jacobian blocks ``Jp`` (M, L, 2, 3) on the pose and ``Jl`` (M, L, 2, 2) on the
    line (branch chosen per pair by alignment to the measured line) and the measurements ``z``
    (M, 2) themselves."""

    nu: NDArray
    Jp: NDArray
    Jl: NDArray
    z: NDArray


class MapInnovations(NamedTuple):
    """Map-frame innovations of every measurement against every landmark (identity
    observation): ``nu`` (M, K, 2), ``S`` and ``S_inv`` (M, K, 2, 2), ``det`` (M, K) and
    ``R_aligned`` (M, K, 2, 2), the measurement covariance in each landmark's chart."""

    nu: NDArray
    S: NDArray
    S_inv: NDArray
    det: NDArray
    R_aligned: NDArray


def predicted_observations(x: NDArray, z: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Innovations and Jacobian blocks of every measurement ``z`` (M, 2, vehicle frame) against
    every line of ``x = (pose, rho_1, theta_1, ...)`` (map frame, signed chart): ``nu``, ``Jp``,
    ``Jl`` of :class:`Linearisation`, the branch chosen per pair by alignment to the measured
    line (the rho row negated with it)."""
    lines = x[3:].reshape(-1, 2)
    pred = h(x[:3], lines, signed=True)  # (L, ...)
    nu, flip = line_residual(z[:, None, :], pred.line[None, :, :])
    sign = np.where(flip, -1.0, 1.0)[..., None]
    Jp = np.broadcast_to(pred.J_pose, (*flip.shape, 2, 3)).copy()
    Jl = np.broadcast_to(pred.J_line, (*flip.shape, 2, 2)).copy()
    Jp[..., 0, :] *= sign
    Jl[..., 0, :] *= sign
    return nu, Jp, Jl


def aligned_innovations(means: NDArray, covs: NDArray, z: NDArray, R: NDArray
                        ) -> MapInnovations:
    """Map-frame innovations of every measurement ``z`` (M, 2), ``R`` (M, 2, 2) against every
    landmark ``means`` (K, 2, signed chart), ``covs`` (K, 2, 2), the measurement aligned to
    each landmark's chart; ``d2`` is ``einsum(nu, S_inv, nu)`` (:func:`map_d2`)."""
    z_al, flip = align_to(means[None, :, :], z[:, None, :])
    R_al = flip_covariance(np.broadcast_to(R[:, None], (*flip.shape, 2, 2)), flip)
    nu = z_al - means[None]
    S = covs[None] + R_al
    S_inv, det = inv2(S)
    return MapInnovations(nu, S, S_inv, det, R_al)


def map_d2(inn: MapInnovations) -> NDArray:
    """(M, K) squared Mahalanobis distances of :func:`aligned_innovations`."""
    return np.einsum("mki,mkij,mkj->mk", inn.nu, inn.S_inv, inn.nu)


def block_diagonal(blocks) -> NDArray:
    """Block-diagonal matrix of (2, 2) blocks."""
    n = 2 * len(blocks)
    out = np.zeros((n, n))
    for k, b in enumerate(blocks):
        out[2 * k:2 * k + 2, 2 * k:2 * k + 2] = b
    return out


@dataclass(frozen=True, eq=False)
class JointModel:
    """The stacked innovations of a set of candidate pairs and their joint covariance, from
    which the joint distance of any subset is read: ``pairs`` (Np, 2) ``(measurement,
    landmark)``, ``v`` (2 Np,) the innovations (pair ``p`` on rows ``2p, 2p + 1``), ``S``
    (2 Np, 2 Np) their covariance (prediction and measurements, cross terms included)."""

    pairs: NDArray[np.int64]
    v: NDArray
    S: NDArray

    @functools.cached_property
    def index(self) -> dict[tuple[int, int], int]:
        return {(int(i), int(j)): p for p, (i, j) in enumerate(self.pairs)}

    def rows(self, pairs: Pairs) -> NDArray[np.int64]:
        """Rows of ``v`` and ``S`` of ``pairs`` (each must be a candidate)."""
        p = np.array([self.index[(int(i), int(j))] for i, j in pairs], dtype=np.int64)
        return (2 * p[:, None] + np.arange(2)).ravel()

    def d2(self, pairs: Pairs) -> float:
        """``v^T S^-1 v`` of the stacked innovation of ``pairs`` (0 for none)."""
        if not len(pairs):
            return 0.0
        ix = self.rows(pairs)
        v = self.v[ix]
        try:
            return float(v @ np.linalg.solve(self.S[np.ix_(ix, ix)], v))
        except np.linalg.LinAlgError:
            return np.inf


@dataclass(frozen=True, eq=False)
class Hypotheses:
    """The hypotheses of one scan against one prediction (module docstring).

    ``d2`` (M, L): the individual distances the association uses (masked pairs infinite);
    ``individual`` (M, L): the same before the masks; ``gate_probability``: of ``ic_gate`` (2
    dof) and of the joint gates (2k dof for k pairs); ``joint_model``: builds the
    :class:`JointModel` of the given candidate pairs (``None``: the pairs are independent,
    their joint distance the sum of theirs); ``model``: what the update needs (a
    :class:`Linearisation` or :class:`MapInnovations`); ``pairs_cov``: the stacked measurement
    covariance of a set of pairs as the joint distance uses it (``None`` when not known);
    ``log_det`` (M, L): ``log det S`` of each pair's innovation covariance [log(m^2 rad^2)]
    (``None`` when not known); ``clutter``: the clutter model the clutter-aware associator
    weighs the hypotheses with (:class:`~linesam.association.clutter.ClutterModel`; ``None``:
    its defaults).
    """

    d2: NDArray
    individual: NDArray
    gate_probability: float
    new_landmark_probability: float
    joint_model: Callable[[NDArray], JointModel] | None = None
    model: Linearisation | MapInnovations | None = None
    pairs_cov: Callable[[Pairs], NDArray] | None = None
    log_det: NDArray | None = None
    clutter: ClutterModel | None = None

    @property
    def ic_gate(self) -> float:
        return gate(self.gate_probability, 2)

    @property
    def new_gate(self) -> float:
        return gate(self.new_landmark_probability, 2)

    @property
    def compatible(self) -> NDArray[np.bool_]:
        """(M, L) the pairs within the individual gate (after the masks)."""
        return self.d2 <= self.ic_gate

    @functools.cached_property
    def joint(self) -> JointModel:
        """The :class:`JointModel` of every individually compatible pair (built on first use:
        only joint tests need it)."""
        pairs = np.argwhere(self.compatible).astype(np.int64)
        if self.joint_model is not None:
            return self.joint_model(pairs)
        # independent pairs: each one's whitened innovation (sqrt d2, 0), unit covariance
        d2 = self.d2[pairs[:, 0], pairs[:, 1]]
        return JointModel(pairs, np.stack([np.sqrt(d2), np.zeros(len(d2))], -1).ravel(),
                          np.eye(2 * len(pairs)))

    def joint_d2(self, pairs: Pairs) -> float:
        """Joint distance of ``pairs`` (individually compatible ones)."""
        return self.joint.d2(pairs)


def _masked(d2: NDArray, allowed: NDArray | None) -> NDArray:
    if allowed is None or d2.shape[1] == 0:
        return d2
    return np.where(allowed, d2, np.inf)


@dataclass(frozen=True)
class LineHypothesiser:
    """Hypotheses of vehicle-frame line measurements against a predicted pose and map lines
    (the first-order, EKF linearisation of the piecewise ``h`` of
    :mod:`linesam.geometry.transforms`).

    :meth:`hypothesise` takes ``x = (pose, rho_1, theta_1, ...)`` (map frame, lines in the
    signed chart) with its joint covariance ``P``, the scan's measurements ``z`` (M, 2),
    ``R`` (M, 2, 2) and, where the scan has one, their joint covariance ``R_joint`` (2M, 2M;
    ``R`` its diagonal blocks); ``model_error`` (M, L, 2, 2), if given, adds to the pair's
    measurement covariance (gates and joint distances); ``allowed`` (M, L) masks pairs.
    """

    gate_probability: float
    new_landmark_probability: float

    def hypothesise(self, x: NDArray, P: NDArray, z: NDArray, R: NDArray,
                    R_joint: NDArray | None = None, model_error: NDArray | None = None,
                    allowed: NDArray | None = None) -> Hypotheses:
        z = np.asarray(z, dtype=float)
        L = (len(x) - 3) // 2
        if L == 0 or len(z) == 0:
            d2 = np.zeros((len(z), L))
            return Hypotheses(d2, d2, self.gate_probability, self.new_landmark_probability)
        nu, Jp, Jl = predicted_observations(x, z)
        lin = Linearisation(nu, Jp, Jl, z)
        Pxx = P[:3, :3]
        idx = 3 + 2 * np.arange(L)
        Pxl = np.stack([P[:3, i:i + 2] for i in idx])  # (L, 3, 2)
        Pll = np.stack([P[i:i + 2, i:i + 2] for i in idx])  # (L, 2, 2)
        S = (Jp @ Pxx @ np.swapaxes(Jp, -1, -2)
             + Jp @ Pxl[None] @ np.swapaxes(Jl, -1, -2)
             + Jl @ np.swapaxes(Pxl, -1, -2)[None] @ np.swapaxes(Jp, -1, -2)
             + Jl @ Pll[None] @ np.swapaxes(Jl, -1, -2)
             + R[:, None])
        if model_error is not None:
            S = S + model_error[:, :L]
        S_inv, det = inv2(S)
        d2 = np.einsum("mli,mlij,mlj->ml", nu, S_inv, nu)
        d2 = np.where(det > 0, d2, np.inf)

        def pairs_cov(pairs: Pairs) -> NDArray:
            """The scan covariance block of the pairs' measurements (block-diagonal without
            ``R_joint``) plus each pair's model error."""
            if R_joint is None:
                out = block_diagonal([R[i] for i, _ in pairs])
            else:
                rows = np.ravel([[2 * i, 2 * i + 1] for i, _ in pairs])
                out = R_joint[np.ix_(rows, rows)]
            if model_error is not None:
                out = out + block_diagonal([model_error[i, j] for i, j in pairs])
            return out

        def joint_model(pairs: NDArray) -> JointModel:
            i, j = pairs[:, 0], pairs[:, 1]
            A = np.concatenate([Jp[i, j], Jl[i, j]], axis=-1)  # (Np, 2, 5) on (pose, line j)
            cols = np.concatenate([np.broadcast_to(np.arange(3), (len(j), 3)),
                                   3 + 2 * j[:, None] + np.arange(2)], axis=1)
            return stacked_model(pairs, nu[i, j], A, cols, P, pairs_cov(list(map(tuple,
                                                                                pairs))))

        with np.errstate(divide="ignore", invalid="ignore"):
            log_det = np.where(det > 0, np.log(np.where(det > 0, det, 1.0)), np.inf)
        return Hypotheses(_masked(d2, allowed), d2, self.gate_probability,
                          self.new_landmark_probability, joint_model, lin, pairs_cov, log_det)


@dataclass(frozen=True)
class MapHypothesiser:
    """Hypotheses of map-frame line measurements against independent map-frame landmarks
    (identity observation, the pose known): ``means`` (K, 2) in the signed chart, ``covs``
    (K, 2, 2); ``z`` (M, 2), ``R`` (M, 2, 2) each aligned to the landmark's chart. Landmarks
    and measurements are independent, so a joint distance is the sum of the pairs'."""

    gate_probability: float
    new_landmark_probability: float

    def hypothesise(self, means: NDArray, covs: NDArray, z: NDArray, R: NDArray,
                    allowed: NDArray | None = None) -> Hypotheses:
        if len(means) == 0 or len(z) == 0:
            d2 = np.zeros((len(z), len(means)))
            return Hypotheses(d2, d2, self.gate_probability, self.new_landmark_probability)
        inn = aligned_innovations(means, covs, z, R)
        d2 = map_d2(inn)
        with np.errstate(divide="ignore", invalid="ignore"):
            log_det = np.where(inn.det > 0, np.log(np.where(inn.det > 0, inn.det, 1.0)), np.inf)
        return Hypotheses(_masked(d2, allowed), d2, self.gate_probability,
                          self.new_landmark_probability, model=inn, log_det=log_det)


def stacked_model(pairs: NDArray, nu: NDArray, A: NDArray, cols: NDArray, P: NDArray,
                  R_pairs: NDArray) -> JointModel:
    """The :class:`JointModel` of ``pairs`` (Np, 2) whose innovations ``nu`` (Np, 2) are
    linear in a state of covariance ``P``: pair ``p``'s Jacobian ``A[p]`` (2, w) acts on the
    state's entries ``cols[p]`` (w,) (pad with zero columns to a common ``w``); ``R_pairs``
    (2 Np, 2 Np): the pairs' measurement covariance."""
    Pg = P[cols[:, None, :, None], cols[None, :, None, :]]  # (Np, Np, w, w)
    n = 2 * len(pairs)
    S = np.einsum("pia,pqab,qjb->piqj", A, Pg, A, optimize=True).reshape(n, n) + R_pairs
    return JointModel(np.asarray(pairs, np.int64), np.asarray(nu, float).reshape(-1),
                      0.5 * (S + S.T))
