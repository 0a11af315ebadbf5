"""Hindsight realignment of the trajectory pieces that follow a weak heading link
(:func:`realign_segments`, run by the ``batch`` back-end before the re-association).

An odometry step whose heading std exceeds ``realign_heading_std_deg`` barely fixes the heading
of what follows; in a scene with a near rotational symmetry the online association can lock onto
a rotated copy of the map, consistently, so that no residual test sees it. A *segment* is the
poses from one weak step ``a`` to the next ``b`` (``a..b-1``); its *prefix* is every factor on
the poses before ``a``. Each segment is tried rotated about its first pose by a few angles
``d`` [rad] (counter-clockwise, map frame), each hypothesis re-associated by nearest neighbour
and solved; the costs are chi-square values (twice GTSAM's error, dimensionless) plus the
new-landmark gate per line first seen in the segment.

Pieces: the rigid score over a 2.5 deg grid (:func:`_segment_costs`, vectorised; its minima are
the candidates), the nearest-neighbour association of a segment (:func:`_nearest_lines`), the
solves of a hypothesis on the whole prefix + segment graph (:func:`_solved`) or on the segment
with the prefix as one Gaussian factor (:func:`_prefix_prior`, :func:`_solved_window`), and the
decision (:func:`_rotation_wins`). Poses are (N, 3) arrays (x, y [m], psi [rad]); lines are
dicts id -> (rho, theta); circles dicts id -> (cx, cy, r). Measurements behind the design:
docs/design-smoothers.md, section 5.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
from numpy.typing import NDArray
from scipy.stats import chi2

from linesam.association.hypothesiser import block_diagonal
from linesam.backends.circle_map import C
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.records import (
    _circles_of,
    _record_until,
    _scan_blocks,
    _values_of,
    _with_first_seen,
)
from linesam.backends.smoothers.solve import optimize
from linesam.factors.graph import (
    GraphRecord,
    L,
    X,
    build_graph,
    poses_of,
)
from linesam.factors.line_factor import line_error
from linesam.factors.solve import LMSettings
from linesam.geometry.angles import wrap_angle
from linesam.geometry.lines import line_residual
from linesam.geometry.transforms import between, g, h

#: Relative cost difference below which a realignment hypothesis ties with no rotation
#: (:func:`realign_segments`; not a setting): the batch LM's relative decrease tolerance.
REALIGN_TIE = LMSettings().relative_tol


def _rotate_about(P: NDArray, c: NDArray, d: float) -> NDArray:
    """Poses (N, 3) rotated by ``d`` [rad] about the map point ``c``."""
    Rm = np.array([[np.cos(d), -np.sin(d)], [np.sin(d), np.cos(d)]])
    out = P.copy()
    out[:, :2] = (P[:, :2] - c) @ Rm.T + c
    out[:, 2] = wrap_angle(P[:, 2] + d)
    return out


def _d2_to_lines(pose: NDArray, z: NDArray, R: NDArray, lines: NDArray) -> NDArray:
    """(m, L) squared Mahalanobis distances (measurement covariances ``R`` (m, 2, 2)) of the
    measurements ``z`` (m, 2) from ``pose`` to each of ``lines`` (L, 2)."""
    m, n = len(z), len(lines)
    e, _, _ = line_error(pose, np.tile(lines, (m, 1)), np.repeat(z, n, 0))
    Ri = np.repeat(np.linalg.inv(R), n, 0)
    return np.einsum("mi,mij,mj->m", e, Ri, e).reshape(m, n)


#: (rotation, measurement, line) triples per chunk of :func:`_segment_costs` (about 150 MB
#: with the observation model's Jacobians).
_SCORE_CHUNK = 200_000


def _odometry_d2s(P: NDArray, k: int, u: NDArray, Q: NDArray) -> NDArray:
    """Squared Mahalanobis distance of odometry step ``k`` (pose k-1 to k) in each of a stack
    of trajectories ``P`` (G, N, 3): (G,)."""
    r = between(P[:, k - 1], P[:, k]) - u
    r[:, 2] = wrap_angle(r[:, 2])
    return np.einsum("gi,ij,gj->g", r, np.linalg.inv(Q), r)


def _segment_costs(P: NDArray, a: int, b: int, ds: NDArray, odo: dict, seg: list,
                   ref: NDArray, new_gate: float, headings: NDArray | None = None) -> NDArray:
    """Cost of rotating poses ``a..b-1`` by each angle in ``ds`` (G,) [rad] about pose ``a``
    (see :func:`realign_segments`): (G,) costs, vectorised over the rotations, the segment's
    measurements and ``ref``'s lines. The odometry steps into and out of the segment, the
    compass readings ``headings`` ((n, 3) pose index, psi, sigma [rad]) inside it, and per
    measurement the squared Mahalanobis distance to its nearest ``ref`` line (the lines first
    seen before it), capped at ``new_gate``. ``seg``: the segment's scans as ``(pose index, z,
    R blocks)``."""
    ds = np.asarray(ds, float)
    c, s_ = np.cos(ds), np.sin(ds)
    Rm = np.stack([np.stack([c, -s_], -1), np.stack([s_, c], -1)], -2)  # (G, 2, 2)
    Pn = np.repeat(P[None], len(ds), axis=0)
    c0 = P[a, :2]
    Pn[:, a:b, :2] = np.einsum("gij,sj->gsi", Rm, P[a:b, :2] - c0) + c0
    Pn[:, a:b, 2] = wrap_angle(P[a:b, 2][None] + ds[:, None])
    cost = _odometry_d2s(Pn, a, *odo[a]) + (_odometry_d2s(Pn, b, *odo[b]) if b in odo else 0.0)
    if headings is not None and len(headings):
        hd = headings[(headings[:, 0] >= a) & (headings[:, 0] < b)]
        dpsi = wrap_angle(Pn[:, hd[:, 0].astype(int), 2] - hd[:, 1])
        cost = cost + np.sum((dpsi / hd[:, 2]) ** 2, axis=1)
    if seg and len(ref):
        k = np.concatenate([np.full(len(z), kk) for kk, z, _ in seg])
        z = np.concatenate([zz for _, zz, _ in seg]).reshape(-1, 2)
        Ri = np.linalg.inv(np.concatenate([R for _, _, R in seg]).reshape(-1, 2, 2))
        chunk = max(1, _SCORE_CHUNK // (len(ds) * len(ref)))  # bounded memory (G, chunk, L)
        for i in range(0, len(k), chunk):
            sl = slice(i, i + chunk)
            pred = h(Pn[:, k[sl]][:, :, None, :], ref[None, None], signed=True).line
            res, _ = line_residual(z[None, sl, None, :], pred)  # (G, m, L, 2)
            d2 = np.einsum("gmli,mij,gmlj->gml", res, Ri[sl], res)
            cost = cost + np.minimum(d2.min(axis=2), new_gate).sum(axis=1)
    return cost


def greedy_by_row(D: NDArray, gate: float) -> NDArray[np.int64]:
    """Per row of ``D`` (m, L), the column it takes or -1: rows in order of their smallest
    distance, each taking its nearest column within ``gate`` not taken by an earlier row (unlike
    ``nearest_neighbour(..., "nn")``, which orders all pairs)."""
    out = np.full(len(D), -1, dtype=np.int64)
    if D.size == 0:
        return out
    taken: set[int] = set()
    for i in np.argsort(D.min(axis=1)):
        for jj in np.argsort(D[i]):
            if D[i, jj] > gate:
                break
            if int(jj) not in taken:
                out[i] = jj
                taken.add(int(jj))
                break
    return out


def _nearest_lines(seg: list, blocks: list[NDArray], P: NDArray, lines: dict[int, NDArray],
                   gate: float, next_id: int) -> tuple[list, dict[int, NDArray], int]:
    """Nearest-neighbour association of a segment's scans, in time order, at the poses ``P``:
    each measurement (the closest first) takes the nearest line within ``gate`` (squared
    Mahalanobis distance under its own covariance) not yet taken in its scan, among ``lines``
    and the lines started earlier in the segment; the others start new lines (ids from
    ``next_id``, initialised through ``g``). Returns the scans, all lines and the next id."""
    lines = dict(lines)
    out = []
    for (k, _, z, R), Rb in zip(seg, blocks, strict=True):
        ids_l = list(lines)
        D = _d2_to_lines(P[k], z, Rb, np.array([lines[j] for j in ids_l]).reshape(-1, 2))
        col = greedy_by_row(D, gate)
        new_ids = [ids_l[c] if c >= 0 else -1 for c in col]
        for i in np.flatnonzero(col < 0):
            new_ids[i] = next_id
            lines[next_id] = g(P[k], z[i]).line
            next_id += 1
        out.append((k, new_ids, z, R))
    return out, lines, next_id


def _solved(r: GraphRecord, P0: NDArray, lines0: dict[int, NDArray], a: int, new_gate: float,
            cfg: SmootherConfig, circles0: dict[int, NDArray] | None = None
            ) -> tuple[float, NDArray, dict[int, NDArray], dict[int, NDArray]]:
    """Cost, poses, lines and circles of the optimum of the record ``r`` (poses
    ``0..len(P0)-1``) from ``P0``, ``lines0`` and ``circles0`` (the record's circles): its
    chi-square (twice GTSAM's error; with a robust kernel, twice its robust cost) plus
    ``new_gate`` per line first seen at pose ``a`` or later (see :func:`realign_segments`).
    The graph has the back-end's robust kernel, as the final solve. Without ``circles0`` the
    circles start at their priors."""
    r = _with_first_seen(r)
    if circles0 is None:
        circles0 = {c: mean for c, mean, _ in r.circle_priors}
    v, info = optimize(build_graph(r, cfg.robust, cfg.robust_k),
                       _values_of(P0, lines0, r.first_seen, circles0), cfg)
    n_new = sum(1 for k, _ in r.first_seen.values() if k >= a)
    return (2.0 * info["final_error"] + new_gate * n_new, poses_of(v, len(P0)),
            {j: v.atVector(L(j)) for j in r.first_seen}, _circles_of(v, r))


def _prefix_prior(graph, values: gtsam.Values, a: int, line_ids: list[int],
                  circle_ids: list[int] = ()) -> gtsam.CustomFactor:
    """The prefix (poses ``0..a-1``, its lines and the circles, solved: ``values``) as one
    Gaussian factor on its last pose, its lines and the circles ``circle_ids``: their joint
    marginal information at the prefix optimum (the Schur complement of the other prefix
    poses), as a whitened error ``U d`` with ``U^T U`` that information and ``d`` the Pose2
    tangent of ``x{a-1}`` (local coordinates at the optimum, Jacobian
    ``Pose2.LogmapDerivative``) and the lines' and circles' differences from their optimum."""
    keys = [X(a - 1), *[L(j) for j in line_ids], *[C(c) for c in circle_ids]]
    info = gtsam.Marginals(graph, values).jointMarginalInformation(
        gtsam.KeyVector(keys)).fullMatrix()
    U = np.linalg.cholesky(0.5 * (info + info.T)).T
    x0 = values.atPose2(X(a - 1))
    v0 = [values.atVector(k) for k in keys[1:]]
    blocks, o = [U[:, :3]], 3
    for v_ in v0:
        blocks.append(U[:, o:o + len(v_)])
        o += len(v_)

    def error(this: gtsam.CustomFactor, v: gtsam.Values, H: list | None) -> NDArray:
        d = np.concatenate([x0.localCoordinates(v.atPose2(keys[0])),
                            *[v.atVector(k) - v0[i] for i, k in enumerate(keys[1:])]])
        if H is not None:
            H[0] = blocks[0] @ gtsam.Pose2.LogmapDerivative(d[:3])
            for i, B in enumerate(blocks[1:], start=1):
                H[i] = B
        return U @ d

    return gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(len(U)), keys, error)


def _solved_window(scans: list, rec: GraphRecord, prior: gtsam.CustomFactor, prior_error: float,
                   P0: NDArray, lines0: dict[int, NDArray], a: int, b: int,
                   prefix_ids: set[int], new_gate: float, cfg: SmootherConfig,
                   circles0: dict[int, NDArray] | None = None
                   ) -> tuple[float, NDArray, dict[int, NDArray], dict[int, NDArray]]:
    """:func:`_solved` of the prefix + segment graph with the prefix replaced by ``prior``
    (:func:`_prefix_prior`, which holds the circles' priors; ``prior_error``: the prefix's own
    error at its optimum): only the segment's poses ``a-1..b-1``, ``scans``, the lines and the
    circles ``circles0`` are variables, so a solve costs the segment's size, not the whole
    graph's. ``rec``: odometry, compass, scan covariances and circle observations."""
    win = GraphRecord(None, [o for o in rec.odometry if a <= o[0] < b],
                      [hd for hd in rec.headings if a <= hd[0] < b], scans, {}, rec.scan_covs,
                      circle_obs=[o for o in rec.circle_obs if a <= o[0] < b])
    graph = build_graph(win, cfg.robust, cfg.robust_k)
    graph.add(prior)
    ids = sorted(prefix_ids | {j for _, js, _, _ in scans for j in js})
    init = gtsam.Values()
    for k in range(a - 1, b):
        init.insert(X(k), gtsam.Pose2(*P0[k]))
    for j in ids:
        init.insert(L(j), np.asarray(lines0[j], float))
    if circles0 is None:  # at their priors
        circles0 = {c: mean for c, mean, _ in rec.circle_priors}
    for c, v_ in circles0.items():
        init.insert(C(c), np.asarray(v_, float))
    v, info = optimize(graph, init, cfg)
    P = P0.copy()
    P[a - 1:b] = [[v.atPose2(X(k)).x(), v.atPose2(X(k)).y(), v.atPose2(X(k)).theta()]
                  for k in range(a - 1, b)]
    n_new = sum(1 for j in ids if j not in prefix_ids)
    return (2.0 * (info["final_error"] + prior_error) + new_gate * n_new, P,
            {j: v.atVector(L(j)) for j in ids}, {c: v.atVector(C(c)) for c in circles0})


def _without_model_error(seg: list, errors: dict[int, NDArray], scan_covs: dict[int, NDArray]
                         ) -> tuple[list, dict[int, NDArray]]:
    """The scans ``seg`` and their joint covariances with each measurement's curvature model
    error (:attr:`GraphRecord.model_errors`, the error of its online pairing) taken out."""
    out, covs = [], {}
    for k, ids, z, R in seg:
        e = errors.get(k)
        if e is None:
            out.append((k, ids, z, R))
            if k in scan_covs:
                covs[k] = scan_covs[k]
            continue
        out.append((k, ids, z, R - e))
        if k in scan_covs:
            covs[k] = scan_covs[k] - block_diagonal(list(e))
    return out, covs


def _rotation_wins(c_none: float, c_best: float, margin: float) -> bool:
    """Whether a rotation hypothesis of cost ``c_best`` is taken against no rotation's
    ``c_none`` (chi-square costs of :func:`realign_segments`): it must be lower by more than
    ``margin`` plus :data:`REALIGN_TIE` times ``c_none``. Costs closer than the solves' own
    resolution (LM stops at a relative decrease of ``relative_tol``) are one optimum: a
    candidate that converged back to no rotation ties with it, and rounding noise must not
    decide the tie (docs/design-smoothers.md, section 5)."""
    return c_none - c_best > margin + REALIGN_TIE * abs(c_none)


def _candidate_rotations(P: NDArray, a: int, b: int, grid: NDArray, none: int, odo: dict,
                         seg: list, blocks: list[NDArray], ref: NDArray, new_gate: float,
                         headings: NDArray, n: int) -> list[int]:
    """Indices into ``grid`` of the ``n`` lowest local minima, beyond two grid steps from no
    rotation (index ``none``), of the rigid score of segment ``a..b-1`` of ``P``
    (:func:`_segment_costs` against the prefix's lines ``ref``)."""
    seg_rigid = [(sc[0], sc[2], bl) for sc, bl in zip(seg, blocks, strict=True)]
    rigid = _segment_costs(P, a, b, grid, odo, seg_rigid, ref, new_gate, headings)
    is_min = (rigid <= np.roll(rigid, 1)) & (rigid <= np.roll(rigid, -1))
    is_min[np.abs(np.arange(len(grid)) - none) <= 2] = False
    return sorted(np.flatnonzero(is_min), key=lambda i: rigid[i])[:n]


@dataclass(frozen=True)
class _Segment:
    """What every hypothesis of segment ``a..b-1`` shares: its scans ``seg`` (without their
    online model error) and their covariance ``blocks``, the prefix record ``pre`` and the
    record up to ``b`` (``head``), the scans' covariances ``plain_covs``, the prefix's marginal
    ``prior`` (None: the whole prefix is solved) and its error ``prior_error``, the prefix's
    optimum lines ``L_pre`` and circles ``C_pre``, the lines a measurement may pair with
    (``ref_ids``) and the id of the next new line."""

    a: int
    b: int
    seg: list
    blocks: list[NDArray]
    pre: GraphRecord
    head: GraphRecord
    plain_covs: dict[int, NDArray]
    prior: gtsam.CustomFactor | None
    prior_error: float
    L_pre: dict[int, NDArray]
    C_pre: dict[int, NDArray]
    ref_ids: list[int]
    next_id: int


def _hypothesis(s: _Segment, P0: NDArray, d: float, gate: float, new_gate: float,
                cfg: SmootherConfig) -> tuple:
    """The segment's poses of ``P0`` rotated by ``d`` [rad] about its first pose, then
    ``realign_rounds`` rounds of nearest-neighbour association and solve. Returns its cost,
    poses, lines, circles, record and next line id (raises GTSAM's RuntimeError if a solve
    fails)."""
    a = s.a
    Pc = _rotate_about(P0, P0[a, :2], d)
    Pc[:a] = P0[:a]
    lines_c, circles_c = dict(s.L_pre), dict(s.C_pre)
    for rnd in range(cfg.realign_rounds):
        # the rotated guess is rough: the first round gates at the new-landmark gate, the
        # later ones (at an optimum) at the association gate
        g_r = new_gate if rnd == 0 else gate
        scans_c, paired, nid = _nearest_lines(
            s.seg, s.blocks, Pc, {j: lines_c[j] for j in s.ref_ids}, g_r, s.next_id)
        lines_c = {**lines_c, **paired}  # with the prefix lines left out
        # circle measurements keep their circles (not re-paired)
        r = GraphRecord(s.pre.prior, s.head.odometry, s.head.headings, s.pre.scans + scans_c,
                        {}, {**s.head.scan_covs, **s.plain_covs},
                        circle_priors=s.head.circle_priors, circle_obs=s.head.circle_obs)
        if s.prior is None:
            cost, Pc, lines_c, circles_c = _solved(r, Pc, lines_c, a, new_gate, cfg, circles_c)
        else:
            cost, Pc, lines_c, circles_c = _solved_window(
                scans_c, r, s.prior, s.prior_error, Pc, lines_c, a, s.b, set(s.L_pre),
                new_gate, cfg, circles_c)
    return cost, Pc, lines_c, circles_c, r, nid


def realign_segments(rec: GraphRecord, values: gtsam.Values, n_poses: int,
                     cfg: SmootherConfig, retired_at: dict[int, int] | None = None
                     ) -> tuple[GraphRecord, gtsam.Values, int]:
    """Re-align the trajectory pieces that follow a weak heading link: several rotation
    hypotheses, each re-associated and scored against the map built before the piece.

    An odometry step whose heading std exceeds ``realign_heading_std_deg`` barely fixes the
    heading of what follows; in a scene with a near rotational symmetry (the arena seen from
    its centre) the association can then lock onto a rotated copy of the map, consistently, so
    no residual test sees it, and a whole-graph optimum has absorbed it. Segments (poses from
    one weak step ``a`` to the next ``b``) are taken in time order. The *prefix* (every factor
    on poses before ``a``, with the decisions taken for earlier segments) is solved alone.
    Candidate rotations ``d`` of the segment about its first pose: the ``realign_candidates``
    lowest local minima, beyond two grid steps from none, of a rigid score on a 2.5 deg grid
    round the whole circle (:func:`_segment_costs` against the prefix's lines: no bound on
    ``d``; the odometry term is its prior). Each candidate and no rotation is a hypothesis:
    the segment's measurements are associated by nearest neighbour (:func:`_nearest_lines`)
    against the prefix's lines (or start new lines) at the rotated poses, the prefix + segment
    graph is solved, and the association is redone at the optimum (``realign_rounds`` solves;
    the first at the new-landmark gate, since the rotated guess is rough, the others at the
    association gate). A hypothesis's cost is the chi-square of its
    optimum (twice GTSAM's error) plus the new-landmark gate per line first seen in the
    segment (the price at which the online association starts a line). The current
    association, solved alone from the prefix's optimum, is the other cost of no rotation;
    the least-cost rotation is taken if it beats both costs of no rotation by more than
    ``realign_margin`` plus :data:`REALIGN_TIE` times that cost (a tie within the solves'
    resolution keeps no rotation). The segment's poses and association then become that
    hypothesis's (later segments keep theirs until judged). Returns the record, the values and
    the number of segments moved. No symmetry of the scene is assumed: the candidates come from
    the prefix's own lines. With ``realign_window`` the hypotheses' rounds (and the first costs)
    are solved against the prefix's marginal (:func:`_solved_window`); if a rotation is best
    there, it, no rotation and the kept association are costed again on the whole graph, and
    those costs decide.

    Circle landmarks: every circle's prior is in every prefix, and a segment's circle
    measurements keep their circle in every hypothesis (only line measurements are re-paired);
    a line a circle took over (``retired_at``: line -> the pose it was taken at) is no
    candidate after that pose, as online. The priors were fitted online, so a circle fitted
    from a misaligned estimate weighs against rotating a segment that sees its wall (not
    measured; docs/design-smoothers.md, section 5)."""
    limit = np.deg2rad(cfg.realign_heading_std_deg)
    weak = [k for k, _, Q in rec.odometry if np.sqrt(Q[2, 2]) > limit]
    if not weak or not rec.first_seen:
        return rec, values, 0
    gate = chi2.ppf(cfg.association.gate_probability, 2)
    new_gate = chi2.ppf(cfg.association.new_landmark_probability, 2)
    P = poses_of(values, n_poses)
    lines = {j: values.atVector(L(j)) for j in rec.first_seen}
    circles = _circles_of(values, rec)
    odo = {k: (u, Q) for k, u, Q in rec.odometry}
    hd = np.array([(k, psi, sigma) for k, psi, sigma in rec.headings], float).reshape(-1, 3)
    step = np.deg2rad(2.5)
    grid = step * np.arange(-71, 73)  # (-177.5, 180] deg
    NONE = 71  # no rotation
    next_id = max(rec.first_seen) + 1
    cur = _with_first_seen(GraphRecord(rec.prior, list(rec.odometry), list(rec.headings),
                                       list(rec.scans), {}, dict(rec.scan_covs),
                                       circle_priors=rec.circle_priors,
                                       circle_obs=rec.circle_obs))
    moved = 0
    for a, b in zip(weak, [*weak[1:], n_poses], strict=True):
        pre = _record_until(cur, a)
        seg = [sc for sc in cur.scans if a <= sc[0] < b]
        if not pre.first_seen or not seg:
            continue
        pre_graph = build_graph(pre, cfg.robust, cfg.robust_k)
        try:
            pv, pre_info = optimize(pre_graph, _values_of(P[:a], lines, pre.first_seen,
                                                          circles), cfg)
        except RuntimeError:
            continue
        P_pre = poses_of(pv, a)
        L_pre = {j: pv.atVector(L(j)) for j in pre.first_seen}
        C_pre = _circles_of(pv, pre)
        prior = None
        if cfg.realign_window:
            try:
                prior = _prefix_prior(pre_graph, pv, a, list(pre.first_seen), list(C_pre))
            except (RuntimeError, np.linalg.LinAlgError):
                prior = None  # no marginal: the whole prefix is solved with each hypothesis
        # the hypotheses re-pair the segment's measurements: without the model error of
        # their online pairing
        seg, plain_covs = _without_model_error(seg, rec.model_errors, cur.scan_covs)
        blocks = [_scan_blocks(GraphRecord(scans=[sc], scan_covs=plain_covs), 0) for sc in seg]

        head = _record_until(cur, b)
        P0 = P[:b].copy()
        P0[:a] = P_pre
        # a line a circle took over (at pose ``retired_at[j]``) takes no measurement after
        # it, in the hypotheses as online: the circle measures that wall
        ref_ids = [j for j in L_pre if (retired_at or {}).get(j, a) >= a]
        cands = _candidate_rotations(P0 if b == n_poses else np.vstack([P0, P[b:]]), a, b,
                                     grid, NONE, odo, seg, blocks,
                                     np.array([L_pre[j] for j in ref_ids]), new_gate, hd,
                                     cfg.realign_candidates)
        shared = _Segment(a, b, seg, blocks, pre, head, plain_covs, prior,
                          pre_info["final_error"], L_pre, C_pre, ref_ids, next_id)
        hyps = {}
        for i in [NONE, *cands]:
            try:
                hyps[i] = _hypothesis(shared, P0, float(grid[i]), gate, new_gate, cfg)
            except RuntimeError:
                continue
        best = min(hyps, key=lambda i: hyps[i][0], default=NONE)
        if best == NONE:
            continue
        keep_rec = GraphRecord(head.prior, head.odometry, head.headings,
                               [sc for sc in head.scans if sc[0] < a] + seg, {},
                               {**head.scan_covs, **plain_covs},  # costed like the others
                               circle_priors=head.circle_priors, circle_obs=head.circle_obs)
        try:  # the current association, kept unless a rotation beats it and NONE
            c_keep = _solved(keep_rec, P0, {**lines, **L_pre}, a, new_gate, cfg,
                             {**circles, **C_pre})[0]
            if prior is not None:  # the window screened; the whole graph decides
                full = {i: _solved(hyps[i][4], hyps[i][1], hyps[i][2], a, new_gate, cfg,
                                   hyps[i][3])
                        for i in {best, NONE} & set(hyps)}
                hyps.update({i: (*sol, *hyps[i][4:]) for i, sol in full.items()})
        except RuntimeError:
            continue
        c_none = min(c_keep, hyps[NONE][0]) if NONE in hyps else c_keep
        if not _rotation_wins(c_none, hyps[best][0], cfg.realign_margin):
            continue
        _, best_P, best_lines, best_circles, best_rec, best_next = hyps[best]
        next_id = best_next
        cur = _with_first_seen(GraphRecord(
            cur.prior, cur.odometry, cur.headings,
            best_rec.scans + [sc for sc in cur.scans if sc[0] >= b], {},
            {**cur.scan_covs, **plain_covs}, circle_priors=cur.circle_priors,
            circle_obs=cur.circle_obs))
        P[:b] = best_P
        lines.update(best_lines)
        circles.update(best_circles)
        moved += 1
    if not moved:
        return rec, values, 0
    return cur, _values_of(P, lines, cur.first_seen, circles), moved
