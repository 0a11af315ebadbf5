"""The batch solve of a smoother's graph (:func:`optimize`): linesam's Levenberg-Marquardt, or
GTSAM's Gauss-Newton or Dogleg (``SmootherConfig.optimizer``).

LM accepts only steps that lower the error, so its final error never exceeds its initial one;
GTSAM's Gauss-Newton may end above it (the ``batch`` back-end then keeps iSAM2's estimate,
:func:`~linesam.backends.smoothers.batch.best_solve`). Errors are GTSAM's
(``0.5 * sum of squared whitened residuals``).
"""

from __future__ import annotations

import time
from typing import Any

import gtsam

from linesam.backends.smoothers.config import SmootherConfig
from linesam.factors.solve import LMSettings, levenberg_marquardt


def optimize(graph, initial, cfg: SmootherConfig) -> tuple[gtsam.Values, dict[str, Any]]:
    """Batch solve; returns the values and diagnostics (iterations, converged, initial and final
    error, stopping reason, time). "lm" is linesam's Levenberg-Marquardt on a Python-owned
    ``Values`` (:mod:`linesam.factors.solve`: no copy of the ``Values`` per factor callback);
    "gn" and "dogleg" are GTSAM's optimisers (their callbacks copy the ``Values``)."""
    if cfg.optimizer == "lm":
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
