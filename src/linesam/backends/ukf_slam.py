"""``ukf``: UKF-SLAM on the same state as ``ekf`` (pose + signed-chart map lines).

The unscented transform is applied to the part of the state each operation touches, and the
cross-covariance with the rest of the state follows by linear regression (exact when the rest is
jointly Gaussian with that part, which it is under the filter's own assumptions):

* prediction: sigma points over (pose, odometry noise), propagated through ``x (+) (u + w)``;
* update: sigma points over (pose, associated lines); each sigma point's predicted line is
  written in the sign closest to the measured line (:func:`linesam.geometry.lines.line_residual`),
  so a sigma point that falls on the other branch of the piecewise model yields a residual next
  to the others instead of one shifted by pi, and cannot corrupt the mean;
* new lines: sigma points over (pose, measurement) through ``g``, lines aligned to the central
  sigma point before averaging.

Angles are averaged as wrapped differences from the central sigma point. Scaled sigma points
(alpha, beta, kappa); the defaults (1, 0, 0) give positive weights, so every sigma-point
covariance is a positively weighted sum of outer products, PSD by construction. The update is
not the difference ``P - K S K^T`` but its Joseph form ``(I - K H) P (I - K H)^T + K R' K^T``,
a sum of PSD terms as in the EKF (:func:`~linesam.backends.line_ekf.joseph`): ``H`` is the
statistical linearisation (the regression of the sigma points' predicted measurements on the
updated block) and ``R'`` the measurement noise plus the weighted outer products of the
regression's residuals (what ``H`` does not explain). The two are equal when the sigma points'
sample covariance is the block's covariance (to rounding on the arena's conditions); when the
spread of an angle wraps it is not, and the difference can be indefinite. Individual
compatibility for association uses the EKF linearisation (shared with ``ekf``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.association import Hypotheses
from linesam.backends.base import Context, register
from linesam.backends.ekf_slam import FilterSLAM
from linesam.backends.line_ekf import LineEKF, joseph, update_cov
from linesam.backends.slam_common import SLAMConfig
from linesam.config import Range, Tunable
from linesam.errors import EstimationError
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.lines import align_to, line_residual
from linesam.geometry.transforms import compose, g, h


@dataclass(frozen=True)
class UKFConfig(SLAMConfig):
    """Scaled unscented transform parameters."""

    alpha: Annotated[float, Range(1e-3, 10.0), Tunable(0.1, 2.0, "log")] = 1.0
    beta: Annotated[float, Range(0.0, 10.0)] = 0.0
    kappa: Annotated[float, Range(0.0, 100.0), Tunable(0.0, 3.0)] = 0.0


def _psd_check(cov: NDArray, what: str, step_index: int) -> tuple[NDArray, NDArray]:
    """Eigen-decomposition of a symmetric matrix that must be PSD; :class:`EstimationError`
    naming the step when an eigenvalue is negative beyond rounding (1e-10 of the largest)."""
    w, V = np.linalg.eigh(0.5 * (cov + cov.T))
    if w.min() < -1e-10 * max(abs(w.max()), 1e-300):
        raise EstimationError(f"step {step_index}: {what} covariance is not positive "
                              f"semi-definite (min eigenvalue {w.min():.3g})")
    return np.clip(w, 0.0, None), V


def sigma_points(mean: NDArray, cov: NDArray, alpha: float, beta: float, kappa: float,
                 step_index: int):
    """``(X (2n+1, n), wm, wc)`` scaled sigma points (Julier 2002).

    The square root is the Cholesky factor, or for a singular PSD ``cov`` (e.g. an exactly
    known start pose) its eigen square root, which is exact there; an indefinite ``cov`` is an
    :class:`EstimationError` naming the step (a filter that lost definiteness has failed)."""
    n = len(mean)
    lam = alpha**2 * (n + kappa) - n
    try:
        L = np.linalg.cholesky((n + lam) * 0.5 * (cov + cov.T))
    except np.linalg.LinAlgError:
        w, V = _psd_check(cov, "sigma-point", step_index)
        L = V * np.sqrt(w * (n + lam))
    X = np.vstack([mean, mean + L.T, mean - L.T])
    wm = np.full(2 * n + 1, 1.0 / (2 * (n + lam)))
    wc = wm.copy()
    wm[0] = lam / (n + lam)
    wc[0] = wm[0] + 1 - alpha**2 + beta
    return X, wm, wc


def _regression(C: NDArray, P: NDArray, what: str, step_index: int) -> NDArray:
    """``C P^-1``: the linear-regression gain of a cross-covariance ``C`` on a state block of
    covariance ``P``. Cholesky when ``P`` is positive definite; for a singular PSD ``P`` the
    pseudo-inverse, the exact regression on its support (``C`` vanishes off it); an indefinite
    ``P`` is an :class:`EstimationError` naming the step."""
    try:
        cho = np.linalg.cholesky(0.5 * (P + P.T))
    except np.linalg.LinAlgError:
        w, V = _psd_check(P, what, step_index)
        inv = np.where(w > 1e-12 * max(w.max(), 1e-300), 1.0 / np.where(w > 0, w, 1.0), 0.0)
        return C @ (V * inv) @ V.T
    return np.linalg.solve(cho.T, np.linalg.solve(cho, C.T)).T


def _angle_mean(X: NDArray, wm: NDArray, angle_cols) -> tuple[NDArray, NDArray]:
    """Weighted mean with angle columns averaged as wrapped differences from X[0]; returns the
    mean and the deviations (angles wrapped)."""
    D = X - X[0]
    D[:, angle_cols] = angle_diff(X[:, angle_cols], X[0, angle_cols])
    mean_d = wm @ D
    mean = X[0] + mean_d
    mean[angle_cols] = wrap_angle(mean[angle_cols])
    return mean, D - mean_d


class LineUKF(LineEKF):
    """The UKF over the :class:`LineEKF` state. Every operation takes the index of the step it
    serves, so a numerical failure is an :class:`EstimationError` naming that step."""

    def __init__(self, pose, pose_cov, cfg: UKFConfig) -> None:
        super().__init__(pose, pose_cov)
        self.ut = (cfg.alpha, cfg.beta, cfg.kappa)

    def predict(self, u: NDArray, Q: NDArray, step_index: int | None = None) -> None:
        k = -1 if step_index is None else step_index
        Pxx = self.P[:3, :3]
        mean = np.concatenate([self.x[:3], np.zeros(3)])
        cov = np.zeros((6, 6))
        cov[:3, :3], cov[3:, 3:] = Pxx, Q
        X, wm, wc = sigma_points(mean, cov, *self.ut, k)
        Y = compose(X[:, :3], u + X[:, 3:])
        y, dY = _angle_mean(Y, wm, [2])
        dX = X[:, :3] - self.x[:3]
        Pyy = (wc[:, None] * dY).T @ dY
        Cyx = (wc[:, None] * dY).T @ dX  # (3, 3)
        A = _regression(Cyx, Pxx, "pose", k)
        self.P[:3, 3:] = A @ self.P[:3, 3:]
        self.P[3:, :3] = self.P[:3, 3:].T
        self.P[:3, :3] = Pyy
        self.x[:3] = y
        self._symmetrise()

    def update(self, pairs, hyp: Hypotheses, step_index: int,
               update_error: NDArray | None = None) -> float:
        lines = sorted({j for _, j in pairs})
        sub = np.r_[0, 1, 2, *[3 + 2 * j + k for j in lines for k in (0, 1)]]
        pos = {j: 3 + 2 * r for r, j in enumerate(lines)}
        Psub = self.P[np.ix_(sub, sub)]
        X, wm, wc = sigma_points(self.x[sub], Psub, *self.ut, step_index)
        z = hyp.model.z
        res = []
        for i, j in pairs:
            pred = h(X[:, :3], X[:, pos[j]:pos[j] + 2], signed=True).line
            r, _ = line_residual(z[i][None, :], pred)
            res.append(r)
        Rz = np.concatenate(res, axis=1)  # (2n+1, 2k) residuals z - h(sigma)
        nu = wm @ Rz
        dZ = -(Rz - nu)  # deviations of predicted measurements
        dX = X - X[0]
        ang = [2, *[pos[j] + 1 for j in lines]]
        dX[:, ang] = angle_diff(X[:, ang], X[0, ang])
        dX = dX - wm @ dX
        noise = update_cov(hyp, pairs, update_error)
        S = (wc[:, None] * dZ).T @ dZ + noise
        S = 0.5 * (S + S.T)
        Csub = (wc[:, None] * dX).T @ dZ  # (n_sub, 2k)
        try:
            cho = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise EstimationError(f"step {step_index}: innovation covariance is not positive "
                                  "definite; not inverting it") from None
        # statistical linearisation: the predicted measurements regressed on the block, and
        # the cross-covariance of the whole state with them (the rest of the state regressed
        # on the block)
        Hsub = _regression(Csub.T, Psub, "updated block", step_index)  # (2k, n_sub)
        C = self.P[:, sub] @ Hsub.T
        K = np.linalg.solve(cho.T, np.linalg.solve(cho, C.T)).T
        self.x += K @ nu
        self.x[2] = wrap_angle(self.x[2])
        self.x[4::2] = wrap_angle(self.x[4::2])
        E = dZ - dX @ Hsub.T  # what the linearisation leaves of each sigma point's prediction
        H = np.zeros((len(nu), len(self.x)))
        H[:, sub] = Hsub
        self.P = joseph(self.P, K, H, C, noise + (wc[:, None] * E).T @ E)
        y = np.linalg.solve(cho, nu)
        return float(y @ y)

    def add_lines(self, z: NDArray, R: NDArray, step_index: int | None = None) -> None:
        k = -1 if step_index is None else step_index
        for zi, Ri in zip(z, R, strict=True):
            mean = np.concatenate([self.x[:3], zi])
            cov = np.zeros((5, 5))
            cov[:3, :3], cov[3:, 3:] = self.P[:3, :3], Ri
            X, wm, wc = sigma_points(mean, cov, *self.ut, k)
            Lm = g(X[:, :3], X[:, 3:]).line
            Lm, _ = align_to(Lm[0], Lm)
            lbar, dL = _angle_mean(Lm, wm, [1])
            dX = X[:, :3] - X[0, :3]
            dX[:, 2] = angle_diff(X[:, 2], X[0, 2])
            dX = dX - wm @ dX
            Pll = (wc[:, None] * dL).T @ dL
            Clx = (wc[:, None] * dL).T @ dX  # (2, 3)
            A = _regression(Clx, self.P[:3, :3], "pose", k)
            Pln = A @ self.P[:3, :]
            n = len(self.x)
            P = np.zeros((n + 2, n + 2))
            P[:n, :n] = self.P
            P[n:, :n] = Pln
            P[:n, n:] = Pln.T
            P[n:, n:] = 0.5 * (Pll + Pll.T)
            self.P = P
            self.x = np.concatenate([self.x, lbar])
            self.ids = np.append(self.ids, self.next_id)
            self.next_id += 1


@register
class UKFSLAM(FilterSLAM):
    name = "ukf"
    description = "UKF-SLAM, pose + line map, branch-aware sigma points"
    Config = UKFConfig

    def __init__(self, config: UKFConfig, context: Context) -> None:
        super().__init__(config, context,
                         LineUKF(context.initial_pose, context.initial_pose_cov, config))
