"""Measurement-to-landmark association on the line manifold.

All distances are squared Mahalanobis distances of innovations computed in the chart aligned to
each landmark (:func:`linesam.geometry.lines.align_to`), so a measurement written as the twin
``(-rho, theta + pi)`` of a landmark near the origin is still recognised as the same line.
"""

from __future__ import annotations

import functools

import numpy as np
from numpy.typing import NDArray

from linesam.geometry.lines import align_to, flip_covariance


def inv2(S: NDArray) -> tuple[NDArray, NDArray]:
    """Inverse and determinant of stacked 2x2 matrices ``(..., 2, 2)`` (closed form)."""
    a, b, c, d = S[..., 0, 0], S[..., 0, 1], S[..., 1, 0], S[..., 1, 1]
    det = a * d - b * c
    with np.errstate(divide="ignore", invalid="ignore"):  # callers check det
        inv = np.stack([np.stack([d, -b], -1), np.stack([-c, a], -1)], -2) / det[..., None, None]
    return inv, det


def aligned_innovations(means: NDArray, covs: NDArray, z: NDArray, R: NDArray):
    """Innovations of every measurement against every landmark.

    ``means`` (K, 2) landmark lines (signed chart), ``covs`` (K, 2, 2); ``z`` (M, 2), ``R``
    (M, 2, 2). Returns ``nu`` (M, K, 2), ``S`` (M, K, 2, 2), ``S_inv``, ``det``, ``d2`` (M, K)
    and ``R_aligned`` (M, K, 2, 2), the measurement covariance in each landmark's chart.
    """
    z_al, flip = align_to(means[None, :, :], z[:, None, :])
    R_al = flip_covariance(np.broadcast_to(R[:, None], (*flip.shape, 2, 2)), flip)
    nu = z_al - means[None]
    S = covs[None] + R_al
    S_inv, det = inv2(S)
    d2 = np.einsum("mki,mkij,mkj->mk", nu, S_inv, nu)
    return nu, S, S_inv, det, d2, R_al


@functools.lru_cache(maxsize=4096)
def gate(probability: float, dof: int = 2) -> float:
    """Chi-square gate on the squared Mahalanobis distance (cached: JCBB asks for it per
    hypothesis size on every call)."""
    # imported here: scipy.stats takes ~1 s to load, too long for every CLI start
    from scipy.stats import chi2

    return float(chi2.ppf(probability, dof))


def nearest_neighbour(d2: NDArray, threshold: float, method: str = "gnn") -> NDArray[np.int64]:
    """Assign measurements (rows) to landmarks (columns), at most one each, within ``threshold``.

    ``method`` "gnn": global nearest neighbour (minimum total distance, Hungarian algorithm);
    "nn": greedy, closest pairs first. Returns, per measurement, the landmark index or -1.
    """
    m, k = d2.shape
    out = np.full(m, -1, dtype=np.int64)
    if m == 0 or k == 0:
        return out
    if method == "gnn":
        # imported here: scipy.optimize takes ~1 s to load, too long for every CLI start
        from scipy.optimize import linear_sum_assignment

        big = threshold * 1e3 + 1.0
        cost = np.where(d2 <= threshold, d2, big)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] <= threshold
        out[rows[ok]] = cols[ok]
        return out
    if method == "nn":
        order = np.argsort(d2, axis=None)
        used_r, used_c = np.zeros(m, bool), np.zeros(k, bool)
        for flat in order:
            r, c = divmod(int(flat), k)
            if d2[r, c] > threshold:
                break
            if not used_r[r] and not used_c[c]:
                out[r] = c
                used_r[r] = used_c[c] = True
        return out
    raise ValueError(f"unknown association method {method!r}")
