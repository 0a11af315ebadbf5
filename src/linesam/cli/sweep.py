"""``linesam sweep``: seeds x a configuration grid (a TOML ``[sweep]`` table) through an
executor, one result file per run, resumable."""

from __future__ import annotations

import argparse

from linesam.cli.common import add_executor_args, add_keep_runs_arg, output_folder, positive_int


def cmd_sweep(args: argparse.Namespace) -> int:
    from linesam.config import config_file, load_toml, parse_seeds
    from linesam.evaluation.experiment import preset_backends
    from linesam.evaluation.runs import sweep_runs
    from linesam.evaluation.sweep import parse_sweep

    positive_int("--jobs", args.jobs)
    with config_file(args.config):
        data = load_toml(args.config)
        if args.seeds is not None and isinstance(data.setdefault("sweep", {}), dict):
            data["sweep"]["seeds"] = args.seeds
        sweep = parse_sweep(data, args.preset, lambda cfg: preset_backends(cfg.preset),
                            parse_seeds, where="sweep")
    # imported once the arguments are checked: the report imports matplotlib (~1 s)
    from linesam.report.outputs import write_sweep

    with output_folder(args.out, "sweep") as out:
        counts, results = sweep_runs(sweep, out, args.executor, args.jobs, args.scheduler,
                                     args.quiet)
        res = write_sweep(sweep, counts, results, out)
    if not args.quiet:
        print(f"{len(res['points'])} points x {len(res['seeds'])} seeds: "
              f"{res['runs_computed']} computed, {res['runs_skipped']} already complete "
              f"-> {out / 'report.md'}")
    return 0


def register(sub) -> None:
    s = sub.add_parser("sweep", help="seeds x a configuration grid, resumable, on any executor",
                       description="Run every point of the [sweep] grid of --config for every "
                       "seed; one result file per run (complete ones are skipped, so an "
                       "interrupted sweep resumes), one aggregate and report per point.")
    s.add_argument("--config", required=True, help="TOML with a [sweep] table (see docs/)")
    s.add_argument("--preset", choices=["mapping", "slam"], help="base preset")
    s.add_argument("--seeds", help="override [sweep] seeds, e.g. 0-19")
    s.add_argument("--jobs", type=int, help="worker processes (local executor; default: cores)")
    add_executor_args(s)
    add_keep_runs_arg(s)
    s.add_argument("--out", required=True, help="output folder")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(func=cmd_sweep)
