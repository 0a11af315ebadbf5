"""Does the marina's whole-mission ATE follow the walls the sector finds? Policy variants on
the marina sector re-simulation, paired per sonar seed (diagnosis, not a results document).

    PYTHONPATH=src python scripts/diag_marina_explore.py --seeds 100000-100009 \\
        --variants sweep,joint,joint:explore=coverage --json out/diag/marina-explore.json

``--from`` takes the per-seed scores of earlier ``--json`` files and runs only what they lack
(a table over runs made at different times; the same ``--steps``).

A variant is a registered policy (``continuous`` is the 360 deg scan) with optional
``[attention]`` overrides after a colon (``joint:explore=coverage,explore_weight=1``), each
validated by :class:`~linesam.attention.AttentionConfig`. Per seed and variant: the aligned
ATE [m], walls found, final spurious lines, line measurements and the map's lines (the
scores of ``linesam attention --dataset marina``); then the medians, each variant's paired
Wilcoxon test against the first variant, and the Spearman correlation, over the seeds, of
the ATE difference with the walls difference against the first variant. Use tuning sonar
seeds (100000 and up) when the result chooses anything.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from scipy import stats

KEYS = ("ate_m", "walls_found", "final_spurious", "measurements", "map_lines", "mean_nees")


def parse_variant(spec: str) -> tuple[str, str, dict[str, object]]:
    """``"joint:explore=coverage,explore_weight=1"`` -> (label, policy, overrides)."""
    policy, _, rest = spec.partition(":")
    over: dict[str, object] = {}
    for item in filter(None, rest.split(",")):
        key, eq, val = item.partition("=")
        if not eq:
            raise SystemExit(f"variant {spec!r}: {item!r} is not key=value")
        try:
            over[key.strip()] = float(val)
        except ValueError:
            over[key.strip()] = val.strip()
    return spec, policy.strip(), over


def run_one(nav: str, steps: int, spec: str, seed: int) -> dict[str, float]:
    from linesam.attention import AttentionConfig
    from linesam.evaluation.attention import MarinaAttention, marina_seed

    _, policy, over = parse_variant(spec)
    cfg = MarinaAttention(nav, steps=steps)
    att = AttentionConfig.from_mapping(cfg.attention.to_dict() | over, "attention")
    cfg = dataclasses.replace(cfg, attention=att)
    sc = marina_seed(cfg, [policy], seed)[policy]
    return {k: float(sc[k]) for k in KEYS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--nav", help="marina navigation logs (default: as `linesam attention "
                    "--dataset marina`: the dataset cache, else ../shared/datasets/stpere-marina)")
    ap.add_argument("--seeds", default="100000-100003")
    ap.add_argument("--steps", type=int, default=0, help="steps (0: the whole mission)")
    ap.add_argument("--variants", default="sweep,joint,joint:explore=coverage")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", help="write the per-seed scores here")
    ap.add_argument("--from", dest="sources", nargs="+", default=[], metavar="JSON",
                    help="scores written by earlier --json runs (same --steps): a (variant, "
                         "seed) found there is not run again")
    a = ap.parse_args()
    from linesam.attention import AttentionConfig
    from linesam.cli.common import default_nav, require_nav
    from linesam.config import parse_seeds
    from linesam.errors import LinesamError
    from linesam.evaluation.attention import MarinaAttention

    try:
        a.nav = require_nav(a.nav or default_nav())
        seeds = parse_seeds(a.seeds)
    except LinesamError as exc:
        print(f"diag_marina_explore: {exc}", file=sys.stderr)
        sys.exit(2)
    variants = _split_variants(a.variants)
    base_att = MarinaAttention(a.nav).attention.to_dict()
    for v in variants:  # validate the overrides before the runs
        AttentionConfig.from_mapping(base_att | parse_variant(v)[2], "attention")
    res: dict[str, dict[int, dict[str, float]]] = {v: {} for v in variants}
    for src in a.sources:
        try:
            old = json.loads(Path(src).read_text())
            if old["steps"] != a.steps:
                raise ValueError(f"steps {old['steps']}, not {a.steps}")
            for v in variants:
                for s in seeds:
                    sc = old["scores"].get(v, {}).get(str(s))
                    if sc is not None and s not in res[v]:
                        res[v][s] = {k: float(sc[k]) for k in KEYS}
        except (OSError, ValueError, KeyError, TypeError) as exc:
            print(f"diag_marina_explore: {src}: not a --json file of this run ({exc})",
                  file=sys.stderr)
            sys.exit(2)
    jobs = [(v, s) for s in seeds for v in variants if s not in res[v]]
    if a.sources:
        print(f"{sum(map(len, res.values()))} scores from --from, {len(jobs)} to run")
    with ProcessPoolExecutor(max(1, min(a.jobs, len(jobs)))) as ex:
        futs = {job: ex.submit(run_one, a.nav, a.steps, *job) for job in jobs}
        for i, ((v, s), f) in enumerate(futs.items()):
            res[v][s] = f.result()
            print(f"[{i + 1}/{len(jobs)}] seed {s} {v}: " + ", ".join(
                f"{k} {res[v][s][k]:.3g}" for k in KEYS), flush=True)
    base = variants[0]
    print(f"\n{len(seeds)} seeds {a.seeds}, steps {a.steps or 'all'}")
    print("| variant | " + " | ".join(f"median {k}" for k in KEYS) + " | ATE vs "
          f"{base} (p) | walls fewer/more | Spearman(dATE, dwalls) (p) |")
    print("|---" * (len(KEYS) + 4) + "|")
    for v in variants:
        arr = {k: np.array([res[v][s][k] for s in seeds]) for k in KEYS}
        row = f"| {v} | " + " | ".join(f"{np.median(arr[k]):.3g}" for k in KEYS)
        if v == base or len(seeds) < 2:
            print(row + " | – | – | – |")
            continue
        b = {k: np.array([res[base][s][k] for s in seeds]) for k in KEYS}
        da, dw = arr["ate_m"] - b["ate_m"], arr["walls_found"] - b["walls_found"]
        p = stats.wilcoxon(da).pvalue if np.any(da) else 1.0
        rho = stats.spearmanr(da, dw) if np.ptp(dw) and np.ptp(da) else None
        ratio = np.median(arr["ate_m"]) / np.median(b["ate_m"])
        print(row + f" | {ratio:.2f}x ({p:.2g}) | {int(np.sum(dw < 0))}/{int(np.sum(dw > 0))} | "
              + (f"{rho.statistic:.2f} ({rho.pvalue:.2g})" if rho is not None else "–") + " |")
    if a.json:
        Path(a.json).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(a.json + ".tmp")
        tmp.write_text(json.dumps({"seeds": seeds, "steps": a.steps, "scores": res}, indent=1))
        tmp.replace(a.json)


def _split_variants(text: str) -> list[str]:
    """Split ``"sweep,joint:explore=coverage,explore_weight=1,joint"`` into variants: a comma
    starts a new variant unless what follows is an override (``key=value``)."""
    out: list[str] = []
    for part in text.split(","):
        if "=" in part and out and ":" in out[-1] and ":" not in part:
            out[-1] += "," + part
        else:
            out.append(part)
    return out


if __name__ == "__main__":
    main()
