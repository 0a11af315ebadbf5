"""The marina as a linesam :class:`~linesam.steps.Scenario`.

Steps are taken every ``step_beams`` sonar beams (default 25, a quarter of the half-turn buffer,
~1.7 s), so that every line is extracted from a buffer in which its sector is complete.
At each step: the odometry since the previous step from DVL dead reckoning with its covariance,
a compass heading observation (MTi, through the compass offset), and the lines the voting
front-end extracts in the vehicle frame at the step's time (beams placed with the dead-reckoned
pose at their own times). The reference pose (``true_pose``) is the DGPS position with the MTi
heading (DGPS has no heading). The sonar log is streamed; only the half-turn buffer is kept.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Generator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Literal, Protocol

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range
from linesam.datasets.marina.logs import LineCounts, MarinaLogs, stream_is
from linesam.datasets.marina.navigation import (
    Heading,
    MountingConfig,
    check_dgps,
    dead_reckoning,
    dgps_ground_truth,
)
from linesam.errors import InputError
from linesam.frontend.msis import BeamConfig, VotingConfig, VotingExtractor, beam_returns
from linesam.frontend.pointcloud import PointCloudConfig, extract_lines_pointcloud
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.transforms import g, transform_point_to_map, transform_point_to_vehicle
from linesam.steps import (
    GroundTruth,
    Landmark,
    LineMeasurements,
    Odometry,
    Scenario,
    Step,
    SweptView,
)


@dataclass(frozen=True)
class MarinaConfig(ConfigSection):
    """Mounting, front-end and step settings for the marina."""

    mounting: MountingConfig = field(default_factory=MountingConfig)
    beams: BeamConfig = field(default_factory=BeamConfig)
    voting: VotingConfig = field(default_factory=VotingConfig)
    # "pointcloud": the open3d route, linesam.frontend.pointcloud
    extractor: Literal["voting", "pointcloud"] = "voting"
    pointcloud: PointCloudConfig = field(default_factory=PointCloudConfig)
    step_beams: Annotated[int, Range(1, 100_000)] = 25
    max_steps: Annotated[int, Range(0, 10_000_000)] = 0  # 0: the whole mission
    # "estimate": beams placed from each back-end's estimate
    motion_correction: Literal["dr", "estimate"] = "dr"
    # (m, deg) added to the voting Gaussian
    extra_line_std: tuple[Annotated[float, Range(0.0, 100.0)],  # m
                          Annotated[float, Range(0.0, 180.0)]] = (0.2, 2.0)  # deg
    # least head rotation over which the voting extractor's minimum votes come together
    # (several returns per beam on an inclined wall; measured on the simulated log, sonar seed 0:
    # in-sample, linesam.evaluation.seed_roles)
    detect_min_span_deg: Annotated[float, Range(0.0, 360.0)] = 24.0
    # the lines of one scan share the motion correction's dead-reckoning error: joint
    # covariance R + J P_path J^T (scan_covariance), P_path scaled by scan_path_scale. Measured
    # on the simulated marina (walk 0.15): the modelled rho cross-covariance of two lines of one
    # scan is 0.075 m^2 against 0.083 empirical. In-sample (linesam.evaluation.seed_roles):
    # over sonar seeds 0-3 (off -> on, mean aligned
    # ATE): ekf 1.95 -> 1.84 m, ukf 1.95 -> 1.90, submap 2.40 -> 2.42, isam2 1.68 -> 1.71
    # (benchmarks/RESULTS.md). Not modelled: the lines' error is also correlated with the last
    # steps' odometry error (rho error against n . odometry error: correlation -0.66)
    scan_covariance: bool = True
    scan_path_scale: Annotated[float, Range(0.0, 1e4)] = 1.0
    # compass offset [deg] of the reference heading (the steps' ``true_pose`` heading and the
    # simulated sonar's world); unset: the mounting's. Set when the mounting is fitted on part
    # of the mission (linesam.evaluation.marina_folds), so that a fitted offset changes the
    # estimator and not the world it is scored in
    reference_compass_offset_deg: Annotated[float, Range(-360.0, 360.0)] | None = None

    def reference_mounting(self) -> MountingConfig:
        """The mounting of the reference heading and the simulated world."""
        if self.reference_compass_offset_deg is None:
            return self.mounting
        return dataclasses.replace(self.mounting,
                                   compass_offset_deg=self.reference_compass_offset_deg)


#: the named windows of :func:`parse_window`
WINDOWS = ("first-half", "second-half")


def parse_window(spec: str) -> tuple[str, float, float]:
    """``"first-half"`` / ``"second-half"`` -> ``(name, nan, nan)``; ``"T0:T1"`` (mission
    seconds, 0 <= T0 < T1) -> ``("", T0, T1)``; a ``ValueError`` saying what is wrong."""
    if spec in WINDOWS:
        return spec, float("nan"), float("nan")
    a, sep, b = spec.partition(":")
    try:
        t0, t1 = float(a), float(b)
    except ValueError:
        t0 = t1 = float("nan")
    if not sep or not (math.isfinite(t0) and math.isfinite(t1)):
        raise ValueError(f"{spec!r} is not first-half, second-half or T0:T1 (mission seconds)")
    if not 0 <= t0 < t1:
        raise ValueError(f"{spec!r}: needs 0 <= T0 < T1 (mission seconds)")
    return "", t0, t1


def navigation_span(logs: MarinaLogs) -> tuple[float, float]:
    """The time span [s, Unix] that the DVL, MTi and valid DGPS rows all cover."""
    t_gps = logs.dgps["time"][logs.dgps["status"] > 0]
    if len(t_gps) == 0:
        check_dgps(logs)  # says what is wrong
    return (float(max(logs.dvl["time"][0], logs.mti["time"][0], t_gps[0])),
            float(min(logs.dvl["time"][-1], logs.mti["time"][-1], t_gps[-1])))


def mission_span(logs: MarinaLogs) -> tuple[float, float]:
    """The mission's time span [s, Unix]: the :func:`navigation_span`, cut to the sonar beam
    times (``_IS_timestamps.log``) when there are any, i.e. the time in which steps are made
    (the real mission's beams end 334 s before its navigation logs)."""
    n0, n1 = navigation_span(logs)
    ts = logs.is_timestamps
    if ts is not None and len(ts):
        b0, b1 = float(ts["time"][0]), float(ts["time"][-1])
        if b0 < n1 and b1 > n0:
            n0, n1 = max(n0, b0), min(n1, b1)
    return n0, n1


def mission_window(logs: MarinaLogs, spec: str, label: str = "--window"
                   ) -> tuple[float, float]:
    """The window ``spec`` (:func:`parse_window`) as ``(t0, t1)`` [s, Unix] inside the
    :func:`mission_span` of ``logs`` (halves split at its midpoint; ``T0:T1`` counted from its
    start); an :class:`InputError` naming ``label`` when it does not fit the mission."""
    try:
        name, a, b = parse_window(spec)
    except ValueError as exc:
        raise InputError(f"{label}: {exc}") from None
    n0, n1 = mission_span(logs)
    span = n1 - n0
    if name:
        return (n0, n0 + span / 2) if name == "first-half" else (n0 + span / 2, n1)
    if b > span:
        raise InputError(f"{label}: {spec!r} ends after the mission, whose logs "
                         f"({logs.folder}) span {span:.1f} s")
    return n0 + a, n0 + b


class PoseEstimate(Protocol):
    """What the closed loop sends back into :func:`marina_steps`: anything with a ``pose``
    (x, y, psi) in the map frame, or ``None`` (e.g. a back-end's ``Estimate``)."""

    @property
    def pose(self) -> NDArray | None: ...


def sonar_pose(vehicle: NDArray, m: MountingConfig) -> NDArray:
    """Sonar head pose(s) (map frame) from vehicle pose(s) ``(..., 3)``."""
    xy = transform_point_to_map(vehicle, np.broadcast_to([m.sonar_x, m.sonar_y],
                                                         (*vehicle.shape[:-1], 2)))
    return np.concatenate([xy, (vehicle[..., 2] + np.deg2rad(m.sonar_yaw_deg))[..., None]], -1)


@dataclass
class FrontEndStats:
    beams: int = 0
    returns: int = 0
    lines: int = 0
    seconds: float = 0.0
    counts: LineCounts = field(default_factory=LineCounts)
    scans: list = field(default_factory=list)  # (step index, returns xy in vehicle frame, lines)


def swept_view(angles: NDArray, step: float, m: MountingConfig, cfg: MarinaConfig
               ) -> SweptView:
    """The :class:`SweptView` of a step whose beams had transducer ``angles`` (n,) [rad]:
    the sector they cover (``step`` [rad] per beam), moved back against the head's rotation by
    the voting extractor's ``edge_beams`` margin (a line is extracted once the head is that far
    past it); look-ahead: twice the maximum incidence (the widest a line is seen); buffer: the
    extractor's ``buffer_angle_deg``; least span: ``detect_min_span_deg``."""
    d = angle_diff(angles[1:], angles[:-1]) if len(angles) > 1 else np.array([step])
    direction = 1.0 if np.median(d) >= 0 else -1.0
    centre = float(np.angle(np.mean(np.exp(1j * angles))))
    margin = cfg.voting.edge_beams * step
    fov = float(min(2 * np.pi, len(angles) * step))
    return SweptView(float(wrap_angle(np.deg2rad(m.sonar_yaw_deg) + centre - direction * margin)),
                     fov, cfg.beams.max_range, float(np.deg2rad(cfg.voting.max_incidence_deg)),
                     direction, float(min(2 * np.pi - fov,
                                          2 * np.deg2rad(cfg.voting.max_incidence_deg))),
                     float(np.deg2rad(cfg.voting.buffer_angle_deg)),
                     float(np.deg2rad(cfg.detect_min_span_deg)))


def scan_joint_covariance(z: NDArray, R: NDArray, P_path: NDArray) -> NDArray:
    """Joint covariance (2M, 2M) of the M vehicle-frame lines ``z`` of one scan: their
    extraction covariances ``R`` (M, 2, 2) on the diagonal plus ``J P_path J^T``, where
    ``P_path`` (3, 3) is the dead-reckoning covariance of the motion correction over the scan
    (the relative pose between the beams' times and the scan's time, the same for every line)
    and ``J`` (2M, 3) stacks each line's Jacobian with respect to that relative pose
    (``g``'s pose Jacobian at the identity: ``d rho = n . d xy``, ``d theta = d psi``)."""
    J = g(np.zeros(3), z).J_pose.reshape(-1, 3)
    out = J @ P_path @ J.T
    for i, Ri in enumerate(R):
        out[2 * i:2 * i + 2, 2 * i:2 * i + 2] += Ri
    return 0.5 * (out + out.T)


def buffer_points(buf, vehicle_pose: NDArray) -> NDArray:
    """The buffered returns as points (K, 2) in the vehicle frame of ``vehicle_pose``."""
    o = transform_point_to_vehicle(vehicle_pose, buf.o)
    bb = buf.b - vehicle_pose[2]
    return o + buf.r[:, None] * np.stack([np.cos(bb), np.sin(bb)], 1)


def wall_truth(walls: NDArray) -> GroundTruth:
    return GroundTruth(tuple(Landmark(i + 1, f"wall {i + 1}", segment=w)
                             for i, w in enumerate(walls)))


class PoseSource:
    """Vehicle poses at beam times: dead reckoning, optionally re-anchored on an estimator's
    latest pose estimate (``anchor``): ``pose(t) = anchor (+) (dr(t_anchor)^-1 (+) dr(t))``."""

    def __init__(self, dr) -> None:
        self.dr = dr
        self.anchor: tuple[float, NDArray] | None = None

    def at(self, t: NDArray) -> NDArray:
        p = self.dr.at(t)
        if self.anchor is None:
            return p
        from linesam.geometry.transforms import between, compose

        t0, est = self.anchor
        return compose(est, between(self.dr.at(np.array([t0]))[0], p))


def _navigation_span(logs: MarinaLogs, m: MountingConfig):
    """The DGPS reference, the heading, the time span [s] all navigation logs cover and the
    reference pose at its start (map frame)."""
    gt = dgps_ground_truth(logs)
    head = Heading(logs, m)
    t_nav0 = max(logs.dvl["time"][0], logs.mti["time"][0], gt.time[0])
    t_nav1 = min(logs.dvl["time"][-1], logs.mti["time"][-1], gt.time[-1])
    start = np.r_[gt.at(np.array([t_nav0]))[0], head.at(np.array([t_nav0]))[0]]
    return gt, head, t_nav0, t_nav1, start


def marina_steps(logs: MarinaLogs, is_path: str | Path, cfg: MarinaConfig,
                 stats: FrontEndStats, keep_scans: tuple[int, ...] = (),
                 progress=None) -> Generator[Step, PoseEstimate | None, None]:
    """Stream the sonar log through the front-end, yielding each step as soon as it is built;
    ``stats`` is filled on the way (``seconds``: the front-end's own time, not the time the
    consumer holds a step).

    Closed loop: an estimate with a pose (:class:`PoseEstimate`) sent back after a step
    (``generator.send``, as :func:`linesam.evaluation.runner.run_backend` does) re-anchors the
    motion correction of the following beams on that pose instead of dead reckoning."""
    m = cfg.mounting
    gt, head, t_nav0, t_nav1, start = _navigation_span(logs, m)
    # the reference heading (true_pose): the mounting's, or the reference compass offset's
    ref_head = head if cfg.reference_compass_offset_deg is None else Heading(
        logs, cfg.reference_mounting())
    dr = dead_reckoning(logs, m, start[:2], t_nav0)
    source = PoseSource(dr)
    extractor = VotingExtractor(cfg.voting)
    n_steps = 0
    step_angles: list[NDArray] = []
    sd = np.array([cfg.extra_line_std[0], np.deg2rad(cfg.extra_line_std[1])])
    beams_since = 0
    last_t = None
    hstd = np.deg2rad(m.heading_std_deg)
    for chunk in stream_is(is_path, logs.setup.n_bins, counts=stats.counts):
        t0 = time.perf_counter()
        held = 0.0  # seconds the consumer held this chunk's steps
        inside = (chunk.time >= t_nav0) & (chunk.time <= t_nav1)
        stats.beams += len(chunk)
        if not np.any(inside):
            stats.seconds += time.perf_counter() - t0
            continue
        idx_all = np.flatnonzero(inside)
        # cut the chunk at step boundaries
        pos = 0
        while pos < len(idx_all):
            take = idx_all[pos:pos + (cfg.step_beams - beams_since)]
            pos += len(take)
            beams_since += len(take)
            t = chunk.time[take]
            poses = sonar_pose(source.at(t), m)  # each beam with the pose at its own time
            b, r, w = beam_returns(chunk.bins[take], logs.setup.bin_size, cfg.beams)
            stats.returns += len(r)
            extractor.add_beams(poses, chunk.angle[take], t, b, r, w)
            step_angles.append(chunk.angle[take])
            if beams_since < cfg.step_beams:
                continue
            beams_since = 0
            # the step's sensor view: the sector the head completed since the last step (this
            # step's beams, shifted back by the extractor's acceptance margin)
            new = np.concatenate(step_angles)[-cfg.step_beams:]
            step_angles = []
            view = swept_view(new, logs.setup.step, m, cfg)
            ts = float(t[-1])
            vpose = source.at(np.array([ts]))[0]
            keep_scan = n_steps in keep_scans
            buf_before = extractor.buffer if keep_scan else None
            t_oldest = float(extractor.buffer.t.min()) if len(extractor.buffer) else ts
            if cfg.extractor == "voting":
                lines = extractor.extract(vpose)
            else:  # the buffer's returns as points in the vehicle frame; a fresh buffer after
                lines = extract_lines_pointcloud(buffer_points(extractor.buffer, vpose),
                                                 cfg.pointcloud)
                extractor.buffer = extractor.buffer.take(np.zeros(len(extractor.buffer), bool))
            stats.lines += len(lines.z)
            R = lines.R + np.diag(sd**2)[None]
            R_joint = None
            if cfg.scan_covariance and len(lines.z):
                R_joint = scan_joint_covariance(lines.z, R, dr.odometry(
                    ts - 0.5 * (ts - t_oldest), ts, m)[1] * cfg.scan_path_scale)
                R = np.stack([R_joint[2 * i:2 * i + 2, 2 * i:2 * i + 2]
                              for i in range(len(R))])
            true_pose = np.r_[gt.at(np.array([ts]))[0], ref_head.at(np.array([ts]))[0]]
            tm = g(true_pose, lines.z)
            meas = LineMeasurements(lines.z, R, lines.segments, tm.line,
                                    tm.J_line @ R @ np.swapaxes(tm.J_line, -1, -2),
                                    -np.ones(len(lines.z), dtype=np.int64), R_joint)
            odo = None
            if last_t is not None:
                u, Q = dr.odometry(last_t, ts, m)
                odo = Odometry(u, Q)
            step = Step(n_steps, ts, odo, meas, view, true_pose,
                        heading=(float(head.at(np.array([ts]))[0]), float(hstd)))
            if keep_scan:
                stats.scans.append((n_steps, buffer_points(buf_before, vpose),
                                    buf_before.w, lines))
            n_steps += 1
            last_t = ts
            t_out = time.perf_counter()
            est = yield step
            held += time.perf_counter() - t_out
            if est is not None and est.pose is not None:
                source.anchor = (ts, est.pose.copy())
            if cfg.max_steps and n_steps >= cfg.max_steps:
                break
        stats.seconds += time.perf_counter() - t0 - held
        if progress is not None:
            progress.update(len(chunk))
        if cfg.max_steps and n_steps >= cfg.max_steps:
            break


def marina_scenario(logs: MarinaLogs, cfg: MarinaConfig, steps: list[Step],
                    walls: NDArray | None = None) -> Scenario:
    """The marina :class:`Scenario` of ``steps`` (from :func:`marina_steps`); its truth is the
    wall map ``walls`` of a simulated sonar (none for recorded data)."""
    gt, _, t_nav0, _, start = _navigation_span(logs, cfg.mounting)
    truth = wall_truth(walls) if walls is not None else GroundTruth(())
    meta = {"dataset": "marina", "clutter_density": 0.0, "t_start": t_nav0,
            "dgps_time": gt.time, "dgps_xy": gt.xy,
            "initial_pose": steps[0].true_pose if steps else start}
    return Scenario("marina", steps, truth, meta)


def build_scenario(logs: MarinaLogs, is_path: str | Path, cfg: MarinaConfig,
                   walls: NDArray | None = None, keep_scans: tuple[int, ...] = (),
                   progress=None) -> tuple[Scenario, FrontEndStats]:
    """The open-loop marina scenario (beams placed by dead reckoning) and the front-end's
    statistics: :func:`marina_steps` run to its end."""
    stats = FrontEndStats()
    steps = list(marina_steps(logs, is_path, cfg, stats, keep_scans, progress))
    return marina_scenario(logs, cfg, steps, walls), stats
