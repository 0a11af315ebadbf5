"""The EKF over a vehicle pose and infinite-line landmarks (shared by ``ekf`` and ``submap``).

State ``x = (x, y, psi, rho_1, theta_1, ..., rho_L, theta_L)``: the pose in the map frame and the
lines in the map frame, each line in a signed chart (``rho`` may become negative; normalised
only on output) so that a line through the origin does not flip. The observation model is the
piecewise ``h`` of :mod:`linesam.geometry.transforms`: the predicted vehicle-frame line is
written in the sign whose normal is closest to the measured normal, and the rho row of its
Jacobian is negated with it, so the residual is continuous across the branch change (a vehicle
crossing a line, a line through the origin). New lines enter through ``g`` with full
cross-covariances.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.association import Assignment, Hypotheses
from linesam.association.hypothesiser import block_diagonal
from linesam.backends.motion import motion
from linesam.config import DATA_LIMITS
from linesam.errors import EstimationError
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import g


class LineEKF:
    """Pose + line-map EKF. ``ids`` are stable landmark identities."""

    def __init__(self, pose: NDArray, pose_cov: NDArray) -> None:
        self.x = np.asarray(pose, dtype=float).copy()
        self.P = np.asarray(pose_cov, dtype=float).copy()
        self.ids = np.zeros(0, dtype=np.int64)
        self.next_id = 0

    @property
    def n_lines(self) -> int:
        return (len(self.x) - 3) // 2

    def predict(self, u: NDArray, Q: NDArray, step_index: int | None = None) -> None:
        """Motion update with odometry ``u`` (vehicle frame) of covariance ``Q``
        (``step_index`` names the step in the errors of subclasses that can fail here)."""
        self.x[:3], F, G = motion(self.x[:3], u)
        self.P[:3, :] = F @ self.P[:3, :]
        self.P[:, :3] = self.P[:, :3] @ F.T
        self.P[:3, :3] += G @ Q @ G.T
        self._symmetrise()

    def _symmetrise(self) -> None:
        self.P = 0.5 * (self.P + self.P.T)

    def _H(self, pairs, Jp, Jl) -> NDArray:
        H = np.zeros((2 * len(pairs), len(self.x)))
        for r, (i, j) in enumerate(pairs):
            H[2 * r:2 * r + 2, :3] = Jp[i, j]
            H[2 * r:2 * r + 2, 3 + 2 * j:5 + 2 * j] = Jl[i, j]
        return H

    def update(self, pairs, hyp: Hypotheses, step_index: int,
               update_error: NDArray | None = None) -> float:
        """EKF update with the stacked measurements of ``pairs`` (Joseph form), linearised as
        in ``hyp`` (:class:`~linesam.association.hypothesiser.LineHypothesiser` at this
        state), measurement covariance ``hyp.pairs_cov(pairs)`` plus each pair's
        ``update_error`` block (M, L, 2, 2; in the update only, not the gates); returns the
        NIS."""
        nu, Jp, Jl = hyp.model.nu, hyp.model.Jp, hyp.model.Jl
        H = self._H(pairs, Jp, Jl)
        v = np.concatenate([nu[i, j] for i, j in pairs])
        Rs = update_cov(hyp, pairs, update_error)
        S = H @ self.P @ H.T + Rs
        S = 0.5 * (S + S.T)
        try:
            cho = np.linalg.cholesky(S)
        except np.linalg.LinAlgError:
            raise EstimationError(
                f"step {step_index}: innovation covariance is not positive definite "
                f"(min eigenvalue {np.linalg.eigvalsh(S).min():.3g}); not inverting it"
            ) from None
        if np.linalg.cond(S) > 1e12:
            raise EstimationError(f"step {step_index}: innovation covariance is singular "
                                  f"(condition number {np.linalg.cond(S):.3g})")
        PHt = self.P @ H.T
        W = np.linalg.solve(cho.T, np.linalg.solve(cho, PHt.T)).T  # K = P H^T S^-1
        y = np.linalg.solve(cho, v)
        self.x += W @ v
        self.x[2] = wrap_angle(self.x[2])
        self.x[4::2] = wrap_angle(self.x[4::2])
        self.P = joseph(self.P, W, H, PHt, Rs)
        return float(y @ y)

    def update_heading(self, psi: float, sigma: float, step_index: int) -> None:
        """Linear update with an absolute heading observation ``psi`` [rad] (std ``sigma``
        [rad], within ``DATA_LIMITS``' ``[std_min, std_angle]``: a larger one would make the
        innovation variance infinite and the covariance NaN)."""
        lo, hi = DATA_LIMITS["std_min"], DATA_LIMITS["std_angle"]
        if not (np.isfinite(psi) and lo <= sigma <= hi):
            raise EstimationError(f"step {step_index}: heading {psi!r} with std {sigma!r} "
                                  f"(need a finite heading, std in [{lo:g}, {hi:g}] rad)")
        v = float(wrap_angle(psi - self.x[2]))
        S = self.P[2, 2] + sigma**2
        if not S > 0:
            raise EstimationError(f"step {step_index}: heading innovation variance {S:.3g}")
        PHt = self.P[:, 2:3]
        K = PHt / S
        self.x += K[:, 0] * v
        self.x[2] = wrap_angle(self.x[2])
        H = np.zeros((1, len(self.x)))
        H[0, 2] = 1.0
        self.P = joseph(self.P, K, H, PHt, np.array([[sigma**2]]))

    def merge(self, a: int, b: int) -> None:
        """Landmark ``b`` is landmark ``a`` (the same line, ``b`` written in ``a``'s chart):
        condition the state on ``x_b - x_a = 0`` (an exact linear constraint, Joseph form with
        no noise), then remove ``b`` from the state and from :attr:`ids`."""
        n = len(self.x)
        ia, ib = 3 + 2 * a, 3 + 2 * b
        d = self.x[ib:ib + 2] - self.x[ia:ia + 2]
        d[1] = wrap_angle(d[1])
        H = np.zeros((2, n))
        H[:, ia:ia + 2], H[:, ib:ib + 2] = -np.eye(2), np.eye(2)
        PHt = self.P[:, ib:ib + 2] - self.P[:, ia:ia + 2]
        K = PHt @ np.linalg.inv(PHt[ib:ib + 2] - PHt[ia:ia + 2])
        self.x = self.x - K @ d
        self.x[ia + 1] = wrap_angle(self.x[ia + 1])
        self.P = joseph(self.P, K, H, PHt, np.zeros((2, 2)))
        keep = np.r_[0:ib, ib + 2:n]
        self.x, self.P = self.x[keep], self.P[np.ix_(keep, keep)]
        self.ids = np.delete(self.ids, b)

    def add_lines(self, z: NDArray, R: NDArray, step_index: int | None = None) -> None:
        """Initialise landmarks from vehicle-frame measurements through ``g`` (``step_index``:
        as in :meth:`predict`)."""
        for zi, Ri in zip(z, R, strict=True):
            tr = g(self.x[:3], zi)
            Gx, Gz = tr.J_pose, tr.J_line
            n = len(self.x)
            Pln = Gx @ self.P[:3, :]  # (2, n)
            Pll = Gx @ self.P[:3, :3] @ Gx.T + Gz @ Ri @ Gz.T
            P = np.zeros((n + 2, n + 2))
            P[:n, :n] = self.P
            P[n:, :n] = Pln
            P[:n, n:] = Pln.T
            P[n:, n:] = Pll
            self.P = P
            self._symmetrise()
            self.x = np.concatenate([self.x, tr.line])
            self.ids = np.append(self.ids, self.next_id)
            self.next_id += 1

    def process(self, hyp: Hypotheses, asg: Assignment, z: NDArray, R: NDArray,
                step_index: int, update_error: NDArray | None = None):
        """Apply a scan's association: update with ``asg``'s pairs (:meth:`update`), then
        initialise its new landmarks from ``z`` (M, 2), ``R`` (M, 2, 2) (each with its own
        covariance block). Returns ``(nis, dof)``."""
        pairs = asg.pairs
        nis = None
        if pairs:
            nis = self.update(pairs, hyp, step_index, update_error)
        if np.any(asg.new):
            self.add_lines(z[asg.new], R[asg.new], step_index)
        return nis, 2 * len(pairs)


def update_cov(hyp: Hypotheses, pairs, update_error: NDArray | None) -> NDArray:
    """The measurement covariance of an update with ``pairs``: ``hyp.pairs_cov`` (the scan's
    joint covariance block and the model error, as in the gates) plus each pair's
    ``update_error`` block."""
    out = hyp.pairs_cov(pairs)
    if update_error is not None:
        out = out + block_diagonal([update_error[i, j] for i, j in pairs])
    return out


def joseph(P: NDArray, K: NDArray, H: NDArray, PHt: NDArray, R: NDArray) -> NDArray:
    """Joseph-form covariance update ``(I - K H) P (I - K H)^T + K R K^T`` (symmetrised).

    Evaluated as a product, not expanded into ``P - K S K^T``: with ``M = (I - K H) P =
    P - K (P H^T)^T`` the update is ``M + (K R - M H^T) K^T``, and it stays accurate and PSD
    when a precise measurement makes ``K H P`` nearly cancel ``P`` (the expanded form loses the
    small eigenvalues there). ``PHt`` is ``P H^T`` (already computed for the gain). ``M H^T``
    uses only the columns where ``H`` is non-zero (the pose and the associated lines), so the
    cost is two n x n x m products for n states and m stacked measurement rows, as for the
    expanded form.
    """
    cols = np.flatnonzero(np.any(H != 0.0, axis=0))
    M = P - K @ PHt.T
    B = K @ R
    B -= M[:, cols] @ H[:, cols].T
    M += B @ K.T
    M += M.T
    M *= 0.5
    return M
