"""``linesam marina`` and ``linesam marina-mounting``: the St. Pere Pescador marina."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from linesam.cli.common import (
    backends_arg,
    default_nav,
    output_folder,
    positive_int,
    real_sonar_folder,
    require_nav,
)
from linesam.config import config_file
from linesam.errors import LinesamError


def cmd_marina(args: argparse.Namespace) -> int:
    from linesam.backends import available
    from linesam.datasets.marina.scenario import parse_window
    from linesam.evaluation.marina import MarinaRunConfig, evaluate_marina

    if args.data is not None and args.simulate_sonar:
        raise LinesamError("give either --data DIR (with the real _IS.log) or --simulate-sonar")
    positive_int("--max-steps", args.max_steps)
    with config_file(args.config):  # a bad configuration is reported before missing data
        cfg = MarinaRunConfig.load(args.config)
    if args.window is not None:  # checked before anything runs; its span once logs are read
        try:
            parse_window(args.window)
        except ValueError as exc:
            raise LinesamError(f"--window: {exc}") from None
    if args.data is None:
        require_nav(args.nav)
    if args.data is None and not args.simulate_sonar:
        args.data = real_sonar_folder(args.nav)  # the cache's recorded sonar log
    backends = backends_arg(args.backends, list(available()))
    with output_folder(args.out, "marina") as out:
        ev = evaluate_marina(Path(args.data) if args.data else None, Path(args.nav),
                             args.simulate_sonar, backends, out, cfg, args.quiet,
                             args.max_steps, args.window)
        # imported once the results are in: the report imports matplotlib (~1 s)
        from linesam.report.marina import write_marina

        res = write_marina(ev, out)
    if not args.quiet:
        print(f"{res['steps']} steps -> {Path(args.out) / 'report.md'}")
        for b, d in res["backends"].items():
            s = d["summary"]
            if "online_ate_raw_m" in s:
                print(f"  {b:7s} ATE raw {s['online_ate_raw_m']:.2f} m, aligned "
                      f"{s['online_ate_aligned_m']:.2f} m, RTF {s['real_time_factor']:.0f}")
    return 0


def cmd_mounting(args: argparse.Namespace) -> int:
    from linesam.evaluation.marina import estimate_mounting

    require_nav(args.data, "--data")  # missing logs: how to get them
    print(json.dumps(estimate_mounting(Path(args.data)), indent=1))
    return 0


def cmd_folds(args: argparse.Namespace) -> int:
    from linesam.backends import available
    from linesam.config import parse_seeds
    from linesam.evaluation.marina import MarinaRunConfig
    from linesam.evaluation.marina_folds import check_fit_seeds, run_folds

    seeds = parse_seeds(args.fit_seeds)
    check_fit_seeds(seeds)  # before anything runs
    with config_file(args.config):
        cfg = MarinaRunConfig.load(args.config)
    require_nav(args.nav)
    backends = backends_arg(args.backends, list(available()))
    with output_folder(args.out, "marina-folds") as out:
        fr = run_folds(Path(args.nav), cfg, backends, out, seeds, args.config, args.quiet)
        from linesam.report.marina_folds import write_folds

        write_folds(fr, out)
    if not args.quiet:
        print(f"-> {Path(args.out) / 'report.md'}")
    return 0


def register(sub) -> None:
    nav = default_nav()
    mr = sub.add_parser("marina", help="the St. Pere Pescador marina pipeline",
                        description="Run the sonar front-end and every back-end on the marina and "
                        "score them against DGPS. --data DIR: a folder with all six logs "
                        "(including the real _IS.log); --simulate-sonar: the navigation logs of "
                        "--nav plus a simulated sonar log over a SYNTHETIC wall map; neither: "
                        "the recorded sonar log of --nav (`linesam data fetch stpere`).")
    mr.add_argument("--data", help="folder with the six logs (SETUP, IS, IS_timestamps, DVL, "
                    "MTI, DGPS), the recorded _IS.log included")
    mr.add_argument("--simulate-sonar", action="store_true",
                    help="simulate the sonar log (written into --out) along the recorded track")
    mr.add_argument("--nav", default=nav, help="folder of the navigation logs "
                    "(default: `linesam data path stpere`)")
    mr.add_argument("--backends", help="comma-separated back-ends (default: all)")
    mr.add_argument("--config", help="TOML with [marina], [sonar_sim], [evaluation], [backends]")
    mr.add_argument("--max-steps", type=int, help="stop after this many steps")
    mr.add_argument("--window", help="run on part of the mission only: first-half, "
                    "second-half or T0:T1 (mission seconds from the start of the span the "
                    "navigation logs and the sonar beam times all cover)")
    mr.add_argument("--out", required=True, help="output folder")
    mr.add_argument("--quiet", action="store_true")
    mr.set_defaults(func=cmd_marina)
    mo = sub.add_parser("marina-mounting", help="estimate the compass offset and DVL mounting",
                        description="Fit the compass offset and the DVL yaw/flip jointly by the "
                        "raw dead-reckoning error against DGPS; prints the fit, the error "
                        "surface's Hessian and which combination the logs determine.")
    mo.add_argument("--data", default=nav, help="folder of the navigation logs")
    mo.set_defaults(func=cmd_mounting)
    fo = sub.add_parser("marina-folds", help="the marina out of sample: fit on one half of "
                        "the mission, score on the other",
                        description="Two folds by time: fit the mounting, the odometry walk, "
                        "the PHD p_detect and the sub-map settings on one half of the mission "
                        "(simulated sonar on tuning seeds), score every back-end on the other "
                        "half (the configuration's sonar seed) with those settings and with the "
                        "whole-mission ones; writes each fold's settings as a TOML for "
                        "`linesam marina --config`, report.md and folds.json.")
    fo.add_argument("--nav", default=nav, help="folder of the navigation logs")
    fo.add_argument("--config", help="the base (in-sample) TOML of `linesam marina`; its "
                    "[sonar_sim] seed scores")
    fo.add_argument("--fit-seeds", default="100000",
                    help="tuning sonar seeds of the fitting runs (default 100000)")
    fo.add_argument("--backends", help="comma-separated back-ends scored (default: all)")
    fo.add_argument("--out", required=True, help="output folder")
    fo.add_argument("--quiet", action="store_true")
    fo.set_defaults(func=cmd_folds)
