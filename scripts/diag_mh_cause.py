"""Diagnostics (read-only, uses the truth): why the smoother with multiple hypotheses
(``hypotheses`` > 1) still ends on the arena's rotational alias, per locked seed.

Per seed: ``isam2`` with the given overrides (``--config key=value,...``) runs the condition;
at every weak step and every pruning the hypotheses are compared with the truth (a hypothesis
is *near* the truth when its heading error is within ``--near-deg``, 15 deg). A seed is locked
when the final heading error exceeds ``--lock-deg`` (30 deg). Its cause:

* ``generation``: at the last weak step at or before the lock step no hypothesis (parent or
  copy kept) was near the truth (then per parent: the rotation the truth needed, the candidate
  rotations of the rigid score, the rigid cost at the truth's rotation minus the least one,
  and which copies the distinctness test dropped);
* ``pruned_score`` / ``pruned_age`` / ``pruned_cap``: a near hypothesis was alive after that
  weak step but the pruning dropped the last one, beyond ``hypothesis_prune`` of the best, past
  its maximum age, or beyond the ``hypotheses`` best;
* ``score_at_end``: a near hypothesis was alive to the end and lost the final choice;
* ``turned_later``: a near hypothesis won (the others left), then, alone, turned onto the
  alias at a later step that was not weak;
* ``no_branch``: no weak step before the lock step (a single hypothesis turned).

With each pruning that dropped (or finally outscored) the last near hypothesis: its score minus
the best's, split into the graph's chi-square and the association terms
(:data:`~linesam.backends.smoothers.hypotheses.TERMS`).

    PYTHONPATH=src nice -n 10 .venv/bin/python scripts/diag_mh_cause.py --condition nonlinear \\
        --seeds 100000-100059 --config hypotheses=3
"""

from __future__ import annotations

import argparse
from collections import Counter
from typing import Any

import numpy as np
from diag_mh_lock import parse_backend

from linesam.backends import create
from linesam.backends.smoothers import hypotheses as H
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.geometry.angles import wrap_angle


def _err_deg(pose, true) -> float:
    return float(np.rad2deg(wrap_angle(pose[2] - true[2])))


def run_seed(condition: str, seed: int, cfg: dict[str, Any], near_deg: float,
             lock_deg: float) -> dict[str, Any]:
    """One seed: the events of the module docstring and the seed's cause."""
    exp = ExperimentConfig.from_mapping({}, "slam")
    sc = make_arena(exp.arena_for(condition), seed)
    est = create("isam2", cfg, context_of(sc))
    mh = est._mh
    now: dict[str, Any] = {}
    weak_log: list[dict[str, Any]] = []  # per weak step: generation
    prune_log: list[dict[str, Any]] = []  # per pruning: hypotheses and what was dropped
    children, distinct, prune = mh._children, mh._distinct, mh._prune

    def t_children(h, step):
        rots, kids = children(h, step)
        pred = h.pose.copy()  # before the step: the prediction's heading, as in _children
        pred_psi = wrap_angle(pred[2] + step.odometry.delta[2])
        need = float(np.rad2deg(wrap_angle(now["true"][2] - pred_psi)))
        now["gen"].append({"need_deg": need,
                           "rotations_deg": [round(float(np.rad2deg(d)), 1) for d in rots],
                           "kids_err_deg": [_err_deg(t.pose, now["true"]) for t in kids]})
        return rots, kids

    def t_distinct(h, kids):
        kept = distinct(h, kids)
        if not now["gen"]:  # not a weak step
            return kept
        now["gen"][len(now["dist"])]["parent_err_deg"] = _err_deg(h.pose, now["true"])
        now["gen"][len(now["dist"])]["dropped_kids_err_deg"] = [
            _err_deg(t.pose, now["true"]) for t in kids if not any(t is k for k in kept)]
        now["dist"].append([_err_deg(t.pose, now["true"]) for t in [h, *kept]])
        return kept

    def t_prune(host):
        hyps = [host, *mh.alts]
        rows = [{"err_deg": _err_deg(h.pose, now["true"]), "chi2": h.solver.chi2(),
                 "terms": h.assoc_terms.copy(), "score": H.score(h, mh.cfg),
                 "lineage": h._lineage, "id": id(h.__dict__)} for h in hyps]
        prune(host)
        kept = {id(h.__dict__) for h in [host, *mh.alts]}
        best = min(rows, key=lambda r: r["score"])
        for r in rows:
            r["kept"] = r["id"] in kept
            r["minus_best"] = r["score"] - best["score"]
            age = host.n_poses - H.parted(r["lineage"], best["lineage"])
            r["why"] = (None if r["kept"] else
                        "score" if r["minus_best"] > mh.cfg.hypothesis_prune else
                        "age" if age > mh.cfg.hypothesis_steps else "cap")
        prune_log.append({"k": now["k"], "rows": rows, "best": best})

    mh._children, mh._distinct, mh._prune = t_children, t_distinct, t_prune
    err = []
    for st in sc.steps:
        now.update(true=st.true_pose, k=st.index, gen=[], dist=[])
        est.step(st)
        if now["gen"]:
            alive = [e for d in now["dist"] for e in d]
            weak_log.append({"k": st.index, "gen": now["gen"],
                             "near": any(abs(e) < near_deg for e in alive)})
        err.append(_err_deg(est.pose, st.true_pose))
    # the final choice (finish) as a last pruning
    end_rows = [{"err_deg": _err_deg(h.pose, sc.steps[-1].true_pose), "chi2": h.solver.chi2(),
                 "terms": h.assoc_terms.copy(), "score": H.score(h, mh.cfg)}
                for h in [est, *mh.alts]]
    est.result()
    locked = abs(err[-1]) > lock_deg
    out: dict[str, Any] = {"seed": seed, "locked": locked, "final_err_deg": err[-1],
                           "weak": [w["k"] for w in weak_log]}
    if not locked:
        return out
    beyond = np.abs(err) > lock_deg
    inside = np.flatnonzero(~beyond)
    lock = int(inside[-1] + 1) if len(inside) else 0
    out["lock_step"] = lock
    before = [w for w in weak_log if w["k"] <= lock]
    if not before:
        out["cause"] = "no_branch"
        return out
    w = before[-1]
    out["branch"] = w
    if not w["near"]:
        out["cause"] = "generation"
        return out
    # the last pruning after the branch that dropped a near hypothesis with none near kept
    for p in prune_log:
        if p["k"] < w["k"]:
            continue
        near = [r for r in p["rows"] if abs(r["err_deg"]) < near_deg]
        if near and not any(r["kept"] for r in near) and abs(p["best"]["err_deg"]) >= near_deg:
            r = min(near, key=lambda r: r["minus_best"])
            out["cause"] = f"pruned_{r['why']}"
            out["at"] = p["k"]
            out["gap"] = _gap(r, p["best"])
            return out
    near = [r for r in end_rows if abs(r["err_deg"]) < near_deg]
    if near:
        best = min(end_rows, key=lambda r: r["score"])
        out["cause"] = "score_at_end"
        out["gap"] = _gap(min(near, key=lambda r: r["score"]), best)
    else:
        out["cause"] = "turned_later"  # a near one won, then alone turned at a later step
    return out


def _gap(r: dict[str, Any], best: dict[str, Any]) -> dict[str, float]:
    """The near hypothesis's score minus the best's, by part."""
    d = {"total": r["score"] - best["score"], "chi2": r["chi2"] - best["chi2"]}
    d.update({t: float(a - b) for t, a, b in zip(H.TERMS, r["terms"], best["terms"],
                                                 strict=True)})
    return d


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--seeds", default="100000-100059")
    ap.add_argument("--config", default="hypotheses=3")
    ap.add_argument("--near-deg", type=float, default=15.0)
    ap.add_argument("--lock-deg", type=float, default=30.0)
    a = ap.parse_args()
    _, cfg = parse_backend(":" + a.config)
    causes: Counter[str] = Counter()
    for seed in parse_seeds(a.seeds):
        r = run_seed(a.condition, seed, cfg, a.near_deg, a.lock_deg)
        if not r["locked"]:
            continue
        causes[r["cause"]] += 1
        print(f"seed {seed}: final heading err {r['final_err_deg']:+.0f} deg, locked from step "
              f"{r['lock_step']}, weak steps {r['weak']}: {r['cause']}"
              + (f" at step {r['at']}" if "at" in r else ""))
        if r["cause"] == "generation":
            for g in r["branch"]["gen"]:
                print(f"    step {r['branch']['k']} parent err {g.get('parent_err_deg', 0):+.0f}"
                      f" deg, truth needs {g['need_deg']:+.0f} deg, candidates "
                      f"{g['rotations_deg']}, copies' err "
                      f"{[round(e) for e in g['kids_err_deg']]}, dropped as duplicates "
                      f"{[round(e) for e in g.get('dropped_kids_err_deg', [])]}")
        if "gap" in r:
            print("    near minus best: " + ", ".join(f"{k} {v:+.1f}"
                                                     for k, v in r["gap"].items()))
    n = len(parse_seeds(a.seeds))
    print(f"{a.condition} isam2 {a.config}: locked {sum(causes.values())}/{n}; causes "
          f"{dict(sorted(causes.items()))}")


if __name__ == "__main__":
    main()
