"""``phd``: Gaussian-mixture PHD mapping of static line landmarks (Vo and Ma, 2006).

The map-frame intensity is a mixture of Gaussians over lines ``(rho, theta)``, each component
kept in a signed chart so that a line through the map origin does not flip. Per step:

1. prediction: static landmarks, weights times ``p_survival``; the births seeded by the previous
   step's measurements are added;
2. update: state-dependent detection probability (:func:`detection_mask`): ``p_detect`` for
   components the sensor can detect at this step from the true pose, 0 otherwise (the component
   is left untouched). For a forward-looking sonar (:class:`~linesam.steps.SensorView`): more
   than ``min_visible_length`` of the component's observed extent in the field of view, within
   range and incidence (:func:`linesam.geometry.footprint.lines_in_view`). For a scanning
   sonar (:class:`~linesam.steps.SweptView`): in view of the sector the head completed since
   the last update and not in view of the sector still ahead of the head (the front-end
   extracts a line once, when the head has swept past its end), so a wall the beam has not
   reached keeps its weight. With ``fov_aware = false``: the thesis's constant ``p_detect`` for
   every component. Each
   measurement ``z`` with covariance ``R`` (aligned to each component's chart) gives components
   ``w p_D q(z) / (kappa + sum p_D w q(z))``; missed detections keep ``(1 - p_D) w``;
3. measurement-driven birth: each measurement seeds a component at ``z`` with covariance
   ``birth_cov_scale * R`` and weight ``birth_weight * (1 - explained)``, where ``explained`` is
   the share of the measurement taken by existing components (used at the next step); a
   measured line that is not in view (for a scanning sonar: of the front-end's buffer) seeds
   nothing (under that model it can only be clutter);
4. pruning below ``prune_threshold``, merging within squared Mahalanobis distance
   ``merge_threshold`` (on the manifold: aligned charts), capping at ``max_components``;
5. extraction of components with weight above ``extract_threshold``.

Clutter intensity ``kappa`` [1 / (m rad)] defaults to the dataset's declared clutter density,
floored at ``min_clutter_density``. Each component carries a label inherited through updates and
merges (label of the heaviest), which gives extracted landmarks a stable identity.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, NamedTuple

import numpy as np
from numpy.typing import NDArray

from linesam.association import gate, inv2
from linesam.backends.base import Context, Estimate, Estimator, MapEstimate, register
from linesam.backends.kf_map import joseph_update
from linesam.backends.mapping import map_frame_measurements
from linesam.config import ConfigSection, Range, Tunable
from linesam.geometry.angles import angle_diff, wrap_angle
from linesam.geometry.footprint import SensorView, lines_in_view, merge_extent, visible_length
from linesam.geometry.lines import align_to, flip_covariance, normalise
from linesam.steps import Step, SweptView


@dataclass(frozen=True)
class PHDConfig(ConfigSection):
    """GM-PHD parameters (weights are expected numbers of landmarks)."""

    p_survival: Annotated[float, Range(0.0, 1.0)] = 0.97
    p_detect: Annotated[float, Range(0.0, 1.0 - 1e-9), Tunable(0.3, 0.995)] = 0.99
    birth_weight: Annotated[float, Range(0.0, 10.0), Tunable(0.003, 0.3, "log")] = 0.03
    birth_cov_scale: Annotated[float, Range(1e-3, 1e3)] = 1.0
    prune_threshold: Annotated[float, Range(0.0, 1.0)] = 1e-5
    merge_threshold: Annotated[float, Range(0.0, 1e3)] = 4.0
    max_components: Annotated[int, Range(1, 100_000)] = 100
    extract_threshold: Annotated[float, Range(0.0, 10.0), Tunable(0.2, 0.8)] = 0.5
    clutter_density: Annotated[float, Range(0.0, 1e6)] | None = None
    min_clutter_density: Annotated[float, Range(1e-12, 1e6)] = 1e-3
    gate_probability: Annotated[float, Range(0.5, 1.0 - 1e-15)] = 0.99999
    min_visible_length: Annotated[float, Range(0.0, 1e3)] = 1.0
    fov_aware: bool = True
    extent_margin: Annotated[float, Range(0.0, 1e3)] = 0.0
    scan_update_deg: Annotated[float, Range(0.0, 3600.0)] = 360.0
    occlusion: bool = True


@dataclass
class Mixture:
    """Gaussian mixture over lines: ``w`` (J,), ``m`` (J, 2) signed chart, ``P`` (J, 2, 2),
    ``label`` (J,), ``extent`` (J, 2, 2) map-frame end points (NaN if unknown)."""

    w: NDArray[np.float64]
    m: NDArray[np.float64]
    P: NDArray[np.float64]
    label: NDArray[np.int64]
    extent: NDArray[np.float64]

    @staticmethod
    def empty() -> Mixture:
        return Mixture(np.zeros(0), np.zeros((0, 2)), np.zeros((0, 2, 2)),
                       np.zeros(0, dtype=np.int64), np.zeros((0, 2, 2)))

    def __len__(self) -> int:
        return len(self.w)

    def take(self, idx) -> Mixture:
        return Mixture(self.w[idx], self.m[idx], self.P[idx], self.label[idx], self.extent[idx])

    @staticmethod
    def concat(parts: list[Mixture]) -> Mixture:
        return Mixture(*(np.concatenate([getattr(p, f) for p in parts])
                         for f in ("w", "m", "P", "label", "extent")))


def _sector(view: SweptView, pan: float, fov: float) -> SensorView:
    return SensorView(float(pan), float(fov), view.max_range, view.max_incidence)


def _grow(lines: NDArray, extent: NDArray, margin: float) -> NDArray:
    """Extents lengthened by ``margin`` [m] at both ends (NaN stays NaN)."""
    if margin <= 0 or len(extent) == 0:
        return extent
    d = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=1)
    s = np.einsum("kpi,ki->kp", extent, d)
    sign = np.where(s[:, 1:] >= s[:, :1], 1.0, -1.0)  # end 1 beyond end 0 along d
    shift = np.concatenate([-sign, sign], axis=1)[:, :, None] * margin * d[:, None, :]
    return extent + shift


def seen_samples(lines: NDArray, extent: NDArray, pose: NDArray, view: SensorView,
                 occluders: NDArray | None = None, samples: int = 41,
                 occluder_group: NDArray | None = None) -> tuple[NDArray, NDArray, NDArray]:
    """Sample points of each line's extent (K, 2) lines, (K, 2, 2) extents, the chord within
    ``max_range`` where unknown) as the sonar at ``pose`` sees them over a full turn: bearing
    from the pose relative to the vehicle heading (K, S) [rad], spacing (K,) [m] and a mask
    (K, S) of samples within range, within ``max_incidence`` and not hidden behind one of
    the ``occluders`` (W, 2, 2) segments (a hit more than 1 m nearer than the sample). With
    ``occluder_group`` (K,), ``occluders`` is (G, W, 2, 2), each group's segments padded with
    NaN, and line ``k`` is hidden only by group ``occluder_group[k]``'s (``rbphd``: each
    particle's own map)."""
    from linesam.geometry.lines import normal, point_on_line, project_to_line

    o = np.asarray(pose[:2], dtype=float)
    n = normal(lines[:, 1])
    dist = n @ o - lines[:, 0]
    half = np.sqrt(np.maximum(view.max_range**2 - dist**2, 0.0))
    s0 = project_to_line(lines, o[None, :])
    lo, hi = s0 - half, s0 + half
    known = np.all(np.isfinite(extent), axis=(1, 2))
    if np.any(known):
        se = project_to_line(lines[known, None, :], extent[known])
        lo[known] = np.maximum(lo[known], se.min(axis=1))
        hi[known] = np.minimum(hi[known], se.max(axis=1))
    t = np.linspace(0.0, 1.0, samples)
    sv = lo[:, None] + (hi - lo)[:, None] * t[None, :]
    pts = point_on_line(lines[:, None, :], sv)
    d = pts - o
    rng = np.hypot(d[..., 0], d[..., 1])
    bearing = np.arctan2(d[..., 1], d[..., 0])
    cos_inc = np.abs(np.cos(bearing - lines[:, 1:2]))
    seen = ((hi > lo)[:, None] & (rng <= view.max_range)
            & (cos_inc >= np.cos(view.max_incidence) - 1e-12))
    if occluders is not None and len(occluders) and np.any(seen):
        from linesam.geometry.segments import nearest_hit_grouped, ray_segment_hits

        idx = np.flatnonzero(seen.ravel())
        u = d.reshape(-1, 2)[idx] / np.maximum(rng.ravel()[idx], 1e-9)[:, None]
        if occluder_group is None:
            hit = ray_segment_hits(o, u, occluders).min(axis=1)
        else:
            hit = nearest_hit_grouped(o, u, occluders, np.asarray(occluder_group)[idx // samples])
        flat = seen.ravel()
        flat[idx] = hit >= rng.ravel()[idx] - 1.0
        seen = flat.reshape(seen.shape)
    rel = wrap_angle(bearing - pose[2])
    return rel, np.maximum(hi - lo, 0.0) / (samples - 1), seen


def swept_detectable(lines: NDArray, extent: NDArray, pose: NDArray, view: SweptView,
                     min_length: float, occluders: NDArray | None = None,
                     lookahead: bool = True, samples: int = 41,
                     occluder_group: NDArray | None = None) -> NDArray[np.bool_]:
    """A scanning sonar's detections at this step (see :func:`detection_mask`): the line's
    seen part (over a full turn, occlusion included) spans at least ``view.min_span`` of head
    rotation (enough beams for the extractor's votes), more than ``min_length`` of it lies in
    the completed sector and, with ``lookahead``, none of it in the sector ahead of the head."""
    if len(lines) == 0:
        return np.zeros(0, dtype=bool)
    rel, ds, seen = seen_samples(lines, extent, pose, view, occluders, samples, occluder_group)
    # angular span of the seen part, measured about its circular mean (no wrap at +-pi)
    cm = np.angle(np.sum(np.where(seen, np.exp(1j * rel), 0.0), axis=1))
    dev = np.where(seen, wrap_angle(rel - cm[:, None]), np.nan)
    any_seen = seen.any(axis=1)
    span = np.zeros(len(lines))
    if np.any(any_seen):
        d = dev[any_seen]
        span[any_seen] = np.nanmax(d, axis=1) - np.nanmin(d, axis=1)
    in_now = seen & (np.abs(wrap_angle(rel - view.pan)) <= view.fov / 2)
    ok = (span >= view.min_span) & (in_now.sum(axis=1) * ds > min_length)
    if lookahead:
        ahead = view.pan + view.direction * (view.fov + view.lookahead) / 2
        ok &= ~np.any(seen & (np.abs(wrap_angle(rel - ahead)) <= view.lookahead / 2), axis=1)
    return ok


def detection_mask(lines: NDArray, extent: NDArray, pose: NDArray, view: SensorView | None,
                   min_length: float, extent_margin: float = 0.0,
                   occluders: NDArray | None = None, lookahead: bool = True,
                   samples: int = 41, occluder_group: NDArray | None = None
                   ) -> NDArray[np.bool_]:
    """Which lines (K, 2) with extents (K, 2, 2) the sensor detects at this step from ``pose``.

    ``None``: all. A :class:`SensorView` (forward-looking sonar): in the field of view
    (:func:`lines_in_view`). A :class:`SweptView` (scanning sonar, :func:`swept_detectable`):
    seen (within range and incidence, not behind an ``occluders`` segment) over at least
    ``view.min_span`` of head rotation, in view of the sector the head completed since the last
    step and, with ``lookahead``, not seen in the sector still ahead of the head (the
    front-end extracts a line once, when the head has swept past its end); extents are first
    lengthened by ``extent_margin`` (a component knows only the part of its wall it has
    seen). ``samples``: points per line at which the view is tested (fewer: faster, the seen
    length coarser)."""
    if view is None or len(lines) == 0:
        return np.ones(len(lines), dtype=bool)
    if not isinstance(view, SweptView):
        if samples == 41:  # lines_in_view's own sampling
            return lines_in_view(lines, extent, pose, view, min_length)
        vis, total = visible_length(lines, extent, pose, view, samples)  # lines_in_view's rule
        return (vis > np.minimum(min_length, 0.5 * total)) & (vis > 0)
    return swept_detectable(lines, _grow(lines, extent, extent_margin), pose, view, min_length,
                            occluders, lookahead, samples, occluder_group)


def in_buffer(lines: NDArray, extent: NDArray, pose: NDArray, view: SensorView | None,
              min_length: float) -> NDArray[np.bool_]:
    """Lines a measurement of this step can come from: in view (for a :class:`SweptView`: of
    the front-end's buffer, the ``buffer`` sector ending with the completed one)."""
    if view is None or len(lines) == 0:
        return np.ones(len(lines), dtype=bool)
    if isinstance(view, SweptView):
        end = view.pan + view.direction * view.fov / 2
        view = _sector(view, end - view.direction * view.buffer / 2, view.buffer)
    return lines_in_view(lines, extent, pose, view, min_length)


def phd_update(
    mix: Mixture, z: NDArray, R: NDArray, seg: NDArray, p_d: NDArray, kappa: float,
    gate2: float,
) -> tuple[Mixture, NDArray]:
    """One GM-PHD measurement update, vectorised over components and measurements.

    ``z`` (M, 2), ``R`` (M, 2, 2) and ``seg`` (M, 2, 2) are map-frame lines, their covariances
    and measured end points; ``p_d`` (J,) the detection probability per component. Returns the
    updated mixture (missed detections first, then one component per gated
    measurement-component pair) and, per measurement, the share of it explained by the existing
    components (for birth). :func:`phd_update_groups` is the same update of many independent
    mixtures at once (one per particle of ``rbphd``).
    """
    upd = _update(mix, z[:, None], R[:, None], lambda rows, cols: seg[rows], p_d, kappa, gate2,
                  None, 1)
    return upd.mixture, upd.explained[0]


class GroupUpdate(NamedTuple):
    """:func:`phd_update_groups`: the updated mixture (with its components' group), and per
    group and measurement (G, M) the share of the measurement explained by the group's
    components and the PHD denominator ``kappa + sum_j p_D w_j q_j(z)``."""

    mixture: Mixture
    group: NDArray[np.int64]
    explained: NDArray[np.float64]
    denominator: NDArray[np.float64]


def phd_update_groups(
    mix: Mixture, group: NDArray, z: NDArray, R: NDArray, seg: NDArray, p_d: NDArray,
    kappa: float, gate2: float,
) -> GroupUpdate:
    """The update of :func:`phd_update` applied to ``G`` independent mixtures stored as one:
    component ``j`` belongs to mixture ``group[j]`` (in ``0..G-1``) and is updated with that
    group's measurements ``z[group[j]]`` (``z`` (G, M, 2), ``R`` (G, M, 2, 2), ``seg`` (G, M,
    2, 2): the same M measurements written in each group's map frame, e.g. with each
    particle's pose). Vectorised over groups, components and measurements."""
    group = np.asarray(group, dtype=np.int64)
    G = z.shape[0]
    zc = np.swapaxes(z[group], 0, 1)  # (M, J, 2): each component's own group's measurements
    Rc = np.swapaxes(R[group], 0, 1)
    return _update(mix, zc, Rc, lambda rows, cols: seg[group[cols], rows], p_d, kappa, gate2,
                   group, G)


def _update(mix: Mixture, zc: NDArray, Rc: NDArray, seg_of, p_d: NDArray, kappa: float,
            gate2: float, group: NDArray | None, G: int) -> GroupUpdate:
    """The GM-PHD update with measurement ``m`` of component ``j`` ``zc[m, j]``, ``Rc[m, j]``
    (broadcast over ``j`` when shared) and end points ``seg_of(rows, cols)``; the sums over
    components run per group (one group when ``group`` is None)."""
    M = zc.shape[0]
    missed = mix.take(slice(None))
    missed.w = (1.0 - p_d) * mix.w
    grp = np.zeros(len(mix), dtype=np.int64) if group is None else group
    if M == 0 or len(mix) == 0:
        return GroupUpdate(missed, grp, np.zeros((G, M)), np.full((G, M), kappa))
    J = len(mix)
    z_al, flip = align_to(mix.m[None, :, :], zc)  # each measurement in each component's chart
    R_al = flip_covariance(np.broadcast_to(Rc, (M, J, 2, 2)), flip)
    nu = z_al - mix.m[None]
    S_inv, det = inv2(mix.P[None] + R_al)
    d2 = np.einsum("mki,mkij,mkj->mk", nu, S_inv, nu)
    q = np.exp(-0.5 * d2) / (2.0 * np.pi * np.sqrt(det))
    q = np.where(d2 <= gate2, q, 0.0)
    num = p_d[None, :] * mix.w[None, :] * q  # (M, J)
    if group is None:
        denom = kappa + num.sum(axis=1, keepdims=True)  # (M, 1)
        w_upd = num / denom
        explained = w_upd.sum(axis=1)[None, :]
        denominator = denom.T
    else:
        flat = (group[None, :] * M + np.arange(M)[:, None]).ravel()  # (group, measurement)
        denominator = kappa + np.bincount(flat, num.ravel(), G * M).reshape(G, M)
        w_upd = num / denominator[group].T
        explained = np.bincount(flat, w_upd.ravel(), G * M).reshape(G, M)
    rows, cols = np.nonzero(num > 0)
    P = mix.P[cols]
    K = P @ S_inv[rows, cols]
    m = mix.m[cols] + np.einsum("kij,kj->ki", K, nu[rows, cols])
    P_upd = joseph_update(P, K, R_al[rows, cols])
    ext = merge_extent(m, np.concatenate([mix.extent[cols], seg_of(rows, cols)], axis=1))
    upd = Mixture(w_upd[rows, cols], m, P_upd, mix.label[cols], ext)
    return GroupUpdate(Mixture.concat([missed, upd]), np.concatenate([grp, grp[cols]]),
                       explained, denominator)


def _pair_d2(mix: Mixture, Pinv: NDArray, i: NDArray, j: NDArray) -> NDArray:
    """Merge distances ``(m_i - m_j)^T P_i^-1 (m_i - m_j)`` of components ``i`` to heads ``j``
    (index arrays broadcast together), ``m_i`` and ``P_i`` written in ``j``'s chart."""
    mi, mj, Pi = mix.m[i], mix.m[j], Pinv[i]
    flip = np.abs(angle_diff(mi[..., 1], mj[..., 1])) > np.pi / 2
    dr = np.where(flip, -mi[..., 0], mi[..., 0]) - mj[..., 0]
    dt = angle_diff(mi[..., 1] + np.where(flip, np.pi, 0.0), mj[..., 1])
    off = np.where(flip, -Pi[..., 0, 1], Pi[..., 0, 1])
    return Pi[..., 0, 0] * dr * dr + 2.0 * off * dr * dt + Pi[..., 1, 1] * dt * dt


def prune_merge_cap(mix: Mixture, prune: float, merge: float, cap: int,
                    block: int = 64) -> Mixture:
    """Vo and Ma's pruning, greedy merging (heaviest first, on the manifold) and capping.

    The merge distance of a candidate ``i`` to the heaviest remaining ``j`` is
    ``(m_i - m_j)^T P_i^-1 (m_i - m_j)`` with ``m_i``, ``P_i`` written in ``j``'s chart. The
    greedy cluster assignment runs on rows of distances computed ``block`` heads at a time;
    the merged moments are then computed for all clusters at once.
    :func:`prune_merge_cap_groups` reduces many independent mixtures at once.
    """
    mix = mix.take(mix.w > prune)
    if len(mix) == 0:
        return Mixture.empty()
    order = np.argsort(-mix.w)
    mix = mix.take(order)
    n = len(mix)
    Pinv, _ = inv2(mix.P)  # the twin flip commutes with inversion: flip(P)^-1 = flip(P^-1)
    head_of = np.full(n, -1, dtype=np.int64)
    rows: dict[int, int] = {}
    D = np.zeros((0, n))
    j = 0
    while j < n:
        if j not in rows:  # distances of the next block of candidate heads
            cand = np.flatnonzero(head_of < 0)[:block]
            D = _pair_d2(mix, Pinv, np.arange(n)[None, :], cand[:, None])
            rows = {int(c): r for r, c in enumerate(cand)}
        close = (D[rows[j]] <= merge) & (head_of < 0)
        close[j] = True
        head_of[close] = j
        free = np.flatnonzero(head_of[j + 1:] < 0)
        j = j + 1 + int(free[0]) if len(free) else n
    merged, _ = _merge_clusters(mix, head_of)
    if len(merged) > cap:
        merged = merged.take(np.argsort(-merged.w, kind="stable")[:cap])
    return merged


def prune_merge_cap_groups(mix: Mixture, group: NDArray, prune: float, merge: float,
                           cap: int) -> tuple[Mixture, NDArray[np.int64]]:
    """:func:`prune_merge_cap` of each group's mixture (component ``j`` in group ``group[j]``)
    at once: the same greedy clusters, found in rounds in which every group takes its heaviest
    unassigned component as a head (so the number of rounds is the largest number of heads of
    a group, each round vectorised over all groups); ``cap`` applies per group. Returns the
    reduced mixture, sorted by group and then by decreasing weight, and its groups."""
    keep = mix.w > prune
    mix, group = mix.take(keep), np.asarray(group, dtype=np.int64)[keep]
    if len(mix) == 0:
        return Mixture.empty(), np.zeros(0, dtype=np.int64)
    order = np.lexsort((-mix.w, group))
    mix, group = mix.take(order), group[order]
    n = len(mix)
    Pinv, _ = inv2(mix.P)
    head_of = np.full(n, -1, dtype=np.int64)
    head_of_group = np.full(int(group.max()) + 1, -1, dtype=np.int64)
    free = np.arange(n)
    while len(free):
        g = group[free]
        first = np.flatnonzero(np.r_[True, g[1:] != g[:-1]])  # each group's heaviest free
        head_of_group[g[first]] = free[first]
        h = head_of_group[g]
        close = (_pair_d2(mix, Pinv, free, h) <= merge) | (free == h)
        head_of[free[close]] = h[close]
        free = free[~close]
    merged, heads = _merge_clusters(mix, head_of)
    mgroup = group[heads]
    order = np.lexsort((-merged.w, mgroup))
    merged, mgroup = merged.take(order), mgroup[order]
    start = np.searchsorted(mgroup, mgroup, side="left")
    ok = np.arange(len(mgroup)) - start < cap
    return merged.take(ok), mgroup[ok]


def _merge_clusters(mix: Mixture, head_of: NDArray) -> tuple[Mixture, NDArray]:
    """The moment-matched merge of the clusters ``head_of`` (per component, the index of its
    cluster's head), in head order, and the heads; each member aligned to its head's chart,
    extents covering every member's end points, the head's label."""
    n = len(mix)
    heads, cluster = np.unique(head_of, return_inverse=True)  # heads in weight order
    k = len(heads)
    m_al, flip = align_to(mix.m[head_of], mix.m)
    w = mix.w
    wsum = np.bincount(cluster, weights=w, minlength=k)
    mean = np.stack([np.bincount(cluster, weights=w * m_al[:, d], minlength=k)
                     for d in range(2)], axis=1) / wsum[:, None]
    dm = m_al - mean[cluster]
    P_al = flip_covariance(mix.P, flip)
    S = w[:, None, None] * (P_al + dm[:, :, None] * dm[:, None, :])
    cov = np.zeros((k, 2, 2))
    np.add.at(cov, cluster, S)
    cov /= wsum[:, None, None]
    cov = 0.5 * (cov + np.swapaxes(cov, 1, 2))
    # extents: every member's end points, padded with NaN, projected on the merged line
    size = np.bincount(cluster, minlength=k)
    slot = np.zeros(n, dtype=np.int64)
    srt = np.argsort(cluster, kind="stable")
    slot[srt] = np.arange(n) - np.repeat(np.cumsum(size) - size, size)
    pts = np.full((k, int(size.max()), 2, 2), np.nan)
    pts[cluster, slot] = mix.extent
    ext = merge_extent(mean, pts.reshape(k, -1, 2))
    return Mixture(wsum, mean, cov, mix.label[heads].copy(), ext), heads


def prune_merge_cap_reference(mix: Mixture, prune: float, merge: float, cap: int) -> Mixture:
    """The same reduction, one cluster at a time (the reference the vectorised one is tested
    and benchmarked against)."""
    mix = mix.take(mix.w > prune)
    order = np.argsort(-mix.w)
    mix = mix.take(order)
    Pinv, _ = inv2(mix.P)
    has_ext = np.all(np.isfinite(mix.extent), axis=(1, 2))
    w_out, m_out, P_out, lab_out, ext_out = [], [], [], [], []
    remaining = np.arange(len(mix))
    while len(remaining):
        j = remaining[0]
        m_al, flip = align_to(mix.m[j], mix.m[remaining])
        diff = m_al - mix.m[j]
        Pi = flip_covariance(Pinv[remaining], flip)
        close = np.einsum("ki,kij,kj->k", diff, Pi, diff) <= merge
        close[0] = True
        idx = remaining[close]
        w = mix.w[idx]
        wsum = w.sum()
        mean = (w[:, None] * m_al[close]).sum(0) / wsum
        dm = m_al[close] - mean
        P_al = flip_covariance(mix.P[idx], flip[close])
        cov = (w[:, None, None] * (P_al + dm[:, :, None] * dm[:, None, :])).sum(0) / wsum
        w_out.append(wsum)
        m_out.append(mean)
        P_out.append(0.5 * (cov + cov.T))
        lab_out.append(mix.label[j])
        if np.any(has_ext[idx]):
            ext_out.append(merge_extent(mean[None], mix.extent[idx].reshape(1, -1, 2))[0])
        else:
            ext_out.append(np.full((2, 2), np.nan))
        remaining = remaining[~close]
    if not w_out:
        return Mixture.empty()
    merged = Mixture(np.array(w_out), np.array(m_out), np.array(P_out),
                     np.array(lab_out, dtype=np.int64), np.array(ext_out))
    if len(merged) > cap:
        merged = merged.take(np.argsort(-merged.w, kind="stable")[:cap])
    return merged


@register
class GMPHDMap(Estimator):
    name = "phd"
    description = "GM-PHD line mapping with the true pose (thesis Sec. 4.5)"
    Config = PHDConfig
    uses_true_pose = True

    def __init__(self, config: PHDConfig, context: Context) -> None:
        super().__init__(config, context)
        self.mix = Mixture.empty()
        self._births = Mixture.empty()
        self._next_label = 0
        self._step = -1
        density = context.clutter_density if config.clutter_density is None \
            else config.clutter_density
        self.kappa = max(density, config.min_clutter_density)
        self._gate2 = gate(config.gate_probability)
        self._scan: list = []  # steps of the head turn in progress (scan_update_deg)
        self._swept = 0.0

    def step(self, step: Step) -> None:
        c = self.config
        self._step = step.index
        z, R, seg = map_frame_measurements(step)
        if c.scan_update_deg > 0 and isinstance(step.view, SweptView):
            # a scanning sonar: gather the steps of one head turn, then one update
            self._scan.append((z, R, seg, step.true_pose, step.view))
            self._swept += step.view.fov
            if self._swept < np.deg2rad(c.scan_update_deg) - 1e-9:
                return
            parts, self._scan, self._swept = self._scan, [], 0.0
        else:
            parts = [(z, R, seg, step.true_pose, step.view)]
        z = np.concatenate([p[0] for p in parts])
        R = np.concatenate([p[1] for p in parts])
        seg = np.concatenate([p[2] for p in parts])
        pred = self.mix.take(slice(None))
        pred.w = pred.w * c.p_survival
        pred = Mixture.concat([pred, self._births])
        visible = np.zeros(len(pred), dtype=bool)
        if c.fov_aware:  # detectable in the sector swept since the last update
            heavy = (self.mix.w > c.extract_threshold) & np.all(
                np.isfinite(self.mix.extent), axis=(1, 2))
            occ = self.mix.extent[heavy] if c.occlusion else None
            for _, _, _, pose, view in parts:
                visible |= detection_mask(pred.m, pred.extent, pose, view,
                                          c.min_visible_length, c.extent_margin, occ,
                                          lookahead=len(parts) == 1)
        else:  # the thesis's constant detection probability
            visible[:] = True
        p_d = np.where(visible, c.p_detect, 0.0)
        upd, explained = phd_update(pred, z, R, seg, p_d, self.kappa, self._gate2)
        self.mix = prune_merge_cap(upd, c.prune_threshold, c.merge_threshold, c.max_components)
        bw = c.birth_weight * np.clip(1.0 - explained, 0.0, 1.0)
        if c.fov_aware and len(z):
            # a measured line the model cannot see can only be clutter: no birth from it
            ok = np.concatenate([in_buffer(p[0], p[2], p[3], p[4], c.min_visible_length)
                                 for p in parts])
            bw = np.where(ok, bw, 0.0)
        keep = bw > c.prune_threshold
        n = int(keep.sum())
        self._births = Mixture(
            bw[keep], z[keep].copy(), c.birth_cov_scale * R[keep],
            self._next_label + np.arange(n, dtype=np.int64), seg[keep].copy(),
        )
        self._next_label += n

    def components(self) -> Mixture:
        """All components of the current intensity (not only the extracted ones)."""
        return self.mix

    def estimate(self) -> Estimate:
        sel = self.mix.take(self.mix.w > self.config.extract_threshold)
        flipped = sel.m[:, 0] < 0
        return Estimate(
            self._step,
            MapEstimate(normalise(sel.m), flip_covariance(sel.P, flipped), sel.w.copy(),
                        sel.label.copy(), sel.extent.copy()),
        )
