"""``linesam run``: back-ends on the arena (one seed or many) with results, figures, report."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from linesam.cli.common import (
    add_executor_args,
    add_keep_runs_arg,
    backends_arg,
    output_folder,
    positive_int,
)
from linesam.config import config_file, parse_seeds
from linesam.errors import LinesamError


def cmd_run(args: argparse.Namespace) -> int:
    from linesam.datasets.registry import dataset_info
    from linesam.evaluation.experiment import ExperimentConfig

    info, source = dataset_info(args.dataset)
    if info.name != "arena":
        return _run_stream(args, info, source)
    positive_int("--steps", args.steps)
    positive_int("--jobs", args.jobs)
    if args.seed is not None and args.seed < 0:
        raise LinesamError("--seed must be a non-negative integer")
    seeds = parse_seeds(args.seeds) if args.seeds is not None else None
    with config_file(args.config):
        cfg = ExperimentConfig.load(args.config, args.preset)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, arena=dataclasses.replace(
            cfg.arena, path=dataclasses.replace(cfg.arena.path, steps=args.steps)))
    if args.conditions is not None:
        names = [c.strip() for c in args.conditions.split(",") if c.strip()]
        if not names:
            raise LinesamError("--conditions needs at least one name")
        missing = [c for c in names if c not in cfg.conditions]
        if missing:
            raise LinesamError(f"unknown condition {missing[0]!r} "
                               f"(configured: {', '.join(cfg.conditions)})")
        cfg = dataclasses.replace(cfg, conditions={c: cfg.conditions[c] for c in names})
    backends = backends_arg(args.backends, cfg.default_backends)
    # imported once the arguments are checked: the report imports matplotlib (~1 s)
    from linesam.evaluation.runs import many_runs, single_run
    from linesam.report.outputs import aggregate_runs, write_single

    if seeds is not None:
        with output_folder(args.out, "run") as out:
            results = many_runs(cfg, backends, seeds, out, args.jobs, args.quiet,
                                args.executor, args.scheduler)
            agg = aggregate_runs(cfg, backends, seeds, results, out, args.seeds)
        if not args.quiet:
            print(f"{agg['n_seeds']} seeds -> {out / 'report.md'}")
            for line in agg["findings"]:
                print(line)
        return 0
    seed = cfg.seed if args.seed is None else args.seed
    with output_folder(args.out, "run") as out:
        res = write_single(*single_run(cfg, backends, seed, args.quiet), out)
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


def _run_stream(args: argparse.Namespace, info, source: str | None) -> int:
    """Any registered dataset but the arena (e.g. ``steps:FILE``): the back-ends on its one
    stream (``--seed``: the seed of whatever the dataset simulates, ``--steps``: at most that
    many steps); a source that is a file is recorded by its sha256."""
    from linesam.backends import available
    from linesam.evaluation.experiment import ExperimentConfig
    from linesam.evaluation.runs import stream_backends, stream_run

    if args.seeds is not None or args.conditions is not None:
        raise LinesamError(f"--seeds and --conditions do not apply to {info.usage} (one "
                           "stream; they are the arena's)")
    positive_int("--steps", args.steps)
    cfg = ExperimentConfig.load(args.config, args.preset)
    backends = None if args.backends is None else backends_arg(args.backends, list(available()))
    scen = info.load(source, args.seed or 0, args.steps)
    backends = stream_backends(scen, backends, args.dataset)
    file = Path(source) if info.source == "FILE" else None
    # imported once the arguments are checked: the report imports matplotlib (~1 s)
    from linesam.report.outputs import write_stream

    with output_folder(args.out, "run") as out:
        res = write_stream(*stream_run(scen, cfg, backends, args.dataset, file, args.quiet),
                           out, file.name if file is not None else args.dataset)
    if not args.quiet:
        print(f"{res['n_steps']} steps -> {Path(args.out) / 'report.md'}")
        for b, d in res["conditions"]["steps"]["backends"].items():
            s = d["summary"]
            ate = f"ATE {s['ate_pos_m']:.3f} m, " if s.get("ate_pos_m") is not None else ""
            print(f"  {b:7s} {ate}{s['final_lines']} map lines, "
                  f"{s['mean_time_per_step_ms']:.2f} ms/step")
    return 0


def register(sub) -> None:
    r = sub.add_parser("run", help="run back-ends on a dataset and write results, figures and "
                       "a report", description="Run the named back-ends on the same measurement"
                       " stream of each condition and write results.json, steps.csv, figures "
                       "and report.md into --out (many seeds: runs/, aggregate.json, "
                       "summary.csv).")
    r.add_argument("--dataset", default="arena", help="a registered dataset: arena (the "
                   "default; presets, conditions, seeds), steps:FILE (a step-stream file, "
                   "docs/steps-format.md) or marina[:DIR] (see linesam.datasets.registry)")
    r.add_argument("--preset", choices=["mapping", "slam"],
                   help="default conditions and back-ends: 'mapping' (the thesis's KF vs GM-PHD "
                   "mapping: every mapping-only back-end on low_noise and heavy_noise; the "
                   "default) or 'slam' (every registered back-end on slam, slam_no_arc and "
                   "nonlinear); a --config's [conditions] add to or override the preset's")
    r.add_argument("--backends", help="comma-separated back-end names (default on the arena: "
                   "the preset's; on any other dataset: every registered back-end, only the "
                   "pose-estimating ones when its steps have no true pose; see `linesam "
                   "backends`)")
    seeds = r.add_mutually_exclusive_group()
    seeds.add_argument("--seed", type=int, help="seed of a single run (default: config's "
                       "seed, 0)")
    seeds.add_argument("--seeds", help="many seeds, e.g. 0-19 or 0,3,5-7 (run in parallel)")
    r.add_argument("--jobs", type=int, help="worker processes for --seeds (default: cores)")
    add_executor_args(r)
    add_keep_runs_arg(r)
    r.add_argument("--config", help="TOML configuration file (see README)")
    r.add_argument("--conditions", help="comma-separated subset of the configured conditions")
    r.add_argument("--steps", type=int, help="override arena.path.steps")
    r.add_argument("--out", required=True, help="output folder (created if needed)")
    r.add_argument("--quiet", action="store_true", help="no progress bars or summary")
    r.set_defaults(func=cmd_run)
