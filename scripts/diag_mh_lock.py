"""Diagnostics (read-only, uses the truth): which seeds of a condition lock onto the arena's
rotational alias, and at which step.

Per seed and back-end (``name`` or ``name:key=value,key=value`` for a config override, e.g.
``isam2:hypotheses=3``): the online estimate's heading error [deg] at every step; a seed is
*locked* when the final heading error exceeds ``--lock-deg`` (30 deg); its *lock step* is the
first step from which the heading error stays beyond ``--lock-deg`` to the end, with that step's
odometry heading std [deg] (a *weak* step: above ``--weak-deg``, the smoothers' realignment
threshold, 15 deg) and whether it is a return to the origin (the true position within 0.1 m of
it). Also per seed: the ATE [m] (position RMSE of the online estimates), the mean NEES over the
steps (``linesam.metrics.trajectory.nees_consistency``), the time per step [ms] (wall and
process CPU) and, for the
final (smoothed) trajectory (``batch``: after its hindsight steps), its ATE and whether its last
heading error exceeds ``--lock-deg``.

    PYTHONPATH=src nice -n 10 .venv/bin/python scripts/diag_mh_lock.py --condition nonlinear \\
        --seeds 100000-100029 --backends isam2 ekf ukf --out /tmp/lock.json
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.metrics import trajectory as T


def parse_backend(spec: str) -> tuple[str, dict[str, Any]]:
    """``name`` or ``name:key=value,...`` (values parsed as JSON where they parse)."""
    name, _, rest = spec.partition(":")
    cfg: dict[str, Any] = {}
    for item in filter(None, rest.split(",")):
        key, _, value = item.partition("=")
        try:
            cfg[key] = json.loads(value)
        except json.JSONDecodeError:
            cfg[key] = value
    return name, cfg


def run_seed(condition: str, seed: int, spec: str, lock_deg: float, weak_deg: float
             ) -> dict[str, Any]:
    """One back-end on one seed: the row described in the module docstring."""
    exp = ExperimentConfig.from_mapping({}, "slam")
    sc = make_arena(exp.arena_for(condition), seed)
    name, cfg = parse_backend(spec)
    est = create(name, cfg, context_of(sc))
    log: list[tuple[int, list[tuple[float, float]]]] = []  # hypotheses' (error, score)
    mh = getattr(est, "_mh", None)
    if mh is not None:  # each pruning's hypotheses: heading error against the truth, score
        from linesam.backends.smoothers.hypotheses import score
        prune, now = mh._prune, {}

        def traced(host):
            t = now["true"]
            log.append((now["k"], [(float(np.rad2deg(T.pose_error(h.pose, t)[2])),
                                    score(h, mh.cfg)) for h in [host, *mh.alts]]))
            prune(host)

        mh._prune = traced
    err, nees, odo_std, at_origin, times, cpu, online = [], [], [], [], [], [], []
    for st in sc.steps:
        if mh is not None:
            now.update(true=st.true_pose, k=st.index)
        t0, c0 = time.perf_counter(), time.process_time()
        est.step(st)
        e = est.estimate()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        online.append(e.pose.copy())
        d = T.pose_error(e.pose, st.true_pose)
        err.append(float(np.rad2deg(d[2])))
        nees.append(T.nees(e.pose, e.pose_cov, st.true_pose))
        odo_std.append(0.0 if st.odometry is None else
                       float(np.rad2deg(np.sqrt(st.odometry.cov[2, 2]))))
        at_origin.append(bool(np.hypot(*st.true_pose[:2]) < 0.1))
    res = est.result()
    err_a = np.abs(np.array(err))
    beyond = err_a > lock_deg
    locked = bool(beyond[-1])
    lock_step = None
    if locked:
        inside = np.flatnonzero(~beyond)
        lock_step = int(inside[-1] + 1) if len(inside) else 0
    online = np.array(online)
    if res.trajectory is not None and len(res.trajectory) != len(online):
        raise RuntimeError(f"{spec}: {len(res.trajectory)} trajectory poses, {len(online)} steps")
    true = np.array([st.true_pose for st in sc.steps])
    weak = [int(k) for k in np.flatnonzero(np.array(odo_std) > weak_deg)]
    return {
        "windows": _windows(log, lock_deg / 2),
        "seed": seed, "backend": spec, "locked": locked, "lock_step": lock_step,
        "lock_step_odo_std_deg": None if lock_step is None else odo_std[lock_step],
        "lock_step_at_origin": None if lock_step is None else at_origin[lock_step],
        "final_heading_err_deg": err[-1], "weak_steps": weak,
        "ate_m": T.ate(online, true)[0],
        "mean_nees": T.nees_consistency(nees)[0],
        "ms_per_step": 1e3 * float(np.mean(times)),
        "cpu_ms_per_step": 1e3 * float(np.mean(cpu)),
        # the final (smoothed) trajectory, where the back-end has one (batch: after hindsight)
        "final_traj_ate_m": (None if res.smoothed_trajectory is None
                             else T.ate(res.smoothed_trajectory, true)[0]),
        "final_traj_locked": (None if res.smoothed_trajectory is None else bool(
            abs(np.rad2deg(T.pose_error(res.smoothed_trajectory[-1], true[-1])[2]))
            > lock_deg)),
        "diagnostics": {k: v for k, v in res.diagnostics.items()
                        if isinstance(v, int | float | str) and k.startswith("mh_")},
    }


def _windows(log: list, near_deg: float) -> list[dict[str, Any]]:
    """The runs of consecutive steps with more than one hypothesis: first and last step,
    whether one was within ``near_deg`` of the truth's heading at any step, and at the last
    step the best's heading error and the score of the nearest-to-truth minus the best's."""
    out, cur = [], []
    for k, hs in [*log, (None, None)]:
        if cur and (k is None or k != cur[-1][0] + 1):
            last = cur[-1][1]
            near = min(last, key=lambda e: abs(e[0]))
            best = min(last, key=lambda e: e[1])
            out.append({"from": cur[0][0], "to": cur[-1][0],
                        "truth_present": any(abs(e[0]) < near_deg for _, h in cur for e in h),
                        "best_err_deg": best[0], "truth_minus_best": near[1] - best[1]})
            cur = []
        if k is not None:
            cur.append((k, hs))
    return out


def summary(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Locked seeds, mean ATE, mean NEES and time per step over the rows of one back-end."""
    return {"seeds": len(rows), "locked": sum(r["locked"] for r in rows),
            "locked_seeds": [r["seed"] for r in rows if r["locked"]],
            "mean_ate_m": float(np.mean([r["ate_m"] for r in rows])),
            "mean_nees": float(np.mean([r["mean_nees"] for r in rows])),
            "median_nees": float(np.median([r["mean_nees"] for r in rows])),
            "ms_per_step": float(np.mean([r["ms_per_step"] for r in rows])),
            "cpu_ms_per_step": float(np.mean([r["cpu_ms_per_step"] for r in rows])),
            "final_traj_locked": sum(bool(r["final_traj_locked"]) for r in rows),
            "final_traj_mean_ate_m": (None if rows[0]["final_traj_ate_m"] is None else
                                      float(np.mean([r["final_traj_ate_m"] for r in rows])))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--seeds", default="100000-100029")
    ap.add_argument("--backends", nargs="+", default=["isam2", "ekf", "ukf"])
    ap.add_argument("--lock-deg", type=float, default=30.0)
    ap.add_argument("--weak-deg", type=float, default=15.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    out: dict[str, Any] = {"condition": a.condition, "seeds": a.seeds, "rows": [],
                           "summary": {}}
    for spec in a.backends:
        rows = [run_seed(a.condition, s, spec, a.lock_deg, a.weak_deg)
                for s in parse_seeds(a.seeds)]
        out["rows"] += rows
        s = out["summary"][spec] = summary(rows)
        print(f"{a.condition} {spec}: locked {s['locked']}/{s['seeds']} {s['locked_seeds']}; "
              f"mean ATE {s['mean_ate_m']:.3f} m, mean NEES {s['mean_nees']:.2f} (median "
              f"{s['median_nees']:.2f}), {s['ms_per_step']:.2f} ms/step (CPU "
              f"{s['cpu_ms_per_step']:.2f}); final trajectory: "
              f"locked {s['final_traj_locked']}, mean ATE {s['final_traj_mean_ate_m']}")
        for r in rows:
            if r["locked"]:
                print(f"  seed {r['seed']}: final heading err {r['final_heading_err_deg']:+.1f}"
                      f" deg, locked from step {r['lock_step']} (odometry heading std "
                      f"{r['lock_step_odo_std_deg']:.1f} deg, return to origin "
                      f"{r['lock_step_at_origin']}); weak steps {r['weak_steps']}")
                for w in r["windows"]:
                    print(f"    hypotheses steps {w['from']}-{w['to']}: one near the truth "
                          f"{w['truth_present']}, best's error {w['best_err_deg']:+.0f} deg, "
                          f"nearest-to-truth minus best score {w['truth_minus_best']:+.1f}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=1)


if __name__ == "__main__":
    main()
