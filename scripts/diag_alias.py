"""Diagnostics (read-only, uses the truth): can the graph tell the arena's rotational alias from
the truth after a weak heading step?

Per seed of a condition (default ``nonlinear``): the batch back-end is run; the trajectory is cut
into segments at the odometry steps whose heading std exceeds ``realign_heading_std_deg``; a
segment is *aliased* when the batch's final heading over it is off the truth's by more than
``--alias-deg``. Segments are judged in time order with the truth's past: the prefix (every
factor before the segment, earlier segments with the association found at the truth's rotation)
is solved alone, then the segment is added at three rotations relative to the truth's (-60, 0,
+60 deg: the arena's near symmetry about the origin, known here, not in the estimator), each
associated by nearest neighbour against the prefix's lines and the segment's new lines and
solved (``--rounds`` times), and once more at the truth's rotation with the truth's association
("oracle": a wall's measurement goes to its wall's prefix line). Cost of a hypothesis: the
chi-square at its optimum (twice GTSAM's error) plus the new-landmark gate per line first seen
in the segment. "alias - truth" > 0: the graph prefers the truth.

Measured at 096d0e6 on ``nonlinear`` seeds 0-49: 35 aliased segments in 16 seeds; the truth
cheaper than the nearer alias by > 5 in 16 with nearest-neighbour association and in 29 with
the better of that and the oracle's, within 5 in 4, the alias cheaper by > 5 in 2 (seed 14 from
step 33, seed 22 from step 11); the batch's mean ATE 0.656 m, with the truth's rotations (and
nearest-neighbour association) 0.345 m.

    .venv/bin/python scripts/diag_alias.py --seeds 0-49 --out /tmp/diag_alias.json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import gtsam
import numpy as np
from scipy.stats import chi2

from linesam.backends import create
from linesam.backends.smoothers import greedy_by_row, optimize
from linesam.backends.smoothers.online import _LineSmoother
from linesam.backends.smoothers.realign import _d2_to_lines
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.factors.graph import GraphRecord, L, X, build_graph, poses_of
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import g
from linesam.metrics import trajectory as T
from linesam.report.outputs import parse_seeds


def _restrict(rec: GraphRecord, stop: int) -> GraphRecord:
    """The record's factors on poses ``< stop`` (lines re-derived from the kept scans)."""
    scans = [s for s in rec.scans if s[0] < stop]
    used = {j for _, ids, _, _ in scans for j in ids}
    first = {}
    for k, ids, z, _ in scans:
        for j, zz in zip(ids, z, strict=True):
            first.setdefault(j, (k, zz.copy()))
    return GraphRecord(rec.prior, [o for o in rec.odometry if o[0] < stop],
                       [h for h in rec.headings if h[0] < stop], scans,
                       {j: first[j] for j in sorted(used)},
                       {k: v for k, v in rec.scan_covs.items() if k < stop})


def _solve(rec: GraphRecord, poses: np.ndarray, lines: dict[int, np.ndarray], n: int, cfg):
    vals = gtsam.Values()
    for k in range(n):
        vals.insert(X(k), gtsam.Pose2(*poses[k]))
    for j in rec.first_seen:
        vals.insert(L(j), lines[j])
    graph = build_graph(rec)
    v, info = optimize(graph, vals, cfg)
    return graph, v, info


def _parts(rec: GraphRecord, v: gtsam.Values, a: int) -> dict[str, float]:
    """Chi-square parts at ``v``: odometry of step ``a``, odometry inside the segment, the
    segment's scans (poses >= a), and everything before."""
    out = {"odo_a": 0.0, "odo_seg": 0.0, "scans_seg": 0.0, "prefix": 0.0}
    from linesam.factors.line_factor import odometry_factor, pose_prior, scan_factor
    for k, u, Q in rec.odometry:
        e = 2 * odometry_factor(X(k - 1), X(k), u, Q).error(v)
        out["odo_a" if k == a else "odo_seg" if k > a else "prefix"] += e
    if rec.prior is not None:
        out["prefix"] += 2 * pose_prior(X(0), *rec.prior).error(v)
    for k, ids, z, R in rec.scans:
        e = 2 * scan_factor(X(k), [L(j) for j in ids], z, rec.scan_covs.get(k, R)).error(v)
        out["scans_seg" if k >= a else "prefix"] += e
    return out


def _rotate(P: np.ndarray, c: np.ndarray, d: float) -> np.ndarray:
    Rm = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    out = P.copy()
    out[:, :2] = (P[:, :2] - c) @ Rm.T + c
    out[:, 2] = wrap_angle(P[:, 2] + d)
    return out


def _associate_segment(pre_lines: dict, seg: list, P: np.ndarray, ic_gate: float,
                       next_id: int, tids: list | None = None, labels: dict | None = None):
    """Nearest-neighbour association of the segment's scans (time order) at poses ``P``
    against the prefix lines and the lines started earlier in the segment (one measurement per
    line per scan, the closest first; beyond the gate: a new line). With the truth ids
    ``tids`` (per scan) and the lines' ``labels``: a wall's measurement goes to a line of its
    wall (any distance), an arc's only to an arc line (an oracle)."""
    lines = dict(pre_lines)
    labels = dict(labels or {})
    scans = []
    for s_i, (k, _, z, R) in enumerate(seg):
        ids_l = list(lines)
        m = len(z)
        D = _d2_to_lines(P[k], z, R, np.array([lines[j] for j in ids_l]).reshape(-1, 2))
        if tids is not None:
            lab = np.array([labels.get(j, -1) for j in ids_l])
            t = np.asarray(tids[s_i])
            same = lab[None, :] == t[:, None]
            D = np.where(same, D, np.inf)
            D = np.where(same & (t[:, None] != 5), np.minimum(D, 0.0), D)
        out = [ids_l[c] if c >= 0 else -1 for c in greedy_by_row(D, ic_gate)]
        for i in range(m):
            if out[i] < 0:
                out[i] = next_id
                lines[next_id] = g(P[k], z[i]).line
                if tids is not None:
                    labels[next_id] = int(tids[s_i][i])
                next_id += 1
        scans.append((k, out, z, R))
    return scans, lines


def _reassociated(pre, pre_lines, seg, P0, odo, hd, a, b, cfg, rounds, ic_gate, tids=None,
                  labels=None):
    """Prefix + segment record with the segment associated at ``P0`` and re-associated at each
    solve's optimum (``rounds`` solves)."""
    P = P0
    lines_pre = dict(pre_lines)
    next_id = max(pre_lines) + 1
    for _ in range(rounds):
        scans, lines = _associate_segment(lines_pre, seg, P, ic_gate, next_id, tids, labels)
        r = GraphRecord(pre.prior, odo, hd, pre.scans + scans, {}, dict(pre.scan_covs))
        first = {}
        for k, ids, z, _ in r.scans:
            for j, zz in zip(ids, z, strict=True):
                first.setdefault(j, (k, zz))
        r.first_seen = {j: first[j] for j in sorted(first)}
        _, v, _ = _solve(r, P, lines, b, cfg)
        P = poses_of(v, b)
        lines_pre = {j: v.atVector(L(j)) for j in pre_lines}
        lines = {j: v.atVector(L(j)) for j in r.first_seen}
    return r, P, lines


def run(seed: int, cond: str, cfg: ExperimentConfig, alias_deg: float, rounds: int
        ) -> list[dict]:
    scen = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
    ctx = context_of(scen)
    true = np.array([s.true_pose for s in scen.steps])
    sm = create("batch", cfg.backends.get("batch", {}), ctx)
    assert isinstance(sm, _LineSmoother)
    tid_of: dict[tuple, int] = {}
    orig = sm._associate

    def hooked(pred, P_pred, z, R, vals):
        ids, keep = orig(pred, P_pred, z, R, vals)
        for zz, t in zip(z[keep], hooked.tid[keep], strict=True):
            tid_of[(hooked.k, *zz.round(9))] = int(t)
        return ids, keep

    sm._associate = hooked
    for st in scen.steps:
        hooked.tid, hooked.k = st.measurements.truth_id, st.index
        sm.step(st)
    res = sm.result()
    n = sm.n_poses
    fin = res.smoothed_trajectory
    bcfg = sm.config
    new_gate = chi2.ppf(bcfg.association.new_landmark_probability, 2)
    ic_gate = chi2.ppf(bcfg.association.gate_probability, 2)
    limit = np.deg2rad(bcfg.realign_heading_std_deg)
    weak = [k for k, _, Q in sm.rec.odometry if np.sqrt(Q[2, 2]) > limit]
    frec = sm.final_record
    fvals = sm.final_values
    f_lines = {j: fvals.atVector(L(j)) for j in frec.first_seen}
    seg_err = lambda P, a, b: float(np.rad2deg(np.angle(np.mean(np.exp(  # noqa: E731
        1j * wrap_angle(P[a:b, 2] - true[a:b, 2]))))))
    odo = {k: (u, Q) for k, u, Q in sm.rec.odometry}
    rows = []
    # the prefix: the batch's final record before the first weak step, then each segment with
    # the association found at the truth's rotation (the past is right when a segment is judged)
    cur = _restrict(frec, weak[0]) if weak else frec
    cur_P = fin.copy()
    cur_lines = dict(f_lines)
    oracle = fin.copy()
    for a, b in zip(weak, [*weak[1:], n], strict=True):
        abs_err = seg_err(fin, a, b)
        u, Q = odo[a]
        row = {"seed": seed, "a": a, "b": b, "abs_deg": abs_err,
               "aliased": abs(abs_err) > alias_deg,
               "odo_sd_deg": float(np.rad2deg(np.sqrt(Q[2, 2]))),
               "odo_err_deg": float(np.rad2deg(wrap_angle(
                   u[2] - wrap_angle(true[a, 2] - true[a - 1, 2])))),
               "final_err_m": float(np.hypot(*(fin[-1, :2] - true[-1, :2])))}
        pre = _restrict(cur, a)
        if not pre.first_seen:
            rows.append(row)
            continue
        _, pv, pinfo = _solve(pre, cur_P, cur_lines, a, bcfg)
        pre_poses = poses_of(pv, a)
        pre_lines = {j: pv.atVector(L(j)) for j in pre.first_seen}
        row["prefix_chi2"] = 2 * pinfo["final_error"]
        seg_all = [s for s in sm.rec.scans if a <= s[0] < b]
        n_meas = sum(len(s[1]) for s in seg_all)
        odo_b = [o for o in sm.rec.odometry if o[0] < b]
        hd_b = [h for h in sm.rec.headings if h[0] < b]
        row["hyp"] = {}
        sols = {}
        cnt: dict[int, Counter] = {}
        for k, ids, z, _ in pre.scans:
            for j, zz in zip(ids, z, strict=True):
                cnt.setdefault(j, Counter())[tid_of.get((k, *zz.round(9)), -1)] += 1
        labels = {j: c.most_common(1)[0][0] for j, c in cnt.items()}
        seg_tids = [[tid_of.get((k, *zz.round(9)), -1) for zz in z] for k, _, z, _ in seg_all]
        for off in (-60, 0, 60, "oracle"):  # relative to the truth's rotation
            d = np.deg2rad((0 if off == "oracle" else off) - abs_err)
            P0 = fin[:b].copy()
            P0[:a] = pre_poses
            P0[a:b] = _rotate(fin[a:b], fin[a, :2], d)
            orc = off == "oracle"
            r, P, lines = _reassociated(pre, pre_lines, seg_all, P0, odo_b, hd_b, a, b, bcfg,
                                        rounds, ic_gate, seg_tids if orc else None,
                                        labels if orc else None)
            _, v, info = _solve(r, P, lines, b, bcfg)
            n_new = sum(1 for j, (k, _) in r.first_seen.items() if k >= a)
            chi = 2 * info["final_error"]
            tr = poses_of(v, b)
            row["hyp"][off] = {"chi2": chi, "cost": chi + new_gate * n_new, "new": n_new,
                               "n_meas": n_meas, **_parts(r, v, a),
                               "seg_err_m": float(T.position_rmse(tr[a:b], true[a:b])),
                               "seg_abs_deg": seg_err(tr, a, b)}
            sols[off] = (r, v, tr)
        rows.append(row)
        r, v, tr = sols[0]
        cur, cur_P = r, np.concatenate([tr, fin[b:]])
        cur_lines = {j: v.atVector(L(j)) for j in r.first_seen}
        oracle[:b] = tr
        row["oracle_ate_so_far"] = float(T.position_rmse(oracle[:b], true[:b]))
    for r in rows:
        r["batch_ate"] = float(T.position_rmse(fin, true))
        r["oracle_rot_ate"] = float(T.position_rmse(oracle, true))
    return rows
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--alias-deg", type=float, default=30.0)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--all", action="store_true", help="print every weak segment")
    ap.add_argument("--config", default=None)
    ap.add_argument("--out", default="/tmp/diag_alias.json")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    rows = []
    for seed in parse_seeds(a.seeds):
        seed_rows = run(seed, a.condition, cfg, a.alias_deg, a.rounds)
        rows += seed_rows
        for r in seed_rows:
            if not (a.all or r["aliased"]) or "hyp" not in r:
                continue
            h = r["hyp"]
            parts = [f"{off}: {h[off]['cost']:6.1f} (scans {h[off]['scans_seg']:5.1f} odo_a "
                     f"{h[off]['odo_a']:4.1f} new {h[off]['new']} abs "
                     f"{h[off]['seg_abs_deg']:+6.1f})" for off in (-60, 0, 60, "oracle")]
            margin = min(h[-60]["cost"], h[60]["cost"]) - h[0]["cost"]
            print(f"{seed:3d} seg {r['a']:2d}-{r['b']:2d} abs {r['abs_deg']:+6.1f} sd "
                  f"{r['odo_sd_deg']:4.1f} odo_err {r['odo_err_deg']:+6.1f} | "
                  + " | ".join(parts) + f" | alias - truth {margin:+6.1f} / oracle "
                  f"{min(h[-60]['cost'], h[60]['cost']) - h['oracle']['cost']:+6.1f}",
                  flush=True)
        if seed_rows:
            print(f"{seed:3d} batch ATE {seed_rows[0]['batch_ate']:.3f} with the truth's "
                  f"rotations {seed_rows[0]['oracle_rot_ate']:.3f}", flush=True)
    with open(a.out, "w") as f:
        json.dump(rows, f)


if __name__ == "__main__":
    main()
