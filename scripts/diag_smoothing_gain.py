"""Diagnostics (read-only): why the smoothed trajectory gains little over the EKF on ``--preset
slam``. Per seed and condition: online EKF ATE, final (smoothed) iSAM2 / batch ATE, their split
into a rigid SE(2) part (the best rigid alignment of the whole trajectory onto the truth) and the
time-varying rest, wrong associations by the simulator's truth ids, and the batch re-solved
without the wrongly associated measurements (an oracle: what the smoother would give with the
online associations minus their mistakes).

    .venv/bin/python scripts/diag_smoothing_gain.py --seeds 0-9 --out /tmp/diag.json
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

import gtsam
import numpy as np

from linesam.backends import create
from linesam.backends.smoothers import optimize, pose_marginals_map_frame
from linesam.backends.smoothers.online import _LineSmoother
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.factors.graph import GraphRecord, L, X, build_graph, poses_of
from linesam.metrics import trajectory as T
from linesam.report.outputs import parse_seeds


def _initial_values(sm, rec: GraphRecord) -> gtsam.Values:
    """The smoother's online estimate of every pose and of the lines ``rec`` still observes
    (a line that lost all its measurements is left out)."""
    init = sm.solver.values()
    used = {j for _, ids, _, _ in rec.scans for j in ids}
    vals = gtsam.Values()
    for k in range(sm.n_poses):
        vals.insert(X(k), init.atPose2(X(k)))
    for j in used:
        vals.insert(L(j), init.atVector(L(j)))
    return vals


def rigid_split(est: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """(ATE, ATE after the best rigid SE(2) alignment of positions) [m]."""
    full = T.position_rmse(est, true)
    aligned, _, _ = T.se2_align(est[:, :2], true[:, :2])
    return full, T.position_rmse(aligned, true)


def wrong_assoc(records: list[tuple[np.ndarray, np.ndarray]]) -> dict:
    """records: per step (truth ids of the kept measurements, their line index). A line's label
    is the majority truth id of its measurements; a measurement is wrong when its truth id is not
    its line's label."""
    by_line: dict[int, Counter] = {}
    for tid, lid in records:
        for t, j in zip(tid, lid, strict=True):
            by_line.setdefault(int(j), Counter())[int(t)] += 1
    label = {j: c.most_common(1)[0][0] for j, c in by_line.items()}
    wrong, total, wrong_steps = 0, 0, []
    for k, (tid, lid) in enumerate(records):
        w = sum(int(t) != label[int(j)] for t, j in zip(tid, lid, strict=True))
        wrong += w
        total += len(tid)
        if w:
            wrong_steps.append(k)
    # landmarks split over several lines (walls only: the arc is legitimately several)
    lines_per_lm = Counter(label.values())
    return {"wrong": wrong, "total": total, "wrong_steps": wrong_steps,
            "lines_per_landmark": {str(t): n for t, n in sorted(lines_per_lm.items())}}


def run(seed: int, cond: str, cfg: ExperimentConfig) -> dict:
    scen = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
    ctx = context_of(scen)
    true = np.array([s.true_pose for s in scen.steps])
    out: dict = {"seed": seed, "condition": cond}

    ekf = create("ekf", cfg.backends.get("ekf", {}), ctx)
    ekf_rec, online_ekf, ekf_cov = [], [], []
    for st in scen.steps:
        n_before = ekf.filter.n_lines
        ekf.step(st)
        e = ekf.estimate()
        online_ekf.append(e.pose)
        ekf_cov.append(e.pose_cov)
        la = ekf.assignment
        tid = st.measurements.truth_id
        if la is not None:
            assigned, new = la.landmark, la.new
            lid = np.where(assigned >= 0, assigned, -1)
            newidx = n_before + np.cumsum(new) - 1
            lid = np.where(new, newidx, lid)
            keep = (assigned >= 0) | new
            ekf_rec.append((tid[keep], lid[keep]))
    online_ekf = np.array(online_ekf)

    sm = create("batch", cfg.backends.get("batch", {}), ctx)
    assert isinstance(sm, _LineSmoother)
    sm_rec = []
    orig = sm._associate

    def hooked(pred, P_pred, z, R, vals, _st=None):
        ids, keep = orig(pred, P_pred, z, R, vals)
        sm_rec.append((hooked.tid[keep], np.asarray(ids, int)))
        return ids, keep

    sm._associate = hooked
    online_sm = []
    for st in scen.steps:
        hooked.tid = st.measurements.truth_id
        sm.step(st)
        online_sm.append(sm.estimate().pose)
    online_sm = np.array(online_sm)
    isam_final = sm.smoothed_isam2()
    res = sm.result()
    batch_final = res.smoothed_trajectory
    batch_cov = res.smoothed_covariances

    for name, tr in (("ekf_online", online_ekf), ("isam2_online", online_sm),
                     ("isam2_final", isam_final), ("batch_final", batch_final)):
        full, aligned = rigid_split(tr, true)
        out[name] = {"ate": full, "ate_aligned": aligned,
                     "rigid": float(np.sqrt(max(full**2 - aligned**2, 0.0))),
                     "ate_heading_deg": float(np.rad2deg(T.ate(tr, true)[1])),
                     "err_first_half": T.position_rmse(tr[:25], true[:25]),
                     "err_second_half": T.position_rmse(tr[25:], true[25:])}
    # the error each estimator's own covariance predicts (consistent estimators: E[ATE^2])
    out["pred_ate_ekf"] = float(np.sqrt(np.mean([np.trace(c[:2, :2]) for c in ekf_cov])))
    if batch_cov is not None:
        out["pred_ate_batch"] = float(np.sqrt(np.mean([np.trace(c[:2, :2])
                                                       for c in batch_cov])))
    # return-to-origin jumps: heading noise of their odometry [deg] and its std
    jumps = []
    for k in range(1, len(true)):
        if np.allclose(true[k, :2], 0.0) and scen.steps[k].odometry is not None:
            from linesam.geometry.transforms import between
            d = between(true[k - 1], true[k])
            o = scen.steps[k].odometry
            noise = float(np.rad2deg(np.angle(np.exp(1j * (o.delta[2] - d[2])))))
            jumps.append((k, noise, float(np.rad2deg(np.sqrt(o.cov[2, 2])))))
    out["jumps"] = jumps
    out["ekf_nees"] = float(np.mean([T.nees(p, c, t) for p, c, t in
                                     zip(online_ekf, ekf_cov, true, strict=True)]))
    if batch_cov is not None:
        out["batch_nees"] = float(np.mean([T.nees(p, c, t) for p, c, t in
                                           zip(batch_final, batch_cov, true, strict=True)]))
    # the batch's final (re-associated) graph judged by the truth ids of its measurements
    tid_of = {}
    s_i = 0
    for tid, lid in sm_rec:
        if len(lid):
            k, _, zk, _ = sm.rec.scans[s_i]
            for t, zz in zip(tid, zk, strict=True):
                tid_of[(k, *zz.round(9))] = int(t)
            s_i += 1
    fin = [(np.array([tid_of[(k, *zz.round(9))] for zz in zk]), np.asarray(ids))
           for k, ids, zk, _ in sm.final_record.scans]
    out["assoc_batch_final"] = wrong_assoc(fin)
    out["batch_diag"] = {k: v for k, v in res.diagnostics.items() if "reassoc" in k}
    out["assoc_ekf"] = wrong_assoc(ekf_rec)
    out["assoc_smoother"] = wrong_assoc(sm_rec)

    # oracle: the batch graph without the wrongly associated measurements
    rec = sm.rec
    label: dict[int, int] = {}
    cnt: dict[int, Counter] = {}
    for tid, lid in sm_rec:
        for t, j in zip(tid, lid, strict=True):
            cnt.setdefault(int(j), Counter())[int(t)] += 1
    label = {j: c.most_common(1)[0][0] for j, c in cnt.items()}
    scan_tids = {}
    i_scan = 0
    for tid, lid in sm_rec:
        if len(lid):
            scan_tids[i_scan] = tid
            i_scan += 1
    clean = GraphRecord(rec.prior, rec.odometry, rec.headings, [], rec.first_seen, {})
    removed = 0
    for s, (k, ids, zk, Rk) in enumerate(rec.scans):
        tid = scan_tids[s]
        ok = np.array([int(t) == label[int(j)] for t, j in zip(tid, ids, strict=True)])
        removed += int((~ok).sum())
        if ok.any():
            clean.scans.append((k, [j for j, o in zip(ids, ok, strict=True) if o], zk[ok],
                                Rk[ok]))
    if removed:
        graph = build_graph(clean)
        v, _ = optimize(graph, _initial_values(sm, clean), sm.config)
        tr = poses_of(v, sm.n_poses)
        full, aligned = rigid_split(tr, true)
        out["batch_clean"] = {"ate": full, "ate_aligned": aligned, "removed": removed}
        try:
            marg = gtsam.Marginals(graph, v)
            covs = pose_marginals_map_frame(
                np.stack([marg.marginalCovariance(X(k)) for k in range(sm.n_poses)]), tr)
            out["batch_clean"]["nees"] = float(np.mean(
                [T.nees(p, c, t) for p, c, t in zip(tr, covs, true, strict=True)]))
        except RuntimeError:
            pass
    else:
        out["batch_clean"] = {"ate": out["batch_final"]["ate"],
                              "ate_aligned": out["batch_final"]["ate_aligned"], "removed": 0}
    # oracle 2: wrong measurements removed and the lines of one wall merged (truth labels)
    canon: dict[int, int] = {}
    for j in sorted(label):
        t = label[j]
        canon[j] = next(i for i in sorted(label) if label[i] == t) if 1 <= t <= 4 else j
    merged = GraphRecord(rec.prior, rec.odometry, rec.headings, [], rec.first_seen, {})
    for (k, ids, zk, Rk) in clean.scans:
        ids2 = [canon[j] for j in ids]
        if len(set(ids2)) < len(ids2):  # two measurements of one wall in a scan: keep the first
            first = [ids2.index(j) == n for n, j in enumerate(ids2)]
            ids2 = [j for j, f in zip(ids2, first, strict=True) if f]
            zk, Rk = zk[np.array(first)], Rk[np.array(first)]
        merged.scans.append((k, ids2, zk, Rk))
    out["n_merged"] = int(sum(canon[j] != j for j in canon))
    graph = build_graph(merged)
    v, _ = optimize(graph, _initial_values(sm, merged), sm.config)
    tr = poses_of(v, sm.n_poses)
    out["batch_merged"] = {"ate": T.position_rmse(tr, true)}
    # per-step errors for later plots
    out["per_step"] = {
        "ekf": np.hypot(*(online_ekf[:, :2] - true[:, :2]).T).round(4).tolist(),
        "batch": np.hypot(*(batch_final[:, :2] - true[:, :2]).T).round(4).tolist(),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", default="0-9")
    ap.add_argument("--conditions", default="slam,slam_no_arc,nonlinear")
    ap.add_argument("--config", default=None, help="TOML (backends sections)")
    ap.add_argument("--out", default="/tmp/diag_smoothing_gain.json")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    rows = []
    for seed in parse_seeds(a.seeds):
        for cond in a.conditions.split(","):
            r = run(seed, cond, cfg)
            rows.append(r)
            print(f"{seed:3d} {cond:12s} ekf {r['ekf_online']['ate']:.3f} "
                  f"(rigid {r['ekf_online']['rigid']:.3f}) batch {r['batch_final']['ate']:.3f} "
                  f"(rigid {r['batch_final']['rigid']:.3f}) ratio "
                  f"{r['batch_final']['ate'] / r['ekf_online']['ate']:.2f} "
                  f"wrong ekf {r['assoc_ekf']['wrong']}/{r['assoc_ekf']['total']} "
                  f"sm {r['assoc_smoother']['wrong']}/{r['assoc_smoother']['total']} "
                  f"final {r['assoc_batch_final']['wrong']}/{r['assoc_batch_final']['total']} "
                  f"{r['assoc_batch_final']['lines_per_landmark']} "
                  f"clean {r['batch_clean']['ate']:.3f} merged {r['batch_merged']['ate']:.3f} "
                  f"(n {r['n_merged']}) nees e/b {r['ekf_nees']:.1f}/"
                  f"{r.get('batch_nees', float('nan')):.1f}", flush=True)
    with open(a.out, "w") as f:
        json.dump(rows, f)


if __name__ == "__main__":
    main()
