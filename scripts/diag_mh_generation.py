"""Diagnostics (read-only, uses the truth): at each weak heading step of the smoother with
multiple hypotheses, which rotations of a parent's prediction reach the truth, and how the
branch's candidates compare.

Per seed, ``isam2`` with the given overrides (``--config key=value,...``) runs the condition;
at every weak step, for every live hypothesis (parent) before it takes the step: a copy of it
is advanced at each rotation of a grid (``--grid-deg``, every ``--step-deg``) of its predicted
heading, and per rotation the solved heading error against the truth [deg], the copy's score
after the step minus the unrotated copy's (:func:`~linesam.backends.smoothers.hypotheses.
score`, with the association terms of this step), and the rigid cost
(:func:`~linesam.backends.smoothers.hypotheses.rigid_costs`) minus its minimum. Printed per
weak step and parent: the rotation the truth needed, the parent's solved error, the candidates
the branch took, and the rows of the grid (rotation, solved error, score, rigid cost), marking
the rows whose solved heading is within ``--near-deg`` of the truth.

    PYTHONPATH=src:scripts nice -n 10 .venv/bin/python scripts/diag_mh_generation.py \\
        --seeds 100014,100020 --config hypotheses=3
"""

from __future__ import annotations

import argparse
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


def sweep(h, step, true, grid: np.ndarray) -> list[dict[str, Any]]:
    """Copies of ``h`` advanced at each rotation of ``grid`` [rad]: solved error, score."""
    cfg = h.config
    rows = []
    for d in grid:
        t = h.clone()
        t._scored = True
        before = t.assoc_terms.copy()
        if not H.advance_rotated(t, step, float(d)):
            continue
        rows.append({"rot_deg": float(np.rad2deg(d)), "err_deg": _err_deg(t.pose, true),
                     "score": H.score(t, cfg), "terms": t.assoc_terms - before,
                     "new": int(t.n_lines - h.n_lines)})
    return rows


def _basins(rows: list[dict[str, Any]], tol_deg: float = 1.0) -> list[list[dict[str, Any]]]:
    """The sweep's rows in runs of consecutive rotations whose solved headings agree."""
    out: list[list[dict[str, Any]]] = []
    for r in rows:
        if out and abs(wrap_angle(np.deg2rad(r["err_deg"] - out[-1][-1]["err_deg"]))) \
                < np.deg2rad(tol_deg):
            out[-1].append(r)
        else:
            out.append([r])
    return out


def run_seed(condition: str, seed: int, cfg: dict[str, Any], grid: np.ndarray,
             near_deg: float) -> None:
    exp = ExperimentConfig.from_mapping({}, "slam")
    sc = make_arena(exp.arena_for(condition), seed)
    est = create("isam2", cfg, context_of(sc))
    mh = est._mh
    children = mh._children
    now: dict[str, Any] = {}

    def t_children(h, step):
        true = now["true"]
        pred_psi = wrap_angle(h.pose[2] + step.odometry.delta[2])
        need = float(np.rad2deg(wrap_angle(true[2] - pred_psi)))
        rows = sweep(h, step, true, grid)
        # the rigid cost on the same grid (as _children computes it)
        live = np.flatnonzero(h.alive & ~h.retired)
        u, Q = step.odometry.delta, step.odometry.cov
        pred = h.pose.copy()
        c, s_ = np.cos(pred[2]), np.sin(pred[2])
        pred[:2] += [c * u[0] - s_ * u[1], s_ * u[0] + c * u[1]]
        pred[2] = wrap_angle(pred[2] + u[2])
        rc = H.rigid_costs(pred, float(h.pose_cov[2, 2] + Q[2, 2]),
                           h.pose_cov[:2, :2] + Q[:2, :2], step.measurements.z_vehicle,
                           step.measurements.R_vehicle, h.lines[live], mh.new_gate)
        rots, kids = children(h, step)
        base = next((r["score"] for r in rows if r["rot_deg"] == 0.0), 0.0)
        print(f"  step {step.index} parent err-before {_err_deg(h.pose, now['prev_true']):+.0f}"
              f" heading std {np.rad2deg(np.sqrt(h.pose_cov[2, 2] + Q[2, 2])):.0f} deg, truth "
              f"needs {need:+.0f} deg; candidates {[round(np.rad2deg(d)) for d in rots]}, "
              f"kids err {[round(_err_deg(t.pose, true)) for t in kids]}")
        for grp in _basins(rows):  # runs of rotations that solve to one heading
            lo, hi = grp[0], grp[-1]
            best = min(grp, key=lambda r: r["score"])
            mark = "*" if abs(best["err_deg"]) < near_deg else " "
            rig = min(rc[int(np.argmin(np.abs(H.GRID - np.deg2rad(r["rot_deg"]))))]
                      for r in grp) - rc.min()
            print(f"   {mark} rot {lo['rot_deg']:+6.1f}..{hi['rot_deg']:+6.1f} -> err "
                  f"{best['err_deg']:+6.1f}  score {best['score'] - base:+8.1f}  least rigid "
                  f"{rig:6.1f}  new {best['new']}  terms "
                  + " ".join(f"{v:+.1f}" for v in best["terms"]))
        return rots, kids

    mh._children = t_children
    prev = sc.steps[0].true_pose
    for st in sc.steps:
        now.update(true=st.true_pose, prev_true=prev)
        est.step(st)
        prev = st.true_pose
    est.result()
    print(f"seed {seed}: final heading err {_err_deg(est.pose, sc.steps[-1].true_pose):+.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--seeds", default="100014")
    ap.add_argument("--config", default="hypotheses=3")
    ap.add_argument("--grid-deg", type=float, default=90.0)
    ap.add_argument("--step-deg", type=float, default=5.0)
    ap.add_argument("--near-deg", type=float, default=15.0)
    a = ap.parse_args()
    _, cfg = parse_backend(":" + a.config)
    grid = np.deg2rad(np.arange(-a.grid_deg, a.grid_deg + 1e-9, a.step_deg))
    for seed in parse_seeds(a.seeds):
        print(f"seed {seed}")
        run_seed(a.condition, seed, cfg, grid, a.near_deg)


if __name__ == "__main__":
    main()
