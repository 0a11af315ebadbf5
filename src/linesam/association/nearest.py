"""Nearest-neighbour associators: each measurement's pair chosen by its individual distance
alone, within the individual gate, one landmark per measurement and one measurement per
landmark."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.association.base import Associator, register
from linesam.association.hypothesiser import Hypotheses


@register
class GlobalNearestNeighbour(Associator):
    """The assignment of least total distance among the pairs within the gate (Hungarian
    algorithm, :func:`scipy.optimize.linear_sum_assignment`); a pair beyond the gate costs more
    than any assignment of gated pairs, so it is taken only where nothing else is, and then
    dropped."""

    name = "gnn"
    description = "global nearest neighbour (least total distance, Hungarian)"

    def assign(self, hyp: Hypotheses) -> NDArray[np.int64]:
        # imported here: the registry is imported by configuration validation (kept fast)
        from scipy.optimize import linear_sum_assignment

        d2, threshold = hyp.d2, hyp.ic_gate
        out = np.full(d2.shape[0], -1, dtype=np.int64)
        if d2.size == 0:
            return out
        big = threshold * 1e3 + 1.0
        cost = np.where(d2 <= threshold, d2, big)
        rows, cols = linear_sum_assignment(cost)
        ok = cost[rows, cols] <= threshold
        out[rows[ok]] = cols[ok]
        return out


@register
class NearestNeighbour(Associator):
    """Greedy: the closest pair first, then the closest among the measurements and landmarks
    left, until no pair within the gate is left."""

    name = "nn"
    description = "greedy nearest neighbour (closest pairs first)"

    def assign(self, hyp: Hypotheses) -> NDArray[np.int64]:
        d2, threshold = hyp.d2, hyp.ic_gate
        m, k = d2.shape
        out = np.full(m, -1, dtype=np.int64)
        if d2.size == 0:
            return out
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
