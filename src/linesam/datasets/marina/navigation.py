"""Marina navigation: mounting, DGPS ground truth, MTi heading, DVL dead reckoning.

Map frame: local East-North (x east, y north, metres) tangent to the WGS84 ellipsoid at the
first DGPS fix (``pymap3d.geodetic2enu``); headings ``psi`` anticlockwise from east.

Mounting (configuration, defaults = the joint fit of ``linesam marina-mounting`` on this
mission, :func:`estimate_mounting`; in-sample: fitted against the DGPS that scores the
trajectories, linesam.evaluation.seed_roles):

* compass: the MTi yaw reads like a compass (clockwise from north) with an offset:
  ``psi = pi/2 - (yaw + compass_offset)``; default ``compass_offset_deg = -86.53``;
* DVL: instrument-frame velocity ``(vx, vy)`` (cm/s in the log) to the vehicle frame: ``vy``
  negated when ``dvl_flip_y``, then rotated by ``dvl_yaw_deg`` (default: no flip, -66.95 deg);
  raw dead reckoning then has 3.95 m RMSE against DGPS over the 690 m track. Dead reckoning
  determines only ``dvl_yaw - compass_offset`` (19.57 deg); the compass offset itself comes
  from the MTi heading against the DGPS course over ground (forward motion assumed);
* sonar on the vehicle: ``sonar_x``, ``sonar_y`` [m] and ``sonar_yaw_deg`` (default
  0.33 m, 0 m, 180 deg, as third-party reimplementations use); its beam bearing in the vehicle
  frame is ``sonar_yaw + transducer angle``.

Dead reckoning integrates the vehicle-frame velocity rotated by the heading: the DVL bottom
velocity when valid, the water velocity as a fallback, else the last valid velocity; each
sample's velocity variance (``bottom_velocity_std``, ``water_velocity_std``, ``hold_velocity_std``)
makes the odometry covariance.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

import numpy as np
import pymap3d
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range
from linesam.datasets.marina.logs import MarinaLogs, Table
from linesam.errors import InputError
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import between

_Angle = Annotated[float, Range(-360.0, 360.0)]  # deg
_Offset = Annotated[float, Range(-10.0, 10.0)]  # m
_VelStd = Annotated[float, Range(1e-4, 10.0)]  # m/s


@dataclass(frozen=True)
class MountingConfig(ConfigSection):
    compass_offset_deg: _Angle = -86.53
    dvl_yaw_deg: _Angle = -66.95
    dvl_flip_y: bool = False
    sonar_x: _Offset = 0.33
    sonar_y: _Offset = 0.0
    sonar_yaw_deg: _Angle = 180.0
    bottom_velocity_std: _VelStd = 0.04
    water_velocity_std: _VelStd = 0.15
    hold_velocity_std: _VelStd = 0.3
    heading_std_deg: Annotated[float, Range(1e-3, 90.0)] = 3.0
    heading_rate_std_deg: Annotated[float, Range(1e-4, 90.0)] = 0.3
    # random walk of the dead-reckoned position [m / sqrt(s)] added to the odometry covariance.
    # In-sample (linesam.evaluation.seed_roles): fitted against the DGPS that scores the runs.
    # Measured on the marina steps (1.73 s) against DGPS: the step odometry's position error is
    # white (lag-1 autocorrelation 0.03-0.05) and its variance summed over 1 to 128 steps is
    # 3.5-4.1x what the DVL variances plus a 0.075 walk predict, i.e. a walk of 0.15; the lines
    # of one scan covary in rho by 0.083 m^2 (empirical), 0.075 modelled with 0.15 (0.021 with
    # 0.075). estimate_mounting's 2-6 s windows give 0.175 (std, mean removed)
    position_walk_std: Annotated[float, Range(0.0, 10.0)] = 0.15


@dataclass
class GroundTruth2D:
    """DGPS positions in the local map frame: ``time`` (N,), ``xy`` (N, 2), origin (lat, lon)."""

    time: NDArray[np.float64]
    xy: NDArray[np.float64]
    origin: tuple[float, float]

    def at(self, t: NDArray) -> NDArray:
        """Linearly interpolated positions at times ``t`` (clamped at the ends)."""
        return np.stack([np.interp(t, self.time, self.xy[:, 0]),
                         np.interp(t, self.time, self.xy[:, 1])], axis=-1)


def _row_line(t: Table, i: int) -> str:
    return f"{t.path}:{t.line_numbers[i]}"


def check_dgps(logs: MarinaLogs) -> NDArray[np.bool_]:
    """The valid DGPS fixes (status > 0); an :class:`InputError` naming the file and line
    unless there are two or more at strictly increasing times (interpolation and speeds need
    both)."""
    g = logs.dgps
    ok = g["status"] > 0
    if ok.sum() < 2:
        raise InputError(f"{g.path}: field status: {int(ok.sum())} valid fix(es) (status > 0);"
                         " the ground truth needs at least two")
    t = g["time"][ok]
    same = np.flatnonzero(np.diff(t) <= 0)
    if len(same):
        i = np.flatnonzero(ok)[same[0] + 1]
        raise InputError(f"{_row_line(g, i)}: field time: {float(g['time'][i])!r} repeats the "
                         "previous valid fix's time (fixes must be at increasing times)")
    return ok


def check_dead_reckoning(logs: MarinaLogs) -> None:
    """An :class:`InputError` naming the file unless dead reckoning is possible: two or more
    DVL rows, at least one with a valid (bottom or water) velocity, two or more MTi rows, and
    the MTi times overlapping the DVL times."""
    d, m = logs.dvl, logs.mti
    if len(d) < 2:
        raise InputError(f"{d.path}: {len(d)} data row(s); dead reckoning needs at least two")
    if not np.any((d["bottom_valid"] == 1) | (d["water_valid"] == 1)):
        raise InputError(f"{d.path}: fields bottom_status, water_status: no row has a valid "
                         "velocity (status 1, no 32767): nothing to dead-reckon")
    if len(m) < 2:
        raise InputError(f"{m.path}: {len(m)} data row(s); the heading needs at least two")
    _overlap(d, m)


def _overlap(a: Table, b: Table) -> None:
    """The time spans of two logs must overlap."""
    lo = max(a["time"][0], b["time"][0])
    hi = min(a["time"][-1], b["time"][-1])
    if hi <= lo:
        raise InputError(f"{b.path}: field time: its span [{b['time'][0]:.1f}, "
                         f"{b['time'][-1]:.1f}] s does not overlap {a.path.name}'s "
                         f"[{a['time'][0]:.1f}, {a['time'][-1]:.1f}] s")


def dgps_ground_truth(logs: MarinaLogs) -> GroundTruth2D:
    g = logs.dgps
    ok = check_dgps(logs)
    lat0, lon0 = logs.dgps_origin or (float(g["lat_deg"][ok][0]), float(g["lon_deg"][ok][0]))
    e, n, _ = pymap3d.geodetic2enu(g["lat_deg"][ok], g["lon_deg"][ok],
                                   np.zeros(int(ok.sum())), lat0, lon0, 0.0)
    return GroundTruth2D(g["time"][ok], np.stack([e, n], axis=1), (lat0, lon0))


class Heading:
    """Vehicle heading ``psi(t)`` [rad] from the MTi yaw and the compass offset."""

    def __init__(self, logs: MarinaLogs, m: MountingConfig) -> None:
        t = logs.mti["time"]
        psi = np.pi / 2 - np.deg2rad(logs.mti["yaw"] + m.compass_offset_deg)
        self.time = t
        self.unwrapped = np.unwrap(psi)

    def at(self, t: NDArray) -> NDArray:
        return wrap_angle(np.interp(t, self.time, self.unwrapped))

    def unwrapped_at(self, t: NDArray) -> NDArray:
        return np.interp(t, self.time, self.unwrapped)


@dataclass
class DeadReckoning:
    """Integrated DR: sample ``time`` (K,), ``pose`` (K, 3) map frame, per-sample velocity
    variance ``var`` (K,) [m^2/s^2] and ``source`` (K,) 0 bottom / 1 water / 2 held."""

    time: NDArray[np.float64]
    pose: NDArray[np.float64]
    var: NDArray[np.float64]
    source: NDArray[np.int64]

    def at(self, t: NDArray) -> NDArray:
        t = np.asarray(t, float)
        x = np.interp(t, self.time, self.pose[:, 0])
        y = np.interp(t, self.time, self.pose[:, 1])
        psi = np.interp(t, self.time, np.unwrap(self.pose[:, 2]))
        return np.stack([x, y, wrap_angle(psi)], axis=-1)

    def odometry(self, t0: float, t1: float, m: MountingConfig) -> tuple[NDArray, NDArray]:
        """Motion ``(dx, dy, dpsi)`` from ``t0`` to ``t1`` in the frame at ``t0``, covariance."""
        a, b = self.at(np.array([t0, t1]))
        u = between(a, b)
        sel = (self.time > t0) & (self.time <= t1)
        dt = np.diff(np.r_[t0, self.time[sel]]) if sel.any() else np.array([t1 - t0])
        var = self.var[sel] if sel.any() else np.array([m.hold_velocity_std**2])
        pos_var = float(np.sum(var * dt**2)) + m.position_walk_std**2 * max(t1 - t0, 0.0)
        head_var = np.deg2rad(m.heading_rate_std_deg) ** 2 * max(t1 - t0, 1e-3)
        return u, np.diag([pos_var, pos_var, head_var])


def vehicle_velocity(logs: MarinaLogs, m: MountingConfig) -> tuple[NDArray, NDArray, NDArray]:
    """Vehicle-frame velocity per DVL row (bottom, else water, else NaN), its variance and its
    source (0 bottom, 1 water, 2 none)."""
    d = logs.dvl
    bottom = np.stack([d["bottom_vx_mps"], d["bottom_vy_mps"]], axis=1)
    water = np.stack([d["water_vx_mps"], d["water_vy_mps"]], axis=1)
    ok_b = d["bottom_valid"] == 1
    ok_w = d["water_valid"] == 1
    v = np.where(ok_b[:, None], bottom, np.where(ok_w[:, None], water, np.nan))
    src = np.where(ok_b, 0, np.where(ok_w, 1, 2))
    var = np.where(ok_b, m.bottom_velocity_std**2,
                   np.where(ok_w, m.water_velocity_std**2, m.hold_velocity_std**2))
    if m.dvl_flip_y:
        v[:, 1] = -v[:, 1]
    c, s = np.cos(np.deg2rad(m.dvl_yaw_deg)), np.sin(np.deg2rad(m.dvl_yaw_deg))
    v = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)
    return v, var, src


def dead_reckoning(logs: MarinaLogs, m: MountingConfig, start_xy=(0.0, 0.0),
                   t_start: float | None = None) -> DeadReckoning:
    """Integrate the DVL velocity with the MTi heading from ``start_xy`` at ``t_start``
    (default: the first DVL row); invalid samples hold the last valid velocity."""
    check_dead_reckoning(logs)
    d = logs.dvl
    t = d["time"]
    v, var, src = vehicle_velocity(logs, m)
    last = np.zeros(2)
    for i in range(len(v)):  # hold the last valid velocity through gaps
        if np.isnan(v[i, 0]):
            v[i] = last
        else:
            last = v[i]
    head = Heading(logs, m)
    psi = head.unwrapped_at(t)
    c, s = np.cos(psi), np.sin(psi)
    w = np.stack([c * v[:, 0] - s * v[:, 1], s * v[:, 0] + c * v[:, 1]], axis=1)
    t0 = t[0] if t_start is None else t_start
    keep = t >= t0
    t, w, psi, var, src = t[keep], w[keep], psi[keep], var[keep], src[keep]
    dt = np.diff(np.r_[t0, t])
    xy = np.asarray(start_xy, float) + np.cumsum(w * dt[:, None], axis=0)
    pose = np.column_stack([xy, wrap_angle(psi)])
    return DeadReckoning(t, pose, var, src.astype(np.int64))


def course_offset(logs: MarinaLogs, min_speed: float = 0.15, window_s: float = 5.0
                  ) -> tuple[float, float, int]:
    """Compass offset [deg] from the MTi yaw against the DGPS course over ground while moving
    faster than ``min_speed`` (circular mean over ``window_s`` differences; assumes the vehicle
    mostly moves forward), the residual spread [deg] and the number of moving samples."""
    gt = dgps_ground_truth(logs)
    t, xy = gt.time, gt.xy
    k = max(1, round(window_s / np.median(np.diff(t))))
    if k >= len(t):
        raise InputError(f"{logs.dgps.path}: {len(t)} valid fixes over "
                         f"{t[-1] - t[0]:.1f} s; the course over ground needs fixes more than "
                         f"{window_s:g} s apart")
    vel = (xy[k:] - xy[:-k]) / (t[k:] - t[:-k])[:, None]
    tm = 0.5 * (t[k:] + t[:-k])
    moving = np.hypot(vel[:, 0], vel[:, 1]) > min_speed
    if not moving.any():
        raise InputError(f"{logs.dgps.path}: fields latitude, longitude: the vehicle never "
                         f"moves faster than {min_speed:g} m/s; the compass offset needs motion")
    cog = np.arctan2(vel[:, 1], vel[:, 0])
    yaw = np.interp(tm, logs.mti["time"], np.unwrap(np.deg2rad(logs.mti["yaw"])))
    # psi = pi/2 - yaw - offset  ->  offset = pi/2 - yaw - cog (circular mean while moving)
    d = wrap_angle(np.pi / 2 - yaw[moving] - cog[moving])
    off = float(np.angle(np.mean(np.exp(1j * d))))
    spread = float(np.std(wrap_angle(d - off)))
    return float(np.rad2deg(off)), float(np.rad2deg(spread)), int(moving.sum())


def dr_rmse(logs: MarinaLogs, m: MountingConfig, gt: GroundTruth2D | None = None) -> float:
    """Raw dead-reckoning position RMSE [m] against DGPS (DR started at the DGPS position of
    the first DVL row, errors at every DGPS fix)."""
    gt = dgps_ground_truth(logs) if gt is None else gt
    _overlap(logs.dvl, logs.dgps)
    dr = dead_reckoning(logs, m, gt.at(np.array([logs.dvl["time"][0]]))[0])
    err = np.hypot(*(dr.at(gt.time)[:, :2] - gt.xy).T)
    return float(np.sqrt(np.mean(err**2)))


def relative_motion_walk(logs: MarinaLogs, m: MountingConfig, gt: GroundTruth2D | None = None,
                         windows_s=(1.7, 3.3, 6.5), every_s: float = 2.0) -> float:
    """Random-walk intensity [m / sqrt(s)] of the dead-reckoned *relative* motion against
    DGPS: the RMS over ``windows_s`` of ``std(u_dr - u_dgps) / sqrt(T)`` (per axis, in the
    frame at the window's start, windows every ``every_s``), the short-term error that the
    odometry covariance and the scans' motion correction must carry."""
    gt = dgps_ground_truth(logs) if gt is None else gt
    head = Heading(logs, m)
    dr = dead_reckoning(logs, m, gt.at(np.array([logs.dvl["time"][0]]))[0])
    out = []
    for T in windows_s:
        t1 = np.arange(gt.time[0] + T + 1.0, gt.time[-1] - 1.0, every_s)
        if len(t1) < 2:
            raise InputError(f"{logs.dgps.path}: field time: the fixes span "
                             f"{gt.time[-1] - gt.time[0]:.1f} s, too short for two {T:g} s "
                             f"windows {every_s:g} s apart")
        a = np.column_stack([gt.at(t1 - T), head.at(t1 - T)])
        b = np.column_stack([gt.at(t1), head.at(t1)])
        e = between(dr.at(t1 - T), dr.at(t1))[:, :2] - between(a, b)[:, :2]
        out.append(float(np.mean(e.var(axis=0))) / T)
    return float(np.sqrt(np.mean(out)))


def estimate_mounting(logs: MarinaLogs, min_speed: float = 0.15, window_s: float = 5.0,
                      hessian_step_deg: float = 0.5) -> dict:
    """Fit the compass offset and the DVL yaw jointly by the raw dead-reckoning error against
    DGPS (:func:`dr_rmse`, ``scipy.optimize``), for either DVL ``vy`` sign.

    Dead reckoning rotates the DVL velocity by ``psi + dvl_yaw = pi/2 - yaw - compass_offset +
    dvl_yaw``: it depends on the two angles only through ``dvl_yaw - compass_offset``. The logs
    therefore determine that difference (the error surface's curved direction) and not the
    common part (a flat valley: the Hessian's eigenvalue along ``(1, 1)/sqrt 2`` is zero to
    rounding). The fit is run on both angles from the course-over-ground offset
    (:func:`course_offset`), plus one weak prior residual holding the compass offset at that
    estimate (its standard error), which picks the point of the valley. Returns the fit, the
    Hessian of ``rmse^2`` [m^2/deg^2] at the minimum, its eigen-decomposition and the 1-sigma
    change of the determined difference that raises the RMSE by 10 %."""
    from scipy.optimize import minimize

    gt = dgps_ground_truth(logs)
    check_dead_reckoning(logs)
    _overlap(logs.dvl, logs.dgps)
    off0, spread, n_moving = course_offset(logs, min_speed, window_s)
    # standard error of the course offset (floored: identical courses give a spread of 0)
    sigma_off = max(spread / np.sqrt(max(n_moving, 1)), 1e-6)

    def f(x: NDArray, flip: bool) -> float:
        m = MountingConfig(compass_offset_deg=float(x[0]), dvl_yaw_deg=float(x[1]),
                           dvl_flip_y=flip)
        return dr_rmse(logs, m, gt) ** 2

    best = None
    for flip in (False, True):
        # a coarse scan of the difference (the only direction that matters), then the joint fit
        diffs = np.arange(-180.0, 180.0, 5.0)
        d0 = diffs[int(np.argmin([f(np.array([off0, off0 + d]), flip) for d in diffs]))]

        def obj(x: NDArray, flip: bool = flip) -> float:
            return f(x, flip) + ((x[0] - off0) / sigma_off) ** 2 * 1e-3

        res = minimize(obj, np.array([off0, off0 + d0]), method="Nelder-Mead",
                       options={"xatol": 1e-3, "fatol": 1e-6, "initial_simplex":
                                np.array([[off0, off0 + d0 - 3], [off0 + 1, off0 + d0],
                                          [off0, off0 + d0 + 3]])})
        rmse = float(np.sqrt(f(res.x, flip)))
        if best is None or rmse < best[1]:
            best = (res.x.copy(), rmse, flip, int(res.nfev))
    x, rmse, flip, nfev = best
    h = hessian_step_deg
    H = np.zeros((2, 2))
    f0 = f(x, flip)
    e = np.eye(2) * h
    for i in range(2):
        for j in range(2):
            H[i, j] = (f(x + e[i] + e[j], flip) - f(x + e[i] - e[j], flip)
                       - f(x - e[i] + e[j], flip) + f(x - e[i] - e[j], flip)) / (4 * h * h)
    H = 0.5 * (H + H.T)
    w, V = np.linalg.eigh(H)
    # width of the determined difference: the change that raises the RMSE by 10 %
    # (rmse^2 * 0.21 = 0.5 * lambda_max * delta^2)
    if not w[-1] > 0:
        raise InputError(f"{logs.dvl.path}: the dead-reckoning error does not change with the "
                         "DVL yaw (no motion in the valid DVL rows): the logs determine no "
                         "mounting")
    tol10 = float(np.sqrt(0.42 * f0 / w[-1]))
    m = MountingConfig(compass_offset_deg=float(x[0]), dvl_yaw_deg=float(x[1]), dvl_flip_y=flip)
    walk = relative_motion_walk(logs, m, gt)
    out = {"compass_offset_deg": float(x[0]), "dvl_yaw_deg": float(x[1]), "dvl_flip_y": flip,
            "position_walk_std": walk,
            "dr_rmse_m": rmse,
            "determined": "dvl_yaw_deg - compass_offset_deg",
            "dvl_yaw_minus_compass_offset_deg": float(x[1] - x[0]),
            "difference_for_10pct_rmse_deg": tol10,
            "undetermined": "dvl_yaw_deg + compass_offset_deg (a common rotation): compass "
                            "offset taken from the course over ground",
            "hessian_m2_per_deg2": H.round(6).tolist(),
            "hessian_eigenvalues": w.tolist(),
            "hessian_eigenvectors": V.T.round(6).tolist(),
            "course_offset_deg": off0, "compass_spread_deg": spread,
            "course_offset_sigma_deg": float(sigma_off),
            "moving_samples": n_moving, "evaluations": nfev}
    bad = _non_finite(out)
    if bad:
        raise InputError(f"{logs.folder}: the mounting fit has a non-finite {bad[0]} (the logs "
                         "do not determine it)")
    return out


def _non_finite(d: dict) -> list[str]:
    """The keys of ``d`` whose numbers (scalars or nested lists) are not all finite."""
    out = []
    for k, v in d.items():
        if isinstance(v, bool | str):
            continue
        if not np.all(np.isfinite(np.asarray(v, dtype=float))):
            out.append(k)
    return out
