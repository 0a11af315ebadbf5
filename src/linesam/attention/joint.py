"""``joint``: a look-ahead over pan sequences on the joint pose-and-line covariance, with an
exploration value for the bearings the map does not know, in place of fixed full scans.

Like ``plan`` (:mod:`linesam.attention.planning`), ``joint`` scores pan sequences reachable
under the pan-rate limit over ``horizon`` steps (at least :func:`reach_steps`: 7 at 30 deg
per step) and pings the first pan of the best (receding horizon). The look-ahead starts from
the estimate after the last step predicted through the coming step's odometry (pose and
covariance: :func:`predict_prior`) and then follows, with ``[attention] motion = "auto"``
(joint's default) or "plan", the vehicle's commanded motion where the simulator declares it
(``planned_motion``, :mod:`linesam.attention.loop`), else the coming odometry repeated. It
differs in four ways, each measured against an oracle that knows the truth
(``scripts/diag_attention_ceiling.py``:
pointing with the true future poses, the true walls and the EKF's full covariance gave 0.79x
the sweep's median ATE on tuning seeds 100000-100019 of the narrow-sector arena, ``plan``
1.11x):

* **the joint covariance**: the state of the look-ahead is the pose and the local map's lines
  with the estimate's pose-line cross-covariances (:attr:`Estimate.pose_line_cov`; the
  lines' mutual cross-covariances are not reported and are neglected; without
  ``pose_line_cov`` the covariance is block-diagonal), propagated with the motion Jacobians
  and updated in covariance form as the EKF would;
* **visibility by ray casting** the local map's segments (map frame): ``beams`` rays over the
  field of view from each predicted pose; a line is expected to be measured when at least
  ``min_hits`` rays hit it first within range and the incidence limit, so a nearer segment
  occludes a farther one;
* **the objective**: the sum over the horizon of the pose marginal's entropy reduction
  [nats] against the same horizon with no ping (what the ATE, an average over steps, pays
  for), plus ``map_weight`` times the lines' entropy reduction, plus the exploration value;
* **exploration** instead of full scans: the bearings around the vehicle (map frame) are
  binned by the field of view; each bin remembers the last step a ping looked along it. A
  ping is worth ``explore_weight`` [nats] times the mean, over its rays, of the ray's bin's
  staleness ``min(1, age / n_scan)`` where the ray hits no known segment within range
  (``n_scan`` the pings of one look-around with this sensor: 12 at 30 deg; age in steps), each
  bin counted once per sequence. An empty map is all unknown, so the first pings look round.
  With ``[attention] explore = "coverage"`` the staleness is kept per map-frame cell instead
  (:mod:`linesam.attention.coverage`): a ping is worth ``explore_weight`` times the share of
  its rays' samples (16 per ray over the range) whose cells are stale, each cell counted once
  per sequence, a ray's samples counted up to the first known segment it hits. A bearing bin
  looked along while a wall was beyond the range no longer hides that wall when the vehicle
  comes within range of it (scripts/diag_attention_walls.py: with the bins, ``joint`` left the
  arc unmeasured on narrow-sector seeds where the arc was measurable on 19-28 of 50 steps).

Hot path (the marina's policy step): the candidate sequences, their distinct (step, pan)
pings and their shared prefixes are built once per sensor, current pan and horizon
(:func:`candidate_sequence_set`, cached); rays are cast and sampled once per distinct ping
and the covariance is propagated once per distinct prefix, each result indexed back to the
sequences (the gains equal those of the plain per-sequence recursion).

Defaults (``joint``'s entry of :data:`~linesam.attention.policies.POLICY_DEFAULTS`, a small
grid on narrow-sector tuning seeds 100000-100019): ``explore_weight`` 3, ``map_weight`` 0,
the shared ``horizon`` 3 (extended to :func:`reach_steps`).

Angles [rad]: pans relative to the vehicle x axis; poses and bearings in the map frame.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from linesam.attention.coverage import SAMPLES, CoverageGrid, ray_samples
from linesam.attention.local_map import LocalMap, local_map
from linesam.attention.planning import candidate_sequences, reach_steps
from linesam.attention.policies import Decision, PlanSource, Policy, register_policy
from linesam.attention.salience import SensorLimits
from linesam.backends.base import Estimate
from linesam.backends.motion import motion
from linesam.geometry.angles import TWO_PI
from linesam.geometry.segments import ray_distances
from linesam.geometry.transforms import h
from linesam.steps import Odometry

#: rays per candidate ping and the hits a line needs to count as measured
BEAMS = 16
MIN_HITS = 2


def predicted_poses(pose: NDArray, odometry: Odometry | None, H: int,
                    plan: Sequence[Odometry] | None = None
                    ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The poses (H, 3) of the coming ``H`` pings (map frame), the motion Jacobians ``F`` (H,
    3, 3) into each pose and the motion noise ``G Q G^T`` (H, 3, 3) into each.

    The first pose is ``pose`` (the coming ping's, predicted with the coming odometry), with
    ``F`` identity and zero noise: the coming step's own motion is put into the prior
    (:func:`predict_prior`). Pose ``j >= 1`` composes step ``j``'s motion: ``plan[j]``
    (:data:`~linesam.attention.policies.PlanSource`: ``plan[0]`` is the coming step's, not
    used here; past its end the last entry repeats) with its covariance, or without a plan
    the coming odometry repeated."""
    if plan is not None and len(plan) > 1:
        steps = [plan[min(j, len(plan) - 1)] for j in range(H)]
        deltas = np.array([np.asarray(o.delta, float) for o in steps]).reshape(H, 3)
        Qs = np.array([np.asarray(o.cov, float) for o in steps]).reshape(H, 3, 3)
    else:
        delta = np.zeros(3) if odometry is None else np.asarray(odometry.delta, float)
        Q = np.zeros((3, 3)) if odometry is None else np.asarray(odometry.cov, float)
        deltas, Qs = np.broadcast_to(delta, (H, 3)), np.broadcast_to(Q, (H, 3, 3))
    poses = np.empty((H, 3))
    poses[0] = pose
    F = np.zeros((H, 3, 3))
    F[:, 0, 0] = F[:, 1, 1] = F[:, 2, 2] = 1.0
    G = np.zeros((H, 3, 3))
    G[:, 2, 2] = 1.0
    x, y, psi = (float(q) for q in pose)
    for j in range(1, H):  # backends.motion.motion on floats (the same arithmetic)
        dx, dy, dpsi = (float(q) for q in deltas[j])
        c, s = math.cos(psi), math.sin(psi)
        F[j, 0, 2], F[j, 1, 2] = -s * dx - c * dy, c * dx - s * dy
        G[j, 0, 0], G[j, 0, 1], G[j, 1, 0], G[j, 1, 1] = c, -s, s, c
        x, y = x + c * dx - s * dy, y + s * dx + c * dy
        psi = math.pi - (math.pi - (psi + dpsi)) % TWO_PI  # angles.wrap_angle
        if psi <= -math.pi:
            psi += TWO_PI
        poses[j] = x, y, psi
    GQG = G @ Qs @ np.swapaxes(G, -1, -2)
    GQG[0] = 0.0
    return poses, F, GQG


def predict_prior(P: NDArray, base: NDArray, odometry: Odometry | None) -> NDArray[np.float64]:
    """The joint covariance ``P`` (pose first, map frame) of the estimate after the last step,
    at pose ``base``, predicted through the coming step's odometry to the coming ping's pose
    (the EKF's prediction: the pose rows and columns by ``F``, plus ``G Q G^T``): the ping of
    step ``k`` is made after step ``k``'s motion noise, which the estimate of step ``k - 1``
    does not hold. Unchanged without odometry (the first step)."""
    if odometry is None:
        return P
    _, F, G = motion(np.asarray(base, float), np.asarray(odometry.delta, float))
    out = np.array(P, float, copy=True)
    out[:3, :] = F @ out[:3, :]
    out[:, :3] = out[:, :3] @ F.T
    out[:3, :3] += G @ np.asarray(odometry.cov, float) @ G.T
    return 0.5 * (out + out.T)


def scan_pings(limits: SensorLimits) -> int:
    """The pings of one look-around with this sensor (360 deg over the narrower of the field
    of view and the pan rate, rounded up): 12 at 30 deg."""
    return max(1, int(np.ceil(2 * np.pi / min(limits.fov, limits.pan_rate) - 1e-9)))


def bearing_bins(bearing: NDArray, n: int) -> NDArray[np.int_]:
    """The bin in ``0 .. n - 1`` of map-frame bearings [rad] (any shape), ``n`` equal bins of
    the circle from -pi."""
    b = np.floor(np.mod(bearing + np.pi, 2 * np.pi) / (2 * np.pi) * n).astype(int)
    return np.minimum(b, n - 1)


def distinct_pings(pans: NDArray) -> tuple[NDArray[np.int_], NDArray[np.int_]]:
    """The distinct (step, pan) pairs of the sequences ``pans`` (T, H) (the sequences share
    many): the first flattened (h, t) cell of each pair and each cell's pair, (H * T,)."""
    H = pans.shape[1]
    if pans.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    # step j's keys lie in j span +- |pan|max, apart from the other steps', and equal only for
    # equal pans
    span = 2.0 * float(np.abs(pans).max()) + 1.0
    _, rep, inv = np.unique((pans.T + span * np.arange(H)[:, None]).ravel(),
                            return_index=True, return_inverse=True)
    return rep, inv.ravel()


def prefix_groups(pans: NDArray, inv: NDArray
                  ) -> tuple[tuple[NDArray[np.int_], NDArray[np.int_], NDArray[np.int_]], ...]:
    """Per step ``j`` of the sequences ``pans`` (T, H) with :func:`distinct_pings`' ``inv``:
    the sequences sharing their first ``j + 1`` pans (a group): each group's first sequence,
    its parent group at step ``j - 1`` (0 at step 0) and each sequence's group (T,)."""
    T, H = pans.shape
    pid = inv.reshape(H, T)
    group = np.zeros(T, int)
    out = []
    for j in range(H):
        _, rep, new = np.unique(group * (H * T) + pid[j], return_index=True,
                                return_inverse=True)
        out.append((rep, group[rep], new.ravel()))
        group = out[-1][2]
    return tuple(out)


@dataclass(frozen=True)
class Sequences:
    """Candidate pan sequences (T, H) [rad] with what :func:`joint_gains` derives from the
    pans alone: the distinct (step, pan) pairs (:func:`distinct_pings`) and the shared
    prefixes (:func:`prefix_groups`). Built once per sensor, current pan and horizon by
    :func:`candidate_sequence_set`."""

    pans: NDArray[np.float64]
    pings: tuple[NDArray[np.int_], NDArray[np.int_]]
    groups: tuple[tuple[NDArray[np.int_], NDArray[np.int_], NDArray[np.int_]], ...]

    @classmethod
    def of(cls, pans: NDArray) -> Sequences:
        pans = np.asarray(pans, float)
        pings = distinct_pings(pans)
        return cls(pans, pings, prefix_groups(pans, pings[1]))


@functools.lru_cache(maxsize=512)
def _candidate_set(limits: SensorLimits, current: float, horizon: int) -> Sequences:
    return Sequences.of(candidate_sequences(limits, current, horizon))


def candidate_sequence_set(limits: SensorLimits, current: float, horizon: int) -> Sequences:
    """:class:`Sequences` of :func:`~linesam.attention.planning.candidate_sequences` (cached:
    the pans a policy reaches repeat)."""
    return _candidate_set(limits, float(current), int(horizon))


def ray_visibility(seg_map: NDArray, poses: NDArray, pans: NDArray, limits: SensorLimits,
                   beams: int = BEAMS, min_hits: int = MIN_HITS, ranges: bool = False,
                   pings: tuple[NDArray, NDArray] | None = None) -> tuple[NDArray, ...]:
    """Ray-cast ``seg_map`` (N, 2, 2) map-frame segments from ``poses`` (H, 3) with ``pans``
    (T, H): which lines a ping would measure (H, T, N) (at least ``min_hits`` rays hit the
    segment first, within range and the incidence limit), which rays hit no segment within
    range (H, T, beams), and the rays' map-frame bearings (H, T, beams); with ``ranges`` also
    each ray's distance [m] to the first segment it hits (H, T, beams; inf for none).

    The rays are cast once per distinct pan of each step (the sequences share most of their
    pans; ``pings``: :func:`distinct_pings` of ``pans`` if already known) and the results
    indexed back to the (H, T) grid."""
    H = len(poses)
    T = pans.shape[0]
    off = ray_offsets(limits.fov, beams)
    bearing = poses[:, None, None, 2] + pans.T[:, :, None] + off  # (H, T, B)
    N = len(seg_map)
    if N == 0 or pans.size == 0:
        out = np.zeros((H, T, N), bool), np.ones((H, T, beams), bool), bearing
        return (*out, np.full((H, T, beams), np.inf)) if ranges else out
    rep, inv = distinct_pings(pans) if pings is None else pings
    hu = rep // T  # the step of each distinct pair; rep its first (h, t) cell, flattened
    bu = bearing.reshape(H * T, beams)[rep]  # (U, B)
    u = np.stack([np.cos(bu), np.sin(bu)], axis=-1)[..., None, :]  # (U, B, 1, 2)
    o = poses[hu, None, None, :2]  # (U, 1, 1, 2)
    e = seg_map[:, 1] - seg_map[:, 0]  # (N, 2)
    t = ray_distances(o, u, seg_map)  # (U, B, N), inf where a ray misses
    first = np.argmin(t, axis=-1)  # (U, B)
    rng = t.min(axis=-1)
    norm = np.maximum(np.hypot(e[:, 0], e[:, 1]), 1e-12)
    nx, ny = -e[:, 1] / norm, e[:, 0] / norm  # the segments' unit normals
    cos_first = np.abs(u[..., 0, 0] * nx[first] + u[..., 0, 1] * ny[first])
    good = (rng <= limits.max_range) & (cos_first >= np.cos(limits.max_incidence))
    cell = np.arange(len(rep))[:, None] * N + first  # (U, B): each ray's (ping, line)
    counts = np.bincount(cell[good], minlength=len(rep) * N).reshape(-1, N)
    vis = (counts >= min_hits)[inv].reshape(H, T, N)
    unknown = ~(rng <= limits.max_range)[inv].reshape(H, T, beams)
    if ranges:
        return vis, unknown, bearing, rng[inv].reshape(H, T, beams)
    return vis, unknown, bearing


@functools.lru_cache(maxsize=64)
def ray_offsets(fov: float, beams: int) -> NDArray[np.float64]:
    """The ``beams`` rays' bearings [rad] over the field of view ``fov`` [rad] relative to the
    pan (cached, read-only)."""
    off = np.linspace(-fov / 2, fov / 2, beams)
    off.flags.writeable = False
    return off


@functools.lru_cache(maxsize=64)
def _ping_cells(fov: float, max_range: float, cell: float, beams: int) -> int:
    off = ray_offsets(fov, beams)
    pts, _ = ray_samples(np.full(2, 0.37 * cell), off, np.full(beams, np.inf), max_range)
    return len(np.unique(CoverageGrid(cell, 1.0).keys(pts)))


def ping_cells(limits: SensorLimits, grid: CoverageGrid, beams: int = BEAMS) -> int:
    """The distinct cells of ``grid`` an unobstructed ping's ray samples reach (from a pose
    off the cell corners): the normaliser of :func:`coverage_gains` (computed once per
    sensor and cell size)."""
    return _ping_cells(float(limits.fov), float(limits.max_range), grid.cell, beams)


def coverage_gains(grid: CoverageGrid, poses: NDArray, pans: NDArray, bearing: NDArray,
                   first_hit: NDArray, max_range: float, k: float, per_ping: float,
                   pings: tuple[NDArray, NDArray] | None = None) -> NDArray[np.float64]:
    """(T,) the coverage exploration value of each sequence ``pans`` (T, H) (module
    docstring): the sum over the cells its rays reach (``poses`` (H, 3), map-frame
    ``bearing`` and ``first_hit`` [m] (H, T, B) from :func:`ray_visibility`), each cell once,
    of the cell's staleness at step ``k``, over ``per_ping`` (:func:`ping_cells`: a fully
    stale, unobstructed ping is worth about 1, as with the bearing bins).

    The rays are sampled once per distinct (step, pan) pair (:func:`distinct_pings`); each
    sequence's cells are then counted once."""
    H, T = bearing.shape[:2]
    rep, inv = distinct_pings(pans) if pings is None else pings
    hu, tu = np.divmod(rep, T)
    pts, reach = ray_samples(poses[hu, None, :2], bearing[hu, tu], first_hit[hu, tu],
                             max_range)  # (U, B, S, 2), (U, B, S): up to the first hit
    ping = np.broadcast_to(np.arange(len(rep))[:, None, None], reach.shape)[reach]
    # the integer cells of the samples reached (CoverageGrid.cells, kept in floats: exact)
    q = np.floor(pts / grid.cell)
    x, y = q[..., 0][reach], q[..., 1][reach]
    if not len(x):
        return np.zeros(T)
    # the cells' index in the samples' bounding box, ordered as the grid's keys (x, then y)
    lo = np.array([x.min(), y.min()])
    nx, ny = int(x.max() - lo[0]) + 1, int(y.max() - lo[1]) + 1
    loc = ((x - lo[0]) * ny + (y - lo[1])).astype(np.int64)
    hit = np.zeros((len(rep), nx * ny), bool)  # the cells each distinct ping reaches
    hit[ping, loc] = True
    cover = hit[inv.reshape(H, T)].any(axis=0)  # (T, cells): each sequence's cells, once
    t, c = np.nonzero(cover)
    vals = grid.cell_value(np.stack(np.divmod(c, ny), axis=-1) + lo.astype(np.int64), k)
    return np.bincount(t, weights=vals, minlength=T) / per_ping


def joint_prior(lmap: LocalMap, estimate: Estimate) -> NDArray[np.float64]:
    """The (3 + 2N) covariance of the pose and the local map's N lines (map frame, reported
    chart): the pose block, the lines' blocks, and the pose-line cross-covariances where the
    estimate reports them (:attr:`Estimate.pose_line_cov`) and the result is positive
    definite; otherwise block-diagonal."""
    N = len(lmap)
    n = 3 + 2 * N
    P = np.zeros((n, n))
    P[:3, :3] = 0.5 * (estimate.pose_cov + estimate.pose_cov.T)
    r = 3 + 2 * np.arange(N)[:, None] + np.arange(2)  # (N, 2): each line's rows
    P[r[:, :, None], r[:, None, :]] = lmap.covs
    cross = estimate.pose_line_cov
    ids = estimate.map.ids
    if cross is None or N == 0 or len(cross) != len(ids) or np.any(lmap.ids < 0):
        return P
    pos = {int(k): row for row, k in enumerate(ids)}
    if len(pos) != len(ids) or any(int(k) not in pos for k in lmap.ids):
        return P
    Pc = P.copy()
    c = np.asarray(cross, float)[[pos[int(k)] for k in lmap.ids]]  # (N, 3, 2)
    Pc[:3, 3:] = c.transpose(1, 0, 2).reshape(3, 2 * N)
    Pc[3:, :3] = Pc[:3, 3:].T
    try:
        np.linalg.cholesky(Pc + 1e-12 * np.eye(n))
    except np.linalg.LinAlgError:
        return P
    return Pc


def _det3(A: NDArray) -> NDArray:
    """Determinants of (..., 3, 3) matrices in closed form."""
    return (A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
            - A[..., 0, 1] * (A[..., 1, 0] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 0])
            + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0]))


def joint_gains(lmap: LocalMap, P0: NDArray, seg_map: NDArray, poses: NDArray, F: NDArray,
                GQG: NDArray, pans: NDArray, limits: SensorLimits, meas_cov: NDArray,
                staleness: NDArray | None, map_weight: float = 0.0,
                explore_weight: float = 1.0, coverage: CoverageGrid | None = None,
                k: float = 0.0, seq: Sequences | None = None) -> NDArray[np.float64]:
    """The score [nats] of each candidate pan sequence ``pans`` (T, H) (module docstring).

    ``P0`` the joint covariance at the first ping's predicted pose (:func:`joint_prior`),
    ``seg_map`` (N, 2, 2) the local map's segments in the map frame, ``poses``/``F``/``GQG``
    from :func:`predicted_poses`, ``staleness(bearings)`` -> the staleness in [0, 1] of
    map-frame bearings (any shape), or ``None`` for no exploration value; ``coverage`` (with
    the policy's step ``k``): the exploration value from that grid instead
    (:func:`coverage_gains`; ``staleness`` is then not read); ``seq``: ``Sequences.of(pans)``
    if already built (the policy's are cached).

    The lines a ping measures at one step have independent noise, so they are applied as one
    stacked update per step (equal to the EKF's line-by-line updates), with the rows of the
    lines a sequence does not see zeroed; with ``map_weight`` 0 the lines no sequence ever
    sees are marginalised out of the state first (they change no pose covariance)."""
    T, H = pans.shape
    N = len(lmap)
    seq = Sequences.of(pans) if seq is None else seq
    vis, unknown, bearing, first_hit = ray_visibility(seg_map, poses, pans, limits,
                                                      ranges=True, pings=seq.pings)
    gain = np.zeros(T)
    if coverage is not None and explore_weight > 0:
        gain += explore_weight * coverage_gains(coverage, poses, pans, bearing, first_hit,
                                                limits.max_range, k,
                                                ping_cells(limits, coverage), seq.pings)
    elif staleness is not None and explore_weight > 0:
        nbin = scan_pings(limits)
        b = bearing_bins(bearing, nbin)  # (H, T, B)
        # a bin counts in the first step of the sequence that looks along it (every ray
        # of that step in the bin), never later
        hh, tt = np.arange(H)[:, None, None], np.arange(T)[None, :, None]
        looks = np.zeros((H, T, nbin), bool)  # which bins each step of a sequence looks along
        looks[hh, tt, b] = True
        first = np.where(looks.any(axis=0), looks.argmax(axis=0), H)  # (T, nbin)
        use = unknown & (first[tt, b] == hh)
        val = np.zeros(b.shape)
        val[use] = staleness(bearing[use])
        gain += explore_weight * val.mean(axis=2).sum(axis=0)
    if N == 0:
        return gain
    seen = vis.any(axis=(0, 1))  # the lines some sequence measures at some step
    if not seen.any():
        return gain
    # the state: the pose and the lines seen (all lines with map_weight: an unseen line's
    # covariance still changes through its cross-covariance with the pose)
    keep = np.arange(N) if map_weight > 0 else np.flatnonzero(seen)
    meas = np.flatnonzero(seen[keep])  # the measured lines' positions in the kept state
    K, M = len(keep), len(meas)
    n = 3 + 2 * K
    idx = np.concatenate([np.arange(3), (3 + 2 * keep[:, None] + np.arange(2)).ravel()])
    tr = h(poses[:, None, :], lmap.lines_map[keep[meas]][None])
    # the stacked measurement Jacobians of every step, (H, 2M, n)
    Hs = np.zeros((H, M, 2, n))
    Hs[..., :3] = tr.J_pose
    cols = 3 + 2 * meas[:, None] + np.arange(2)  # (M, 2): each measured line's columns
    Hs[:, np.arange(M)[:, None, None], np.arange(2)[None, :, None], cols[:, None, :]] = tr.J_line
    Hs = Hs.reshape(H, 2 * M, n)
    mask = np.repeat(vis[:, :, keep[meas]], 2, axis=2).astype(float)  # (H, T, 2M)
    Rs = np.zeros((M, 2, M, 2))
    Rs[np.arange(M), :, np.arange(M), :] = np.asarray(meas_cov, float)
    Rs = Rs.reshape(2 * M, 2 * M)
    # the sequences that share their first j + 1 pans share the covariance after step j: it
    # is propagated once per distinct prefix (group), from its parent group of step j - 1
    P = P0[np.ix_(idx, idx)][None]  # (groups, n, n)
    Pn = P0[:3, :3].copy()  # the pose block of the same horizon without a ping
    pose_blocks, Pns = [], np.empty((H, 3, 3))  # each step's pose blocks, per group
    for j, (rep, parent, _) in enumerate(seq.groups):
        P = P[parent]
        if j > 0:
            P[..., :3, :] = F[j] @ P[..., :3, :]
            P[..., :, :3] = P[..., :, :3] @ F[j].T
            P[..., :3, :3] += GQG[j]
            Pn = F[j] @ Pn @ F[j].T + GQG[j]
        if mask[j].any():  # one update with every line; an unseen line's rows are zeroed
            mj = mask[j][rep]
            PHt = (P @ Hs[j].T) * mj[:, None, :]  # (groups, n, 2M)
            S = (Hs[j] @ PHt) * mj[:, :, None] + Rs  # (groups, 2M, 2M)
            P = P - PHt @ np.linalg.solve(S, np.swapaxes(PHt, -1, -2))
            P = 0.5 * (P + np.swapaxes(P, -1, -2))
        pose_blocks.append(P[:, :3, :3])
        Pns[j] = Pn
    # the determinants of every step at once, indexed back to the sequences
    dets = _det3(np.concatenate(pose_blocks))
    start = np.cumsum([0] + [len(b) for b in pose_blocks])
    det = np.stack([dets[start[j]:start[j + 1]][g[2]] for j, g in enumerate(seq.groups)])
    det_n = _det3(Pns)
    floor = 1e-300
    gain += 0.5 * np.sum(np.log(np.maximum(det_n, floor))[:, None]
                         - np.log(np.maximum(det, floor)), axis=0)
    if map_weight > 0:
        k = 3 + 2 * np.arange(N)
        P = P[seq.groups[-1][2]]  # each sequence's final covariance
        a, b_, d = P[:, k, k], P[:, k, k + 1], P[:, k + 1, k + 1]  # (T, N)
        ld = np.log(np.maximum(a * d - b_ * b_, floor))
        c = lmap.covs
        ld0 = np.log(np.maximum(c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] * c[:, 1, 0], floor))
        gain += map_weight * 0.5 * np.sum(ld0[None] - ld, axis=1)
    return gain


@register_policy
class JointPlanningPolicy(Policy):
    name = "joint"
    description = ("look-ahead over pan sequences on the joint pose-line covariance, lines "
                   "visible by ray casting the map, exploration of unknown bearings in place "
                   "of full scans")
    attentive = True

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        lim = self.limits
        self.n_scan = scan_pings(lim)
        self._seen_at = np.full(self.n_scan, -10**9, dtype=float)
        self._odometry: Odometry | None = None
        self.coverage = (CoverageGrid(lim.max_range / SAMPLES, self.n_scan)
                         if self.cfg.explore == "coverage" else None)
        self._seg_map = np.zeros((0, 2, 2))

    def _bins(self, bearing: NDArray) -> NDArray:
        return bearing_bins(bearing, self.n_scan)

    def staleness(self, bearing: NDArray) -> NDArray:
        """``min(1, age / n_scan)`` of map-frame bearings [rad] (age in steps since a ping
        last looked along the bearing's bin)."""
        return np.minimum(1.0, (self.k - self._seen_at[self._bins(bearing)]) / self.n_scan)

    def choose(self, odometry: Odometry | None, plan: PlanSource | None = None) -> float:
        self._odometry = odometry
        pan = super().choose(odometry, plan)
        d = self.last
        lim = self.limits
        if d is not None:  # the bins this ping looks along (at the predicted heading)
            off = ray_offsets(lim.fov, BEAMS)
            self._seen_at[self._bins(d.pose[2] + pan + off)] = self.k - 1
            if self.coverage is not None:  # the cells its rays reach (the known map occludes)
                _, _, bearing, hit = ray_visibility(self._seg_map, d.pose[None],
                                                    np.array([[pan]]), lim, ranges=True)
                pts, reach = ray_samples(d.pose[:2], bearing, hit, lim.max_range)
                self.coverage.mark(pts[reach], self.k - 1)
        return pan

    def horizon_poses(self, pose: NDArray, H: int) -> tuple[NDArray, NDArray, NDArray]:
        """The look-ahead's poses, motion Jacobians and motion noise (:func:`predicted_poses`
        from the coming ping's predicted pose ``pose``: with ``motion = "plan"`` along the
        simulator's commanded motion where it declares one, else the coming odometry
        repeated)."""
        return predicted_poses(pose, self._odometry, H, self.planned_motion(H))

    def _decide(self, pose: NDArray) -> Decision:
        lim = self.limits
        H = max(self.cfg.horizon, reach_steps(lim))
        seq = candidate_sequence_set(lim, self.pan, H)
        pans = seq.pans
        e = self.estimate
        lmap = local_map(e, pose, lim.max_range)
        poses, F, GQG = self.horizon_poses(pose, H)
        if e is None or e.pose_cov is None:
            lmap = local_map(None, pose, lim.max_range)
            P0 = np.diag([1e-6] * 3)
        else:  # the estimate's (step k - 1) covariance predicted to the coming ping (step k)
            P0 = predict_prior(joint_prior(lmap, e), self.base_pose(), self._odometry)
        c, s = np.cos(pose[2]), np.sin(pose[2])
        seg_map = lmap.segments @ np.array([[c, s], [-s, c]]) + pose[:2]
        self._seg_map = seg_map
        gains = joint_gains(lmap, P0, seg_map, poses, F, GQG, pans, lim, self.meas_cov,
                            self.staleness, self.cfg.map_weight, self.cfg.explore_weight,
                            self.coverage, self.k, seq)
        best = int(np.argmax(gains))
        return Decision(float(pans[best, 0]), self.name, pose, lmap)


__all__ = ["JointPlanningPolicy", "Sequences", "candidate_sequence_set", "coverage_gains",
           "joint_gains", "joint_prior", "predict_prior", "predicted_poses", "prefix_groups",
           "ray_visibility"]
