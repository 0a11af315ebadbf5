"""Marina consistency measurements (run: python benchmarks/marina_consistency.py [--nav DIR]
[--walk W] [--scan-covariance 0|1] [--seed S] [--compare-seeds 0,1,2,3]).

On the simulated sonar (true poses and true walls known), with the marina step stream:

1. Odometry: the error of each step's dead-reckoned motion against DGPS (map frame), summed over
   N steps, against the modelled variance (DVL + ``position_walk_std``): their ratio per N, and
   the error's lag-1 autocorrelation (white noise: ratio flat in N, autocorrelation near 0).
2. Lines: each extracted line's error against its wall in the vehicle frame at the step's time
   (wall = nearest in the measured segment's neighbourhood, theta within 15 deg); per-line NEES
   under ``R_vehicle``; for two lines of one scan, the mean product of their errors (empirical
   cross-covariance) against ``R_joint``'s cross block, split by whether both lines are of one
   wall.
3. UKF against EKF on the same state: along the ekf run, its state is copied into a UKF before
   each step; the ratio of their pose standard deviations after predict and after the update
   with the ekf's own association, then the two back-ends' NEES per 100 steps and the steps
   where their associations differ.
4. ``--compare-seeds``: per sonar seed, mean NEES and SE(2)-aligned ATE of ekf, ukf, submap and
   isam2 (and isam2's final trajectory) for walk 0.075 without the scan covariance (the former
   defaults), walk 0.15 without and with it.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import tempfile
from pathlib import Path

import numpy as np

from linesam.association import LineHypothesiser
from linesam.backends import create
from linesam.backends.slam_association import associate_scan
from linesam.backends.slam_common import odometry_of, scan_covariance, vehicle_measurements
from linesam.backends.ukf_slam import LineUKF, UKFConfig
from linesam.datasets.marina.logs import PREFIX, load_logs
from linesam.datasets.marina.scenario import MarinaConfig, build_scenario
from linesam.datasets.marina.sonar_sim import SonarSimConfig, write_is_log
from linesam.datasets.marina.walls import load_walls
from linesam.evaluation.experiment import context_of
from linesam.geometry.lines import line_residual, line_through
from linesam.geometry.transforms import between, h, transform_point_to_vehicle
from linesam.metrics import trajectory as T


def odometry_check(scen) -> None:
    S = scen.steps
    tp = np.array([s.true_pose for s in S])
    u = np.array([s.odometry.delta for s in S[1:]])
    var = np.array([s.odometry.cov[0, 0] for s in S[1:]])
    e = between(tp[:-1], tp[1:])[:, :2] - u[:, :2]
    c, s = np.cos(tp[:-1, 2]), np.sin(tp[:-1, 2])
    em = np.stack([c * e[:, 0] - s * e[:, 1], s * e[:, 0] + c * e[:, 1]], axis=1)
    ce, cv = np.cumsum(em, axis=0), np.cumsum(var)
    print("1. odometry error summed over N steps / modelled variance:")
    for n in (1, 4, 32, 128):
        ratio = np.mean((ce[n:] - ce[:-n]) ** 2) / np.mean(cv[n:] - cv[:-n])
        print(f"   N={n:4d}: {ratio:.2f}")
    ac = [np.corrcoef(em[:-1, k], em[1:, k])[0, 1] for k in (0, 1)]
    print(f"   lag-1 autocorrelation x {ac[0]:.3f}, y {ac[1]:.3f}")


def _seg_dist(p, a, b) -> float:
    d = b - a
    t = np.clip((p - a) @ d / (d @ d), 0.0, 1.0)
    return float(np.hypot(*(p - (a + t * d))))


def line_errors(scen, walls):
    """Per step with lines: (errors (M, 2), wall index (M,) or -1, R (M, 2, 2), R_joint)."""
    wl = line_through(walls[:, 0], walls[:, 1])
    out = []
    for st in scen.steps:
        m = st.measurements
        if len(m) == 0:
            continue
        tl = h(st.true_pose, wl).line
        wv = transform_point_to_vehicle(st.true_pose[None, None, :], walls)
        err, wid = np.full((len(m), 2), np.nan), np.full(len(m), -1)
        for i, z in enumerate(m.z_vehicle):
            r, _ = line_residual(z[None], tl)
            mid = np.nanmean(m.segments_vehicle[i], axis=0)
            cand = np.flatnonzero(np.abs(r[:, 1]) < np.deg2rad(15.0))
            if len(cand) == 0 or not np.all(np.isfinite(mid)):
                continue
            d = [_seg_dist(mid, wv[k, 0], wv[k, 1]) for k in cand]
            if min(d) < 3.0:
                j = cand[int(np.argmin(d))]
                err[i], wid[i] = r[j], j
        out.append((err, wid, m.R_vehicle, m.R_joint))
    return out


def line_check(scen, walls) -> None:
    E = line_errors(scen, walls)
    e = np.concatenate([x[0] for x in E])
    R = np.concatenate([x[2] for x in E])
    ok = np.all(np.isfinite(e), axis=1)
    d2 = np.einsum("ni,nij,nj->n", e[ok], np.linalg.inv(R[ok]), e[ok])
    print(f"2. lines: {ok.sum()} of {len(e)} matched to a wall; rms error rho "
          f"{np.sqrt(np.mean(e[ok, 0] ** 2)):.3f} m, theta "
          f"{np.rad2deg(np.sqrt(np.mean(e[ok, 1] ** 2))):.2f} deg; modelled sd rho "
          f"{np.sqrt(R[ok, 0, 0].mean()):.3f} m, theta "
          f"{np.rad2deg(np.sqrt(R[ok, 1, 1].mean())):.2f} deg; per-line NEES {d2.mean():.2f} "
          "(2 expected)")
    if E[0][3] is None:
        print("   (no R_joint: scan_covariance is off)")
        return
    rows: dict[bool, list] = {True: [], False: []}
    for err, wid, _, Rj in E:
        idx = np.flatnonzero(np.all(np.isfinite(err), axis=1))
        for a, i in enumerate(idx):
            for j in idx[a + 1:]:
                rows[bool(wid[i] == wid[j])].append(
                    (err[i, 0] * err[j, 0], Rj[2 * i, 2 * j],
                     err[i, 1] * err[j, 1], Rj[2 * i + 1, 2 * j + 1]))
    for same, r in rows.items():
        if not r:
            continue
        a = np.array(r)
        se = a.std(axis=0) / np.sqrt(len(a))
        print(f"   pairs of one scan, {'same wall' if same else 'different walls'} ({len(a)}): "
              f"rho cross-cov {a[:, 0].mean():.3f} +- {se[0]:.3f} m^2 (modelled "
              f"{a[:, 1].mean():.3f}), theta {a[:, 2].mean():.2e} +- {se[2]:.1e} rad^2 "
              f"(modelled {a[:, 3].mean():.2e})")


def ukf_ekf_check(scen) -> None:
    ekf = create("ekf", {}, context_of(scen))
    rp, ru = [], []
    for st in scen.steps:
        f = ekf.filter
        if st.odometry is not None and f.n_lines:
            u = LineUKF(f.x[:3], f.P[:3, :3], UKFConfig())
            u.x, u.P = f.x.copy(), f.P.copy()
            e = copy.deepcopy(f)
            u.predict(*odometry_of(st), st.index)
            e.predict(*odometry_of(st), st.index)
            rp.append(np.sqrt(np.diag(u.P[:3, :3]) / np.diag(e.P[:3, :3])))
            z, R = vehicle_measurements(st)
            if len(z):
                cfg = ekf.config.association
                hyp = LineHypothesiser(cfg.gate_probability, cfg.new_landmark_probability
                                       ).hypothesise(e.x, e.P, z, R, scan_covariance(st))
                pairs = associate_scan(hyp, cfg, float(e.P[2, 2])).pairs
                if pairs:
                    e.update(pairs, hyp, st.index)
                    u.update(pairs, hyp, st.index)
                    ru.append(np.sqrt(np.diag(u.P[:3, :3]) / np.diag(e.P[:3, :3])))
        ekf.step(st)
    for what, r in (("predict", np.array(rp)), ("update", np.array(ru))):
        print(f"3. same state, after {what}: UKF/EKF pose sd ratio (x, y, psi) mean "
              f"{r.mean(0).round(4)}, min {r.min(0).round(4)}, max {r.max(0).round(4)}")
    runs = {}
    for b in ("ekf", "ukf"):
        est = create(b, {}, context_of(scen))
        nees, assign = [], []
        for st in scen.steps:
            est.step(st)
            x = est.estimate()
            nees.append(T.nees(x.pose, x.pose_cov, st.true_pose))
            la = est.assignment
            assign.append(None if la is None else (tuple(la.landmark), tuple(la.new)))
        runs[b] = (np.array(nees), assign)
    diff = [k for k, (a, b) in enumerate(zip(runs["ekf"][1], runs["ukf"][1], strict=True))
            if a != b]
    print(f"   mean NEES ekf {runs['ekf'][0].mean():.2f}, ukf {runs['ukf'][0].mean():.2f}; "
          f"associations differ at {len(diff)} steps, first {diff[:5]}")
    print("   NEES per 100 steps (ekf / ukf): " + ", ".join(
        f"{k}: {runs['ekf'][0][k:k + 100].mean():.1f}/{runs['ukf'][0][k:k + 100].mean():.1f}"
        for k in range(0, len(scen.steps), 100)))


def compare_seeds(logs, walls, seeds) -> None:
    base = MarinaConfig()
    print("4. seed | walk | scan cov | NEES / aligned ATE (m) per back-end (isam2: + final)")
    for seed in seeds:
        with tempfile.TemporaryDirectory() as tmp:
            path = Path(tmp) / f"{PREFIX}IS.log"
            write_is_log(logs, walls, path, base.mounting, SonarSimConfig(seed=seed))
            for walk, on in ((0.075, False), (0.15, False), (0.15, True)):
                cfg = dataclasses.replace(base, scan_covariance=on, mounting=dataclasses.replace(
                    base.mounting, position_walk_std=walk))
                scen, _ = build_scenario(logs, path, cfg, walls)
                ref = np.array([s.true_pose[:2] for s in scen.steps])
                cells = []
                for b in ("ekf", "ukf", "submap", "isam2"):
                    est = create(b, {}, context_of(scen))
                    nees, xy = [], []
                    for st in scen.steps:
                        est.step(st)
                        x = est.estimate()
                        nees.append(T.nees(x.pose, x.pose_cov, st.true_pose))
                        xy.append(x.pose[:2])
                    cell = (f"{b} {np.mean(nees):.2f} / "
                            f"{T.position_rmse(T.se2_align(np.array(xy), ref)[0], ref):.2f}")
                    final = est.result().smoothed_trajectory
                    if final is not None:
                        cell += f" / {T.position_rmse(T.se2_align(final[:, :2], ref)[0], ref):.2f}"
                    cells.append(cell)
                print(f"   {seed} | {walk} | {int(on)} | " + " | ".join(cells), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nav", default="/work/shared/datasets/stpere-marina")
    ap.add_argument("--walk", type=float, default=None, help="position_walk_std (default: "
                    "the configuration's)")
    ap.add_argument("--scan-covariance", type=int, choices=(0, 1), default=None)
    ap.add_argument("--seed", type=int, default=0, help="sonar simulation seed")
    ap.add_argument("--compare-seeds", default=None, help="comma-separated sonar seeds: only "
                    "measurement 4")
    args = ap.parse_args()
    logs = load_logs(Path(args.nav))
    walls = load_walls()
    if args.compare_seeds:
        compare_seeds(logs, walls, [int(s) for s in args.compare_seeds.split(",")])
        return
    cfg = MarinaConfig()
    if args.walk is not None:
        cfg = dataclasses.replace(cfg, mounting=dataclasses.replace(
            cfg.mounting, position_walk_std=args.walk))
    if args.scan_covariance is not None:
        cfg = dataclasses.replace(cfg, scan_covariance=bool(args.scan_covariance))
    print(f"position_walk_std {cfg.mounting.position_walk_std}, scan_covariance "
          f"{cfg.scan_covariance}, sonar seed {args.seed}")
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / f"{PREFIX}IS.log"
        write_is_log(logs, walls, path, cfg.mounting, SonarSimConfig(seed=args.seed))
        scen, _ = build_scenario(logs, path, cfg, walls)
    odometry_check(scen)
    line_check(scen, walls)
    ukf_ekf_check(scen)


if __name__ == "__main__":
    main()
