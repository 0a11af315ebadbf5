"""Diagnostics (read-only, uses the truth): does the UKF trail the EKF on a condition because of
its filter or because of its associations?

Per seed, ``ekf`` and ``ukf`` are run twice on the same stream:

* ``own``: with their own association; every pairing of a measurement with an existing line is
  checked against the truth: a line's label is the truth id of the measurement that started it
  (1-4 the walls, 5 the arc), and a pairing is *wrong* when the measurement's truth id differs;
  a *duplicate* is a line started for a wall that already has one (a missed pairing);
* ``oracle``: with the truth's association (the association component replaced, in this
  process only, by one that pairs each measurement with the line of its wall, an arc measurement
  with the nearest arc line within the individual gate, and starts a line otherwise), so that
  the two filters differ only in their prediction and update.

Printed per back-end and mode: locked seeds (final heading error > ``--lock-deg``), mean ATE
[m], mean NEES, the share of wrong pairings, the seeds with any; then UKF - EKF ATE per mode
(mean, seeds the UKF is better).

    PYTHONPATH=src nice -n 10 .venv/bin/python scripts/diag_ukf_ekf.py --seeds 1000-1049

Measured at f660ec9 on ``nonlinear`` seeds 1000-1049: own association: ekf locked 18, ukf 16,
mean ATE 0.726 vs 0.815 m, wrong pairings 520/4356 vs 483/4322, duplicate lines 41 vs 56; the
three seeds of largest difference give +0.079 of the +0.090 m mean. The truth's association:
both locked 0, mean ATE 0.290 vs 0.290 m, mean NEES 3.97 vs 3.88, UKF - EKF -0.0007 m (std
0.0153), the UKF better in 23 of 50: the deficit is the association's, and with it right the
UKF is not better than the EKF here.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

import numpy as np

import linesam.backends.slam_common as slam_common
from linesam.association import Assignment
from linesam.backends import create
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.metrics import trajectory as T

ARC = 5
_own_associate = slam_common.associate_scan
#: what the oracle needs of the step being processed: truth ids of its measurements, the label of
#: each filter row (by row index), and the mode
_STATE: dict[str, Any] = {"truth": None, "labels": None, "oracle": False}


def _associate(hyp, cfg, heading_var, scene) -> Assignment:
    """The configured association (``own``) or the truth's (``oracle``)."""
    if not _STATE["oracle"]:
        return _own_associate(hyp, cfg, heading_var, scene)
    truth, labels = _STATE["truth"], _STATE["labels"]
    m, n = hyp.d2.shape[0], len(labels)
    d2 = np.asarray(hyp.d2[:, :n], float)
    landmark = np.full(m, -1, dtype=np.int64)
    taken: set[int] = set()
    for i in np.argsort(d2.min(axis=1) if n else np.zeros(m), kind="stable"):
        cand = [j for j in range(n) if labels[j] == truth[i] and j not in taken]
        if truth[i] == ARC:  # one of several tangents: the nearest within the gate
            cand = [j for j in cand if d2[i, j] <= hyp.ic_gate]
        if cand:
            j = min(cand, key=lambda c: d2[i, c])
            landmark[i] = j
            taken.add(j)
    return Assignment(landmark, landmark < 0, np.where(np.isfinite(d2), d2, 1e300)
                      if n else np.zeros((m, 0)), np.inf)


slam_common.associate_scan = _associate


def run_seed(condition: str, seed: int, name: str, oracle: bool, lock_deg: float
             ) -> dict[str, Any]:
    """One filter on one seed (see the module docstring)."""
    sc = make_arena(ExperimentConfig.from_mapping({}, "slam").arena_for(condition), seed)
    est = create(name, {}, context_of(sc))
    label: dict[int, int] = {}  # stable line id -> truth id of its first measurement
    wrong = pairs = duplicates = 0
    poses, nees, err = [], [], []
    _STATE["oracle"] = oracle
    for st in sc.steps:
        ids_before = np.asarray(est.filter.ids).copy()
        truth = (np.asarray(st.measurements.truth_id, int) if st.measurements.truth_id
                 is not None else np.full(len(st.measurements.z_vehicle), -1))
        _STATE["truth"], _STATE["labels"] = truth, [label[int(j)] for j in ids_before]
        est.step(st)
        asg = est.assignment
        if asg is not None:
            for i, j in asg.pairs:
                pairs += 1
                wrong += int(label[int(ids_before[j])] != truth[i])
            new_ids = np.asarray(est.filter.ids)[len(ids_before):]
            for j, i in zip(new_ids, np.flatnonzero(asg.new), strict=True):
                duplicates += int(truth[i] != ARC and truth[i] in label.values())
                label[int(j)] = int(truth[i])
        e = est.estimate()
        poses.append(e.pose.copy())
        nees.append(T.nees(e.pose, e.pose_cov, st.true_pose))
        err.append(float(np.rad2deg(T.pose_error(e.pose, st.true_pose)[2])))
    true = np.array([st.true_pose for st in sc.steps])
    return {"seed": seed, "backend": name, "oracle": oracle,
            "ate_m": T.ate(np.array(poses), true)[0], "mean_nees": T.nees_consistency(nees)[0],
            "locked": abs(err[-1]) > lock_deg, "pairs": pairs, "wrong": wrong,
            "duplicates": duplicates}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--seeds", default="1000-1049")
    ap.add_argument("--lock-deg", type=float, default=30.0)
    ap.add_argument("--out", default=None)
    a = ap.parse_args()
    seeds = parse_seeds(a.seeds)
    rows = [run_seed(a.condition, s, name, oracle, a.lock_deg)
            for oracle in (False, True) for name in ("ekf", "ukf") for s in seeds]
    for oracle in (False, True):
        mode = "oracle" if oracle else "own"
        by = {}
        for name in ("ekf", "ukf"):
            r = [x for x in rows if x["backend"] == name and x["oracle"] == oracle]
            by[name] = np.array([x["ate_m"] for x in r])
            print(f"{a.condition} {name} {mode}: locked {sum(x['locked'] for x in r)}/{len(r)}, "
                  f"mean ATE {np.mean(by[name]):.3f} m, mean NEES "
                  f"{np.mean([x['mean_nees'] for x in r]):.2f}, wrong pairings "
                  f"{sum(x['wrong'] for x in r)}/{sum(x['pairs'] for x in r)}, seeds with any "
                  f"{sum(x['wrong'] > 0 for x in r)}, duplicate lines "
                  f"{sum(x['duplicates'] for x in r)} (seeds with any "
                  f"{sum(x['duplicates'] > 0 for x in r)})")
        d = by["ukf"] - by["ekf"]
        print(f"{a.condition} {mode}: UKF - EKF ATE mean {d.mean():+.4f} m (std {d.std():.4f}),"
              f" UKF better in {int((d < 0).sum())}/{len(d)}")
        r = {(x["backend"], x["seed"]): x for x in rows if x["oracle"] == oracle}
        clean = [s for s in seeds if all(r[b, s]["wrong"] == 0 and r[b, s]["duplicates"] == 0
                                         for b in ("ekf", "ukf"))]
        if clean:
            dc = np.array([r["ukf", s]["ate_m"] - r["ekf", s]["ate_m"] for s in clean])
            print(f"  seeds where neither made a wrong pairing or a duplicate: {len(clean)}; "
                  f"UKF - EKF ATE mean {dc.mean():+.4f} m (std {dc.std():.4f}), UKF better in "
                  f"{int((dc < 0).sum())}")
    if a.out:
        with open(a.out, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
