"""ROS 1 / ROS 2 bags to the step-stream format, without a ROS install (the ``rosbags`` package,
``pip install 'linesam[ros]'``).

Topics (found by message type when not named; a type with several topics must be named):

* ``nav_msgs/Odometry`` (``--odom``): the dead-reckoned pose ``(x, y, yaw)`` and its pose
  covariance (rows/columns x, y, yaw of the 6x6 matrix);
* ``sensor_msgs/Imu`` (``--imu``, optional): heading = yaw of ``orientation``, its std from
  ``orientation_covariance[8]`` (``heading_std`` when that is 0 or -1, i.e. unknown);
* ``sensor_msgs/LaserScan`` or ``sensor_msgs/PointCloud2`` (``--scan``): the sonar returns of
  one scan (x, y of the cloud), in the sensor frame, mounted at ``sensor_pose`` ``(x, y, yaw)``
  on the vehicle; lines come from the point-cloud front-end
  (:func:`linesam.frontend.pointcloud.extract_lines_pointcloud`);
* a second ``nav_msgs/Odometry`` (``--truth``, optional): the true pose.

One step per scan message, at its header time. Odometry and heading are interpolated linearly
to that time (yaw unwrapped). The step's odometry is ``between(pose_{k-1}, pose_k)``; its
covariance is the growth of the pose covariance between the two times, rotated into the
previous vehicle frame, its eigenvalues floored at ``min_odom_std``^2 (a bag whose odometry
covariance is all zero gets that floor). Scans outside the odometry's time span are dropped.

The file is checked as :func:`linesam.datasets.steps_file.read_steps` checks it (every bound of
``steps_file.LIMITS``) before it is written: a bag whose values fall outside is refused with
the reader's one-line error and nothing is written.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from linesam.datasets.steps_file import check_steps_data, header_record
from linesam.datasets.steps_file import load as steps_load
from linesam.errors import InputError
from linesam.frontend.pointcloud import PointCloudConfig, extract_lines_pointcloud
from linesam.geometry import wrap_angle
from linesam.geometry.transforms import between, transform_point_to_map

if TYPE_CHECKING:
    from linesam.steps import Scenario

ODOM, IMU, SCAN, CLOUD = ("nav_msgs/msg/Odometry", "sensor_msgs/msg/Imu",
                          "sensor_msgs/msg/LaserScan", "sensor_msgs/msg/PointCloud2")


@dataclass(frozen=True)
class BagImportConfig:
    odom: str | None = None
    imu: str | None = None
    scan: str | None = None
    truth: str | None = None
    sensor_pose: tuple[float, float, float] = (0.0, 0.0, 0.0)
    heading_std_deg: float = 2.0
    min_odom_std: tuple[float, float] = (0.005, 0.1)  # m, deg
    pointcloud: PointCloudConfig = field(default_factory=PointCloudConfig)


def _yaw(q, where: str) -> float:
    """Yaw [rad] of quaternion ``q`` (any non-zero scale: it is divided by its largest component
    first, so no product overflows); a non-finite or zero quaternion is an :class:`InputError`
    naming ``where``."""
    v = np.array([q.w, q.x, q.y, q.z], dtype=float)
    big = np.max(np.abs(v)) if np.all(np.isfinite(v)) else np.nan
    if not big > 0:  # NaN or zero
        raise InputError(f"{where}: orientation {v.tolist()} is not a rotation")
    w, x, y, z = v / big
    return float(np.arctan2(2.0 * (w * z + x * y), w * w + x * x - y * y - z * z))


def _stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def _cloud_xy(msg) -> NDArray[np.float64]:
    """x, y of a PointCloud2 (any point step; fields x and y as FLOAT32 or FLOAT64)."""
    fields = {f.name: f for f in msg.fields}
    if "x" not in fields or "y" not in fields:
        raise InputError("PointCloud2 without x and y fields")
    kinds = {7: "f4", 8: "f8"}
    dt = {}
    for name in ("x", "y"):
        f = fields[name]
        if f.datatype not in kinds:
            raise InputError(f"PointCloud2 field {name}: datatype {f.datatype} (need FLOAT32/64)")
        dt[name] = (("<" if not msg.is_bigendian else ">") + kinds[f.datatype], f.offset)
    rec = np.dtype({"names": list(dt), "formats": [v[0] for v in dt.values()],
                    "offsets": [v[1] for v in dt.values()], "itemsize": msg.point_step})
    n = msg.width * msg.height
    arr = np.frombuffer(np.asarray(msg.data, dtype=np.uint8).tobytes(), dtype=rec, count=n)
    with np.errstate(invalid="ignore"):  # signalling NaNs become NaN, dropped below
        xy = np.stack([arr["x"], arr["y"]], axis=1).astype(float)
    return xy[np.all(np.isfinite(xy), axis=1)]


def _scan_xy(msg) -> NDArray[np.float64]:
    with np.errstate(invalid="ignore"):  # a signalling NaN (a corrupt range) becomes NaN,
        r = np.asarray(msg.ranges, dtype=float)  # dropped below as not finite
    a = msg.angle_min + msg.angle_increment * np.arange(len(r))
    ok = np.isfinite(r) & (r >= msg.range_min) & (r <= msg.range_max)
    return np.stack([r[ok] * np.cos(a[ok]), r[ok] * np.sin(a[ok])], axis=1)


def _pick(topics: dict[str, str], want: str | None, types: tuple[str, ...], what: str,
          required: bool, exclude: str | None = None) -> str | None:
    if want is not None:
        if want not in topics:
            raise InputError(f"topic {want} is not in the bag (topics: {', '.join(topics)})")
        if topics[want] not in types:
            raise InputError(f"topic {want} is {topics[want]}, not {' or '.join(types)}")
        return want
    cands = [t for t, ty in topics.items() if ty in types and t != exclude]
    if len(cands) > 1:
        raise InputError(f"several {what} topics ({', '.join(cands)}): name one")
    if not cands:
        if required:
            raise InputError(f"no {what} topic ({' or '.join(types)}) in the bag")
        return None
    return cands[0]


def _interp_pose(t: NDArray, poses: NDArray, tq: float) -> NDArray:
    yaw = np.unwrap(poses[:, 2])
    return np.array([np.interp(tq, t, poses[:, 0]), np.interp(tq, t, poses[:, 1]),
                     wrap_angle(np.interp(tq, t, yaw))])


def _interp_cov(t: NDArray, covs: NDArray, tq: float) -> NDArray:
    i = int(np.clip(np.searchsorted(t, tq), 1, len(t) - 1))
    w = (tq - t[i - 1]) / max(t[i] - t[i - 1], 1e-12)
    return (1 - w) * covs[i - 1] + w * covs[i]


def _brief(exc: Exception, limit: int = 160) -> str:
    """A library's exception as one short line (rosbags quotes whole message definitions)."""
    text = f"{type(exc).__name__}: {' '.join(str(exc).split())}"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _open(bag: str | Path):
    """An open rosbags reader of ``bag`` (one-line errors for a missing extra or a bad bag)."""
    try:
        from rosbags.highlevel import AnyReader
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("importing bags needs the ros extra: pip install 'linesam[ros]'"
                         ) from None
    path = Path(bag)
    if not path.exists():
        raise InputError(f"{path}: no such bag")
    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
        reader.open()
    except Exception as exc:  # rosbags raises its own error types per format
        raise InputError(f"{path}: not a readable ROS 1 or ROS 2 bag ({_brief(exc)})") from None
    return reader


def _messages(path: Path, reader, conns) -> Iterator[tuple[int, Any, bytes]]:
    """``(message number, connection, raw bytes)`` of ``conns``' messages, 1-based; a bag
    that breaks off or is corrupt inside is an :class:`InputError` naming the message."""
    it = iter(reader.messages(connections=conns))
    n = 0
    while True:
        n += 1
        try:
            conn, _t, raw = next(it)
        except StopIteration:
            return
        except Exception as exc:  # rosbags' ReaderError, struct/index/lz4 errors, ...
            raise InputError(f"{path}: message {n}: corrupt bag ({_brief(exc)})") from None
        yield n, conn, raw


def read_bag(bag: str | Path, cfg: BagImportConfig) -> dict[str, Any]:
    """The bag's odometry, IMU headings, scans and truth as arrays (see the module doc)."""
    path = Path(bag)
    reader = _open(path)
    try:
        topics = {c.topic: c.msgtype for c in reader.connections}
        try:
            odom = _pick(topics, cfg.odom, (ODOM,), "odometry", True, exclude=cfg.truth)
            truth = _pick(topics, cfg.truth, (ODOM,), "truth", False, exclude=odom) \
                if cfg.truth is not None else None
            imu = _pick(topics, cfg.imu, (IMU,), "IMU", False)
            scan = _pick(topics, cfg.scan, (SCAN, CLOUD), "scan", True)
        except InputError as exc:  # name the bag
            raise InputError(f"{path}: {exc}") from None
        data: dict[str, list] = {k: [] for k in ("odom", "imu", "scan", "truth")}
        by_topic = {odom: "odom", imu: "imu", scan: "scan", truth: "truth"}
        conns = [c for c in reader.connections if c.topic in by_topic]
        for n, conn, raw in _messages(path, reader, conns):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
            except Exception as exc:  # rosbags' deserialisers raise many types on bad bytes
                raise InputError(f"{path}: message {n} (topic {conn.topic}): cannot be "
                                 f"decoded as {conn.msgtype} ({_brief(exc)})") from None
            kind = by_topic[conn.topic]
            ts = _stamp(msg)
            if kind in ("odom", "truth"):
                p = msg.pose.pose
                c = np.asarray(msg.pose.covariance, dtype=float).reshape(6, 6)[
                    np.ix_([0, 1, 5], [0, 1, 5])]
                data[kind].append((ts, [p.position.x, p.position.y, _yaw(
                    p.orientation, f"{path}: message {n} (topic {conn.topic})")], c))
            elif kind == "imu":
                var = float(msg.orientation_covariance[8])
                data["imu"].append((ts, _yaw(msg.orientation,
                                             f"{path}: message {n} (topic {conn.topic})"), var))
            else:
                xy = _scan_xy(msg) if conn.msgtype == SCAN else _cloud_xy(msg)
                data["scan"].append((ts, xy))
    finally:
        reader.close()
    for k in ("odom", "scan"):
        if len(data[k]) < 2:
            raise InputError(f"{path}: fewer than two {k} messages")
    out: dict[str, Any] = {"topics": {"odom": odom, "imu": imu, "scan": scan, "truth": truth}}
    for k in ("odom", "truth"):
        if data[k]:
            rows = sorted(data[k], key=lambda r: r[0])
            out[k] = (np.array([r[0] for r in rows]), np.array([r[1] for r in rows], float),
                      np.array([r[2] for r in rows], float))
    if data["imu"]:
        rows = sorted(data["imu"], key=lambda r: r[0])
        out["imu"] = tuple(np.array([r[i] for r in rows], float) for i in range(3))
    out["scan"] = sorted(data["scan"], key=lambda r: r[0])
    for k, v in out.items():
        if k in ("odom", "truth", "imu") and not all(np.all(np.isfinite(a)) for a in v):
            raise InputError(f"{path}: topic {out['topics'][k]}: non-finite values")
    return out


def bag_to_steps(bag: str | Path, out_file: str | Path, cfg: BagImportConfig,
                 make_bar=None) -> dict[str, Any]:
    """Import ``bag`` and write the step-stream file ``out_file``; returns counts.
    ``make_bar(total)`` (optional) gives a progress bar over the scans, once the bag is read."""
    import contextlib

    d = read_bag(bag, cfg)
    with make_bar(len(d["scan"])) if make_bar else contextlib.nullcontext() as bar:
        return _convert(bag, out_file, cfg, d, bar)


def _convert(bag, out_file, cfg: BagImportConfig, d: dict[str, Any], progress) -> dict[str, Any]:
    from linesam.io import write_text

    t_o, poses, covs = d["odom"]
    floor = np.diag([cfg.min_odom_std[0] ** 2] * 2 + [np.deg2rad(cfg.min_odom_std[1]) ** 2])
    mount = np.asarray(cfg.sensor_pose, dtype=float)
    recs: list[dict[str, Any]] = []
    prev = prev_cov = None
    n_lines = 0
    for ts, xy in d["scan"]:
        if progress is not None:
            progress.update(1)
        if not t_o[0] <= ts <= t_o[-1]:
            continue
        pose, cov = _interp_pose(t_o, poses, ts), _interp_cov(t_o, covs, ts)
        rec: dict[str, Any] = {"t": ts}
        if prev is not None:
            c, s = np.cos(prev[2]), np.sin(prev[2])
            rot = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # map -> previous frame
            grow = rot @ (cov - prev_cov) @ rot.T
            w, V = np.linalg.eigh(0.5 * (grow + grow.T))
            grow = (V * np.maximum(w, 0.0)) @ V.T + floor
            rec["odom"] = {"delta": between(prev, pose).tolist(), "cov": grow.tolist()}
        prev, prev_cov = pose, cov
        pts = transform_point_to_map(mount, xy) if len(xy) else xy  # sensor -> vehicle frame
        ext = extract_lines_pointcloud(pts, cfg.pointcloud)
        rec["lines"] = [{"z": z.tolist(), "R": R.tolist(), "segment": sg.tolist()}
                        for z, R, sg in zip(ext.z, ext.R, ext.segments, strict=True)]
        n_lines += len(ext.z)
        if "imu" in d:
            t_i, yaw_i, var_i = d["imu"]
            if t_i[0] <= ts <= t_i[-1]:
                yaw = wrap_angle(np.interp(ts, t_i, np.unwrap(yaw_i)))
                var = float(np.interp(ts, t_i, var_i))
                std = np.sqrt(var) if var > 0 else np.deg2rad(cfg.heading_std_deg)
                rec["heading"] = [float(yaw), float(std)]
        if "truth" in d:
            t_t, p_t, _ = d["truth"]
            rec["truth"] = _interp_pose(t_t, p_t, ts).tolist()
        recs.append(rec)
    if len(recs) < 2:
        raise InputError(f"{bag}: fewer than two scans inside the odometry's time span")
    if "truth" in d and not all(d["truth"][0][0] <= r["t"] <= d["truth"][0][-1] for r in recs):
        raise InputError(f"{bag}: topic {d['topics']['truth']} does not cover every scan")
    head = header_record(Path(bag).stem, metadata={"source_bag": str(bag), **{
        f"topic_{k}": v for k, v in d["topics"].items() if v}})
    text = "\n".join(json.dumps(r) for r in [head, *recs]) + "\n"
    try:  # the reader's own checks and bounds, before anything is written
        check_steps_data(text.encode("utf-8"), out_file)
    except InputError as exc:
        raise InputError(f"{bag}: not imported, the step-stream file would be refused "
                         f"({exc})") from None
    write_text(out_file, text)
    return {"steps": len(recs), "lines": n_lines, "topics": d["topics"]}


def load(source: str | None, seed: int = 0, max_steps: int | None = None) -> Scenario:
    """The dataset registry's loader (:mod:`linesam.datasets.registry`): the ROS 1 ``.bag`` file
    or ROS 2 bag folder ``source``, imported as ``linesam import-bag`` would with its defaults
    (topics found by type, the sonar at the vehicle origin; of two odometry topics, the one
    whose name contains "truth" is the true pose) into a temporary step-stream file and read
    back; ``seed`` unused; its first ``max_steps`` steps if given. For other topics or a
    mounting, run ``linesam import-bag`` and use ``steps:FILE``."""
    import tempfile

    if not source:
        raise InputError("bag: needs a bag (bag:PATH)")
    reader = _open(source)
    try:
        odometry = [c.topic for c in reader.connections if c.msgtype == ODOM]
    finally:
        reader.close()
    truth = [t for t in odometry if "truth" in t.lower()]
    cfg = BagImportConfig(truth=truth[0]) if len(odometry) == 2 and len(truth) == 1 \
        else BagImportConfig()
    with tempfile.TemporaryDirectory(prefix="linesam-bag-") as tmp:
        steps_file = Path(tmp) / "steps.jsonl"
        bag_to_steps(source, steps_file, cfg)
        scen = steps_load(str(steps_file), seed, max_steps)
        scen.steps = list(scen.steps)  # read whole: the temporary file goes with the folder
        return scen
