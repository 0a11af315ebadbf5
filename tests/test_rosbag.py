"""ROS bags (written here with rosbags, no ROS install) -> step-stream -> ekf and isam2, scored."""

import json

import numpy as np
import pytest

from linesam.errors import InputError

pytest.importorskip("rosbags")

from rosbags.typesys import Stores, get_typestore

from linesam.cli import main

# four walls of a 20 m x 14 m basin with 2 m gaps at the corners (so no cluster bends)
WALLS = np.array([[[-8, -7], [8, -7]], [[10, -5], [10, 5]], [[8, 7], [-8, 7]],
                  [[-10, 5], [-10, -5]]], dtype=float)


def _raycast(pose, angles):
    """Range of each beam (vehicle-frame angles) to the nearest wall; inf where none."""
    o = pose[:2]
    d = np.stack([np.cos(angles + pose[2]), np.sin(angles + pose[2])], axis=1)
    best = np.full(len(angles), np.inf)
    for a, b in WALLS:
        e = b - a
        den = d[:, 0] * (-e[1]) - d[:, 1] * (-e[0])
        with np.errstate(divide="ignore", invalid="ignore"):
            r = ((a[0] - o[0]) * (-e[1]) - (a[1] - o[1]) * (-e[0])) / den
            s = (d[:, 0] * (a[1] - o[1]) - d[:, 1] * (a[0] - o[0])) / den
        ok = (r > 0) & (s >= 0) & (s <= 1)
        best = np.where(ok & (r < best), r, best)
    return best


def _quat(ts, yaw):
    Q = ts.types["geometry_msgs/msg/Quaternion"]
    return Q(x=0.0, y=0.0, z=float(np.sin(yaw / 2)), w=float(np.cos(yaw / 2)))


def _header(ts, t, frame, ros1):
    H, T = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    stamp = T(sec=int(t), nanosec=round((t - int(t)) * 1e9))
    return H(seq=0, stamp=stamp, frame_id=frame) if ros1 else H(stamp=stamp, frame_id=frame)


def _odom(ts, t, pose, var, ros1):
    g = ts.types
    cov = np.zeros(36)
    cov[0] = cov[7] = var[0]
    cov[35] = var[1]
    cov[14] = cov[21] = cov[28] = 1.0
    V = g["geometry_msgs/msg/Vector3"]
    return g["nav_msgs/msg/Odometry"](
        header=_header(ts, t, "odom", ros1), child_frame_id="base_link",
        pose=g["geometry_msgs/msg/PoseWithCovariance"](pose=g["geometry_msgs/msg/Pose"](
            position=g["geometry_msgs/msg/Point"](x=float(pose[0]), y=float(pose[1]), z=0.0),
            orientation=_quat(ts, pose[2])), covariance=cov),
        twist=g["geometry_msgs/msg/TwistWithCovariance"](twist=g["geometry_msgs/msg/Twist"](
            linear=V(x=0.0, y=0.0, z=0.0), angular=V(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36)))


def write_bag(path, ros1: bool, cloud: bool, seed: int = 0, duration: float = 50.0,
              imu_std: float = 0.01, truth_offset: float = 0.0):
    """A vehicle on an ellipse in the basin: 10 Hz odometry (drifting) and IMU (heading std
    ``imu_std`` [rad]), 1 Hz sonar scans (LaserScan or PointCloud2), and the true pose on
    /ground_truth (shifted by ``truth_offset`` [m] in x)."""
    rng = np.random.default_rng(seed)
    ts = get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)
    g = ts.types
    if ros1:
        from rosbags.rosbag1 import Writer
        writer, ser = Writer(path), ts.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer
        writer, ser = Writer(path, version=8), ts.serialize_cdr
    dt, n = 0.1, int(duration / 0.1) + 1
    t = np.arange(n) * dt
    w = 2 * np.pi / duration
    true = np.stack([5 * np.cos(w * t), 3 * np.sin(w * t),
                     np.arctan2(3 * np.cos(w * t), -5 * np.sin(w * t))], axis=1)
    # odometry: integrate the true increments with noise (drifts)
    odo = [true[0].copy()]
    for k in range(1, n):
        a, b = true[k - 1], true[k]
        c, s = np.cos(a[2]), np.sin(a[2])
        dx, dy = c * (b[0] - a[0]) + s * (b[1] - a[1]), -s * (b[0] - a[0]) + c * (b[1] - a[1])
        dpsi = np.angle(np.exp(1j * (b[2] - a[2])))
        dx, dy = dx * 1.03 + rng.normal(0, 0.01), dy + rng.normal(0, 0.01)
        dpsi += rng.normal(0, 0.004) + 0.002
        p = odo[-1]
        c, s = np.cos(p[2]), np.sin(p[2])
        odo.append(np.array([p[0] + c * dx - s * dy, p[1] + s * dx + c * dy, p[2] + dpsi]))
    with writer:
        kinds = {"/odom": "nav_msgs/msg/Odometry", "/ground_truth": "nav_msgs/msg/Odometry",
                 "/imu": "sensor_msgs/msg/Imu",
                 "/sonar": "sensor_msgs/msg/PointCloud2" if cloud else "sensor_msgs/msg/LaserScan"}
        conns = {tp: writer.add_connection(tp, ty, typestore=ts) for tp, ty in kinds.items()}

        def put(topic, tt, msg):
            writer.write(conns[topic], int(tt * 1e9), ser(msg, kinds[topic]))

        V = g["geometry_msgs/msg/Vector3"]
        for k in range(n):
            tk = 100.0 + t[k]
            put("/odom", tk, _odom(ts, tk, odo[k], (1e-4 * k + 1e-6, 3e-6 * k + 1e-8), ros1))
            put("/ground_truth", tk, _odom(ts, tk, true[k] + [truth_offset, 0, 0], (1e-6, 1e-8),
                                           ros1))
            cov = np.zeros(9)
            cov[8] = imu_std**2
            put("/imu", tk, g["sensor_msgs/msg/Imu"](
                header=_header(ts, tk, "imu", ros1),
                orientation=_quat(ts, true[k, 2] + rng.normal(0, 0.01)),
                orientation_covariance=cov, angular_velocity=V(x=0.0, y=0.0, z=0.0),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=V(x=0.0, y=0.0, z=0.0),
                linear_acceleration_covariance=np.zeros(9)))
            if k % 10 == 5:
                ang = -np.pi + np.arange(360) * (2 * np.pi / 360)
                r = _raycast(true[k], ang) + rng.normal(0, 0.03, len(ang))
                hdr = _header(ts, tk, "sonar", ros1)
                if not cloud:
                    put("/sonar", tk, g["sensor_msgs/msg/LaserScan"](
                        header=hdr, angle_min=-np.pi, angle_max=np.pi - 2 * np.pi / 360,
                        angle_increment=2 * np.pi / 360, time_increment=0.0, scan_time=1.0,
                        range_min=0.5, range_max=30.0, ranges=r.astype(np.float32),
                        intensities=np.zeros(len(r), np.float32)))
                else:
                    ok = np.isfinite(r)
                    pts = np.stack([r[ok] * np.cos(ang[ok]), r[ok] * np.sin(ang[ok]),
                                    np.zeros(ok.sum())], axis=1).astype(np.float32)
                    F = g["sensor_msgs/msg/PointField"]
                    fields = [F(name=c, offset=4 * i, datatype=7, count=1)
                              for i, c in enumerate("xyz")]
                    put("/sonar", tk, g["sensor_msgs/msg/PointCloud2"](
                        header=hdr, height=1, width=len(pts), fields=fields,
                        is_bigendian=False, point_step=12, row_step=12 * len(pts),
                        data=np.frombuffer(pts.tobytes(), np.uint8), is_dense=True))
    return true


@pytest.mark.parametrize(("ros1", "cloud"), [(False, False), (True, True)],
                         ids=["ros2-laserscan", "ros1-pointcloud2"])
def test_bag_imports_and_runs_through_ekf_and_isam2(tmp_path, capsys, ros1, cloud):
    bag = tmp_path / ("b.bag" if ros1 else "b2")
    write_bag(bag, ros1, cloud)
    steps = tmp_path / "s.jsonl"
    assert main(["import-bag", str(bag), "--out", str(steps), "--truth", "/ground_truth",
                 "--odom", "/odom"]) == 0
    out_txt = capsys.readouterr().out
    assert "50 steps" in out_txt, out_txt
    recs = [json.loads(x) for x in steps.read_text().splitlines()]
    assert recs[0]["format"] == "linesam-steps" and len(recs) == 51
    n_lines = [len(r["lines"]) for r in recs[1:]]
    assert np.mean(n_lines) >= 2.5 and max(n_lines) <= 4, n_lines  # walls in view, no ghosts
    assert all("heading" in r and "truth" in r for r in recs[1:])
    out = tmp_path / "o"
    assert main(["run", "--dataset", f"steps:{steps}", "--backends", "dr,ekf,isam2", "--out",
                 str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())["conditions"]["steps"]["backends"]
    ate = {b: res[b]["summary"]["ate_pos_m"] for b in ("dr", "ekf", "isam2")}
    assert ate["ekf"] < 0.5 and ate["isam2"] < 0.5, ate
    assert ate["ekf"] < ate["dr"] and ate["isam2"] < ate["dr"], ate
    assert res["isam2"]["summary"]["final_lines"] >= 4


def test_bag_errors_are_one_line(tmp_path, capsys):
    assert main(["import-bag", str(tmp_path / "none"), "--out", str(tmp_path / "s")]) == 2
    assert "no such bag" in capsys.readouterr().err
    bag = tmp_path / "b2"
    write_bag(bag, False, False, duration=3.0)
    assert main(["import-bag", str(bag), "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert "several odometry topics" in err and err.count("\n") == 1
    assert main(["import-bag", str(bag), "--odom", "/imu", "--out", str(tmp_path / "s")]) == 2
    assert "not nav_msgs/msg/Odometry" in capsys.readouterr().err
    for bad in ("0", "1e-9", "181", "nan"):  # outside the file's bounds on a heading's std
        with pytest.raises(SystemExit) as exc:
            main(["import-bag", str(bag), "--heading-std", bad, "--out", str(tmp_path / "s")])
        assert exc.value.code == 2
        err = capsys.readouterr().err
        assert "--heading-std" in err and "expected degrees in" in err and err.count("\n") == 1
    assert not (tmp_path / "s").exists()


@pytest.mark.parametrize(("edit", "field"), [
    ({"imu_std": 1e-9}, "'heading': its standard deviation 1e-09"),  # below 1e-6 rad
    ({"truth_offset": 2e6}, "'truth': must be finite with |x|, |y| <= 1e+06 m"),
], ids=["heading-std-below-the-bound", "true-pose-beyond-1000-km"])
def test_bag_with_values_beyond_the_bounds_is_refused_and_nothing_written(
        tmp_path, capsys, edit, field):
    """What the step-stream reader would refuse is refused before the file is written."""
    from linesam.datasets.steps_file import read_steps

    bag = tmp_path / "b2"
    write_bag(bag, False, False, duration=6.0, **edit)
    out = tmp_path / "out" / "s.jsonl"
    out.parent.mkdir()
    code = main(["import-bag", str(bag), "--out", str(out), "--truth", "/ground_truth",
                 "--odom", "/odom", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    assert f"{bag}: not imported" in err and f"{out}:2: field {field}" in err, err
    assert list(out.parent.iterdir()) == []  # nothing written, no temporary left
    # the same bag within the bounds imports, and the reader takes what was written
    write_bag(tmp_path / "ok", False, False, duration=6.0)
    assert main(["import-bag", str(tmp_path / "ok"), "--out", str(out), "--truth",
                 "/ground_truth", "--odom", "/odom", "--quiet"]) == 0
    assert len(list(read_steps(out).steps)) == 6


def test_yaw_of_any_quaternion_scale_without_overflow_and_bad_ones_refused():
    from types import SimpleNamespace as Q

    from linesam.datasets.rosbag import _yaw

    a = 0.7
    unit = Q(w=np.cos(a / 2), x=0.0, y=0.0, z=np.sin(a / 2))
    assert _yaw(unit, "b") == pytest.approx(a)
    scaled = Q(w=unit.w * 1e300, x=0.0, y=0.0, z=unit.z * 1e300)  # the fuzz test's overflow
    assert _yaw(scaled, "b") == pytest.approx(a)
    assert abs(_yaw(Q(w=0.9991610267903256, x=0.0, y=0.0, z=-7.362299739548926e306), "b")) \
        == pytest.approx(np.pi)
    for bad in (Q(w=0.0, x=0.0, y=0.0, z=0.0), Q(w=np.nan, x=0.0, y=0.0, z=1.0)):
        with pytest.raises(InputError, match=r"^bag x: orientation .* is not a rotation$"):
            _yaw(bad, "bag x")


def test_signalling_nan_ranges_are_dropped_without_a_warning():
    """A corrupt bag's float32 ranges can hold a signalling NaN, whose cast to float64 raises
    numpy's "invalid value" warning; the reader drops it silently."""
    import types
    import warnings

    from linesam.datasets.rosbag import _scan_xy

    snan = np.array([0x7FA00000], dtype=np.uint32).view(np.float32)[0]
    ranges = np.array([1.0, snan, 2.0], dtype=np.float32)
    msg = types.SimpleNamespace(ranges=ranges, angle_min=0.0, angle_increment=np.pi / 2,
                                range_min=0.1, range_max=10.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        xy = _scan_xy(msg)
    np.testing.assert_allclose(xy, [[1.0, 0.0], [-2.0, 0.0]], atol=1e-12)
