"""``linesam import-bag``: a ROS 1 / ROS 2 bag to a step-stream file (no ROS install)."""

from __future__ import annotations

import argparse

from linesam.errors import LinesamError


def _floats(flag: str, text: str, n: int) -> tuple[float, ...]:
    try:
        vals = tuple(float(x) for x in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != n or not all(abs(v) < float("inf") for v in vals):
        raise LinesamError(f"{flag} {text!r}: expected {n} comma-separated numbers")
    return vals


def _heading_std(text: str) -> float:
    """``--heading-std`` [deg] within the step-stream file's bounds on a heading's std."""
    import math

    from linesam.datasets.steps_file import LIMITS

    lo, hi = math.degrees(LIMITS["std_min"]), math.degrees(LIMITS["std_angle"])
    try:
        v = float(text)
    except ValueError:
        v = math.nan
    if not lo <= v <= hi:
        raise argparse.ArgumentTypeError(f"{text!r}: expected degrees in [{lo:.3g}, {hi:g}]")
    return v


def cmd_import_bag(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    from tqdm import tqdm

    from linesam.datasets.rosbag import BagImportConfig, bag_to_steps

    x, y, yaw = _floats("--sensor-pose", args.sensor_pose, 3)
    cfg = BagImportConfig(args.odom, args.imu, args.scan, args.truth,
                          (x, y, math.radians(yaw)), args.heading_std)
    from linesam.cli.common import output_paths

    # --out locked against another import into it, removed if this import created it and fails
    with output_paths([args.out], "import-bag"):
        res = bag_to_steps(Path(args.bag), Path(args.out), cfg, lambda n: tqdm(
            total=n, desc="scans", unit="scan", disable=args.quiet))
    if not args.quiet:
        print(f"{res['steps']} steps, {res['lines']} lines -> {args.out} (topics: "
              + ", ".join(f"{k} {v}" for k, v in res["topics"].items() if v) + ")")
    return 0


def register(sub) -> None:
    p = sub.add_parser("import-bag", help="convert a ROS 1/2 bag to a step-stream file",
                       description="Odometry (nav_msgs/Odometry), heading (sensor_msgs/Imu) "
                       "and sonar returns (sensor_msgs/LaserScan or PointCloud2, lines by the "
                       "point-cloud front-end) to the step-stream format "
                       "(docs/steps-format.md); one step per scan. Topics are found by type "
                       "unless named.")
    p.add_argument("bag", help="a ROS 2 bag folder or a ROS 1 .bag file")
    p.add_argument("--out", required=True, help="step-stream file to write (.jsonl)")
    p.add_argument("--odom", help="nav_msgs/Odometry topic")
    p.add_argument("--imu", help="sensor_msgs/Imu topic (heading)")
    p.add_argument("--scan", help="sensor_msgs/LaserScan or PointCloud2 topic")
    p.add_argument("--truth", help="nav_msgs/Odometry topic of the true pose (optional)")
    p.add_argument("--sensor-pose", default="0,0,0",
                   help="sonar mounting x,y [m],yaw [deg] on the vehicle (default 0,0,0)")
    p.add_argument("--heading-std", type=_heading_std, default=2.0,
                   help="heading std [deg] when the IMU gives no covariance (default 2)")
    p.add_argument("--quiet", action="store_true")
    p.set_defaults(func=cmd_import_bag)
