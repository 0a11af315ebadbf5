"""The batch solve of a smoother's graph (:func:`optimize`): linesam's Levenberg-Marquardt, or
GTSAM's Gauss-Newton or Dogleg (``SmootherConfig.optimizer``; "gnc" solves with LM here), and
graduated non-convexity on a record's line measurements (:func:`gnc`), which the ``batch``
back-end runs after its first solve when ``optimizer = "gnc"``.

LM accepts only steps that lower the error, so its final error never exceeds its initial one;
GTSAM's Gauss-Newton may end above it (the ``batch`` back-end then keeps iSAM2's estimate,
:func:`~linesam.backends.smoothers.batch.best_solve`). Errors are GTSAM's
(``0.5 * sum of squared whitened residuals``).
"""

from __future__ import annotations

import math
import time
from typing import Any

import gtsam
import numpy as np
from numpy.typing import NDArray

from linesam.backends.smoothers.config import SmootherConfig
from linesam.factors.graph import GraphRecord, L, X, build_graph
from linesam.factors.line_factor import line_factors
from linesam.factors.solve import LMSettings, levenberg_marquardt


def optimize(graph, initial, cfg: SmootherConfig) -> tuple[gtsam.Values, dict[str, Any]]:
    """Batch solve; returns the values and diagnostics (iterations, converged, initial and final
    error, stopping reason, time). "lm" is linesam's Levenberg-Marquardt on a Python-owned
    ``Values`` (:mod:`linesam.factors.solve`: no copy of the ``Values`` per factor callback),
    also for "gnc" (whose weights are :func:`gnc`'s, on a record); "gn" and "dogleg" are GTSAM's
    optimisers (their callbacks copy the ``Values``)."""
    if cfg.optimizer in ("lm", "gnc"):
        return levenberg_marquardt(graph, initial, LMSettings(max_iterations=cfg.max_iterations))
    if cfg.optimizer == "gn":
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(cfg.max_iterations)
        opt = gtsam.GaussNewtonOptimizer(graph, initial, params)
    else:
        params = gtsam.DoglegParams()
        params.setMaxIterations(cfg.max_iterations)
        opt = gtsam.DoglegOptimizer(graph, initial, params)
    e0 = graph.error(initial)
    t0 = time.perf_counter()
    result = opt.optimize()
    info = {"iterations": int(opt.iterations()), "initial_error": float(e0),
            "final_error": float(graph.error(result)), "time_s": time.perf_counter() - t0}
    info["converged"] = info["iterations"] < cfg.max_iterations
    info["stop_reason"] = "tolerance" if info["converged"] else "max_iterations"
    return result, info


#: GNC's control-parameter step per iteration (GTSAM's ``GncParams`` default: mu times 1.4 for
#: TLS, divided by 1.4 for GM) and its limits, not settings: the schedule of Yang et al. (2020)
GNC_MU_STEP = 1.4
GNC_MAX_ITERATIONS = 100
GNC_WEIGHTS_TOL = 1e-4  # TLS has converged when every weight is within this of 0 or 1
GNC_COST_TOL = 1e-5  # or when the weighted cost changes by less than this, relatively


def measurement_costs(rec: GraphRecord, values: gtsam.Values) -> list[NDArray]:
    """Per scan of ``rec``, each line measurement's factor cost at ``values``: GTSAM's error
    ``0.5 |w_i|^2`` of its :func:`~linesam.factors.line_factor.line_factors` factor (with a joint
    scan covariance, the line's error decorrelated from the lines before it)."""
    out = []
    for k, ids, z, R in rec.scans:
        fs = line_factors(X(k), [L(j) for j in ids], z, rec.scan_covs.get(k, R))
        out.append(np.array([f.error(values) for f in fs]))
    return out


def _gnc_weights(u: NDArray, mu: float, barc: float, loss: str) -> NDArray:
    """GNC's weights of costs ``u`` at control parameter ``mu`` (threshold ``barc``, a cost):
    the truncated-least-squares or Geman-McClure surrogate's (Yang et al. 2020, as GTSAM's
    ``GncOptimizer::calculateWeights``)."""
    if loss == "gm":
        return (mu * barc / (u + mu * barc)) ** 2
    with np.errstate(divide="ignore", over="ignore"):
        w = np.sqrt(barc * mu * (mu + 1.0) / u) - mu
    w = np.where(u >= (mu + 1.0) / mu * barc, 0.0, w)
    w = np.where(u <= mu / (mu + 1.0) * barc, 1.0, w)
    return np.clip(w, 0.0, 1.0)


def _restricted(values: gtsam.Values, graph: gtsam.NonlinearFactorGraph) -> gtsam.Values:
    """``values`` of the variables ``graph`` constrains (a line only rejected measurements saw
    is in no factor: the solve leaves it out)."""
    out = gtsam.Values()
    keys = set(graph.keys())
    for key in values.keys():
        if key in keys:
            if gtsam.Symbol(key).chr() == ord("x"):
                out.insert(key, values.atPose2(key))
            else:
                out.insert(key, values.atVector(key))
    return out


def gnc(rec: GraphRecord, initial: gtsam.Values, cfg: SmootherConfig
        ) -> tuple[gtsam.Values, list[NDArray], dict[str, Any]]:
    """Graduated non-convexity on ``rec``'s line measurements from ``initial`` (a least-squares
    optimum of the graph, e.g. the batch LM solve): the weights of the surrogate of
    ``cfg.gnc_loss`` with the inlier cost threshold ``barc = 0.5 chi2_2^-1(p) = -ln(1 - p)``
    (``p = cfg.gnc_inlier_probability``; a factor cost, GTSAM's ``0.5 d2``), then a weighted LM
    solve (:func:`~linesam.factors.graph.build_graph` with ``weights``), and again with the
    control parameter ``mu`` stepped towards the true loss, until the TLS weights are binary,
    GM's ``mu`` reaches 1 or the weighted cost settles. Every factor but the line measurements
    (prior, odometry, compass, circles) keeps weight 1: a known inlier.

    ``gtsam.GncOptimizer`` cannot run this graph: it re-weights a factor by cloning it with a
    new noise model, and a ``CustomFactor`` cannot be cloned (GTSAM raises "Attempting to clone
    factor with no clone() implemented"), so the schedule is run here around linesam's LM, on the
    same conventions (``GncParams``' defaults, its threshold as a factor cost).

    With a scan's joint covariance a weight scales the line's decorrelated error, which holds
    the errors of the lines before it in the scan too; the ``batch`` back-end then removes the
    rejected measurements from their scans (the kept rows keep their joint covariance), so its
    final graph is exact.

    Returns the values (every variable of ``initial``: one no inlier measures keeps its
    ``initial`` value), per scan the final weights, and ``info`` (iterations, converged, stop
    reason, the final weighted error, time)."""
    t0 = time.perf_counter()
    barc = -math.log1p(-cfg.gnc_inlier_probability)
    values = gtsam.Values(initial)
    u = measurement_costs(rec, values)
    weights = [np.ones(len(x)) for x in u]
    flat = np.concatenate(u) if u else np.zeros(0)
    u_max = float(flat.max()) if len(flat) else 0.0
    info: dict[str, Any] = {"iterations": 0, "converged": True, "stop_reason": "all_inliers",
                            "final_error": None}
    if u_max <= barc:  # every measurement already within the threshold
        info["time_s"] = time.perf_counter() - t0
        return values, weights, info
    mu = 2.0 * u_max / barc if cfg.gnc_loss == "gm" else barc / (2.0 * u_max - barc)
    lm = LMSettings(max_iterations=cfg.max_iterations)
    prev = math.inf
    info["stop_reason"] = "max_iterations"
    info["converged"] = False
    for it in range(1, GNC_MAX_ITERATIONS + 1):
        weights = [_gnc_weights(x, mu, barc, cfg.gnc_loss) for x in u]
        graph = build_graph(rec, weights=weights)
        solved, lm_info = levenberg_marquardt(graph, _restricted(values, graph), lm)
        for key in solved.keys():
            if gtsam.Symbol(key).chr() == ord("x"):
                values.update(key, solved.atPose2(key))
            else:
                values.update(key, solved.atVector(key))
        cost = lm_info["final_error"]
        info["iterations"], info["final_error"] = it, cost
        flat = np.concatenate(weights)
        if cfg.gnc_loss == "tls" and np.all(np.minimum(flat, 1.0 - flat) <= GNC_WEIGHTS_TOL):
            info["stop_reason"], info["converged"] = "binary_weights", True
            break
        if cfg.gnc_loss == "gm" and mu <= 1.0:
            info["stop_reason"], info["converged"] = "mu_reached_one", True
            break
        if abs(prev - cost) <= GNC_COST_TOL * max(abs(cost), 1e-300):
            info["stop_reason"], info["converged"] = "cost_converged", True
            break
        prev = cost
        u = measurement_costs(rec, values)
        mu = max(1.0, mu / GNC_MU_STEP) if cfg.gnc_loss == "gm" else mu * GNC_MU_STEP
    info["time_s"] = time.perf_counter() - t0
    return values, weights, info
