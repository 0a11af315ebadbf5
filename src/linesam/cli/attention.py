"""``linesam attention``: passive vs attentive sonar pointing on the arena, paired over seeds."""

from __future__ import annotations

import argparse
import shlex
import sys

from linesam.cli.common import add_keep_runs_arg, output_folder, positive_int
from linesam.errors import LinesamError


def cmd_attention(args: argparse.Namespace) -> int:
    from linesam.attention.policies import policy_names
    from linesam.config import parse_seeds
    from linesam.datasets.registry import dataset_info

    positive_int("--jobs", args.jobs)
    args.steps = steps_arg(args.steps)
    seeds = parse_seeds(args.seeds)
    if len(seeds) < 2:
        raise LinesamError("--seeds needs at least two seeds for the paired comparisons")
    info, source = dataset_info(args.dataset, steerable=True)
    if info.name != "marina":
        policies = policy_names(args.policies)
    # imported once the arguments above are checked: it imports scipy.stats (~1 s)
    from linesam.evaluation.attention import AttentionExperiment, run_seeds, salience_runs

    if info.name == "marina":  # each steerable dataset has its own attention experiment
        return _marina(args, seeds, source)
    if args.steps == 0:
        raise LinesamError("--steps all is for the marina (the arena's path has no end)")
    exp = AttentionExperiment.load(args.config, args.backend)
    if args.steps is not None:
        import dataclasses

        path = dict(exp.experiment.arena.path.to_dict(), steps=args.steps)
        cfg = exp.to_dict()
        cfg["arena"] = dict(cfg["arena"], path=path)
        cond = dict(cfg["condition"])
        if "path" in cond:
            cond["path"] = dict(cond["path"], steps=args.steps)
        cfg["condition"] = cond
        exp = dataclasses.replace(AttentionExperiment.from_mapping(cfg), backend=exp.backend)
    # imported once the arguments are checked: the report imports matplotlib (~1 s)
    from linesam.report.attention import write_attention

    command = "linesam attention " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if len(sys.argv) > 1 and sys.argv[1] == "attention" else "linesam attention"
    with output_folder(args.out, "attention") as out:
        results = run_seeds(exp, policies, seeds, out, args.jobs, args.quiet)
        data = write_attention(exp, policies, seeds, results,
                               salience_runs(exp, policies, seeds[0]), out, args.seeds, command)
    if not args.quiet:
        print(f"{data['n_seeds']} seeds, back-end {data['backend']} -> {out / 'report.md'}")
        for p, st in data["per_policy"].items():
            print(f"  {p:12s} median ATE {st['ate_m']['median']:.3f} m, walls found "
                  f"{st['walls_found']['mean']:.2f} (mean)")
        for p, g in data["goal"].items():
            print(f"  goal {p}: median ATE {100 * g['ate_relative_change']:+.1f} % vs fixed "
                  f"(p = {g['ate_p_value']:.3g}), walls {g['walls_mean_policy']:.2f} vs "
                  f"{g['walls_mean_baseline']:.2f}: {'met' if g['met'] else 'NOT met'}")
    return 0


def steps_arg(text: str | None) -> int | None:
    """``--steps``: a positive number of steps, or ``all`` (0: the whole mission)."""
    if text is None:
        return None
    if text.strip().lower() == "all":
        return 0
    try:
        n = int(text)
    except ValueError:
        raise LinesamError(f"--steps must be a positive integer or 'all', got {text!r}") from None
    return positive_int("--steps", n)


def _marina(args: argparse.Namespace, seeds: list[int], source: str | None) -> int:
    """``--dataset marina[:DIR]``: the logs from DIR, else ``--nav``, else the cache."""
    import dataclasses

    from linesam.backends import backend_class
    from linesam.cli.common import default_nav, require_nav
    from linesam.evaluation.attention import (
        MARINA_BASELINE,
        MarinaAttention,
        marina_seeds,
        policy_names,
    )

    if args.config:
        raise LinesamError("--config is for the arena; the marina takes --steps, "
                           "--sector-deg, --backend")
    asked = args.policies if args.policies else "salience,information"
    # "fixed" (a sector fixed ahead) only when asked for: the marina's baseline is continuous
    names = [p for p in policy_names(asked)
             if p != "fixed" or "fixed" in [a.strip() for a in asked.split(",")]]
    policies = [MARINA_BASELINE, *names]
    cfg = MarinaAttention(require_nav(str(source or args.nav or default_nav())))
    if args.backend:
        cls = backend_class(args.backend)
        if cls.uses_true_pose or cls.baseline:
            raise LinesamError(f"back-end {args.backend!r} does not estimate the pose")
        cfg = dataclasses.replace(cfg, backend=args.backend)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, steps=args.steps)
    if args.sector_deg is not None:
        if not 5.0 <= args.sector_deg <= 360.0:
            raise LinesamError(f"--sector-deg must be in [5, 360], got {args.sector_deg}")
        cfg = dataclasses.replace(cfg, sector_deg=args.sector_deg)
    from linesam.datasets.marina.logs import load_logs

    load_logs(cfg.nav)  # validate the logs before the runs
    # imported once the arguments are checked: the report imports matplotlib (~1 s)
    from linesam.report.attention import write_marina_attention

    command = "linesam attention " + " ".join(shlex.quote(a) for a in sys.argv[2:]) \
        if len(sys.argv) > 1 and sys.argv[1] == "attention" else "linesam attention"
    with output_folder(args.out, "attention") as out:
        results = marina_seeds(cfg, policies, seeds, out, args.jobs, args.quiet)
        data = write_marina_attention(cfg, policies, seeds, results, out, args.seeds, command)
    if not args.quiet:
        print(f"marina, {data['n_seeds']} seeds, back-end {data['backend']} -> "
              f"{out / 'report.md'}")
        for p, g in data["goal"].items():
            print(f"  goal {p}: median ATE {100 * g['ate_relative_change']:+.1f} % vs "
                  f"continuous (p = {g['ate_p_value']:.3g}), walls {g['walls_mean_policy']:.2f}"
                  f" vs {g['walls_mean_baseline']:.2f}: {'met' if g['met'] else 'NOT met'}")
        mg = data.get("mission_goal")
        if mg and mg.get("policies"):
            print(f"  whole-mission goal (issue 28), best attentive policy {mg['best']}: "
                  f"{'met' if mg['met'] else 'NOT met'}")
    return 0


def register(sub) -> None:
    r = sub.add_parser(
        "attention", help="sonar focus of attention: policies pointing the sonar in the closed "
        "loop, paired against the fixed forward sonar",
        description="Run every policy in the closed loop on the arena (the policy chooses the "
        "pan of each ping from the back-end's estimate), on the same seeds, and write "
        "attention.json, runs/, figures and report.md into --out. Equal ping budget: one ping "
        "per step for every policy.")
    r.add_argument("--dataset", default="arena", help="a registered dataset with a steerable "
                   "sonar: arena (default) or marina (sector scanning re-simulated along the "
                   "recorded track vs the continuous scan)")
    r.add_argument("--nav", help="marina navigation logs (default: the dataset cache, "
                   "`linesam data path stpere`, filled by `linesam data fetch stpere`)")
    r.add_argument("--sector-deg", type=float, help="marina: sector width [deg] (default 90)")
    r.add_argument("--policies", help="comma-separated policy names (default: all; fixed is "
                   "always run as the baseline)")
    r.add_argument("--backend", help="pose-estimating back-end (default: the config's, ekf)")
    r.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-199 or 0,3,5-7 "
                   "(default: 0-19)")
    r.add_argument("--config", help="TOML config (see linesam.evaluation.attention)")
    r.add_argument("--steps", help="steps per run (overrides the config); marina: `all` runs "
                   "the whole mission (1,744 steps of the recording)")
    r.add_argument("--jobs", type=int, help="worker processes (default: cores)")
    r.add_argument("--out", default="results/attention", help="output directory")
    r.add_argument("--quiet", action="store_true", help="no progress bar or summary")
    add_keep_runs_arg(r)
    r.set_defaults(func=cmd_attention)
