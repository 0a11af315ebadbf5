"""Joint compatibility branch and bound (Neira and Tardós, 2001), with a bound on the pairs a
branch can still reach.

The hypothesis sought: the most pairs, then the least joint distance, among the hypotheses
built measurement by measurement (in index order) whose every partial hypothesis is jointly
compatible: the stacked innovation of its ``k`` pairs within the chi-square gate of ``2k``
degrees of freedom at the individual gate's probability (:class:`~linesam.association.
hypothesiser.Hypotheses`). Only individually compatible pairs are candidates; a measurement
with none is unpaired in every hypothesis, so the search runs over the others alone.

The search is depth first, a measurement's candidates in order of individual distance, then the
branch that leaves it unpaired. A node holds the innovations of every candidate of the
measurements still to decide conditioned on the node's pairs (mean and covariance, a Schur
complement), so the joint distance of a child is the node's plus one 2-dof increment and a
child's conditioning is a rank-2 update: no stacked system is solved again. At each node:

* a candidate of a later measurement ``r`` steps ahead whose distance with the node's pairs
  already exceeds the gate of ``k + 1 + r`` pairs is dead: adding pairs never lowers a joint
  distance (a quadratic form of a sub-vector is at most the whole one's), and at most ``r``
  pairs come between;
* the pairs still achievable are at most a maximum matching of the live candidates between the
  undecided measurements and the unused landmarks (augmenting paths); before any of that, at
  most one of all candidates of the undecided measurements (computed once per search);
* a branch that cannot reach more pairs than the best hypothesis, or as many with a smaller
  joint distance (at least the node's plus the least increment of a live candidate), is cut;
  a measurement with no live candidate is skipped (left unpaired) without a node of its own.

The bounds cut only branches that cannot win, so the result is that of the exhaustive search
(between hypotheses of equal size and joint distance, the first in search order).
:data:`MAX_NODES` caps the nodes of one search as a last resort (never reached in the tests and
benchmarks); past it the best hypothesis found so far is returned.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from linesam.association.base import Associator, gate, register
from linesam.association.hypothesiser import Hypotheses

#: nodes of one search after which JCBB returns the best hypothesis found so far
MAX_NODES = 100_000


def _max_matching(rows: NDArray, cols: NDArray) -> int:
    """Size of a maximum matching of the bipartite graph with edges ``(rows[e], cols[e])``
    (augmenting paths; the graphs of a scan are small)."""
    return _Matching(rows, cols).grow(sorted(set(rows.tolist())))[-1]


class _Matching:
    """Augmenting-path (Kuhn) matching, grown one row at a time: after each row the matching
    is a maximum one of the rows added so far."""

    def __init__(self, rows: NDArray, cols: NDArray) -> None:
        self.adj: dict[int, list[int]] = {}
        for r, c in zip(rows.tolist(), cols.tolist(), strict=True):
            self.adj.setdefault(r, []).append(c)
        self.owner: dict[int, int] = {}

    def _augment(self, r: int, seen: set[int]) -> bool:
        for c in self.adj.get(r, ()):
            if c not in seen:
                seen.add(c)
                if c not in self.owner or self._augment(self.owner[c], seen):
                    self.owner[c] = r
                    return True
        return False

    def grow(self, rows) -> list[int]:
        """Add ``rows`` in turn; the matching's size after each."""
        size, out = 0, []
        for r in rows:
            size += self._augment(r, set())
            out.append(size)
        return out


def jcbb(hyp: Hypotheses, max_nodes: int = MAX_NODES) -> tuple[NDArray[np.int64], int]:
    """The JCBB hypothesis of ``hyp`` (module docstring): per measurement the landmark or -1,
    and the number of search nodes visited."""
    d2_ic, ok = hyp.d2, hyp.compatible
    m, n_land = d2_ic.shape
    out = np.full(m, -1, dtype=np.int64)
    rows = [i for i in range(m) if ok[i].any()]
    n = len(rows)
    if n == 0:
        return out, 0
    joint = hyp.joint
    cands = [[int(j) for j in np.argsort(d2_ic[i]) if ok[i, j]] for i in rows]
    # candidate pairs in search order: measurement by measurement, each by individual distance;
    # the candidates of the measurements from the k-th on are a suffix, from start[k]
    order = np.array([joint.index[(i, j)] for i, cs in zip(rows, cands, strict=True)
                      for j in cs], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum([len(c) for c in cands])])
    land = np.array([j for cs in cands for j in cs], dtype=np.int64)
    rowpos = np.repeat(np.arange(n), [len(c) for c in cands])
    ix = (2 * order[:, None] + np.arange(2)).ravel()
    S0, v0 = joint.S[np.ix_(ix, ix)], joint.v[ix]
    limits = np.array([0.0] + [gate(hyp.gate_probability, 2 * k) for k in range(1, n + 1)])
    # pairs reachable by the measurements from the k-th on, whatever the joint gate: a maximum
    # matching of their candidates, grown from the last measurement back
    reach0 = [*_Matching(rowpos, land).grow(range(n - 1, -1, -1))[::-1], 0]
    free = np.ones(n_land, dtype=bool)  # landmarks the current branch has not paired
    best: list = [[], np.inf]
    nodes = [0]

    def leaf(pairs: list[tuple[int, int]], d2: float) -> None:
        if len(pairs) > len(best[0]) or (len(pairs) == len(best[0]) and d2 < best[1]):
            best[0], best[1] = list(pairs), d2

    def cut(h: int, reach: int, d2_least: float) -> bool:
        """No completion with at most ``reach`` more pairs, each adding at least
        ``d2_least - d2`` beyond the node's first, beats the best."""
        return h + reach < len(best[0]) or (h + reach == len(best[0]) and d2_least >= best[1])

    def node(k: int, pairs: list[tuple[int, int]], d2: float, S: NDArray, v: NDArray) -> None:
        """Decide measurements ``k, k+1, ...`` given ``pairs`` (joint distance ``d2``); ``S``,
        ``v``: the candidates' (from ``start[k]``) innovations conditioned on ``pairs``."""
        nodes[0] += 1
        h = len(pairs)
        if k == n or reach0[k] == 0 or nodes[0] > max_nodes:
            leaf(pairs, d2)
            return
        if cut(h, reach0[k], d2):  # a completion that ties the count adds a pair (>= 0)
            return
        # increments of the joint distance by each candidate: r^T B^-1 r, B its 2x2 block
        dg = np.diagonal(S)
        a, b, c_, = dg[0::2], np.diagonal(S, 1)[0::2], dg[1::2]
        det = a * c_ - b * b
        r0, r1 = v[0::2], v[1::2]
        inc = (c_ * r0 * r0 - 2.0 * b * r0 * r1 + a * r1 * r1) / det
        ahead = rowpos[start[k]:] - k
        alive = (det > 0) & (d2 + inc <= limits[np.minimum(h + 1 + ahead, n)])
        if h:
            alive &= free[land[start[k]:]]
        live = np.flatnonzero(alive)
        if len(live) == 0:
            leaf(pairs, d2)  # every later measurement unpaired
            return
        least = d2 + float(inc[live].min())
        live_rows = ahead[live]
        if live_rows[0] > 0:  # no live candidate of measurement k: on to the next that has one
            skip = int(live_rows[0])
            c = 2 * (start[k + skip] - start[k])
            node(k + skip, pairs, d2, S[c:, c:], v[c:])
            return
        if cut(h, int(np.count_nonzero(np.diff(live_rows))) + 1, least):
            return
        reach = _max_matching(live_rows, land[start[k]:][live])
        if cut(h, reach, least):
            return
        q = start[k + 1] - start[k]  # row k's candidates
        c = 2 * q
        for p in live[:np.searchsorted(live, q)]:  # row k's live candidates, in order
            if h + reach < len(best[0]):
                break
            if cut(h, reach, d2 + float(inc[p])) or cut(h + 1, reach0[k + 1], d2 + float(inc[p])):
                continue
            pa = slice(2 * p, 2 * p + 2)
            Binv = np.array([[c_[p], -b[p]], [-b[p], a[p]]]) / det[p]
            K = S[c:, pa] @ Binv
            j = int(land[start[k] + p])
            free[j] = False
            node(k + 1, [*pairs, (rows[k], j)], d2 + float(inc[p]),
                 S[c:, c:] - K @ S[pa, c:], v[c:] - K @ v[pa])
            free[j] = True
        if not cut(h, reach0[k + 1], d2):
            node(k + 1, pairs, d2, S[c:, c:], v[c:])

    with np.errstate(divide="ignore", invalid="ignore"):  # a singular block is no candidate
        node(0, [], 0.0, S0, v0)
    for i, j in best[0]:
        out[i] = j
    return out, nodes[0]


@register
class JointCompatibility(Associator):
    """Joint compatibility branch and bound (module docstring): the most pairs whose stacked
    innovation is jointly compatible, with the joint covariance of the prediction and of the
    scan's measurements."""

    name = "jcbb"
    description = "joint compatibility branch and bound (Neira and Tardós 2001)"

    def assign(self, hyp: Hypotheses) -> NDArray[np.int64]:
        return jcbb(hyp)[0]
