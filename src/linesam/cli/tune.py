"""``linesam tune``: Optuna search of one back-end's (or one attention policy's) tunable
parameters on tuning seeds, resumable, with ``best.toml`` for ``linesam run --config`` (of a
policy: ``linesam attention --config``) and a report."""

from __future__ import annotations

import argparse
import dataclasses
import shlex
from pathlib import Path

from linesam.cli.common import add_executor_args, output_folder, positive_int
from linesam.config import config_file, load_toml, parse_seeds
from linesam.errors import LinesamError


def cmd_tune(args: argparse.Namespace) -> int:
    from linesam.backends import check_name, pose_backends
    from linesam.evaluation.experiment import ExperimentConfig

    if args.backend is None and args.policy is None:
        raise LinesamError("tune needs --backend NAME (a back-end) or --policy NAME (an "
                           "attention policy)")
    if args.backend is not None:
        check_name(args.backend)
    positive_int("--trials", args.trials)
    positive_int("--jobs", args.jobs)
    positive_int("--steps", args.steps)
    positive_int("--stop-after", args.stop_after)
    if args.nees_weight < 0:
        raise LinesamError(f"--nees-weight must be non-negative, got {args.nees_weight}")
    if args.walls_weight < 0:
        raise LinesamError(f"--walls-weight must be non-negative, got {args.walls_weight}")
    seeds = parse_seeds(args.seeds)
    if args.policy is not None:
        return _run(args, _policy_spec(args, seeds))
    preset = args.preset or ("slam" if args.backend in pose_backends() else "mapping")
    with config_file(args.config):
        base = load_toml(args.config) if args.config else {}
        cfg = ExperimentConfig.from_mapping(base, preset)
    if args.steps is not None:
        cfg = dataclasses.replace(cfg, arena=dataclasses.replace(
            cfg.arena, path=dataclasses.replace(cfg.arena.path, steps=args.steps)))
    if args.conditions is not None:
        names = [c.strip() for c in args.conditions.split(",") if c.strip()]
        missing = [c for c in names if c not in cfg.conditions] or ([] if names else [""])
        if missing:
            raise LinesamError(f"--conditions: unknown condition {missing[0]!r} "
                               f"(configured: {', '.join(cfg.conditions)})")
        cfg = dataclasses.replace(cfg, conditions={c: cfg.conditions[c] for c in names})
    from linesam.evaluation.tuning import TuneSpec

    spec = TuneSpec(args.backend, cfg, seeds, args.trials, args.sampler_seed, args.nees_weight,
                    allow_eval_seeds=args.allow_eval_seeds, base_toml=base,
                    trajectory=args.trajectory)
    return _run(args, spec)


def _policy_spec(args: argparse.Namespace, seeds: list[int]):
    """``--policy``: a study of an attention policy's ``[attention]`` fields in the closed loop
    of ``linesam attention`` (its ``--config``, ``--backend`` and ``--steps``)."""
    from linesam.attention.policies import available_policies
    from linesam.evaluation.tuning import TuneSpec, check_tuning_seeds, policy_parameters

    if args.policy not in available_policies():
        raise LinesamError(f"--policy: unknown policy {args.policy!r} (available: "
                           f"{', '.join(available_policies())})")
    if not policy_parameters(args.policy):
        raise LinesamError(f"policy {args.policy} declares no tunable parameters (Tunable "
                           "with policies=... in AttentionConfig)")
    check_tuning_seeds(seeds, args.allow_eval_seeds)  # before the experiment's heavy imports
    for flag in ("preset", "conditions"):
        if getattr(args, flag) is not None:
            raise LinesamError(f"--{flag} is for a back-end study; --policy runs the attention "
                               "experiment of --config (its [condition])")
    from linesam.evaluation.attention import AttentionExperiment

    with config_file(args.config):
        base = load_toml(args.config) if args.config else {}
        exp = AttentionExperiment.from_mapping(base, args.backend)
    if args.steps is not None:  # as `linesam attention --steps`
        cfg = exp.to_dict()
        cfg["arena"] = dict(cfg["arena"], path=dict(cfg["arena"]["path"], steps=args.steps))
        if "path" in cfg["condition"]:
            cfg["condition"] = dict(cfg["condition"], path=dict(cfg["condition"]["path"],
                                                                steps=args.steps))
        exp = AttentionExperiment.from_mapping(cfg)
    return TuneSpec.for_policy(args.policy, exp, seeds, args.trials,
                               sampler_seed=args.sampler_seed,
                               allow_eval_seeds=args.allow_eval_seeds, base_toml=base,
                               walls_weight=args.walls_weight)


def _run(args: argparse.Namespace, spec) -> int:
    """Run (or resume) the study of ``spec`` into ``--out`` and write its outputs."""
    spec.check()  # before the output folder and the heavy imports
    from linesam.evaluation.executor import make_executor
    from linesam.evaluation.tuning import tune
    from linesam.io import ensure_writable_dir
    from linesam.report.tuning import write_tune

    # one study run at a time per --out (its study.db is written by Optuna, not recorded, so a
    # failed or interrupted run keeps it and the same command resumes)
    with output_folder(args.out, "tune"):
        out = ensure_writable_dir(Path(args.out))
        ex = make_executor(args.executor, args.jobs, args.scheduler)
        try:
            res = tune(spec, out, ex, args.quiet, args.stop_after)
        finally:
            ex.close()
        write_tune(res, out, _command(args))
    if not args.quiet:
        print(f"{len(res.trials)} trials ({res.computed} run now); best trial "
              f"{res.best.number}: {res.best.value:.4f} -> {out / 'best.toml'}, "
              f"{out / 'report.md'}")
    return 0


def _command(args: argparse.Namespace) -> str:
    """The command that resumes this study (the arguments that define it)."""
    parts = ["linesam", "tune"]
    for flag in ("policy", "backend"):
        if getattr(args, flag) is not None:
            parts += [f"--{flag}", getattr(args, flag)]
    parts += ["--trials", str(args.trials), "--seeds", args.seeds]
    for flag in ("preset", "conditions", "config", "steps"):
        if getattr(args, flag) is not None:
            parts += [f"--{flag}", str(getattr(args, flag))]
    parts += ["--sampler-seed", str(args.sampler_seed)]
    parts += ["--walls-weight", str(args.walls_weight)] if args.policy else [
        "--nees-weight", str(args.nees_weight), "--trajectory", args.trajectory]
    if args.allow_eval_seeds:
        parts.append("--allow-eval-seeds")
    return " ".join(shlex.quote(p) for p in [*parts, "--out", args.out])


def register(sub) -> None:
    t = sub.add_parser("tune", help="tune a back-end's or an attention policy's parameters "
                       "with Optuna on tuning seeds",
                       description="Search the tunable parameters of one back-end, or of one "
                       "attention policy (--policy), declared beside their config fields, with "
                       "Optuna's seeded TPE sampler and a median pruner on the arena's tuning "
                       "seeds; the study is stored in --out/study.db, so the same command "
                       "resumes it. Writes best.toml (for `linesam run --config`, or with "
                       "--policy `linesam attention --config`), trials.csv, trials.json and a "
                       "report. A policy's objective: its mean ATE [m] over the seeds plus "
                       "--walls-weight times how far its mean walls found lies below the fixed "
                       "policy's on the same seeds (0 when not below).")
    t.add_argument("--backend", help="the back-end to tune (see `linesam backends`); with "
                   "--policy the back-end of the closed loop (default: the config's, ekf)")
    t.add_argument("--policy", help="tune this attention policy's [attention] fields instead "
                   "(salience, information, plan) in the closed loop of `linesam attention` "
                   "(--config is then an attention configuration)")
    t.add_argument("--walls-weight", type=float, default=1.0, help="--policy: metres of "
                   "objective per wall of mean walls found below fixed's (default 1.0)")
    t.add_argument("--trials", type=int, default=30, help="trials in the study, counting those "
                   "already finished in --out (default 30; trial 0 is the defaults)")
    t.add_argument("--seeds", default="100000-100009", help="tuning seeds (default "
                   "100000-100009; 100000 and up, see linesam.evaluation.seed_roles)")
    t.add_argument("--allow-eval-seeds", action="store_true", help="tune on seeds below "
                   "100000 anyway (their results are then in-sample)")
    t.add_argument("--preset", choices=["mapping", "slam"], help="base preset (default: slam "
                   "for a pose-estimating back-end, else mapping)")
    t.add_argument("--conditions", help="comma-separated subset of the preset's conditions")
    t.add_argument("--config", help="base TOML configuration (its [backends.NAME] is where "
                   "the search starts from)")
    t.add_argument("--steps", type=int, help="override arena.path.steps")
    t.add_argument("--sampler-seed", type=int, default=0, help="seed of the TPE sampler "
                   "(default 0)")
    t.add_argument("--nees-weight", type=float, default=0.1, help="metres of objective per "
                   "unit of |log(mean NEES / nearest 95%% bound)| outside the bounds "
                   "(default 0.1)")
    t.add_argument("--trajectory", choices=["final", "online"], default="final",
                   help="the trajectory the objective scores: a smoother's final one where the "
                   "back-end gives one (default), or the online estimates")
    t.add_argument("--stop-after", type=int, help="run at most this many trials now (the same "
                   "command without it resumes)")
    t.add_argument("--jobs", type=int, help="worker processes for a trial's seeds (default: "
                   "cores)")
    add_executor_args(t)
    t.add_argument("--out", required=True, help="output folder (holds the resumable study)")
    t.add_argument("--quiet", action="store_true", help="no per-trial lines or summary")
    t.set_defaults(func=cmd_tune)
