"""The attention defaults re-derived on tuning seeds: runs (or resumes) ``linesam tune --policy``
for each attentive policy with the same trial budget on the same tuning seeds, and writes
``docs/results-tuning-attention.md``: per policy and parameter the old default, the best
trial's value and the default adopted in :mod:`linesam.attention.policies`, the objective of
the old defaults (trial 0) and of the best trial on the tuning seeds, and the evaluation
result of the old and of the adopted defaults (``docs/results-attention.md`` before and after,
evaluation seeds that tuned nothing).

    .venv/bin/python scripts/tuning_attention.py --trials 12 --tune-seeds 100000-100019 \\
        --out out/tune-attention --old-doc bc97ada:docs/results-attention.md \\
        --new-eval out/results/attention-1/attention.json

``--new-eval``: the ``attention.json`` of ``scripts/make_results.py --only attention``'s first
run (regenerated with the adopted defaults); ``--old-doc``: the git revision and path of the
document regenerated before (its tables are read back). Seeds are checked against their roles
first (one-line error, exit 2).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
POLICIES = ["salience", "information", "plan"]


def _num(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, int):
        return str(v)
    return f"{v:.3g}" if abs(v) < 100 else f"{v:.1f}"


def old_document(spec: str) -> dict[str, dict[str, float]]:
    """Per policy the median ATE [m] and mean walls found of a results-attention document
    ``REV:PATH`` (its "Per policy" and "The goal" tables, read back from git)."""
    text = subprocess.run(["git", "show", spec], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout
    out: dict[str, dict[str, float]] = {}
    per = text.split("## Per policy", 1)[1].split("\n## ", 1)[0]
    for m in re.finditer(r"^\| (\w+) \| ([0-9.]+) \[", per, flags=re.M):
        out.setdefault(m.group(1), {})["ate_median_m"] = float(m.group(2))
    goal = text.split("## The goal", 1)[1].split("\n## ", 1)[0]
    for m in re.finditer(r"^\| (\w+) \|[^\n]*\| [0-9.]+ \(([0-9.]+)\) vs [0-9.]+ \(([0-9.]+)\)",
                         goal, flags=re.M):
        out.setdefault(m.group(1), {})["walls_mean"] = float(m.group(2))
        out.setdefault("fixed", {})["walls_mean"] = float(m.group(3))
    if not out:
        raise SystemExit(f"tuning_attention.py: error: {spec}: no per-policy table found")
    return out


def new_evaluation(path: Path) -> tuple[dict[str, dict[str, float]], dict[str, Any]]:
    """Per policy the median ATE [m] and mean walls found of an ``attention.json``."""
    d = json.loads(path.read_text())
    return ({p: {"ate_median_m": st["ate_m"]["median"], "walls_mean": st["walls_found"]["mean"]}
             for p, st in d["per_policy"].items()}, d)


def _finished(doc: dict[str, Any], n_trials: int, seeds: list[int]) -> bool:
    """Whether a study's ``trials.json`` holds ``n_trials`` complete or pruned trials on
    ``seeds`` (then it is read, not resumed: a study is bound to the code that ran it)."""
    counted = sum(t["state"] in ("complete", "pruned") for t in doc["trials"])
    return doc["seeds"] == seeds and counted >= n_trials


def _trial_table(p: str, d: dict[str, Any]) -> list[str]:
    """Every trial of policy ``p``'s study: state, objective, seeds run, mean ATE [m], mean
    walls found (fixed's), full-scan steps per run and the values."""
    keys = [q["key"] for q in d["parameters"]]
    out = [f"**{p}** (`{d['command']}`):", "",
           "| trial | state | objective | seeds run | mean ATE [m] | mean walls (fixed) | "
           "full-scan steps | " + " | ".join(f"`{k}`" for k in keys) + " |",
           "|---" * (7 + len(keys)) + "|"]
    for t in d["trials"]:
        info = [i for i in t["seed_info"] if "failed" not in i]
        n = len(info)

        def mean(key, info=info, n=n):
            return sum(i[key] for i in info) / n if n else None

        out.append(f"| {t['number']} | {t['state']} | {_num(t['value'])} | {len(t['costs'])} | "
                   f"{_num(mean('ate_m'))} | {_num(mean('walls_found'))} "
                   f"({_num(mean('fixed_walls_found'))}) | {_num(mean('scan_steps'))} | "
                   + " | ".join(_num(t["values"].get(k)) for k in keys) + " |")
    return [*out, ""]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--policies", default=",".join(POLICIES))
    ap.add_argument("--trials", type=int, default=12)
    ap.add_argument("--tune-seeds", default="100000-100019")
    ap.add_argument("--sampler-seed", type=int, default=0)
    ap.add_argument("--walls-weight", type=float, default=1.0)
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out", default="out/tune-attention")
    ap.add_argument("--old-doc", required=True, help="REV:docs/results-attention.md before")
    ap.add_argument("--new-eval", default="out/results/attention-1/attention.json")
    ap.add_argument("--doc", default=str(ROOT / "docs" / "results-tuning-attention.md"))
    ap.add_argument("--studies-commit", help="the commit whose code ran the studies (a study "
                    "is bound to its code; stated in the document)")
    args = ap.parse_args(argv)

    from linesam.attention.policies import POLICY_DEFAULTS, SHARED_DEFAULTS, AttentionConfig
    from linesam.config import parse_seeds
    from linesam.errors import LinesamError
    from linesam.evaluation import seed_roles
    from linesam.evaluation.tuning import check_tuning_seeds

    policies = [p.strip() for p in args.policies.split(",") if p.strip()]
    try:
        seeds = parse_seeds(args.tune_seeds)
        check_tuning_seeds(seeds)
        new, new_doc = new_evaluation(Path(args.new_eval))
        seed_roles.check_evaluation(args.new_eval, "arena", new_doc["seeds"], {"attention"})
    except (LinesamError, OSError, KeyError, ValueError) as exc:
        print(f"tuning_attention.py: error: {exc}", file=sys.stderr)
        return 2
    old = old_document(args.old_doc)
    linesam = str(Path(sys.executable).with_name("linesam"))
    studies = {}
    for p in policies:
        out = Path(args.out) / p
        done = out / "trials.json"
        if done.exists() and _finished(json.loads(done.read_text()), args.trials, seeds):
            studies[p] = json.loads(done.read_text())  # a study finished before: read back
            continue
        cmd = [linesam, "tune", "--policy", p, "--trials", str(args.trials), "--seeds",
               args.tune_seeds, "--sampler-seed", str(args.sampler_seed), "--walls-weight",
               str(args.walls_weight), "--jobs", str(args.jobs), "--quiet", "--out", str(out)]
        print("$ " + " ".join(cmd), flush=True)
        subprocess.run(cmd, cwd=ROOT, check=True)  # resumes: no finished trial is redone
        studies[p] = json.loads(done.read_text())

    n_seeds = len(seeds)
    lines = [
        "<!-- generated by: scripts/tuning_attention.py (" + " ".join(
            a for a in (argv if argv is not None else sys.argv[1:])) + ") -->",
        "# Attention defaults re-derived on tuning seeds", "",
        f"Each attentive policy tuned by `linesam tune --policy` with the same budget: "
        f"{args.trials} trials (trial 0: the old defaults; TPE sampler seed "
        f"{args.sampler_seed}, median pruner) on tuning seeds {args.tune_seeds} "
        f"({n_seeds} seeds), back-end ekf, 50 steps, 90 deg sonar (the arena defaults of "
        "`linesam attention`). Objective (lower is better): the policy's mean ATE (position) "
        f"[m] over the seeds + {args.walls_weight} m per wall x max(0, mean walls found by "
        "`fixed` - mean walls found by the policy). A tuned value is adopted as the policy's "
        "default only where the best trial beats trial 0 (the old defaults) on the tuning "
        "seeds; the evaluation (`docs/results-attention.md`, evaluation seeds "
        f"{seed_roles.spans_text(seed_roles.as_spans(new_doc['seeds']))}, which tuned "
        "nothing) is reported after the choice and changed nothing.", "",
        "| policy | parameter | old default | best trial's value | adopted default |",
        "|---|---|---|---|---|"]
    for p in policies:
        d = studies[p]
        adopted = AttentionConfig().for_policy(p)
        for par in d["parameters"]:
            k = par["key"]
            lines.append(f"| {p} | `{k}` | {_num(SHARED_DEFAULTS[k])} | "
                         f"{_num(d['best_values'][k])} | {_num(getattr(adopted, k))}"
                         + (" (tuned)" if k in POLICY_DEFAULTS.get(p, {}) else " (kept)")
                         + " |")
    lines += ["", "| policy | trials counted (complete / pruned) | objective on tuning seeds: old "
              "defaults (trial 0) / best (trial) | adopted | evaluation median ATE [m]: old "
              "/ new | evaluation mean walls found: old / new (fixed: old / new) |",
              "|---|---|---|---|---|---|"]
    for p in policies:
        d = studies[p]
        t0 = next(t for t in d["trials"] if t["number"] == 0)
        states = [t["state"] for t in d["trials"]]
        tuned = bool(POLICY_DEFAULTS.get(p))
        lines.append(
            f"| {p} | {states.count('complete') + states.count('pruned')} "
            f"({states.count('complete')} / {states.count('pruned')}) | "
            f"{t0['value']:.4f} / {d['best_value']:.4f} (trial {d['best_trial']}) | "
            f"{'tuned values' if tuned else 'old defaults kept'} | "
            f"{_num(old.get(p, {}).get('ate_median_m'))} / {_num(new[p]['ate_median_m'])} | "
            f"{_num(old.get(p, {}).get('walls_mean'))} / {_num(new[p]['walls_mean'])} "
            f"({_num(old.get('fixed', {}).get('walls_mean'))} / "
            f"{_num(new['fixed']['walls_mean'])}) |")
    lines += ["", "## The trials", "", "A pruned trial's objective is that of the seeds it "
              "ran (the median pruner stopped it); a failed one was interrupted (the study was "
              "stopped at the budget) and counts for nothing.", ""]
    for p in policies:
        lines += _trial_table(p, studies[p])
    lines += ["", f"Old evaluation: `{args.old_doc}` (generated before, at the commit its head "
              f"names); new: `{new_doc['command']}` (configuration digest "
              f"`{new_doc['config_digest']}`, `docs/results-attention.md`). Studies: "
              f"`{args.out}/POLICY/` (`study.db` resumable, `report.md`, `trials.csv`, "
              "`best.toml` for `linesam attention --config`)"
              + (f", run by the code of commit `{args.studies_commit}`" if args.studies_commit
                 else "") + ".", ""]
    doc = Path(args.doc)
    tmp = doc.with_suffix(".md.tmp")
    tmp.write_text("\n".join(lines))
    os.replace(tmp, doc)
    print(f"-> {doc}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
