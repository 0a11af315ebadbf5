"""Trajectory metrics and export: ATE, RPE, NEES/NIS with chi-square bounds, TUM files.

Definitions (map frame, no alignment: every back-end starts from the known initial pose):

* ``pos_err``: ``|p_est - p_true|`` [m]; ``heading_err``: ``wrap(psi_est - psi_true)`` [rad];
  ATE = RMSE of those over the steps;
* RPE over ``delta`` steps: the error of the relative motion ``T_k^-1 T_{k+delta}`` between the
  estimate and the truth, translation [m] and rotation [rad], RMSE over ``k``;
* NEES: ``e^T P^-1 e`` with ``e = (dx, dy, wrap(dpsi))`` (3 dof); NIS: the update's normalised
  innovation squared (2 dof per associated line). Bounds: the two-sided 95 % chi-square interval,
  for an average over ``N`` runs ``chi2(0.025 / 0.975, N dof) / N``. A step whose estimate is
  exactly the truth (NEES 0: the known start pose every back-end is given) tests no
  uncertainty and is left out of the NEES summaries (:func:`nees_consistency`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.transforms import between


def pose_error(est: NDArray, true: NDArray) -> NDArray:
    """``(dx, dy, wrap(dpsi))`` for poses ``(..., 3)``."""
    e = np.asarray(est, float) - np.asarray(true, float)
    e[..., 2] = wrap_angle(e[..., 2])
    return e


def nees(est: NDArray, cov: NDArray, true: NDArray) -> float:
    e = pose_error(est, true)
    try:
        return float(e @ np.linalg.solve(cov, e))
    except np.linalg.LinAlgError:
        return float("inf")


def nees_consistency(nees: ArrayLike, dof: int = 3,
                     p: float = 0.95) -> tuple[float | None, float | None]:
    """``(mean NEES, fraction inside the two-sided p chi-square(dof) bounds)`` over the steps
    with an error to test: a NEES of exactly 0 is an estimate that is exactly the truth (the
    known start pose, given, not estimated), no sample of the chi-square, so it is left out.
    ``(None, None)`` when no step is left."""
    v = np.asarray(nees, dtype=float)
    tested = v[v != 0.0]
    if tested.size == 0:
        return None, None
    lo, hi = chi2_bounds(dof, 1, p)
    return float(tested.mean()), float(np.mean((tested >= lo) & (tested <= hi)))


def chi2_bounds(dof: int, runs: int = 1, p: float = 0.95) -> tuple[float, float]:
    """Two-sided ``p`` interval of the average of ``runs`` chi-square(dof) values."""
    # imported here: scipy.stats takes ~1 s to load, too long for every CLI start
    from scipy.stats import chi2

    a = (1 - p) / 2
    return (float(chi2.ppf(a, dof * runs) / runs), float(chi2.ppf(1 - a, dof * runs) / runs))


def position_rmse(est: NDArray, ref: NDArray) -> float:
    """RMSE [m] of the distances between two ``(N, 2+)`` position sequences (x, y columns)."""
    d = np.asarray(est, float)[:, :2] - np.asarray(ref, float)[:, :2]
    return float(np.sqrt(np.mean(d[:, 0] ** 2 + d[:, 1] ** 2)))


def ate(est: NDArray, true: NDArray) -> tuple[float, float]:
    """``(position RMSE [m], heading RMSE [rad])`` of two ``(N, 3)`` trajectories."""
    e = pose_error(est, true)
    return position_rmse(est, true), float(np.sqrt(np.mean(e[:, 2] ** 2)))


def se2_align(est: NDArray, ref: NDArray) -> tuple[NDArray, float, NDArray]:
    """Least-squares rotation + translation of ``est`` (N, 2) onto ``ref`` (Umeyama, no scale).
    Returns the aligned points, the rotation [rad] and the translation."""
    mu_e, mu_r = est.mean(0), ref.mean(0)
    H = (est - mu_e).T @ (ref - mu_r)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    Rm = Vt.T @ D @ U.T
    t = mu_r - Rm @ mu_e
    return est @ Rm.T + t, float(np.arctan2(Rm[1, 0], Rm[0, 0])), t


def error_per_10m(est: NDArray, ref: NDArray) -> float:
    """Mean relative displacement error [%] over 10 m of travel along the reference track."""
    dist = np.r_[0.0, np.cumsum(np.hypot(*np.diff(ref, axis=0).T))]
    errs = []
    for i in range(len(ref)):
        j = np.searchsorted(dist, dist[i] + 10.0)
        if j >= len(ref):
            break
        dt = ref[j] - ref[i]
        de = est[j] - est[i]
        errs.append(np.hypot(*(de - dt)) / max(np.hypot(*dt), 1e-9))
    return float(100 * np.mean(errs)) if errs else float("nan")


def rpe(est: NDArray, true: NDArray, delta: int = 1) -> tuple[float, float]:
    """``(translation RMSE [m], rotation RMSE [rad])`` of the relative motion over ``delta``."""
    est, true = np.asarray(est, float), np.asarray(true, float)
    if len(est) <= delta:
        return float("nan"), float("nan")
    de = between(est[:-delta], est[delta:])
    dt = between(true[:-delta], true[delta:])
    # error of the estimated relative motion expressed in the true one's frame
    err = between(dt, de)
    return float(np.sqrt(np.mean(err[:, 0] ** 2 + err[:, 1] ** 2))), float(
        np.sqrt(np.mean(angle_diff(de[:, 2], dt[:, 2]) ** 2)))


def tum_text(times: NDArray, poses: NDArray) -> str:
    """TUM trajectory format ``t x y z qx qy qz qw`` (z = 0, rotation about z by psi)."""
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for t, (x, y, psi) in zip(times, poses, strict=True):
        lines.append(f"{t:.6f} {x:.6f} {y:.6f} 0.000000 0.000000 0.000000 "
                     f"{np.sin(psi / 2):.9f} {np.cos(psi / 2):.9f}")
    return "\n".join(lines) + "\n"


def map_csv(est) -> str:
    """A map estimate as CSV: id, rho, theta (normal form), covariance, weight, extent."""
    rows = ["id,rho_m,theta_rad,var_rho,cov_rho_theta,var_theta,weight,x0,y0,x1,y1"]
    m = est.map
    for k in range(len(m)):
        ext = m.extents[k].ravel()
        rows.append(",".join([str(int(m.ids[k])), f"{m.lines[k, 0]:.6f}", f"{m.lines[k, 1]:.6f}",
                              f"{m.covs[k, 0, 0]:.6g}", f"{m.covs[k, 0, 1]:.6g}",
                              f"{m.covs[k, 1, 1]:.6g}", f"{m.weights[k]:.6g}",
                              *("" if not np.isfinite(v) else f"{v:.4f}" for v in ext)]))
    return "\n".join(rows) + "\n"
