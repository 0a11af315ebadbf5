"""rbphd's consistency and cost on the arena's SLAM conditions: per condition, over the given
seeds, the mean NEES (the experiment's ``mean_nees``: 3 dof, the known start left out), the
mean ATE, walls found and ghosts at the last step (the experiment's scores), the resamples,
the median number of distinct particles after a step and the CPU time per step
(``time.process_time`` around ``step()`` plus ``estimate()``, so the load of other processes
does not count). With many seeds it also prints the 95 % interval of a many-seed mean of the
per-seed mean NEES under consistency (chi-square(3) steps, each seed's mean over its steps
taken as one chi-square(3) draw, the conservative end: ``chi2(3 S) / S``).

    PYTHONPATH=src .venv/bin/python scripts/diag_rbphd_consistency.py \
        '{"jitter": "none"}' 100000-100019 slam,slam_clutter,slam_heavy
"""

from __future__ import annotations

import json
import sys
import time

import numpy as np

from linesam.backends import create
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of, score_backend
from linesam.evaluation.runner import BackendTrace


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def run_one(cfg: dict, cond: str, seed: int, exp: ExperimentConfig) -> dict:
    """One seed of one condition: the experiment's summary plus CPU time and diversity."""
    scen = make_arena(exp.arena_for(cond), np.random.SeedSequence(seed))
    scen.name = cond
    est = create("rbphd", cfg, context_of(scen))
    estimates, times, distinct = [], [], []
    for st in scen.steps:
        t0 = time.process_time()
        est.step(st)
        e = est.estimate()
        times.append(time.process_time() - t0)
        estimates.append(e)
        distinct.append(len(np.unique(np.round(est.poses, 9), axis=0)))
    trace = BackendTrace(list(scen.steps), estimates, times, est.result())
    s = score_backend("rbphd", scen, trace, exp).summary
    return {"nees": s["mean_nees"], "ate": s["ate_pos_m"], "walls": s["final_found"],
            "ghosts": s["final_spurious"], "resamples": est.resamples,
            "distinct": float(np.median(distinct)), "cpu_ms": 1e3 * float(np.mean(times))}


def main() -> None:
    cfg = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    seeds = _seeds(sys.argv[2]) if len(sys.argv) > 2 else [100000]
    conds = sys.argv[3].split(",") if len(sys.argv) > 3 else ["slam", "slam_clutter",
                                                              "slam_heavy"]
    exp = ExperimentConfig.from_mapping({"backends": {"rbphd": cfg}}, preset="slam")
    print(f"rbphd {cfg}, seeds {sys.argv[2] if len(sys.argv) > 2 else seeds}")
    allrows = []
    for cond in conds:
        rows = [run_one(cfg, cond, s, exp) for s in seeds]
        allrows += rows
        mean = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        nees = [r["nees"] for r in rows]
        print(f"  {cond:13s} mean NEES {mean['nees']:7.2f} (median {np.median(nees):6.2f}, "
              f"max {max(nees):7.1f})  ATE {mean['ate']:.3f} m  walls {mean['walls']:.2f}  "
              f"ghosts {mean['ghosts']:.2f}  resamples {mean['resamples']:.1f}  distinct "
              f"{mean['distinct']:.0f}  CPU {mean['cpu_ms']:.1f} ms/step", flush=True)
    if len(seeds) > 1:
        from scipy.stats import chi2

        S = len(seeds)
        lo, hi = chi2.ppf([0.025, 0.975], 3 * S) / S
        print(f"  95 % interval of a {S}-seed mean of chi-square(3): [{lo:.2f}, {hi:.2f}]")
    print(f"  all: mean NEES {np.mean([r['nees'] for r in allrows]):.2f}, ATE "
          f"{np.mean([r['ate'] for r in allrows]):.3f} m, CPU "
          f"{np.mean([r['cpu_ms'] for r in allrows]):.1f} ms/step")


if __name__ == "__main__":
    main()
