"""Diagnostics (read-only, uses the truth): while several hypotheses live, why the one on the
truth's heading scores worse than the best (the rotated map's).

Per seed, ``isam2`` with the given overrides (``--config key=value,...``) runs the condition; at
every pruning with more than one hypothesis (:class:`~linesam.backends.smoothers.hypotheses.
Hypotheses`), for the hypothesis nearest the truth's heading and for the best (lowest score),
each hypothesis's heading error [deg] and its score split into the graph's chi-square by factor
kind (twice GTSAM's error summed per factor class and key letters, e.g. ``BetweenFactorPose2:xx``)
and the association terms (:data:`~linesam.backends.smoothers.hypotheses.TERMS`); printed: the
score difference nearest minus best and the parts that differ by more than ``--min`` (1.0), and
how the parts of (nearer-to-truth minus the other: the best minus the runner-up where the best
is the nearest) changed since the previous pruning.

    PYTHONPATH=src:scripts nice -n 10 .venv/bin/python scripts/diag_mh_scores.py \\
        --seeds 100031 --config hypotheses=3
"""

from __future__ import annotations

import argparse
from collections import defaultdict
from typing import Any

import gtsam
import numpy as np
from diag_mh_lock import parse_backend

from linesam.backends import create
from linesam.backends.smoothers import hypotheses as H
from linesam.config import parse_seeds
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.geometry.angles import wrap_angle


def parts(h) -> dict[str, float]:
    """The score of ``h`` by part: chi-square per factor kind, association terms per term."""
    isam = h.solver.isam
    fg, est = isam.getFactorsUnsafe(), isam.calculateEstimate()
    out: dict[str, float] = defaultdict(float)
    for i in range(fg.size()):
        f = fg.at(i)
        if f is None:
            continue
        letters = "".join(sorted(chr(gtsam.Symbol(k).chr()) for k in f.keys()))
        out[f"{type(f).__name__}:{letters}"] += 2.0 * float(f.error(est))
    for name, v, w in zip(H.TERMS, h.assoc_terms, H._weights(h.config), strict=True):
        out[f"term:{name}"] += float(v * w)
    return dict(out)


def run_seed(condition: str, seed: int, cfg: dict[str, Any], min_diff: float) -> None:
    exp = ExperimentConfig.from_mapping({}, "slam")
    sc = make_arena(exp.arena_for(condition), seed)
    est = create("isam2", cfg, context_of(sc))
    mh = est._mh
    prune, now = mh._prune, {}

    def traced(host):
        true = now["true"]
        hyps = [host, *mh.alts]
        err = [float(np.rad2deg(wrap_angle(h.pose[2] - true[2]))) for h in hyps]
        s = [H.score(h, mh.cfg) for h in hyps]
        b, n = int(np.argmin(s)), int(np.argmin(np.abs(err)))
        line = (f"  step {now['k']}: {len(hyps)} hyps err "
                f"{[round(e) for e in err]} score-best {[round(x - s[b], 1) for x in s]}")
        if b != n:
            pb, pn = parts(hyps[b]), parts(hyps[n])
            d = {k: pn.get(k, 0.0) - pb.get(k, 0.0) for k in {*pb, *pn}}
            big = sorted((k for k in d if abs(d[k]) > min_diff), key=lambda k: -abs(d[k]))
            line += (f"; nearest ({err[n]:+.0f}) minus best ({err[b]:+.0f}) {s[n] - s[b]:+.1f}"
                     f" = " + ", ".join(f"{k} {d[k]:+.1f}" for k in big))
        else:  # the best is the nearest: the runner-up's parts minus the best's
            r = int(np.argsort(s)[1])
            pb, pr = parts(hyps[b]), parts(hyps[r])
            d = {k: pb.get(k, 0.0) - pr.get(k, 0.0) for k in {*pb, *pr}}
        prev = now.get("diff")
        if prev is not None and len(hyps) > 1:
            ch = {k: d.get(k, 0.0) - prev.get(k, 0.0) for k in {*d, *prev}}
            big = sorted((k for k in ch if abs(ch[k]) > min_diff), key=lambda k: -abs(ch[k]))
            line += ("\n      change of (nearer-to-truth minus other) since the last pruning: "
                     + ", ".join(f"{k} {ch[k]:+.1f}" for k in big))
        now["diff"] = d if len(hyps) > 1 else None
        print(line)
        prune(host)

    mh._prune = traced
    for st in sc.steps:
        now.update(true=st.true_pose, k=st.index)
        est.step(st)
    est.result()
    print(f"seed {seed}: final heading err "
          f"{np.rad2deg(wrap_angle(est.pose[2] - sc.steps[-1].true_pose[2])):+.0f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--condition", default="nonlinear")
    ap.add_argument("--seeds", default="100031")
    ap.add_argument("--config", default="hypotheses=3")
    ap.add_argument("--min", type=float, default=1.0)
    a = ap.parse_args()
    _, cfg = parse_backend(":" + a.config)
    for seed in parse_seeds(a.seeds):
        print(f"seed {seed}")
        run_seed(a.condition, seed, cfg, a.min)


if __name__ == "__main__":
    main()
