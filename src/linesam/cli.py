"""The ``linesam`` command line. Every user error is one line on stderr and exit status 2."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from linesam.errors import LinesamError


def _backends_arg(text: str) -> list[str]:
    from linesam.backends import backend_class

    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise LinesamError("--backends needs at least one name")
    for n in names:
        backend_class(n)
    return names


def cmd_run(args: argparse.Namespace) -> int:
    import dataclasses

    from linesam.evaluation.experiment import ExperimentConfig
    from linesam.evaluation.outputs import parse_seeds, run_many, run_single

    if args.dataset != "arena":
        raise LinesamError(f"unknown dataset {args.dataset!r} (available: arena)")
    cfg = ExperimentConfig.load(args.config, args.preset)
    if args.steps is not None:
        if args.steps < 1:
            raise LinesamError("--steps must be at least 1")
        cfg = dataclasses.replace(cfg, arena=dataclasses.replace(
            cfg.arena, path=dataclasses.replace(cfg.arena.path, steps=args.steps)))
    if args.conditions:
        names = [c.strip() for c in args.conditions.split(",") if c.strip()]
        missing = [c for c in names if c not in cfg.conditions]
        if missing:
            raise LinesamError(f"unknown condition {missing[0]!r} "
                               f"(configured: {', '.join(cfg.conditions)})")
        cfg = dataclasses.replace(cfg, conditions={c: cfg.conditions[c] for c in names})
    backends = _backends_arg(args.backends) if args.backends else cfg.default_backends
    if args.jobs is not None and args.jobs < 1:
        raise LinesamError("--jobs must be at least 1")
    if args.seed is not None and args.seed < 0:
        raise LinesamError("--seed must be a non-negative integer")
    out = Path(args.out)
    if args.seeds:
        seeds = parse_seeds(args.seeds)
        agg = run_many(cfg, backends, seeds, out, args.jobs, args.quiet, args.seeds)
        if not args.quiet:
            print(f"{agg['n_seeds']} seeds -> {out / 'report.md'}")
            for line in agg["findings"]:
                print(line)
        return 0
    seed = cfg.seed if args.seed is None else args.seed
    res = run_single(cfg, backends, seed, out, args.quiet)
    if not args.quiet:
        print(f"seed {seed} -> {out / 'report.md'}")
        for cond, data in res["conditions"].items():
            for b, d in data["backends"].items():
                s = d["summary"]
                ate = f", ATE {s['ate_pos_m']:.3f} m" if "ate_pos_m" in s else ""
                rmse = s["final_rmse_dh"]
                print(f"  {cond:12s} {b:6s} final RMSE d_h "
                      f"{'n/a' if rmse is None else f'{rmse:.3f} m'}, found "
                      f"{s['final_found']}/{s['n_landmarks']}, ghosts {s['final_spurious']}{ate}, "
                      f"{s['mean_time_per_step_ms']:.2f} ms/step")
    return 0


def cmd_solve_graph(args: argparse.Namespace) -> int:
    import numpy as np

    from linesam.evaluation.io import ensure_writable_dir, write_json, write_text
    from linesam.evaluation.trajectory import tum_text
    from linesam.factors.graph_io import solve_graph_file

    out = ensure_writable_dir(args.out)
    try:
        poses, lines, info = solve_graph_file(args.graph, args.optimizer, args.max_iterations)
    except RuntimeError as exc:  # GTSAM's failures (e.g. an indeterminant system)
        raise LinesamError(f"{args.graph}: optimisation failed: {exc}") from None
    write_text(out / "trajectory.tum", tum_text(np.arange(len(poses), dtype=float), poses))
    rows = ["id,rho_m,theta_rad"] + [f"{j},{ln[0]:.6f},{ln[1]:.6f}" for j, ln in
                                     enumerate(lines)]
    write_text(out / "map.csv", "\n".join(rows) + "\n")
    write_json(out / "solve.json", {"graph": str(args.graph), **info,
                                    "poses": len(poses), "lines": len(lines)})
    print(f"{len(poses)} poses, {len(lines)} lines, {info['iterations']} iterations, error "
          f"{info['initial_error']:.4g} -> {info['final_error']:.4g}"
          + ("" if info["converged"] else " (did not converge)"))
    return 0


def cmd_marina(args: argparse.Namespace) -> int:
    from linesam.evaluation.marina_run import MARINA_BACKENDS, MarinaRunConfig, run_marina

    if (args.data is None) == (not args.simulate_sonar):
        raise LinesamError("give either --data DIR (with the real _IS.log) or --simulate-sonar")
    cfg = MarinaRunConfig.load(args.config)
    backends = _backends_arg(args.backends) if args.backends else list(MARINA_BACKENDS)
    res = run_marina(Path(args.data) if args.data else None, Path(args.nav), args.simulate_sonar,
                     backends, Path(args.out), cfg, args.quiet, args.max_steps)
    if not args.quiet:
        print(f"{res['steps']} steps -> {Path(args.out) / 'report.md'}")
        for b, d in res["backends"].items():
            s = d["summary"]
            if "online_ate_raw_m" in s:
                print(f"  {b:7s} ATE raw {s['online_ate_raw_m']:.2f} m, aligned "
                      f"{s['online_ate_aligned_m']:.2f} m, RTF {s['real_time_factor']:.0f}")
    return 0


def cmd_mounting(args: argparse.Namespace) -> int:
    import json

    from linesam.datasets.marina.logs import load_logs
    from linesam.datasets.marina.navigation import estimate_mounting

    print(json.dumps(estimate_mounting(load_logs(args.data)), indent=1))
    return 0


def cmd_backends(args: argparse.Namespace) -> int:
    from linesam.backends import available

    for name, cls in available().items():
        print(f"{name:8s} {cls.description}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="linesam", description="Underwater SLAM with sonar line "
                                "features: run estimators on datasets and score them.")
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run back-ends on a dataset and write results, figures and "
                       "a report", description="Run the named back-ends on the same measurement"
                       " stream of each condition and write results.json, steps.csv, figures "
                       "and report.md into --out (many seeds: runs/, aggregate.json, "
                       "summary.csv).")
    r.add_argument("--dataset", default="arena", help="dataset name (default: arena)")
    r.add_argument("--preset", choices=["mapping", "slam"],
                   help="default conditions and back-ends: 'mapping' (the thesis's KF vs GM-PHD "
                   "mapping, low_noise and heavy_noise; the default) or 'slam' (dr, ekf, ukf, "
                   "submap, kf, phd on the slam and nonlinear conditions)")
    r.add_argument("--backends", help="comma-separated back-end names (default: the preset's; "
                   "see `linesam backends`)")
    r.add_argument("--seed", type=int, help="seed of a single run (default: config's seed, 0)")
    r.add_argument("--seeds", help="many seeds, e.g. 0-19 or 0,3,5-7 (run in parallel)")
    r.add_argument("--jobs", type=int, help="worker processes for --seeds (default: cores)")
    r.add_argument("--config", help="TOML configuration file (see README)")
    r.add_argument("--conditions", help="comma-separated subset of the configured conditions")
    r.add_argument("--steps", type=int, help="override arena.path.steps")
    r.add_argument("--out", required=True, help="output folder (created if needed)")
    r.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    r.set_defaults(func=cmd_run)
    s = sub.add_parser("solve-graph", help="re-load an exported factor graph and solve it",
                       description="Solve a graph file written by the isam2/batch back-ends "
                       "(graph_*.txt; format in linesam.factors.graph_io) and write "
                       "trajectory.tum, map.csv and solve.json into --out.")
    s.add_argument("graph", help="graph file")
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--optimizer", choices=["lm", "gn", "dogleg"], default="lm")
    s.add_argument("--max-iterations", type=int, default=100)
    s.set_defaults(func=cmd_solve_graph)
    import os

    default_nav = os.environ.get("LINESAM_DATA", str(Path("..") / "shared" / "datasets"
                                                     / "stpere-marina"))
    mr = sub.add_parser("marina", help="the St. Pere Pescador marina pipeline",
                        description="Run the sonar front-end and every back-end on the marina and "
                        "score them against DGPS. --data DIR: a folder with all five logs "
                        "(including the real _IS.log); --simulate-sonar: the navigation logs of "
                        "--nav plus a simulated sonar log over a SYNTHETIC wall map.")
    mr.add_argument("--data", help="folder with the five logs, the real _IS.log included")
    mr.add_argument("--simulate-sonar", action="store_true",
                    help="simulate the sonar log (written into --out) along the recorded track")
    mr.add_argument("--nav", default=default_nav, help="folder of the navigation logs "
                    "(default: $LINESAM_DATA or ../shared/datasets/stpere-marina)")
    mr.add_argument("--backends", help="comma-separated back-ends (default: all)")
    mr.add_argument("--config", help="TOML with [marina], [sonar_sim], [evaluation], [backends]")
    mr.add_argument("--max-steps", type=int, help="stop after this many steps")
    mr.add_argument("--out", required=True, help="output folder")
    mr.add_argument("--quiet", action="store_true")
    mr.set_defaults(func=cmd_marina)
    mo = sub.add_parser("marina-mounting", help="estimate the compass offset and DVL mounting",
                        description="Estimate the compass offset (MTi heading vs DGPS course) "
                        "and the DVL yaw/flip (smallest dead-reckoning error against DGPS).")
    mo.add_argument("--data", default=default_nav, help="folder of the navigation logs")
    mo.set_defaults(func=cmd_mounting)
    b = sub.add_parser("backends", help="list the registered back-ends",
                       description="List the registered back-ends.")
    b.set_defaults(func=cmd_backends)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args))
    except LinesamError as exc:
        print(f"linesam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("linesam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
