"""Hindsight re-association at the batch optimum (:func:`reassociate`, run by the ``batch``
back-end after the realignment, up to ``reassociation_rounds`` times).

A round judges every measurement by its residual at the optimum: the squared Mahalanobis distance
(2 dof) of its line residual under its measurement covariance (:func:`measurement_d2`; a circle
measurement's against its circle's tangent, :func:`circle_measurement_d2`), and drops the worst
of those beyond the ``outlier_probability`` chi-square gate that share a landmark or lie within
``outlier_window`` poses; it merges pairs of lines never measured in one scan that are the same
line within the ``merge_probability`` gate of their joint marginal (:func:`merge_candidates`;
the merged line keeps the lower id). Line ids of the returned record are unchanged (merged ones
are no longer used: renumber it before a solve). Circles are never merged. Measurements:
docs/design-smoothers.md, section 4.
"""

from __future__ import annotations

from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam.backends.circle_map import C
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.records import _keep_in_scan, _scan_blocks
from linesam.factors.graph import (
    GraphRecord,
    L,
    X,
)
from linesam.factors.line_factor import line_error
from linesam.geometry.circles import circle_residual
from linesam.geometry.lines import TWIN_JACOBIAN, align_to


def measurement_d2(rec: GraphRecord, values: gtsam.Values) -> list[NDArray]:
    """Per scan, the squared Mahalanobis distance ``e^T R^-1 e`` (2 dof) of each measurement's
    residual at ``values`` (the piecewise model of :func:`line_error`)."""
    out = []
    for s, (k, ids, z, _) in enumerate(rec.scans):
        p = values.atPose2(X(k))
        lines = np.array([values.atVector(L(j)) for j in ids])
        e, _, _ = line_error(np.array([p.x(), p.y(), p.theta()]), lines, z)
        out.append(np.einsum("mi,mij,mj->m", e, np.linalg.inv(_scan_blocks(rec, s)), e))
    return out


def circle_measurement_d2(rec: GraphRecord, values: gtsam.Values) -> list[NDArray]:
    """Per circle observation of ``rec``, the squared Mahalanobis distance (2 dof) of each
    measured line's residual against its circle's tangent at ``values``
    (:func:`linesam.geometry.circles.circle_residual`)."""
    out = []
    for k, c, z, R, mid in rec.circle_obs:
        p = values.atPose2(X(k))
        res, _, _ = circle_residual(np.array([p.x(), p.y(), p.theta()]),
                                    values.atVector(C(c)), z, mid)
        out.append(np.einsum("mi,mij,mj->m", res, np.linalg.inv(R), res))
    return out


def merge_candidates(rec: GraphRecord, graph, values: gtsam.Values, probability: float
                     ) -> list[tuple[float, int, int]]:
    """Pairs of lines ``(d2, a, b)`` that are the same line within the chi-square gate (2 dof)
    at ``values``: ``d2`` is the squared Mahalanobis distance of their difference (``b`` in
    ``a``'s chart, twinned if needed) under their joint marginal. Lines measured in one scan
    are never the same line (a scan yields one line per landmark). Sorted by ``d2``."""
    lines = sorted({j for _, ids, _, _ in rec.scans for j in ids})
    if len(lines) < 2:
        return []
    together = {(a, b) for _, ids, _, _ in rec.scans for a in ids for b in ids}
    gate = chi2.ppf(probability, 2)
    est = {j: values.atVector(L(j)) for j in lines}
    marg = gtsam.Marginals(graph, values)
    out = []
    for ia, a in enumerate(lines):
        for b in lines[ia + 1:]:
            if (a, b) in together:
                continue
            lb, flip = align_to(est[a], est[b])
            d = lb - est[a]
            if abs(d[0]) > 5.0 or abs(d[1]) > 0.5:  # far apart: no covariance query needed
                continue
            C = marg.jointMarginalCovariance(gtsam.KeyVector([L(a), L(b)])).fullMatrix()
            J = np.hstack([-np.eye(2), TWIN_JACOBIAN if flip else np.eye(2)])
            S = J @ C @ J.T
            d2 = float(d @ np.linalg.solve(S, d))
            if d2 <= gate:
                out.append((d2, a, b))
    return sorted(out)


def reassociate(rec: GraphRecord, graph, values: gtsam.Values, cfg: SmootherConfig
                ) -> tuple[GraphRecord, dict[str, int]]:
    """One round of hindsight re-association at the batch optimum ``values`` of ``graph``
    (built from ``rec``): drop each measurement (of a line or of a circle) whose residual is
    beyond the ``outlier_probability`` gate, and merge line pairs that are the same line within the
    ``merge_probability`` gate (:func:`merge_candidates`; each line in at most one merge per
    round, the most compatible pairs first; the merged line keeps the lower id). Returns the
    new record (line ids unchanged, merged ones no longer used) and the counts."""
    gate = chi2.ppf(cfg.outlier_probability, 2)
    d2 = measurement_d2(rec, values)
    try:
        pairs = merge_candidates(rec, graph, values, cfg.merge_probability)
    except RuntimeError:  # an indeterminant system: no marginals, no merges
        pairs = []
    into: dict[int, int] = {}
    for _, a, b in pairs:
        if a not in into and b not in into and a not in into.values() \
                and b not in into.values():
            into[b] = a
    # One gross outlier pulls its pose and line, so measurements near it fail the gate too: drop
    # only the worst of the failing measurements that share a line or lie within
    # ``outlier_window`` poses of each other (the others are judged again after the re-solve).
    # a circle's measurements are judged alike (the landmark "c" + id: one per round)
    d2c = circle_measurement_d2(rec, values)
    where = [(s, i, rec.scans[s][0], rec.scans[s][1][i], float(d2[s][i]))
             for s in range(len(rec.scans)) for i in np.flatnonzero(d2[s] > gate)]
    where += [(("c", o), i, rec.circle_obs[o][0], ("c", rec.circle_obs[o][1]),
               float(d2c[o][i])) for o in range(len(rec.circle_obs))
              for i in np.flatnonzero(d2c[o] > gate)]
    drop: set[tuple[Any, int]] = set()
    taken: list[tuple[int, Any]] = []  # (pose, landmark) of this round's drops
    for s, i, k, j, _ in sorted(where, key=lambda w: w[4], reverse=True):
        if all(j != jt and abs(k - kt) > cfg.outlier_window for kt, jt in taken):
            drop.add((s, i))
            taken.append((k, j))
    circle_obs = []  # a circle's ids stay; only dropped measurements go
    for o, (k, c, z, R, mid) in enumerate(rec.circle_obs):
        keep = np.array([(("c", o), i) not in drop for i in range(len(z))], dtype=bool)
        if keep.all():
            circle_obs.append(rec.circle_obs[o])
        elif keep.any():
            circle_obs.append((k, c, z[keep], R[keep], mid[keep]))
    new = GraphRecord(rec.prior, rec.odometry, rec.headings, [], {}, {},
                      circle_priors=rec.circle_priors, circle_obs=circle_obs,
                      circle_estimates=dict(rec.circle_estimates))
    dropped = sum(len(o[2]) for o in rec.circle_obs) - sum(len(o[2]) for o in circle_obs)
    for s, (_, ids, _, _) in enumerate(rec.scans):
        keep = np.array([(s, i) not in drop for i in range(len(ids))], dtype=bool)
        dropped += int((~keep).sum())
        scan = _keep_in_scan(rec, s, keep, [into.get(j, j) for j, kp in zip(ids, keep,
                                                                            strict=True) if kp])
        if scan is None:
            continue
        k, kept_ids, z, R, Rj = scan
        new.scans.append((k, kept_ids, z, R))
        if Rj is not None:
            new.scan_covs[k] = Rj
    used = {j for _, ids, _, _ in new.scans for j in ids}
    new.first_seen = {j: v for j, v in rec.first_seen.items() if j in used}
    return new, {"dropped": dropped, "merged": len(into)}
