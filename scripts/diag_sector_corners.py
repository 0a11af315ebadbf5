"""Where the voting front-end's ghost lines come from on the marina (issue 28): which returns
vote a line that represents no wall. Tuning sonar seeds only (>= 100000).

One closed loop per policy (:func:`linesam.evaluation.attention.marina_closed_loop`, EKF) with
the voting extractor recording, per extracted line, the buffered returns that voted for it
(:attr:`linesam.frontend.msis.VotingExtractor.last_voters`). Each voter is traced back to the
simulated echo: its TRUE point (the beam's true sonar pose, its transducer angle, its range)
and the wall it hit (the closest wall segment within ``--wall-tol`` m; else "none", a noise or
spurious return). Per line:

* ghost: the measurement, put in the map frame with the true pose, represents no wall (d_h
  <= 1 m and extents overlapping, as scripts/diag_sector_mission.py);
* walls: the voters' walls; a *multi-wall* line has a second wall with at least
  ``--second-share`` of its voters (a line spanning two walls: a corner line);
* passes: the head sweeps (between reversals of the head) its voters come from, and for a
  multi-wall line whether the two walls' voters share a sweep;
* registration: each voter's point in the extraction's dead-reckoned vehicle frame minus its
  true point in the true vehicle frame, projected on the line's normal: its spread over the
  voters (several passes registered by dead reckoning);
* straightness: the voters' beam-centre points' distances to the line [m] (the voting accepts
  a return anywhere across its beam aperture) and the voters' total-least-squares fit residual
  [m], per wall.

    python scripts/diag_sector_corners.py --nav NAV --seeds 100000 --policies continuous,plan
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path
from typing import ClassVar

import numpy as np

import linesam.datasets.marina.sector_sim as sector_sim
from linesam.config import parse_seeds
from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.scenario import sonar_pose
from linesam.datasets.marina.sonar_sim import beam_poses
from linesam.datasets.marina.walls import load_walls
from linesam.evaluation.attention import MarinaAttention, marina_closed_loop
from linesam.evaluation.seed_roles import TUNING, in_spans
from linesam.frontend.msis import Returns, VotingExtractor
from linesam.geometry.angles import angle_diff
from linesam.geometry.transforms import transform_point_to_map, transform_point_to_vehicle
from linesam.metrics import trajectory as T
from linesam.metrics.maps import EvaluationConfig, associate, overlaps, score_map

EVAL = EvaluationConfig(local_dh=True)


class Recording(VotingExtractor):
    """The voting extractor, keeping per extraction the buffer, the voters of each line and the
    vehicle pose, and per beam time the head sweep it belongs to."""

    records: ClassVar[list] = []

    max_fit_angle: float | None = None
    max_bend: float | None = None

    def __init__(self, cfg) -> None:
        if Recording.max_fit_angle is not None:
            cfg = dataclasses.replace(cfg, max_fit_angle_deg=Recording.max_fit_angle)
        if Recording.max_bend is not None:
            cfg = dataclasses.replace(cfg, max_bend_deg=Recording.max_bend)
        super().__init__(cfg)
        Recording.records = []
        self.sweep_t: list[np.ndarray] = []
        self.sweep_id: list[np.ndarray] = []
        self._sweep = 0
        self._dir = 0.0
        self._prev: float | None = None

    def add_beams(self, sonar_poses, angles, times, beam_idx, ranges, intensity) -> None:
        prev = self._prev if self._prev is not None else float(angles[0])
        d = angle_diff(angles, np.r_[prev, angles[:-1]])
        ids = np.empty(len(angles), np.int64)
        for i, di in enumerate(d):
            s = float(np.sign(di))
            if s != 0 and self._dir != 0 and s != self._dir:
                self._sweep += 1
            if s != 0:
                self._dir = s
            ids[i] = self._sweep
        self._prev = float(angles[-1])
        self.sweep_t.append(np.asarray(times, float))
        self.sweep_id.append(ids)
        super().add_beams(sonar_poses, angles, times, beam_idx, ranges, intensity)

    def extract(self, vehicle_pose):
        buf = self.buffer.take(np.arange(len(self.buffer)))
        out = super().extract(vehicle_pose)
        Recording.records.append((buf, [v.copy() for v in self.last_voters],
                                  np.array(vehicle_pose, float), self, out.votes.copy()))
        return out


def seg_dist(p: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """(K, W) distances of points (K, 2) to wall segments (W, 2, 2)."""
    a, b = walls[None, :, 0], walls[None, :, 1]
    ab = b - a
    t = np.clip(np.einsum("kwi,kwi->kw", p[:, None] - a, ab) / np.einsum("kwi,kwi->kw", ab,
                                                                          ab), 0, 1)
    q = a + t[..., None] * ab
    return np.linalg.norm(p[:, None] - q, axis=-1)


def analyse(policy: str, seed: int, cfg: MarinaAttention, logs, walls, a) -> list[dict]:
    c0 = time.process_time()
    run, scen = marina_closed_loop(cfg, policy, seed, logs, walls)
    cpu = time.process_time() - c0
    recs = Recording.records
    ext = recs[0][3]
    sw_t, sw_id = np.concatenate(ext.sweep_t), np.concatenate(ext.sweep_id)
    order = np.argsort(sw_t)
    sw_t, sw_id = sw_t[order], sw_id[order]
    m = sector_sim.MarinaConfig().mounting
    from linesam.datasets.marina.navigation import Heading, dead_reckoning, dgps_ground_truth

    gt, head = dgps_ground_truth(logs), Heading(logs, m)
    t0 = max(logs.dvl["time"][0], logs.mti["time"][0], gt.time[0])
    start = np.r_[gt.at(np.array([t0]))[0], head.at(np.array([t0]))[0]]
    dr = dead_reckoning(logs, m, start[:2], t0)
    rows = []
    for k, st in enumerate(run.steps):
        buf, voters, vpose, _, votes = recs[k]
        dominant: list[int] = []
        ms = st.measurements
        if len(ms.z_vehicle) == 0:
            continue
        assert len(voters) == len(ms.z_vehicle)
        seg_map = transform_point_to_map(st.true_pose, ms.segments_vehicle)
        _, _, D = associate(ms.z_map, scen.truth, EVAL.h, EVAL.local_dh)
        rep = ((D <= EVAL.match_threshold) & overlaps(ms.z_map, seg_map, scen.truth,
                                                       EVAL.overlap_tolerance, EVAL.h)).any(1)
        for i, v in enumerate(voters):
            r: Returns = buf.take(v)
            dr_sonar = sonar_pose(dr.at(r.t), m)
            ang = r.b - dr_sonar[:, 2]
            tp = beam_poses(logs, r.t, m)
            tb = tp[:, 2] + ang
            p_true = tp[:, :2] + r.r[:, None] * np.c_[np.cos(tb), np.sin(tb)]
            p_dr = r.o + r.r[:, None] * np.c_[np.cos(r.b), np.sin(r.b)]
            dist = seg_dist(p_true, walls)
            j = np.argmin(dist, axis=1)
            wall = np.where(dist[np.arange(len(j)), j] <= a.wall_tol, j, -1)
            ids, cnt = np.unique(wall, return_counts=True)
            o = np.argsort(-cnt)
            ids, cnt = ids[o], cnt[o]
            share = cnt / cnt.sum()
            hit = ids >= 0
            w_ids, w_share = ids[hit], share[hit]
            multi = len(w_ids) >= 2 and w_share[1] >= a.second_share
            z = ms.z_vehicle[i]
            nrm = np.array([np.cos(z[1]), np.sin(z[1])])
            q_dr = transform_point_to_vehicle(vpose, p_dr)  # the extraction's DR frame
            q_true = transform_point_to_vehicle(st.true_pose, p_true)
            resid = q_dr @ nrm - z[0]  # beam-centre distance to the line
            reg = (q_dr - q_true) @ nrm
            sweeps = np.searchsorted(sw_t, r.t)
            sid = sw_id[np.clip(sweeps, 0, len(sw_id) - 1)]
            dom = int(w_ids[0]) if len(w_ids) else -1
            row = {"step": k, "ghost": bool(~rep[i]), "n": len(v), "multi": bool(multi),
                   "order": i, "votes": int(votes[i]), "dominant_done": dom in dominant,
                   "none_share": float(share[ids == -1].sum()),
                   "top_share": float(w_share[0]) if len(w_share) else 0.0,
                   "n_sweeps": len(np.unique(sid)),
                   "reg_spread": float(np.ptp(reg)), "reg_sd": float(np.std(reg)),
                   "resid_abs_p90": float(np.quantile(np.abs(resid), 0.9)),
                   "length": float(np.linalg.norm(np.diff(ms.segments_vehicle[i], axis=0))),
                   "range": float(np.median(r.r))}
            dominant.append(dom)
            if dom >= 0:  # the line and its voters' TLS fit against the dominant wall
                dw = walls[dom, 1] - walls[dom, 0]
                th_w = np.arctan2(dw[0], -dw[1])
                row["ang_err_deg"] = float(np.rad2deg(abs(angle_diff(2 * ms.z_map[i, 1],
                                                                     2 * th_w)) / 2))
                pm = transform_point_to_map(st.true_pose, q_dr)  # voters, DR-registered
                c = pm - pm.mean(axis=0)
                _, vec = np.linalg.eigh(c.T @ c)
                th_t = np.arctan2(vec[1, 0], vec[0, 0])
                row["tls_ang_err_deg"] = float(np.rad2deg(abs(angle_diff(2 * th_t,
                                                                         2 * th_w)) / 2))
                row["line_vs_tls_deg"] = float(np.rad2deg(abs(angle_diff(2 * ms.z_map[i, 1],
                                                                         2 * th_t)) / 2))
                nw = np.array([np.cos(th_w), np.sin(th_w)])
                mid = seg_map[i].mean(axis=0)
                row["mid_off_m"] = float(abs((mid - walls[dom, 0]) @ nw))
            # the two largest sweeps' own TLS lines: angle between them [deg], normal offset [m]
            us, uc = np.unique(sid, return_counts=True)
            if len(us) >= 2:
                big = us[np.argsort(-uc)[:2]]
                f = [tls_fit(q_dr[sid == b_]) for b_ in big]
                if all(x is not None for x in f):
                    row["sweeps_ang_deg"] = float(np.rad2deg(abs(angle_diff(2 * f[0][1],
                                                                            2 * f[1][1])) / 2))
                    row["sweeps_off_m"] = float(abs((f[1][0] - f[0][0]) @ nrm))
            row["bend_z"], row["bend_deg"] = bend(q_dr, nrm)
            if multi:
                wa, wb = int(w_ids[0]), int(w_ids[1])
                da, db = walls[wa, 1] - walls[wa, 0], walls[wb, 1] - walls[wb, 0]
                cross = abs(float(np.arctan2(da[0] * db[1] - da[1] * db[0], da @ db)))
                row["walls_angle_deg"] = float(np.rad2deg(min(cross, np.pi - cross)))
                ends = np.linalg.norm(walls[wa][:, None] - walls[wb][None], axis=-1).min()
                row["walls_end_gap_m"] = float(ends)
                sa, sb = set(sid[wall == wa]), set(sid[wall == wb])
                row["same_sweep"] = bool(sa & sb)
                # the straight-run residual: a TLS line fitted to each wall's voters alone vs
                # to both; and the line's angle against each wall
                th_line = float(angle_diff(ms.z_map[i, 1], 0.0))
                wl = []
                for w in (wa, wb):
                    dw = walls[w, 1] - walls[w, 0]
                    wl.append(float(np.rad2deg(abs(angle_diff(2 * th_line,
                                                              2 * np.arctan2(dw[0], -dw[1])))
                                               / 2)))
                row["line_vs_walls_deg"] = wl
                row["resid_by_wall"] = [float(np.sqrt(np.mean(resid[wall == w] ** 2)))
                                        for w in (wa, wb)]
                row["tls_rms_both"] = tls_rms(q_dr[(wall == wa) | (wall == wb)])
                row["tls_rms_each"] = [tls_rms(q_dr[wall == w]) for w in (wa, wb)]
            rows.append(row)
    final = run.estimates[-1]
    sc = score_map(final.map.lines, scen.truth, set(), EVAL, final.map.extents)
    ate = T.ate(np.array([e.pose for e in run.estimates]),
                np.array([st.true_pose for st in run.steps]))[0]
    print(f"# {policy} seed {seed}: {len(run.steps)} steps, {cpu:.0f} s CPU; final map: walls "
          f"{len(sc.represented)}, ghosts {sum(x == 'ghost' for x in sc.status)}, ATE "
          f"(unaligned) {ate:.3f} m", flush=True)
    return rows


def tls_fit(p: np.ndarray):
    """(centroid, direction angle [rad]) of a TLS line through points (K >= 3, 2)."""
    if len(p) < 3:
        return None
    c = p - p.mean(axis=0)
    _, vec = np.linalg.eigh(c.T @ c)
    return p.mean(axis=0), float(np.arctan2(vec[1, 1], vec[0, 1]))


def bend(p: np.ndarray, nrm: np.ndarray) -> tuple[float, float]:
    """The voters as one straight run: the points ordered along the line, split at the median,
    a TLS line per half; their angle difference [deg] and that over its standard error (each
    half's angle sd from its own residuals: sd_perp sqrt(12 / n) / length)."""
    d = np.array([-nrm[1], nrm[0]])
    s = p @ d
    o = np.argsort(s)
    halves = [p[o[: len(o) // 2]], p[o[len(o) // 2:]]]
    th, var = [], []
    for hp in halves:
        f = tls_fit(hp)
        if f is None:
            return float("nan"), float("nan")
        c = hp - f[0]
        u = np.array([np.cos(f[1]), np.sin(f[1])])
        res = c @ np.array([-u[1], u[0]])
        length = max(float(np.ptp(c @ u)), 1e-3)
        th.append(f[1])
        var.append(max(float(np.var(res)), 0.05**2) * 12 / len(hp) / length**2)
    dth = abs(float(angle_diff(2 * th[0], 2 * th[1]))) / 2
    return float(dth / np.sqrt(sum(var))), float(np.rad2deg(dth))


def tls_rms(p: np.ndarray) -> float:
    """RMS orthogonal residual of a total-least-squares line through points (K, 2) [m]."""
    if len(p) < 3:
        return float("nan")
    c = p - p.mean(axis=0)
    return float(np.sqrt(np.linalg.eigvalsh(c.T @ c / len(p))[0]))


def q(x, p=(0.1, 0.5, 0.9)) -> str:
    x = np.asarray([v for v in x if np.isfinite(v)], float)
    if len(x) == 0:
        return "-"
    return "/".join(f"{v:.2f}" for v in np.quantile(x, p))


def summary(policy: str, rows: list[dict]) -> None:
    n = len(rows)
    g = [r for r in rows if r["ghost"]]
    ok = [r for r in rows if not r["ghost"]]
    print(f"{policy}: lines {n}, ghosts {len(g)} ({len(g) / max(n, 1):.1%})")
    for name, sel in (("good", ok), ("ghost", g)):
        if not sel:
            continue
        mu = [r for r in sel if r["multi"]]
        print(f"  {name:5s} n {len(sel):5d}  multi-wall {len(mu):4d} ({len(mu) / len(sel):.0%})"
              f"  mostly-noise (none share > 0.5) {sum(r['none_share'] > 0.5 for r in sel):4d}"
              f"  top-wall share p10/50/90 {q([r['top_share'] for r in sel])}"
              f"  sweeps {q([r['n_sweeps'] for r in sel])}"
              f"  reg spread [m] {q([r['reg_spread'] for r in sel])}"
              f"  |resid| p90 [m] {q([r['resid_abs_p90'] for r in sel])}"
              f"  length [m] {q([r['length'] for r in sel])}"
              f"  range [m] {q([r['range'] for r in sel])}")
        print(f"        extraction order 0 {sum(r['order'] == 0 for r in sel)}, dominant wall "
              f"already extracted this step {sum(r['dominant_done'] for r in sel)}, votes "
              f"{q([r['votes'] for r in sel])}")
        print(f"        vs dominant wall: line angle err [deg] "
              f"{q([r.get('ang_err_deg', np.nan) for r in sel])}  voters' TLS angle err "
              f"{q([r.get('tls_ang_err_deg', np.nan) for r in sel])}  line vs TLS "
              f"{q([r.get('line_vs_tls_deg', np.nan) for r in sel])}  midpoint off wall [m] "
              f"{q([r.get('mid_off_m', np.nan) for r in sel])}")
        for nm, ss in (("single", [r for r in sel if not r["multi"]]),
                       ("multi", [r for r in sel if r["multi"]])):
            if not ss:
                continue
            print(f"        {nm}-wall n {len(ss)}: angle err "
                  f"{q([r.get('ang_err_deg', np.nan) for r in ss])}"
                  f"  TLS err {q([r.get('tls_ang_err_deg', np.nan) for r in ss])}"
                  f"  two sweeps' angle [deg] {q([r.get('sweeps_ang_deg', np.nan) for r in ss])}"
                  f"  offset [m] {q([r.get('sweeps_off_m', np.nan) for r in ss])}"
                  f"  reg spread {q([r['reg_spread'] for r in ss])}"
                  f"  bend z {q([r['bend_z'] for r in ss])}  bend [deg] "
                  f"{q([r['bend_deg'] for r in ss])}")
        if mu:
            print(f"        multi-wall: walls' angle [deg] {q([r['walls_angle_deg'] for r in mu])}"
                  f"  walls' end gap [m] {q([r['walls_end_gap_m'] for r in mu])}"
                  f"  same sweep {sum(r['same_sweep'] for r in mu)}/{len(mu)}"
                  f"  line vs dominant wall [deg] {q([r['line_vs_walls_deg'][0] for r in mu])}"
                  f"  vs second [deg] {q([r['line_vs_walls_deg'][1] for r in mu])}")
            print(f"        multi-wall: order 0 {sum(r['order'] == 0 for r in mu)}, dominant "
                  f"wall already extracted {sum(r['dominant_done'] for r in mu)}")
            print(f"        multi-wall: TLS rms both walls [m] {q([r['tls_rms_both'] for r in mu])}"
                  f"  dominant wall alone {q([r['tls_rms_each'][0] for r in mu])}"
                  f"  second alone {q([r['tls_rms_each'][1] for r in mu])}"
                  f"  rms resid dominant {q([r['resid_by_wall'][0] for r in mu])}"
                  f"  second {q([r['resid_by_wall'][1] for r in mu])}")
    single = [r for r in ok if not r["multi"]]
    if single:
        print(f"  good single-wall lines: |resid| p90 "
              f"{q([r['resid_abs_p90'] for r in single])}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--nav", required=True)
    ap.add_argument("--seeds", default="100000")
    ap.add_argument("--policies", default="continuous,plan")
    ap.add_argument("--steps", type=int, default=0, help="0: the whole mission")
    ap.add_argument("--wall-tol", type=float, default=0.5)
    ap.add_argument("--second-share", type=float, default=0.2)
    ap.add_argument("--max-fit-angle", type=float, help="VotingConfig.max_fit_angle_deg "
                    "(default: the code's)")
    ap.add_argument("--max-bend", type=float, help="VotingConfig.max_bend_deg "
                    "(default: the code's)")
    a = ap.parse_args(argv)
    Recording.max_fit_angle, Recording.max_bend = a.max_fit_angle, a.max_bend
    seeds = parse_seeds(a.seeds)
    bad = [s for s in seeds if not in_spans(s, TUNING)]
    if bad:
        print(f"diag_sector_corners.py: error: seed {bad[0]} is not a tuning seed (>= 100000)",
              file=sys.stderr)
        return 2
    cfg = MarinaAttention(a.nav, steps=a.steps)
    logs, walls = load_logs(Path(a.nav)), load_walls()
    sector_sim.VotingExtractor = Recording  # the simulator builds the recording extractor
    for p in a.policies.split(","):
        rows = [r for s in seeds for r in analyse(p, s, cfg, logs, walls, a)]
        summary(p, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
