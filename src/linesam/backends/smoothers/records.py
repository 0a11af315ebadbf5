"""Helpers on a :class:`~linesam.factors.graph.GraphRecord`, the smoothers' record of every factor
they added (prior, odometry, compass, scans with their covariances, circle priors and
observations), from which ``build_graph`` rebuilds the graph.

A scan is ``(k, ids, z, R)``: pose index, line id per measurement, measurements (m, 2) (rho [m],
theta [rad], vehicle frame) and their (m, 2, 2) covariances; ``scan_covs[k]`` its joint
(2m, 2m) covariance where it has one. ``first_seen[j]`` is line ``j``'s first measurement
``(k, z)``. Line ids are the online smoother's (merges leave gaps) until :func:`renumbered`
numbers the used lines 0.. in id order (:func:`line_numbering`); circles keep their ids.
"""

from __future__ import annotations

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.backends.circle_map import C
from linesam.factors.graph import (
    GraphRecord,
    L,
    X,
)


def _scan_blocks(rec: GraphRecord, s: int) -> NDArray:
    """(m, 2, 2) covariance blocks of scan ``s``'s measurements (its joint covariance's
    diagonal blocks where it has one)."""
    k, ids, _, R = rec.scans[s]
    Rj = rec.scan_covs.get(k)
    if Rj is None:
        return np.asarray(R, float).reshape(-1, 2, 2)
    return np.stack([Rj[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(len(ids))])


def _keep_in_scan(rec: GraphRecord, s: int, keep: NDArray, ids: list[int]) -> tuple | None:
    """Scan ``s`` restricted to the measurements ``keep`` with line ids ``ids`` (one per kept
    measurement); ``None`` if none is kept. The joint covariance keeps its kept rows."""
    k, _, z, R = rec.scans[s]
    if not keep.any():
        return None
    rows = np.ravel([[2 * i, 2 * i + 1] for i in np.flatnonzero(keep)])
    Rj = rec.scan_covs.get(k)
    return (k, ids, z[keep], R[keep], None if Rj is None else Rj[np.ix_(rows, rows)])


def without_measurements(rec: GraphRecord, keep: list[NDArray]) -> GraphRecord:
    """``rec`` with only the line measurements ``keep`` (per scan, a mask of its measurements):
    a scan left empty goes, a line no kept measurement measures leaves the record
    (``first_seen`` is rebuilt from the kept scans; ids unchanged, renumber before a solve), the
    joint covariances, model errors and measurement rows keep their kept rows."""
    out = GraphRecord(rec.prior, rec.odometry, rec.headings, [], {}, {}, {},
                      rec.circle_priors, rec.circle_obs, dict(rec.circle_estimates), {})
    for s, (k, ids, _, _) in enumerate(rec.scans):
        kp = np.asarray(keep[s], dtype=bool)
        scan = _keep_in_scan(rec, s, kp, [j for j, x in zip(ids, kp, strict=True) if x])
        if scan is None:
            continue
        k, kept_ids, z, R, Rj = scan
        out.scans.append((k, kept_ids, z, R))
        if Rj is not None:
            out.scan_covs[k] = Rj
        if k in rec.model_errors:
            out.model_errors[k] = rec.model_errors[k][kp]
        if k in rec.measurement_rows:
            out.measurement_rows[k] = rec.measurement_rows[k][kp]
    return _with_first_seen(out)


def _record_until(rec: GraphRecord, stop: int) -> GraphRecord:
    """The factors of ``rec`` on poses ``< stop`` (lines first seen as its kept scans say), and
    every circle's prior (a circle not yet measured is a variable its prior alone fixes)."""
    scans = [sc for sc in rec.scans if sc[0] < stop]
    return _with_first_seen(GraphRecord(
        rec.prior, [o for o in rec.odometry if o[0] < stop],
        [h for h in rec.headings if h[0] < stop], scans, {},
        {k: c for k, c in rec.scan_covs.items() if k < stop},
        circle_priors=rec.circle_priors,
        circle_obs=[o for o in rec.circle_obs if o[0] < stop]))


def _with_first_seen(rec: GraphRecord) -> GraphRecord:
    """``rec`` with ``first_seen`` rebuilt from its scans (each line's first measurement)."""
    first: dict[int, tuple[int, NDArray]] = {}
    for k, ids, z, _ in sorted(rec.scans, key=lambda sc: sc[0]):
        for j, zz in zip(ids, z, strict=True):
            first.setdefault(j, (k, zz.copy()))
    rec.first_seen = {j: first[j] for j in sorted(first)}
    return rec


def _values_of(P: NDArray, lines: dict[int, NDArray], line_ids,
               circles: dict[int, NDArray] | None = None) -> gtsam.Values:
    """Values of the poses ``P`` (N, 3), the lines ``line_ids`` of ``lines`` and the circles
    ``circles`` (c -> (cx, cy, r))."""
    vals = gtsam.Values()
    for k in range(len(P)):
        vals.insert(X(k), gtsam.Pose2(*P[k]))
    for j in line_ids:
        vals.insert(L(j), np.asarray(lines[j], float))
    for c, v in (circles or {}).items():
        vals.insert(C(c), np.asarray(v, float))
    return vals


def _circles_of(values: gtsam.Values, rec: GraphRecord) -> dict[int, NDArray]:
    """The record's circles at ``values``: c -> (cx, cy, r)."""
    return {c: values.atVector(C(c)) for c, _, _ in rec.circle_priors}


def line_numbering(rec: GraphRecord) -> dict[int, int]:
    """The new id (0.., in id order) of each line ``rec``'s scans use (see :func:`renumbered`)."""
    return {j: n for n, j in enumerate(sorted({j for _, ids, _, _ in rec.scans for j in ids}))}


def renumbered(rec: GraphRecord, values: gtsam.Values | None, n_poses: int
               ) -> tuple[GraphRecord, gtsam.Values | None]:
    """``rec`` with its used lines numbered 0.. in id order, and ``values`` restricted to the
    poses and those lines (renumbered alike; ``None`` stays ``None``)."""
    new_id = line_numbering(rec)
    used = list(new_id)
    out = GraphRecord(rec.prior, rec.odometry, rec.headings,
                      [(k, [new_id[j] for j in ids], z, R) for k, ids, z, R in rec.scans],
                      {new_id[j]: rec.first_seen[j] for j in used}, dict(rec.scan_covs),
                      dict(rec.model_errors), rec.circle_priors, rec.circle_obs,
                      dict(rec.circle_estimates), dict(rec.measurement_rows))
    if values is None:
        return out, None
    vals = gtsam.Values()
    for k in range(n_poses):
        vals.insert(X(k), values.atPose2(X(k)))
    for j in used:
        vals.insert(L(new_id[j]), values.atVector(L(j)))
    for c, _, _ in rec.circle_priors:  # circles keep their ids
        vals.insert(C(c), values.atVector(C(c)))
    return out, vals
