"""A SYNTHETIC marina mission in the St. Pere log format: an offline stand-in for the real logs.

:func:`write_mission` writes the navigation logs of one made-up mission into a folder, in the
published format that :mod:`linesam.datasets.marina.logs` parses (same file names, prefix
``_040825_1735_``, columns, ``%`` headers, CRLF line ends), so that every marina command runs
without the real logs (``linesam data synth stpere DIR``). Nothing in it is recorded data:

* the folder holds :data:`MANIFEST` (``"synthetic": true``, the generator, its seed and
  parameters) and every log's header says SYNTHETIC; :func:`mission_label` reads the manifest,
  and the marina runs put that label into their results and reports;
* the route: the vehicle starts at the map origin (the first DGPS fix, as the shipped wall map's
  frame; :mod:`~linesam.datasets.marina.walls`) and follows the water outline of that SYNTHETIC
  wall map ``wall_distance_m`` inside it, anticlockwise, at ``speed_mps`` (about the real
  mission's median speed over ground while moving), with slow speed and side-slip variations;
* the sensors sample that truth with the rates of the published logs and white noise (plus a
  slow compass disturbance), encoded through linesam's default mounting
  (:class:`~linesam.datasets.marina.navigation.MountingConfig`: compass offset, DVL yaw), so that
  the defaults decode it: DGPS at 1 Hz (lat/lon in NMEA ``ddmm.mmmm``, four decimals of minutes);
  MTi at 10 Hz (compass-like yaw, gyro, acceleration); DVL at about 1.5 Hz (bottom and water
  velocity in the instrument frame [cm/s], a fraction of invalid rows flagged as the instrument
  does: status 0 and 32767); sonar beam times (``_IS_timestamps.log``) every ``beam_period_s``
  for ``steps`` steps of ``step_beams`` beams. The sonar log itself is not written: ``linesam
  marina --simulate-sonar`` simulates it over the synthetic walls at these beam times.

Frames and units: map frame local east-north [m] at the first fix, headings ``psi`` [rad]
anticlockwise from east; vehicle frame x forward, y left. Deterministic from ``seed``
(``numpy.random.SeedSequence(seed)``, one child stream per sensor).
"""

from __future__ import annotations

import datetime as dt
import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Annotated

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range
from linesam.datasets.marina.logs import PREFIX
from linesam.datasets.marina.navigation import MountingConfig
from linesam.errors import LinesamError
from linesam.geometry.angles import wrap_angle
from linesam.io import atomic_path

#: the file that marks (and describes) a synthetic mission folder
MANIFEST = "SYNTHETIC.json"
LABEL = "SYNTHETIC mission (linesam data synth), not recorded data"
_SETUP_ROW = "50 0.1 0.03141592653590"  # the published sonar set-up: 50 m, 0.1 m bins, 1.8 deg


@dataclass(frozen=True)
class SyntheticMissionConfig(ConfigSection):
    """Parameters of :func:`write_mission` (SI units unless the name says otherwise)."""

    steps: Annotated[int, Range(1, 100_000)] = 300  # sonar steps of step_beams beams
    step_beams: Annotated[int, Range(1, 10_000)] = 25
    speed_mps: Annotated[float, Range(0.01, 5.0)] = 0.22
    speed_variation: Annotated[float, Range(0.0, 0.9)] = 0.15  # relative std, 30 s correlation
    wall_distance_m: Annotated[float, Range(1.0, 30.0)] = 8.0
    corner_smoothing_m: Annotated[float, Range(0.0, 50.0)] = 3.0  # Gaussian, along the route
    side_slip_std_deg: Annotated[float, Range(0.0, 45.0)] = 3.0  # heading - course, 60 s corr.
    start_time: Annotated[float, Range(0.0, 4e9)] = 946728000.0  # 2000-01-01T12:00:00Z
    lead_s: Annotated[float, Range(0.0, 600.0)] = 3.0  # navigation before the first beam
    beam_period_s: Annotated[float, Range(1e-3, 10.0)] = 0.068
    beam_jitter_s: Annotated[float, Range(0.0, 1.0)] = 0.002
    dgps_period_s: Annotated[float, Range(0.01, 60.0)] = 1.0
    dgps_std_m: Annotated[float, Range(0.0, 100.0)] = 0.3
    mti_period_s: Annotated[float, Range(1e-3, 10.0)] = 0.1
    compass_std_deg: Annotated[float, Range(0.0, 90.0)] = 0.5
    compass_disturbance_deg: Annotated[float, Range(0.0, 90.0)] = 1.0  # slow, 60 s correlation
    gyro_std: Annotated[float, Range(0.0, 10.0)] = 0.005  # rad/s
    acc_std: Annotated[float, Range(0.0, 10.0)] = 0.02  # m/s^2
    dvl_period_s: Annotated[float, Range(1e-3, 10.0)] = 0.66
    dvl_bottom_std_cmps: Annotated[float, Range(0.0, 500.0)] = 3.0
    dvl_water_std_cmps: Annotated[float, Range(0.0, 500.0)] = 8.0
    current_cmps: tuple[Annotated[float, Range(-500.0, 500.0)],  # east
                        Annotated[float, Range(-500.0, 500.0)]] = (3.0, -2.0)  # north
    dvl_bottom_dropout: Annotated[float, Range(0.0, 1.0)] = 0.02
    dvl_water_dropout: Annotated[float, Range(0.0, 1.0)] = 0.03
    altitude_m: Annotated[float, Range(0.1, 100.0)] = 1.9  # DVL height above the bottom


def _ou(rng: np.random.Generator, n: int, dt_s: float, tau_s: float, std: float) -> NDArray:
    """A stationary Ornstein-Uhlenbeck sequence (n,) of standard deviation ``std``."""
    a = np.exp(-dt_s / tau_s)
    e = rng.normal(0.0, std * np.sqrt(1 - a * a), n)
    out = np.empty(n)
    out[0] = rng.normal(0.0, std)
    for i in range(1, n):
        out[i] = a * out[i - 1] + e[i]
    return out


def route(walls: NDArray, wall_distance_m: float, length_m: float, smoothing_m: float,
          ds: float = 0.25) -> NDArray:
    """Points ``(K, 2)`` every ``ds`` metres (map frame) from the origin along the water outline
    of ``walls`` (the face of the wall map that holds the origin, shrunk by
    ``wall_distance_m``), anticlockwise, ``length_m`` long (laps repeated), corners smoothed."""
    from scipy.ndimage import gaussian_filter1d
    from shapely.geometry import LineString, Point, Polygon
    from shapely.geometry.polygon import orient
    from shapely.ops import polygonize

    origin = Point(0.0, 0.0)
    faces = [f for f in polygonize([LineString(w) for w in walls]) if f.contains(origin)]
    if not faces:
        raise LinesamError("the wall map has no closed water outline around the map origin")
    inner = faces[0].buffer(-wall_distance_m)
    parts = [inner] if isinstance(inner, Polygon) else list(getattr(inner, "geoms", []))
    parts = [p for p in parts if not p.is_empty]
    if not parts:
        raise LinesamError(f"no water {wall_distance_m} m from every wall of the wall map")
    ring = orient(min(parts, key=lambda p: p.distance(origin)), 1.0).exterior
    lap = ring.length
    s0 = ring.project(origin)
    first = np.asarray(ring.interpolate(s0).coords[0])
    lead = float(np.hypot(*first))
    n_lead = max(1, int(np.ceil(lead / ds)))
    pts = [np.linspace([0.0, 0.0], first, n_lead, endpoint=False)]
    s = np.arange(0.0, max(length_m - lead, 0.0) + 10 * ds + 4 * smoothing_m, ds)
    pts.append(np.array([ring.interpolate((s0 + si) % lap).coords[0] for si in s]))
    xy = np.concatenate(pts)
    if smoothing_m > 0:
        xy = gaussian_filter1d(xy, smoothing_m / ds, axis=0, mode="nearest")
        xy -= xy[0]  # the smoothed route still starts at the origin
    return xy


def _truth(cfg: SyntheticMissionConfig, walls: NDArray, t: NDArray,
           rng: np.random.Generator) -> dict[str, NDArray]:
    """The vehicle's true motion at times ``t`` (uniform): map position, heading, ground and
    vehicle-frame velocity, yaw rate and vehicle-frame acceleration."""
    dt_s = float(t[1] - t[0])
    ramp = np.clip((t - t[0]) / 10.0, 0.0, 1.0)  # from rest over the first 10 s
    speed = cfg.speed_mps * ramp * (1 + _ou(rng, len(t), dt_s, 30.0, cfg.speed_variation))
    speed = np.maximum(speed, 0.0)
    s = np.r_[0.0, np.cumsum(0.5 * (speed[1:] + speed[:-1]) * dt_s)]
    pts = route(walls, cfg.wall_distance_m, float(s[-1]) + 1.0, cfg.corner_smoothing_m)
    seg = np.hypot(*np.diff(pts, axis=0).T)
    along = np.r_[0.0, np.cumsum(seg)]
    xy = np.stack([np.interp(s, along, pts[:, 0]), np.interp(s, along, pts[:, 1])], axis=1)
    tang = np.diff(pts, axis=0)
    course_pts = np.unwrap(np.arctan2(tang[:, 1], tang[:, 0]))
    course = np.interp(s, along[:-1] + 0.5 * seg, course_pts)
    slip = np.deg2rad(_ou(rng, len(t), dt_s, 60.0, cfg.side_slip_std_deg))
    psi = course + slip  # unwrapped
    v_map = np.gradient(xy, t, axis=0)
    c, sn = np.cos(psi), np.sin(psi)
    v_veh = np.stack([c * v_map[:, 0] + sn * v_map[:, 1], -sn * v_map[:, 0] + c * v_map[:, 1]],
                     axis=1)
    r = np.gradient(psi, t)
    a_map = np.gradient(v_map, t, axis=0)
    a_veh = np.stack([c * a_map[:, 0] + sn * a_map[:, 1], -sn * a_map[:, 0] + c * a_map[:, 1]],
                     axis=1)
    return {"t": t, "xy": xy, "psi": psi, "v_map": v_map, "v_veh": v_veh, "r": r,
            "a_veh": a_veh}


def _at(truth: dict[str, NDArray], key: str, t: NDArray) -> NDArray:
    v = truth[key]
    if v.ndim == 1:
        return np.interp(t, truth["t"], v)
    return np.stack([np.interp(t, truth["t"], v[:, i]) for i in range(v.shape[1])], axis=1)


def _header(kind: str, columns: str, seed: int) -> str:
    return ("% ---------------------------------------\r\n"
            f"% SYNTHETIC {kind} log written by linesam (linesam.datasets.marina.synthetic, "
            f"seed {seed}): not recorded data\r\n"
            f"% {columns}\r\n"
            "% ---------------------------------------\r\n")


def _sample_times(rng: np.random.Generator, t0: float, t1: float, period: float,
                  jitter: float) -> NDArray:
    n = int(np.floor((t1 - t0) / period)) + 1
    t = t0 + period * np.arange(n) + rng.uniform(-jitter, jitter, n)
    return np.clip(np.maximum.accumulate(t), t0, t1)


def _nmea(deg: NDArray) -> NDArray:
    """Decimal degrees to NMEA ``dddmm.mmmm`` (as the DGPS log writes them)."""
    d = np.trunc(deg)
    return d * 100.0 + (deg - d) * 60.0


def mission_logs(cfg: SyntheticMissionConfig, seed: int) -> dict[str, str]:
    """The text of each log (file name -> content) of the synthetic mission; see the module
    docstring for what each holds."""
    import pymap3d

    from linesam.datasets.marina.walls import load_walls, wall_origin

    m = MountingConfig()
    walls = load_walls()
    lat0, lon0 = wall_origin()
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(6)]
    r_truth, r_beam, r_dgps, r_mti, r_dvl, r_drop = rngs
    t_beam0 = cfg.start_time + cfg.lead_s
    n_beams = (cfg.steps + 1) * cfg.step_beams  # one step's margin at the end
    t1 = t_beam0 + n_beams * cfg.beam_period_s + cfg.lead_s
    t = np.arange(cfg.start_time, t1 + 0.02, 0.02)
    tr = _truth(cfg, walls, t, r_truth)
    out: dict[str, str] = {}

    out["SETUP"] = f"% SYNTHETIC mission written by linesam, seed {seed}\r\n{_SETUP_ROW}"

    # sonar beam times: time [s], sensor time [ms of the day]
    tb = t_beam0 + cfg.beam_period_s * np.arange(n_beams) + r_beam.uniform(
        -cfg.beam_jitter_s, cfg.beam_jitter_s, n_beams)
    tb = np.round(np.maximum.accumulate(tb), 3)
    ms = np.round((tb % 86400.0) * 1000.0)
    out["IS_timestamps"] = (_header("sonar beam time", "time, sensorTime(ms)", seed)
                            .replace("\r\n", "\n")
                            + "".join(f"{a:.3f} {b:.0f}\n" for a, b in zip(tb, ms, strict=True)))

    # DGPS: the first fix exact (it defines the map frame), then white position noise
    tg = np.round(np.arange(cfg.start_time + 0.9, t1, cfg.dgps_period_s), 1)
    xy = _at(tr, "xy", tg) + r_dgps.normal(0.0, cfg.dgps_std_m, (len(tg), 2))
    xy[0] = 0.0
    lat, lon, _ = pymap3d.enu2geodetic(xy[:, 0], xy[:, 1], np.zeros(len(tg)), lat0, lon0, 0.0)
    vg = _at(tr, "v_map", tg)
    cog = np.mod(90.0 - np.rad2deg(np.arctan2(vg[:, 1], vg[:, 0])), 360.0)
    spd = np.hypot(vg[:, 0], vg[:, 1])
    alt = -2.0 + r_dgps.normal(0.0, 0.3, len(tg))
    rows = [f"{a:.1f} {la:.4f} {lo:.4f} 1 {h:.1f} 51.8 {c:.1f} {c + 0.5:.1f} {v * 1.943844:.1f} "
            f"{v * 3.6:.1f}"
            for a, la, lo, h, c, v in zip(tg, _nmea(lat), _nmea(lon), alt, cog, spd, strict=True)]
    out["DGPS"] = _header("DGPS", "time, latitude, longitude, status, altitude(m), "
                          "geoideAltitude(m), trueCourse, magneticCourse, speed(kts), "
                          "speed(Km/h)", seed) + "\r\n".join(rows) + "\r\n"

    # MTi: compass-like yaw through the default compass offset, gyro, acceleration
    tm = _sample_times(r_mti, cfg.start_time + 0.04, t1, cfg.mti_period_s, 0.004)
    psi = _at(tr, "psi", tm)
    disturb = _ou(r_mti, len(tm), cfg.mti_period_s, 60.0, cfg.compass_disturbance_deg)
    yaw = np.rad2deg(wrap_angle(np.pi / 2 - psi - np.deg2rad(m.compass_offset_deg)))
    yaw = np.rad2deg(wrap_angle(np.deg2rad(yaw + disturb
                                           + r_mti.normal(0, cfg.compass_std_deg, len(tm)))))
    roll = _ou(r_mti, len(tm), cfg.mti_period_s, 5.0, 0.8)
    pitch = -2.0 + _ou(r_mti, len(tm), cfg.mti_period_s, 5.0, 0.3)
    gyro = np.column_stack([r_mti.normal(0, cfg.gyro_std, (len(tm), 2)),
                            _at(tr, "r", tm) + r_mti.normal(0, cfg.gyro_std, len(tm))])
    acc = np.column_stack([_at(tr, "a_veh", tm), np.full(len(tm), -9.78)]) + r_mti.normal(
        0, cfg.acc_std, (len(tm), 3))
    rows = [f"{a:.3f} {ro:.5f} {pi:.5f} {y:.4f} {g[0]:.6f} {g[1]:.6f} {g[2]:.6f} {c[0]:.5f} "
            f"{c[1]:.5f} {c[2]:.5f} "
            for a, ro, pi, y, g, c in zip(tm, roll, pitch, yaw, gyro, acc, strict=True)]
    out["MTI"] = _header("MTi", "time, roll, pitch, yaw (deg, compass-like), gyroX, gyroY, "
                         "gyroZ (rad/s), accX, accY, accZ (m/s^2)", seed) + "\r\n".join(rows) \
        + "\r\n"

    out["DVL"] = _dvl_log(cfg, m, tr, _sample_times(r_dvl, cfg.start_time + 0.15, t1,
                                                    cfg.dvl_period_s, 0.01), r_dvl, r_drop,
                          seed)
    return out


def _dvl_log(cfg: SyntheticMissionConfig, m: MountingConfig, tr: dict[str, NDArray],
             td: NDArray, rng: np.random.Generator, r_drop: np.random.Generator,
             seed: int) -> str:
    """The DVL log: vehicle-frame velocities taken to the instrument frame through the default
    DVL mounting (``v_vehicle = R(dvl_yaw) v_instrument``), in cm/s, with noise and dropouts."""
    n = len(td)
    psi = _at(tr, "psi", td)
    v_veh = _at(tr, "v_veh", td)
    cur = np.asarray(cfg.current_cmps, float) / 100.0
    c, s = np.cos(psi), np.sin(psi)
    w_veh = v_veh - np.stack([c * cur[0] + s * cur[1], -s * cur[0] + c * cur[1]], axis=1)
    a = np.deg2rad(-m.dvl_yaw_deg)
    ca, sa = np.cos(a), np.sin(a)

    def inst(v: NDArray, std: float) -> NDArray:
        x = np.stack([ca * v[:, 0] - sa * v[:, 1], sa * v[:, 0] + ca * v[:, 1],
                      np.zeros(n)], axis=1) * 100.0
        return x + rng.normal(0.0, std, (n, 3))

    bottom, water = inst(v_veh, cfg.dvl_bottom_std_cmps), inst(w_veh, cfg.dvl_water_std_cmps)
    b_ok = r_drop.random(n) >= cfg.dvl_bottom_dropout
    w_ok = r_drop.random(n) >= cfg.dvl_water_dropout
    dist = np.cumsum(np.where(b_ok[:, None], bottom[:, :2], 0.0)
                     * np.diff(np.r_[td[0], td])[:, None], axis=0) / 100.0
    heading = np.mod(90.0 - np.rad2deg(psi) + rng.normal(0, 1.0, n), 360.0)
    ranges = cfg.altitude_m + rng.normal(0.0, 0.03, (n, 3))
    amps = np.rint(rng.normal(140.0, 8.0, (n, 3)))
    rows = []
    for i in range(n):
        when = dt.datetime.fromtimestamp(td[i], tz=dt.UTC)
        b = ("32767.00 32767.00 32767.00 0" if not b_ok[i]
             else f"{bottom[i, 0]:.2f} {bottom[i, 1]:.2f} {bottom[i, 2]:.2f} 1")
        w = ("32767.00 32767.00 32767.00 0" if not w_ok[i]
             else f"{water[i, 0]:.2f} {water[i, 1]:.2f} {water[i, 2]:.2f} 1")
        rows.append(
            f"{td[i]:.3f} {when.year} {when.month} {when.day} {when.hour} {when.minute} "
            f"{when.second} {w} {b} "
            f"{ranges[i, 0]:.2f} {ranges[i, 1]:.2f} {ranges[i, 2]:.2f} "
            f"{amps[i, 0]:.2f} {amps[i, 1]:.2f} {amps[i, 2]:.2f} {100 if b_ok[i] else 0} "
            f"{heading[i]:.2f} -0.50 1.60 18.50 1500.00 12.50 0.50 1.50 "
            f"{dist[i, 0]:.2f} {dist[i, 1]:.2f}")
    return _header("DVL", "time, year, month, day, hour, minute, second, waterVelX, waterVelY, "
                   "waterVelZ, waterVelStatus, bottomVelX, bottomVelY, bottomVelZ, "
                   "bottomVelStatus, rangeBottom1-3, amplitude1-3, percentGoodPings, heading, "
                   "pitch, roll, temperature, pressure, powerLevel, slosv, elosv, "
                   "distanceTravelX, distanceTravelY (velocities cm/s)", seed) \
        + "\r\n".join(rows) + "\r\n"


def is_synthetic(folder: str | Path) -> bool:
    return (Path(folder) / MANIFEST).is_file()


def mission_label(folder: str | Path) -> str:
    """What the navigation logs in ``folder`` are: :data:`LABEL` (with the seed) for a synthetic
    mission, else ``"recorded"``."""
    p = Path(folder) / MANIFEST
    if not p.is_file():
        return "recorded"
    try:
        seed = json.loads(p.read_text(encoding="utf-8")).get("seed")
    except (OSError, ValueError, AttributeError):
        seed = None
    return LABEL + (f", seed {seed}" if seed is not None else "")


def write_mission(folder: str | Path, seed: int = 0,
                  cfg: SyntheticMissionConfig | None = None) -> dict:
    """Write the synthetic mission into ``folder`` (created if needed) and return its manifest.

    Every file is written to a temporary file and renamed; the manifest comes last, so a folder
    with a manifest is complete. A folder that holds marina logs without the manifest (a real
    mission) is refused, never overwritten."""
    cfg = cfg or SyntheticMissionConfig()
    f = Path(folder)
    if (f / f"{PREFIX}DGPS.log").exists() and not is_synthetic(f):
        raise LinesamError(f"{f}: holds marina logs that are not a synthetic mission (no "
                           f"{MANIFEST}); not overwritten")
    try:
        f.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise LinesamError(f"{f}: cannot create the folder ({exc.strerror})") from None
    logs = mission_logs(cfg, seed)
    from linesam import __version__

    manifest = {
        "synthetic": True,
        "description": "SYNTHETIC St. Pere marina mission written by linesam "
                       "(linesam.datasets.marina.synthetic): navigation logs in the published "
                       "format along the synthetic wall map, not recorded data. Run it with "
                       "`linesam marina --simulate-sonar --nav THIS_FOLDER`.",
        "generator": "linesam.datasets.marina.synthetic.write_mission",
        "linesam_version": __version__,
        "seed": seed,
        "parameters": asdict(cfg),
        "files": sorted(f"{PREFIX}{k}.log" for k in logs),
    }
    for name, text in logs.items():
        with atomic_path(f / f"{PREFIX}{name}.log") as tmp:
            tmp.write_bytes(text.encode("latin-1"))
    with atomic_path(f / MANIFEST) as tmp:
        tmp.write_text(json.dumps(manifest, indent=1) + "\n", encoding="utf-8")
    return manifest
