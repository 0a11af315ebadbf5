"""rbphd's consistency on the slam condition: per seed, the mean and median NEES (3 dof, the
known start left out), the squared position error over the trace of the position covariance,
how many distinct particles survive each step (after its resampling), how often it
resampled, the mean NEES of the first and the last 15 steps and, at the last step, how many
steps back all particles share one ancestor (the trajectory history the particles no longer
represent, Bailey, Nieto and Nebot 2006). The measurement behind the NEES note in
linesam.backends.rbphd.

    python scripts/diag_rbphd_nees.py '{"particles": 400}' 1000,1001,1002,1003
"""

import json
import sys

import numpy as np

import linesam.backends.rbphd as rb
from linesam.backends import Context, create
from linesam.datasets.arena import ArenaConfig, make_arena
from linesam.evaluation.experiment import SLAM_CONDITIONS
from linesam.geometry.angles import wrap_angle


def main() -> None:
    cfg = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    seeds = [int(s) for s in sys.argv[2].split(",")] if len(sys.argv) > 2 else [1000]
    cond = SLAM_CONDITIONS["slam"]
    arena = ArenaConfig.from_mapping({"path": {"steps": 50, **cond["path"]},
                                      "sonar": {k: v for k, v in cond.items() if k != "path"}},
                                     "arena")
    drawn: list = []
    orig = rb.systematic_resample

    def recording(w, u):
        drawn.append(orig(w, u))
        return drawn[-1]

    rb.systematic_resample = recording
    for seed in seeds:
        sc = make_arena(arena, seed)
        est = create("rbphd", cfg, Context(initial_pose=sc.steps[0].true_pose))
        nees, ratio, distinct = [], [], []
        ancestors = np.arange(est.config.particles)[:, None]  # (N, steps): ancestor indices
        for st in sc.steps:
            drawn.clear()
            est.step(st)
            for idx in drawn:
                ancestors = ancestors[idx]
            ancestors = np.c_[ancestors, np.arange(est.config.particles)]
            e = est.estimate()
            d = e.pose - st.true_pose
            d[2] = wrap_angle(d[2])
            if st.index > 0:
                nees.append(float(d @ np.linalg.solve(e.pose_cov, d)))
                ratio.append(float(d[:2] @ d[:2]) / float(np.trace(e.pose_cov[:2, :2])))
            distinct.append(len(np.unique(np.round(est.poses, 9), axis=0)))
        shared = [k for k in range(ancestors.shape[1]) if len(np.unique(ancestors[:, k])) == 1]
        back = ancestors.shape[1] - 1 - max(shared) if shared else None
        print(f"seed {seed}: mean NEES {np.mean(nees):.1f} (median {np.median(nees):.1f}; "
              f"first 15 steps {np.mean(nees[:15]):.1f}, last 15 {np.mean(nees[-15:]):.1f}), "
              f"one common ancestor {back} steps back, "
              f"mean |e_xy|^2 / tr(P_xy) {np.mean(ratio):.1f}, distinct particles after a step "
              f"median {np.median(distinct):.0f} (min {min(distinct)}), resamples "
              f"{est.resamples}")


if __name__ == "__main__":
    main()
