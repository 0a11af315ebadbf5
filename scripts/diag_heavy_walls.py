"""Why walls seen on ``slam_heavy`` end unrepresented under the clutter-aware association
(issue 25): for every wall seen but not represented in the final online map, per back-end,

* *never confirmed*: how many of its detections the association saw, how many went to
  tentative lines (and those lines' peak track score against the confirm threshold), how many
  were paired with other landmarks, how many were out of view or dropped;
* *confirmed but unrepresented*: the map line that took most of its measurements, at its birth
  and at the end: ``d_h`` to the wall and its split into the rho and theta errors [m, deg],
  whether its observed extent overlaps the wall, how many measurements it took after birth
  (0: the born estimate was never corrected), what the error of the fused tentative detections
  would have been at birth (the held detections taken to the map frame with the true poses'
  estimate at their steps, information-form fused with the confirming one), and its final
  status (ghost, duplicate of another wall, or gone: merged).

    python scripts/diag_heavy_walls.py --config docs/slam-clutter.toml \\
        --backends ekf,ukf,isam2,batch --seeds 100000-100029 --conditions slam_heavy

The finding is the TABLE printed per back-end: one cause per wall not represented in the final
map (never seen; never confirmed with 1 detection, with its detections split over several
tentative lines, with one tentative line whose score fell short, or paired with other map
lines; confirmed but the line deleted or merged away, a duplicate of another wall, kept with
d_h beyond ``match_threshold`` (split by the online heading error at its measurements), or kept
within it but with no extent overlap). Tuning seeds only (>= 100000). Not for ``submap`` (its
measurement-to-line record is per sub-map).

Finding (tuning seeds 100000-100029, slam_heavy; walls not represented at the end, total over
the 30 runs):

    cause                                                         ekf  ukf  isam2  batch
    confirmed, kept, d_h > 1 m, |online heading err| > 5 deg        9    9     10     10
    confirmed, kept, d_h > 1 m, |online heading err| <= 5 deg       1    2      3      3
    never confirmed, >= 2 detections split over >= 2 tentative      6    6      6      6
    never confirmed, 1 detection                                    5    5      5      5
    never confirmed, >= 2 detections in one tentative, score short  4    4      4      4
    never seen                                                      3    3      3      3
    (walls found per run: ekf 4.07, ukf 4.03, isam2 3.97, batch 3.97; no wall's line was
    deleted, merged away or a duplicate of another wall; batch scored on its online map)

The heading class is the dead-reckoning heading drift the map inherits: the lines take the
online heading error at their measurements (mean 12.6 deg, theta error 14.3 deg, 4.1 deg
apart; the online heading tracks dead reckoning's in seeds 100004 and 100009, 3 walls each).

Filters: rows -> line ids from each step's assignment; smoothers: from their graph record
(``rec.scans`` with ``rec.measurement_rows``). Walls are scored as ``linesam run`` scores them
(the last online estimate, for batch too).
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

import numpy as np

from linesam.association import clutter
from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of, seen_landmarks
from linesam.geometry.angles import angle_diff
from linesam.geometry.lines import normalise, twin
from linesam.geometry.transforms import g
from linesam.metrics.maps import overlaps, score_map


class Recorder:
    """Wraps :meth:`TentativeLines.process`: per confirmed line (step, row) of its detections
    and the tentative line's fused map-frame estimate before the confirming update; per
    dropped or still tentative line its detections and peak score."""

    def __init__(self) -> None:
        self.step = 0
        self.confirmed: list[dict] = []
        self.dropped: list[dict] = []
        self.live: list = []
        self.step_of: dict[int, int] = {}
        self._orig = clutter.TentativeLines.process
        rec = self

        self._orig_keep = clutter.TentativeLines._keep

        def _keep(tent, keep):
            # each line's peak score, by its history list, before the confirmed and dropped
            # ones are removed
            rec.peaks = {id(h): float(p) for h, p in zip(tent.history, tent.peak, strict=True)}
            return rec._orig_keep(tent, keep)

        def process(tent, *args, **kwargs):
            # the smoothers' stamp (their pose index, used for their held factors) is kept;
            # the filters' (-1: unused) is set to the step index; the step index of each
            # stamp is recorded
            if kwargs.get("stamp", -1) < 0:
                kwargs["stamp"] = rec.step
            rec.step_of[kwargs["stamp"]] = rec.step
            rec.peaks = {}
            out = rec._orig(tent, *args, **kwargs)
            for i, past in tent.released.items():
                rec.confirmed.append({"dets": [(rec.step_of[d.stamp], d.row) for d in past]
                                      + [(rec.step, int(i))]})
            for h in tent.discarded:
                rec.dropped.append({"dets": [(rec.step_of[d.stamp], d.row) for d in h],
                                    "peak": rec.peaks.get(id(h), np.nan)})
            rec.live = tent
            return out

        clutter.TentativeLines.process = process
        clutter.TentativeLines._keep = _keep

    def restore(self) -> None:
        clutter.TentativeLines.process = self._orig
        clutter.TentativeLines._keep = self._orig_keep


def row_ids(est, steps) -> dict[tuple[int, int], int]:
    """(step index, row) -> line id the back-end gave the measurement (filters: filled while
    stepping into ``est._diag_rows``; smoothers: their record)."""
    if hasattr(est, "_diag_rows"):
        return est._diag_rows
    out = {}
    for k, ids, _, _ in est.rec.scans:
        rows = est.rec.measurement_rows.get(k, np.zeros(0, dtype=int))
        for r, j in zip(rows, ids, strict=False):
            out[(steps[k].index, int(r))] = int(j)
    return out


def line_error(line: np.ndarray, lm, h: float) -> tuple[float, float, float]:
    """(d_h, |rho error| [m], signed theta error [deg]) of a normal-form map line to landmark
    ``lm``."""
    tl, d = lm.closest_line(line[None], h)
    tl = tl.reshape(-1, 2)[0]
    best = None
    for cand in (tl, twin(tl)):
        dr, dt = line[0] - cand[0], angle_diff(line[1], cand[1])
        if best is None or abs(dr) + abs(dt) / h < abs(best[0]) + abs(best[1]) / h:
            best = (dr, dt)
    return float(np.ravel(d)[0]), abs(best[0]), float(np.rad2deg(best[1]))


def fused(dets, sc, trajectory, covs) -> np.ndarray | None:
    """The information-form fusion of detections (step, row) taken to the map frame with the
    back-end's own online pose at their steps (with its covariance): normal form."""
    lines, infos = [], []
    by_index = {st.index: (n, st) for n, st in enumerate(sc.steps)}
    for s, r in dets:
        n, st = by_index[s]
        m = st.measurements
        tr = g(trajectory[n], m.z_vehicle[r][None], signed=True)
        C = (tr.J_pose @ covs[n] @ np.swapaxes(tr.J_pose, -1, -2)
             + tr.J_line @ m.R_vehicle[r][None] @ np.swapaxes(tr.J_line, -1, -2))[0]
        ln = tr.line[0]
        if lines:  # same chart as the first
            d = ln - lines[0]
            if abs(angle_diff(ln[1], lines[0][1])) > np.pi / 2:
                ln = twin(ln)
            ln = np.array([ln[0], lines[0][1] + angle_diff(ln[1], lines[0][1])])
            del d
        lines.append(ln)
        infos.append(np.linalg.inv(C))
    if not lines:
        return None
    info = sum(infos)
    x = np.linalg.solve(info, sum(Ii @ li for Ii, li in zip(infos, lines, strict=True)))
    return normalise(x)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config")
    ap.add_argument("--backends", default="ekf,isam2")
    ap.add_argument("--seeds", default="100000-100009")
    ap.add_argument("--conditions", default="slam_heavy")
    a = ap.parse_args()
    cfg = ExperimentConfig.load(a.config, "slam")
    ev = cfg.evaluation
    for cond in a.conditions.split(","):
        for backend in a.backends.split(","):
            missed = Counter()
            table = Counter()  # the finding: one class per wall not represented at the end
            never, unrep = defaultdict(list), defaultdict(list)
            n_runs = n_found = n_ghost = 0
            rec_all: list[dict] = []
            all_truth: dict = {}
            for seed in parse_seeds(a.seeds):
                sc = make_arena(cfg.arena_for(cond), np.random.SeedSequence(seed))
                rec = Recorder()
                ests = []
                try:
                    est = create(backend, cfg.backends.get(backend, {}), context_of(sc))
                    is_filter = hasattr(est, "filter")
                    if is_filter:
                        est._diag_rows = {}
                    for st in sc.steps:
                        rec.step = st.index
                        n_before = est.filter.n_lines if is_filter else 0
                        est.step(st)
                        if is_filter and est.assignment is not None:
                            asg, ids = est.assignment, est.filter.ids
                            for i, j in enumerate(asg.landmark):
                                if j >= 0:
                                    est._diag_rows[(st.index, i)] = int(ids[j])
                            for k, i in enumerate(np.flatnonzero(asg.new)):
                                est._diag_rows[(st.index, int(i))] = int(ids[n_before + k])
                        ests.append(est.estimate())
                finally:
                    rec.restore()
                e = ests[-1]
                truth = {st.index: st.measurements.truth_id for st in sc.steps}
                all_truth.update({(seed, k): v for k, v in truth.items()})
                rec_all += [{"dets": [((seed, s), r) for s, r in c["dets"]]}
                            for c in rec.confirmed]
                seen = seen_landmarks(sc.steps)[-1]
                score = score_map(e.map.lines, sc.truth, seen, ev, e.map.extents)
                n_runs += 1
                n_found += score.found
                n_ghost += score.spurious
                rows = row_ids(est, sc.steps)
                traj = np.array([x.pose for x in ests])
                covs = np.array([x.pose_cov for x in ests])
                status = dict(zip(e.map.ids.tolist(), score.status, strict=True))
                table["(not seen at all)"] += len(sc.truth.landmarks) - len(seen)
                for w in sorted(seen):
                    if w in score.represented:
                        continue
                    lm = next(x for x in sc.truth.landmarks if x.index == w)
                    dets = [(s, r) for s, ids in truth.items()
                            for r in np.flatnonzero(ids == w)]
                    conf = [c for c in rec.confirmed
                            if sum(truth[s][r] == w for s, r in c["dets"]) * 2
                            > len(c["dets"])]
                    got = Counter(rows[d] for d in dets if d in rows)
                    in_tent_drop = sum(truth[s][r] == w for c in rec.dropped
                                       for s, r in c["dets"])
                    if not conf:
                        missed["never confirmed"] += 1
                        # the tentative lines that held any of its detections
                        held = ([c["dets"] for c in rec.dropped + rec.confirmed]
                                + [[(rec.step_of[d.stamp], d.row) for d in h]
                                   for h in rec.live.history])
                        n_tent = sum(any(truth[s][r] == w for s, r in h) for h in held)
                        if len(dets) == 1:
                            table["never confirmed: 1 detection"] += 1
                        elif sum(got.values()) * 2 >= len(dets):
                            table["never confirmed: paired with other map lines"] += 1
                        elif n_tent >= 2:
                            table["never confirmed: >= 2 detections split over >= 2 "
                                  "tentative lines"] += 1
                        else:
                            table["never confirmed: >= 2 detections in one tentative line, "
                                  "score short"] += 1
                        peaks = [c["peak"] for c in rec.dropped
                                 if any(truth[s][r] == w for s, r in c["dets"])]
                        never["detections"].append(len(dets))
                        never["to other lines"].append(sum(got.values()))
                        never["in dropped tentative"].append(in_tent_drop)
                        never["dropped tentative lines"].append(len(peaks))
                        never["steps seen"].append(len({s for s, _ in dets}))
                        if peaks:
                            never["best peak"].append(max(peaks))
                        print(f"  {cond} {backend} seed {seed} wall {w}: never confirmed, "
                              f"{len(dets)} detections, {sum(got.values())} paired with lines "
                              f"{dict(got)}, {in_tent_drop} in {len(peaks)} dropped tentative "
                              f"lines (peaks {np.round(peaks, 1).tolist()})")
                        continue
                    missed["confirmed, unrepresented"] += 1
                    # the map line with most of the wall's measurements (or the first born)
                    j = got.most_common(1)[0][0] if got else None
                    col = {int(i): n for n, i in enumerate(e.map.ids.tolist())}
                    born = next((x for x in ests if j is not None and j in x.map.ids.tolist()),
                                None)
                    if j is None or born is None:
                        missed["(no line took it)"] += 1
                        table["confirmed, no line took its measurements"] += 1
                        continue
                    bl = born.map.lines[born.map.ids.tolist().index(j)]
                    d0, r0, t0 = line_error(bl, lm, ev.h)
                    fz = fused(conf[0]["dets"], sc, traj, covs)
                    df = line_error(fz, lm, ev.h)[0] if fz is not None else np.nan
                    # the filters' rows hold the confirming detection, not the held ones;
                    # the smoothers' hold the held ones too when they are added as factors
                    held_in = sum(d in rows for d in conf[0]["dets"][:-1])
                    n_after = got[j] - 1 - held_in
                    if j in col:
                        fl = e.map.lines[col[j]]
                        d1, r1, t1 = line_error(fl, lm, ev.h)
                        ov = bool(overlaps(fl[None], e.map.extents[col[j]][None], sc.truth,
                                           ev.overlap_tolerance, ev.h)
                                  [0, [x.index for x in sc.truth.landmarks].index(w)])
                        st_ = status[j]
                    else:
                        d1 = r1 = t1 = np.nan
                        ov, st_ = False, "gone"
                    steps_j = sorted(s for (s, r), jj in rows.items() if jj == j)
                    pos = {st.index: n for n, st in enumerate(sc.steps)}
                    herr = [np.rad2deg(angle_diff(traj[pos[s], 2], sc.steps[pos[s]].true_pose[2]))
                            for s in steps_j]
                    hbar = float(np.mean(herr)) if herr else np.nan
                    if st_ == "gone":
                        table["confirmed, line deleted or merged away"] += 1
                    elif st_ == "duplicate":
                        table["confirmed, line duplicates another wall"] += 1
                    elif d1 > ev.match_threshold:
                        table["confirmed, kept, d_h > threshold, |online heading err| at its "
                              + ("measurements > 5 deg" if abs(hbar) > 5
                                 else "measurements <= 5 deg")] += 1
                    elif not ov:
                        table["confirmed, kept, d_h <= threshold, extent not overlapping"] += 1
                    else:
                        table["confirmed, kept, other (" + st_ + ")"] += 1
                    unrep["d_h born"].append(d0)
                    unrep["d_h fused at birth"].append(df)
                    unrep["d_h end"].append(d1)
                    unrep["rho err end"].append(r1)
                    unrep["|theta err| end deg"].append(abs(t1))
                    # hbar: the online heading error [deg] at the line's measurements
                    unrep["|theta err - mean heading err| deg"].append(abs(t1 - hbar))
                    unrep["|mean heading err| deg"].append(abs(hbar))
                    unrep["after birth"].append(n_after)
                    unrep["overlap"].append(ov)
                    unrep["status " + st_].append(1)
                    unrep["other lines of it"].append(len(got) - 1)
                    print(f"  {cond} {backend} seed {seed} wall {w}: confirmed after "
                          f"{len(conf[0]['dets'])} detections (of {len(dets)}); line {j} took "
                          f"{got[j]} ({n_after} after birth), {len(got) - 1} other lines "
                          f"{dict(got)}; d_h born {d0:.2f} (rho {r0:.2f} m, theta {t0:.1f} "
                          f"deg), fused-at-birth {df:.2f}, end {d1:.2f} (rho {r1:.2f}, theta "
                          f"{t1:.1f}), heading err at its measurements {hbar:.1f} deg, extent "
                          f"overlaps {ov}, status {st_}")
            truth = all_truth
            imp = [sum(truth[s][r] != Counter(truth[s2][r2] for s2, r2 in c["dets"])
                       .most_common(1)[0][0] for s, r in c["dets"]) for c in rec_all]
            n_dets = max(1, sum(len(c["dets"]) for c in rec_all))
            print(f"   confirmed lines: {len(rec_all) / n_runs:.2f} per run, detections "
                  f"{np.mean([len(c['dets']) for c in rec_all]):.2f} each, of which not of "
                  f"the line's majority truth {np.sum(imp) / n_dets:.3f}")
            print(f"== {cond}, {backend}, seeds {a.seeds}: walls {n_found / n_runs:.2f}, "
                  f"ghosts {n_ghost / n_runs:.2f}; seen and not found per run: "
                  + ", ".join(f"{k} {v / n_runs:.2f}" for k, v in missed.items()))
            print(f"   TABLE {cond} {backend} ({n_runs} runs; walls found {n_found / n_runs:.2f}"
                  f" of {len(sc.truth.landmarks)}): count of walls not represented at the end"
                  " by cause (total, per run)")
            for k, v in sorted(table.items(), key=lambda kv: -kv[1]):
                print(f"     {v:4d} {v / n_runs:.2f}  {k}")
            for k, v in never.items():
                print(f"   never confirmed: {k}: mean {np.mean(v):.2f} (n {len(v)})")
            for k, v in unrep.items():
                if k.startswith("status"):
                    print(f"   unrepresented: {k}: {len(v)}")
                else:
                    print(f"   unrepresented: {k}: mean {np.nanmean(v):.2f} median "
                          f"{np.nanmedian(v):.2f} (n {len(v)})")


if __name__ == "__main__":
    main()
