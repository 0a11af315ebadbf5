"""Line-landmark factor graphs as plain numbers (:class:`GraphRecord`) and their GTSAM form.

Keys: pose ``k`` is ``x{k}``, line ``j`` is ``l{j}``, circle ``c`` is ``c{c}``. Poses are
``(x, y, psi)`` in the map frame [m, rad]; lines ``(rho, theta)`` in the map frame; circles
``(cx, cy, r)`` [m] in the map frame; measurements in the vehicle frame. A record is rebuilt
into a graph whenever one is needed, since CustomFactors cannot be pickled.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.factors.circle_factor import circle_factor
from linesam.factors.line_factor import (
    heading_factor,
    line_factors,
    odometry_factor,
    pose_prior,
    scan_factor,
)
from linesam.geometry.transforms import compose, g


def X(i: int) -> int:
    return gtsam.symbol("x", i)


def L(i: int) -> int:
    return gtsam.symbol("l", i)


def C(i: int) -> int:
    return gtsam.symbol("c", i)


@dataclass
class GraphRecord:
    """What the graph holds, in plain numbers (for rebuilding, export and batch init)."""

    prior: tuple[NDArray, NDArray] | None = None
    odometry: list[tuple[int, NDArray, NDArray]] = field(default_factory=list)  # (k, u, Q)
    headings: list[tuple[int, float, float]] = field(default_factory=list)
    scans: list[tuple[int, list[int], NDArray, NDArray]] = field(default_factory=list)
    first_seen: dict[int, tuple[int, NDArray]] = field(default_factory=dict)  # line -> (k, z)
    # pose k -> the joint (2m, 2m) covariance of its scan's lines, where they are correlated
    # (the scan's entry in ``scans`` keeps the diagonal blocks)
    scan_covs: dict[int, NDArray] = field(default_factory=dict)
    # pose k -> (m, 2, 2) the curvature model error of each kept measurement's online pairing,
    # already inside its R and joint covariance (a re-pairing removes it); not exported
    model_errors: dict[int, NDArray] = field(default_factory=dict)
    # circle landmarks (linesam.factors.circle_factor): (c, mean (3,), cov (3, 3)) priors and
    # (k, c, z (n, 2), R (n, 2, 2), vehicle-frame segment midpoints (n, 2)) observations
    circle_priors: list[tuple[int, NDArray, NDArray]] = field(default_factory=list)
    circle_obs: list[tuple[int, int, NDArray, NDArray, NDArray]] = field(default_factory=list)
    circle_estimates: dict[int, NDArray] = field(default_factory=dict)  # c -> (3,), optional
    # pose k -> (m,) the row of each kept measurement in its step's measurements (the
    # measurement's id with the pose; for reports of rejected measurements); not exported
    measurement_rows: dict[int, NDArray] = field(default_factory=dict)


def build_graph(rec: GraphRecord, robust: str = "none", robust_k: float = 1.345,
                per_line: bool | None = None, weights: list[NDArray] | None = None
                ) -> gtsam.NonlinearFactorGraph:
    """The factor graph of a record (rebuilt from numbers: CustomFactors cannot be pickled).

    Each scan is one :func:`~linesam.factors.line_factor.scan_factor` or, with ``per_line``
    (default: whenever a kernel ``robust`` is set, so that it acts on each line), its
    :func:`~linesam.factors.line_factor.line_factors`; without a kernel both forms are the same
    cost. ``weights`` (implies ``per_line``): per scan, a weight in [0, 1] of each measurement's
    factor (its whitened error times ``sqrt(w)``; a zero weight leaves the factor out), for
    graduated non-convexity; the other factors keep weight 1."""
    graph = gtsam.NonlinearFactorGraph()
    if rec.prior is not None:
        graph.add(pose_prior(X(0), *rec.prior))
    for k, u, Q in rec.odometry:
        graph.add(odometry_factor(X(k - 1), X(k), u, Q))
    for k, heading, sigma in rec.headings:
        graph.add(heading_factor(X(k), heading, sigma))
    rb = None if robust == "none" else robust
    per_line = (rb is not None or weights is not None) if per_line is None else per_line
    for s, (k, lines, z, R) in enumerate(rec.scans):
        keys = [L(j) for j in lines]
        cov = rec.scan_covs.get(k, R)
        if not per_line and weights is None:
            graph.add(scan_factor(X(k), keys, z, cov, rb, robust_k))
            continue
        w = None if weights is None else weights[s]
        for f in line_factors(X(k), keys, z, cov, rb, robust_k, w):
            if f is not None:
                graph.add(f)
    graph.push_back(circle_graph(rec))
    return graph


def circle_graph(rec: GraphRecord) -> gtsam.NonlinearFactorGraph:
    """The record's circle landmarks: their priors and observation factors (keys ``C(c)``)."""
    graph = gtsam.NonlinearFactorGraph()
    for c, mean, cov in rec.circle_priors:
        graph.add(gtsam.PriorFactorVector(C(c), np.asarray(mean, float),
                                          gtsam.noiseModel.Gaussian.Covariance(cov)))
    for k, c, z, R, mid in rec.circle_obs:
        graph.add(circle_factor(X(k), C(c), z, R, mid))
    return graph


def dead_reckoning_values(rec: GraphRecord, n_poses: int) -> gtsam.Values:
    """Initial values: poses by composing odometry from the prior, lines through ``g`` from
    their first observation at the dead-reckoned pose, circles at their priors."""
    vals = gtsam.Values()
    poses = np.zeros((n_poses, 3))
    poses[0] = rec.prior[0]
    odo = {k: u for k, u, _ in rec.odometry}
    for k in range(1, n_poses):
        poses[k] = compose(poses[k - 1], odo[k])
    for k in range(n_poses):
        vals.insert(X(k), gtsam.Pose2(*poses[k]))
    for j, (k, z) in rec.first_seen.items():
        vals.insert(L(j), g(poses[k], z).line)
    for c, mean, _ in rec.circle_priors:
        vals.insert(C(c), np.asarray(mean, float))
    return vals


def poses_of(values: gtsam.Values, n_poses: int) -> NDArray:
    """``(n_poses, 3)`` poses ``x0..x{n-1}`` of a Values."""
    return np.array([[values.atPose2(X(k)).x(), values.atPose2(X(k)).y(),
                      values.atPose2(X(k)).theta()] for k in range(n_poses)])


def lines_of(values: gtsam.Values, n_lines: int) -> NDArray:
    return np.array([values.atVector(L(j)) for j in range(n_lines)]).reshape(-1, 2)
