"""GTSAM factors for infinite-line landmarks with the piecewise observation model.

Parameterisation: a vehicle pose is a ``gtsam.Pose2`` (map frame); a line landmark is a
``Vector2`` value ``(rho, theta)`` in the map frame in a *signed chart* (rho may become negative
during optimisation; reported lines are normalised), so the optimiser never meets the jump of
the normal form at a line through the map origin (the ``rho ~ 0`` twin).

Observation: the measured vehicle-frame line ``z`` (normal form) against ``h(pose, line)``.
The error is ``e = h_aligned(pose, line) - z`` (rho in metres, theta wrapped into ``(-pi, pi]``)
where ``h_aligned`` is the unconstrained ``(rho_v', theta_v')`` or its twin
``(-rho_v', theta_v' + pi)``, whichever has its normal closest to the measured normal; the
twin negates the rho row of both Jacobians. This is the piecewise model of the thesis with a
residual that is continuous where the branch changes (vehicle crossing the line) because the
branch is chosen relative to the measurement, not by the sign of ``rho_v'``.

Jacobians are with respect to GTSAM's tangent spaces: ``Pose2.retract`` applies
``(dx, dy, dpsi)`` in the body frame, so the map-frame Jacobian is multiplied by
``blockdiag(R(psi), 1)``; a ``Vector2`` retracts additively.

:func:`scan_factor` puts all line observations of one pose (one scan) into one
``gtsam.CustomFactor`` (keys: the pose then the lines), which divides the number of Python
callbacks by the number of lines per scan; :func:`line_factor` is the one-observation form.

:func:`line_factors` is the same scan as one factor *per line*, so that a robust kernel or a
GNC weight acts on each line alone (one outlier line does not down-weight its scan). With the
scan's joint covariance ``S = L L^T`` (lower Cholesky factor ``L``) the whitened scan error is
``w = L^-1 e``; since ``L^-1`` is lower triangular, line ``i``'s block ``w_i`` depends on the
errors ``e_1..e_i`` only (the error of line ``i`` decorrelated from the lines before it), and
``sum_i |w_i|^2 = e^T S^-1 e``: without a kernel the per-line factors are the scan factor
exactly (same error, same linearisation). Factor ``i`` therefore has the keys of the pose and
lines ``1..i``, an error ``w_i`` that is already whitened and a unit noise model (wrapped in the
kernel, if any). With block-diagonal covariances (no joint one), ``L^-1`` is block-diagonal and
factor ``i`` is :func:`line_factor` with its own covariance.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.geometry.lines import line_residual
from linesam.geometry.transforms import h


def line_error(pose: NDArray, lines: NDArray, z: NDArray) -> tuple[NDArray, NDArray, NDArray]:
    """Errors and tangent-space Jacobians of k observations from one pose.

    ``pose`` (3,) map frame; ``lines`` (k, 2) signed chart; ``z`` (k, 2) measured normal form.
    Returns ``e`` (k, 2), ``J_pose`` (k, 2, 3) w.r.t. the Pose2 tangent, ``J_line`` (k, 2, 2).
    """
    pred = h(pose, lines, signed=True)
    res, flip = line_residual(z, pred.line)  # z - h_aligned
    sign = np.where(flip, -1.0, 1.0)[:, None]
    Jp = pred.J_pose.copy()
    Jl = pred.J_line.copy()
    Jp[:, 0, :] *= sign
    Jl[:, 0, :] *= sign
    c, s = np.cos(pose[2]), np.sin(pose[2])
    Rb = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return -res, Jp @ Rb, Jl


def aligned_error(rho_v: float, th_v: float, zr: float, zt: float) -> tuple[float, float, float]:
    """The piecewise model's error ``h_aligned - z`` of one predicted vehicle-frame line
    ``(rho_v, th_v)`` (signed chart) against the measured ``(zr, zt)``, in plain floats for the
    factor callbacks' scalar paths: ``(e_rho, e_theta, sign)``, ``sign`` -1 where the twin's
    normal is the closer one (its Jacobian's rho row is then negated)."""
    two_pi = 2.0 * math.pi
    dth = (zt - th_v + math.pi) % two_pi - math.pi
    if abs(dth) <= math.pi / 2:
        return rho_v - zr, -dth, 1.0
    th_v = th_v + math.pi  # the twin (-rho_v, th_v + pi)
    dth = (zt - th_v + math.pi) % two_pi - math.pi
    return -rho_v - zr, -dth, -1.0


def _scan_error(x: float, y: float, psi: float, lines: NDArray, z: NDArray, k: int,
                want_jac: bool):
    """Scalar fast path of :func:`line_error` for one scan (the factor callback's hot path):
    plain floats avoid numpy's per-call overhead on 2-vectors. Same conventions."""
    e = np.empty(2 * k)
    Jp = np.zeros((2 * k, 3)) if want_jac else None
    Jl = np.zeros((k, 2, 2)) if want_jac else None
    cp, sp = math.cos(psi), math.sin(psi)
    for i in range(k):
        rho_m, th_m = float(lines[i, 0]), float(lines[i, 1])
        c, s = math.cos(th_m), math.sin(th_m)
        e[2 * i], e[2 * i + 1], sign = aligned_error(rho_m - (x * c + y * s), th_m - psi,
                                                     float(z[i, 0]), float(z[i, 1]))
        if want_jac:
            # map-frame pose Jacobian (-c, -s, 0) rotated into the Pose2 tangent
            jx, jy = -c * sign, -s * sign
            Jp[2 * i, 0] = jx * cp + jy * sp
            Jp[2 * i, 1] = -jx * sp + jy * cp
            Jp[2 * i + 1, 2] = -1.0
            Jl[i, 0, 0] = sign
            Jl[i, 0, 1] = sign * (x * s - y * c)
            Jl[i, 1, 1] = 1.0
    return e, Jp, Jl


def _pose_vec(p: gtsam.Pose2) -> NDArray:
    return np.array([p.x(), p.y(), p.theta()])


def _checked_scan(line_keys: Sequence[int], z: NDArray, R: NDArray, who: str
                  ) -> tuple[NDArray, NDArray, bool]:
    """A scan's ``z`` as (k, 2) and ``R`` as (k, 2, 2), or as the (2k, 2k) joint covariance
    (then ``True``), after the checks every scan factor needs (``who`` names the caller)."""
    z = np.asarray(z, dtype=float).reshape(-1, 2)
    k = len(z)
    R = np.asarray(R, dtype=float)
    if k == 0 or len(line_keys) != k:
        raise ValueError(f"{who} needs one line key per measurement")
    if not (np.all(np.isfinite(z)) and np.all(np.isfinite(R))):
        raise ValueError(f"{who}: non-finite measurement")
    if R.shape == (2 * k, 2 * k) and k > 1:
        return z, R, True
    if R.size != 4 * k:
        raise ValueError(f"{who}: R must be (k, 2, 2) or (2k, 2k)")
    return z, R.reshape(k, 2, 2), False


def scan_factor(pose_key: int, line_keys: Sequence[int], z: NDArray, R: NDArray,
                robust: str | None = None, robust_k: float = 1.345) -> gtsam.CustomFactor:
    """One CustomFactor for all line observations of one pose.

    ``z`` (k, 2) measured vehicle-frame lines, ``R`` (k, 2, 2) their covariances, or the scan's
    joint (2k, 2k) covariance (rows ``rho_1, theta_1, rho_2, ...``; the error is whitened with
    its Cholesky factor, so correlated lines of one scan are weighted correctly). ``robust``:
    None, "huber" or "cauchy" (``gtsam.noiseModel.Robust`` with parameter ``robust_k``, applied
    to the whole scan's whitened error; :func:`line_factors` applies it per line).
    """
    z, R, joint = _checked_scan(line_keys, z, R, "scan_factor")
    k = len(z)
    if joint:  # the scan's joint covariance
        cov = 0.5 * (R + R.T)
    else:
        cov = np.zeros((2 * k, 2 * k))
        for i in range(k):
            cov[2 * i:2 * i + 2, 2 * i:2 * i + 2] = R[i]
    noise = _robust(gtsam.noiseModel.Gaussian.Covariance(cov), robust, robust_k)
    keys = [int(pose_key), *map(int, line_keys)]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> NDArray:
        p = values.atPose2(keys[0])
        lines = np.array([values.atVector(kk) for kk in keys[1:]])
        e, Jp, Jl = _scan_error(p.x(), p.y(), p.theta(), lines, z, k, H is not None)
        if H is not None:  # every Jacobian must be filled (an unfilled one crashes GTSAM)
            H[0] = Jp
            for i in range(k):
                Ji = np.zeros((2 * k, 2))
                Ji[2 * i:2 * i + 2] = Jl[i]
                H[1 + i] = Ji
        return e

    return gtsam.CustomFactor(noise, keys, error)


def _robust(noise, robust: str | None, robust_k: float):
    """``noise`` wrapped in the M-estimator ``robust`` ("huber", "cauchy"; None: unchanged)."""
    if robust is None:
        return noise
    est = {"huber": gtsam.noiseModel.mEstimator.Huber,
           "cauchy": gtsam.noiseModel.mEstimator.Cauchy}[robust].Create(robust_k)
    return gtsam.noiseModel.Robust.Create(est, noise)


def _whitened_line_factor(pose_key: int, line_keys: Sequence[int], z: NDArray, W: NDArray,
                          noise) -> gtsam.CustomFactor:
    """Line ``i = len(line_keys) - 1``'s factor of a decorrelated scan: error
    ``W @ e_{1..i}`` (``W`` (2, 2(i + 1)): its rows of ``L^-1``), keys the pose then lines
    ``1..i`` (see the module docstring)."""
    k = len(z)
    keys = [int(pose_key), *map(int, line_keys)]

    def error(this: gtsam.CustomFactor, values: gtsam.Values, H: list | None) -> NDArray:
        p = values.atPose2(keys[0])
        lines = np.array([values.atVector(kk) for kk in keys[1:]])
        e, Jp, Jl = _scan_error(p.x(), p.y(), p.theta(), lines, z, k, H is not None)
        if H is not None:
            H[0] = W @ Jp
            for j in range(k):
                H[1 + j] = W[:, 2 * j:2 * j + 2] @ Jl[j]
        return W @ e

    return gtsam.CustomFactor(noise, keys, error)


def line_factors(pose_key: int, line_keys: Sequence[int], z: NDArray, R: NDArray,
                 robust: str | None = None, robust_k: float = 1.345,
                 weights: NDArray | None = None) -> list[gtsam.CustomFactor | None]:
    """One factor per line observation of one pose (the module docstring): the scan of
    :func:`scan_factor` (same ``z``, ``R`` and kernels), decorrelated by the Cholesky factor of
    its joint covariance where it has one, so that ``robust`` acts on each line's whitened
    error. Factor ``i`` measures line ``i`` (keys: the pose, then lines ``1..i`` with a joint
    covariance, line ``i`` alone without). ``weights`` (k,) in [0, 1]: factor ``i``'s whitened
    error is scaled by ``sqrt(weights[i])`` (its cost by the weight; graduated
    non-convexity); a zero weight gives ``None`` in its place (no factor)."""
    z, R, joint = _checked_scan(line_keys, z, R, "line_factors")
    k = len(z)
    w = np.ones(k) if weights is None else np.asarray(weights, dtype=float).reshape(k)
    if np.any(~np.isfinite(w)) or np.any(w < 0.0) or np.any(w > 1.0):
        raise ValueError("line_factors: weights must be in [0, 1]")
    if not joint:
        return [scan_factor(pose_key, [line_keys[i]], z[i:i + 1], R[i:i + 1] / w[i], robust,
                            robust_k) if w[i] > 0 else None for i in range(k)]
    try:
        chol = np.linalg.cholesky(0.5 * (R + R.T))
    except np.linalg.LinAlgError:
        raise ValueError("line_factors: the joint covariance is not positive definite") \
            from None
    Winv = np.tril(np.linalg.inv(chol))  # L^-1, lower triangular (tril: exact zeros above)
    noise = _robust(gtsam.noiseModel.Unit.Create(2), robust, robust_k)
    return [_whitened_line_factor(pose_key, line_keys[:i + 1], z[:i + 1],
                                  np.sqrt(w[i]) * Winv[2 * i:2 * i + 2, :2 * i + 2], noise)
            if w[i] > 0 else None for i in range(k)]


def line_factor(pose_key: int, line_key: int, z: NDArray, R: NDArray, **kw) -> gtsam.CustomFactor:
    """The one-observation line factor."""
    return scan_factor(pose_key, [line_key], np.reshape(z, (1, 2)), np.reshape(R, (1, 2, 2)),
                       **kw)


def line_prior(line_key: int, mean: NDArray, cov: NDArray) -> gtsam.NonlinearFactor:
    """A Gaussian prior on a line (native ``PriorFactorVector``), signed chart."""
    return gtsam.PriorFactorVector(int(line_key), np.asarray(mean, float),
                                   gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)))


def odometry_factor(key_a: int, key_b: int, u: NDArray, Q: NDArray) -> gtsam.NonlinearFactor:
    """``BetweenFactorPose2`` for a motion ``u = (dx, dy, dpsi)`` in the frame of ``key_a``."""
    return gtsam.BetweenFactorPose2(int(key_a), int(key_b), gtsam.Pose2(*map(float, u)),
                                    gtsam.noiseModel.Gaussian.Covariance(np.asarray(Q, float)))


def heading_factor(pose_key: int, heading: float, sigma: float) -> gtsam.NonlinearFactor:
    """An absolute heading (compass) observation: a ``PriorFactorPose2`` whose position sigmas
    are 1e6 m (no position information); its heading error is exact, its position part
    carries no weight."""
    noise = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e6, 1e6, float(sigma)]))
    return gtsam.PriorFactorPose2(int(pose_key), gtsam.Pose2(0.0, 0.0, float(heading)), noise)


def pose_prior(pose_key: int, pose: NDArray, cov: NDArray) -> gtsam.NonlinearFactor:
    return gtsam.PriorFactorPose2(int(pose_key), gtsam.Pose2(*map(float, pose)),
                                  gtsam.noiseModel.Gaussian.Covariance(np.asarray(cov, float)))
