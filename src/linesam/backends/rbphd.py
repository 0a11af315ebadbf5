"""``rbphd``: Rao-Blackwellised PHD SLAM with line landmarks (Mullane, Vo, Adams and Vo, "A
random-finite-set approach to Bayesian SLAM", IEEE T-RO 2011).

Particles sample the vehicle trajectory; each particle carries a GM-PHD intensity of the map
lines conditioned on its trajectory, kept and updated exactly as the ``phd`` mapping back-end
does with a known pose (:mod:`linesam.backends.gmphd_map`: field-of-view-aware ``p_D``,
clutter intensity ``kappa``, measurement-driven births, pruning and merging), all particles'
mixtures stored as one mixture with a particle index per component, so that every stage is
one vectorised call over particles, components and measurements
(:func:`~linesam.backends.gmphd_map.phd_update_groups`,
:func:`~linesam.backends.gmphd_map.prune_merge_cap_groups`). Per step:

1. prediction: each particle's pose ``x' = x (+) (u + e)``, ``e ~ N(0, Q)`` (the step's
   odometry ``u``, ``Q`` in the previous vehicle frame, :mod:`linesam.geometry.transforms`);
   with ``use_heading`` a compass heading ``(psi_c, s)`` multiplies each weight by
   ``N(wrap(psi - psi_c); 0, s^2)``;
2. the vehicle-frame lines ``z`` (covariance ``R``) are taken to the map frame with each
   particle's pose, ``g(x, z)`` with covariance ``J_z R J_z^T`` (``det J_z = 1``, so densities
   and the clutter intensity [1 / (m rad)] are the same in both frames); detection
   probabilities come from each component written in its particle's vehicle frame;
3. the PHD update of each particle's map, and the particle weight from the set likelihood
   ``g(Z | Z_{1:k-1}, X_{1:k})``: ``likelihood = "empty_map"`` is Mullane et al.'s empty-map
   strategy, ``kappa^Z exp(m_{k|k} - m_{k|k-1} - int kappa)`` (``m``: the expected number of
   map lines, the mixture's total weight, after and before the update);
   ``"poisson"`` is the likelihood of ``Z`` under the Poisson predicted map, ``exp(-int kappa
   - sum_j p_D w_j) prod_z (kappa + sum_j p_D w_j q_j(z))`` (the factor common to every
   particle is dropped in both);
4. pruning and merging of each particle's mixture (``max_components`` per particle), and
   systematic resampling when the effective sample size falls below
   ``resample_threshold * particles``;
5. births at the step's measurements (``phd``'s rule) in each particle's map frame, for the
   next step.

With a scanning sonar (:class:`~linesam.steps.SweptView`) the steps of ``scan_update_deg`` of
head rotation are gathered, each with every particle's pose at that step, and update the maps
and the weights once (``phd``'s rule); poses are still predicted at every step. With
``occlusion`` (off by default) each particle's components above ``extract_threshold`` hide,
for that particle only, the walls behind them (``phd``'s occlusion rule per particle,
:func:`~linesam.backends.gmphd_map.seen_samples` with grouped occluders).

Options against the overconfident covariance (both off by default; see the measurements
below): ``jitter = "gaussian"``, the regularised particle filter (Musso, Oudjane and Le Gland
2001): after a resampling each pose moves by ``h L e``, ``L L^T`` the weighted sample
covariance before the resampling, ``e ~ N(0, I)``, ``h = jitter_scale`` times the optimal
Gaussian bandwidth (:func:`musso_bandwidth`, 0.50 for 100 particles), and the reported
covariance is the kernel density's, ``(1 + h^2)`` times the sample covariance;
``likelihood_exponent`` ``beta``, a tempered set likelihood (each weight multiplied by
``g^beta``, the power or fractional posterior of generalised Bayes): the particle weights act
as if the step's measurements carried ``beta`` times their information, which keeps more
particles alive at the price of a less selective weighting.

The estimate: pose the weighted mean (heading the weighted circular mean), covariance the
weighted sample covariance of the particles (heading differences wrapped), symmetric PSD,
both taken before a resampling of the step; the
map is the highest-weight particle's components with weight above ``extract_threshold``, with
their labels as ids and their observed extents. Random numbers come from one generator seeded
with ``seed`` and a digest of the first step's content (``Context`` carries no run seed, and
each run's data comes from its seed), so a run is reproducible and two seeds' runs draw
independent particle noise.

Tuned: ``likelihood = "poisson"`` and ``resample_threshold = 0.5`` were chosen on the arena's
tuning seeds 100000-100019 only (conditions ``slam``, ``slam_clutter``, ``slam_heavy``, 50
steps, 100 particles), against ``"empty_map"`` (whose weights barely separate the particles:
it resampled 0-3 times in 50 steps, and its mean ATE was about twice the Poisson one's) and a
threshold of 0.2. ``view_samples`` is a speed setting; every other setting is ``phd``'s
default, ``max_components`` per particle excepted (50, not tuned).

Known weakness: the pose covariance is overconfident. On evaluation seeds 1000-1019 (50
steps, 100 particles) the mean NEES was 56.6 on ``slam`` (ekf 3.5), 32.6 on ``slam_clutter``,
4.5 on ``slam_heavy``, 30.8 on the marina; 300 particles did not fix it on tuning seeds
100000-100002, and the filter resampled in 35-44 of 50 steps. Measured cause
(``scripts/diag_rbphd_nees.py``, ``slam``, tuning seeds 100000-100005): the particles'
histories coalesce (Bailey, Nieto and Nebot 2006): at step 50 all 100 share one ancestor 6-25
steps back, so the error of the map that ancestor drew is common to every particle and not in
their spread; the mean NEES of the first 15 steps is 3.4-11.0, of the last 15 7.6-59.4.

Measured on the arena's tuning seeds 100000-100019 (``slam`` / ``slam_clutter`` /
``slam_heavy``, 50 steps, 100 particles, ``scripts/diag_rbphd_consistency.py``; mean NEES and
mean ATE [m]; 95 % interval of a 20-seed mean of chi-square(3): [2.02, 4.16]):

| setting | slam | slam_clutter | slam_heavy | all three | CPU ms/step |
|---|---|---|---|---|---|
| default | 43.6 / 0.306 | 34.7 / 0.394 | 5.7 / 0.518 | 28.0 / 0.406 | 11.5 |
| ``jitter = "gaussian"`` | 39.3 / 0.421 | 43.7 / 0.454 | 3.1 / 0.501 | 28.7 / 0.458 | 11.9 |
| ``likelihood_exponent = 0.5`` | 11.0 / 0.365 | 6.8 / 0.368 | 3.2 / 0.526 | 7.0 / 0.419 | 13.7 |
| ``likelihood_exponent = 0.75`` | 22.7 / 0.347 | 19.9 / 0.373 | 5.6 / 0.521 | 16.1 / 0.414 | 14.5 |
| ``likelihood_exponent = 0.25`` | 4.7 / 0.404 | 3.0 / 0.436 | 2.9 / 0.609 | 3.6 / 0.483 | 14.0 |

The kernel does not help (the coalesced map, not the current pose, carries the error);
tempering brings the NEES to the consistent range at 0.25 but costs ATE at every exponent
tried, so neither is the default (a default must be no worse in ATE on the tuning seeds). CPU
times were taken on a loaded machine (``slam_heavy`` alone: 17-22 ms per step).
``likelihood_exponent = 0.25`` scored once on evaluation seeds 1000-1049 (``linesam run
--preset slam --backends rbphd --seeds 1000-1049 --conditions slam,slam_clutter,slam_heavy``
with ``[backends.rbphd] likelihood_exponent = 0.25``): mean per-seed NEES 3.22 / 2.76 / 2.70
(inside [2.36, 3.72], the 95 % interval of a 50-seed mean of chi-square(3)), ATE 0.402 /
0.447 / 0.553 m, walls 3.62 / 2.76 / 2.28, ghosts 0.62 / 1.42 / 1.48, against the default's
(docs/results-slam.md, the same seeds) NEES 72.9 / 29.2 / 6.0, ATE 0.450 / 0.380 / 0.469 m,
walls 3.88 / 3.74 / 3.40, ghosts 0.50 / 0.48 / 0.62.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray

from linesam.association import gate
from linesam.backends.base import Context, Estimate, Estimator, MapEstimate, Result, register
from linesam.backends.gmphd_map import (
    Mixture,
    detection_mask,
    in_buffer,
    phd_update_groups,
    prune_merge_cap_groups,
)
from linesam.backends.slam_common import odometry_of, vehicle_measurements
from linesam.config import ConfigSection, Range
from linesam.geometry.angles import angle_diff, circular_mean, wrap_angle
from linesam.geometry.lines import flip_covariance, normalise
from linesam.geometry.transforms import (
    compose,
    g,
    h,
    transform_point_to_map,
    transform_point_to_vehicle,
)
from linesam.steps import Step, SweptView


@dataclass(frozen=True)
class RBPHDConfig(ConfigSection):
    """RB-PHD-SLAM parameters: ``particles`` and ``seed`` (with the first step's digest, see
    the module docstring), ``resample_threshold`` (fraction of ``particles``: resample when the
    effective sample size is below it), ``likelihood`` (the set likelihood of the weights),
    ``motion_noise_scale`` (the odometry covariance is multiplied by it when sampling),
    ``use_heading`` (weight by a compass heading where the dataset has one); the rest are the
    per-particle GM-PHD's, as in ``phd`` (weights are expected numbers of lines, ``max_components``
    per particle, ``min_visible_length`` and ``extent_margin`` [m], ``scan_update_deg``
    [deg]); ``view_samples``: points per component at which the field of view is tested
    (``phd`` tests 41; 11 keeps the test of a 10-m extent to 1-m spacing at a quarter of the
    cost, which dominates a step)."""

    particles: Annotated[int, Range(1, 100_000)] = 100
    seed: Annotated[int, Range(0, 2**63 - 1)] = 0
    resample_threshold: Annotated[float, Range(0.0, 1.0)] = 0.5
    likelihood: Literal["empty_map", "poisson"] = "poisson"
    likelihood_exponent: Annotated[float, Range(1e-3, 1.0)] = 1.0
    motion_noise_scale: Annotated[float, Range(0.0, 100.0)] = 1.0
    use_heading: bool = True
    p_survival: Annotated[float, Range(0.0, 1.0)] = 0.97
    p_detect: Annotated[float, Range(0.0, 1.0 - 1e-9)] = 0.99
    birth_weight: Annotated[float, Range(0.0, 10.0)] = 0.03
    birth_cov_scale: Annotated[float, Range(1e-3, 1e3)] = 1.0
    prune_threshold: Annotated[float, Range(0.0, 1.0)] = 1e-5
    merge_threshold: Annotated[float, Range(0.0, 1e3)] = 4.0
    max_components: Annotated[int, Range(1, 100_000)] = 50
    extract_threshold: Annotated[float, Range(0.0, 10.0)] = 0.5
    clutter_density: Annotated[float, Range(0.0, 1e6)] | None = None
    min_clutter_density: Annotated[float, Range(1e-12, 1e6)] = 1e-3
    gate_probability: Annotated[float, Range(0.5, 1.0 - 1e-15)] = 0.99999
    min_visible_length: Annotated[float, Range(0.0, 1e3)] = 1.0
    fov_aware: bool = True
    view_samples: Annotated[int, Range(2, 1000)] = 11
    extent_margin: Annotated[float, Range(0.0, 1e3)] = 0.0
    scan_update_deg: Annotated[float, Range(0.0, 3600.0)] = 360.0
    occlusion: bool = False
    jitter: Literal["none", "gaussian"] = "none"
    jitter_scale: Annotated[float, Range(0.0, 100.0)] = 1.0


def musso_bandwidth(n: int, dim: int = 3) -> float:
    """The optimal bandwidth of a Gaussian kernel for ``n`` equally weighted samples of a
    ``dim``-dimensional Gaussian density (Musso, Oudjane and Le Gland 2001, eq. 2.8):
    ``h = (4 / (n (dim + 2)))^(1 / (dim + 4))``, in units of the sample standard deviation
    (0.50 for 100 particles in 3 dimensions)."""
    return float((4.0 / (n * (dim + 2.0))) ** (1.0 / (dim + 4.0)))


def regularise(poses: NDArray, cov: NDArray, h: float, rng: np.random.Generator) -> NDArray:
    """Poses (N, 3) ``(x, y, psi)`` [m, m, rad] (map frame) moved by the regularised particle
    filter's kernel (Musso et al. 2001): ``x_i + h L e_i``, ``L L^T = cov`` (the weighted
    sample covariance before resampling, 3 x 3; a singular one is factored through its
    eigen-decomposition), ``e_i ~ N(0, I)``; heading wrapped. The kernel's covariance is
    ``h^2 cov``."""
    vals, vecs = np.linalg.eigh(0.5 * (cov + cov.T))
    L = vecs * np.sqrt(np.clip(vals, 0.0, None))[None, :]
    out = poses + h * rng.standard_normal(poses.shape) @ L.T
    out[:, 2] = wrap_angle(out[:, 2])
    return out


def systematic_resample(weights: NDArray, u: float) -> NDArray[np.int64]:
    """Systematic resampling: the indices (N,) of the particles drawn for ``weights`` (N,),
    normalised, with the one uniform ``u`` in ``[0, 1)``: particle ``i`` is drawn once for each
    of the points ``(k + u) / N`` in its cumulative-weight interval (so ``floor(N w_i)`` or one
    more times)."""
    w = np.asarray(weights, dtype=float)
    n = len(w)
    c = np.cumsum(w)
    c /= c[-1]
    idx = np.searchsorted(c, (np.arange(n) + u) / n, side="right")
    return np.minimum(idx, n - 1).astype(np.int64)


def effective_sample_size(weights: NDArray) -> float:
    """``1 / sum w_i^2`` of normalised ``weights``."""
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    return float(1.0 / np.sum(w * w))


def set_log_likelihood(kind: str, explained: NDArray, denominator: NDArray,
                       expected_detections: NDArray, kappa: float) -> NDArray:
    """Per particle (G,), the log set likelihood of the step's measurements up to the terms
    common to every particle (``M log kappa`` and ``int kappa``), from the PHD update's
    ``explained`` and ``denominator`` (G, M) and ``expected_detections`` (G,) ``sum_j p_D w_j``
    of the predicted mixture: ``"empty_map"``: ``m_{k|k} - m_{k|k-1} = sum_z explained(z) -
    sum_j p_D w_j``; ``"poisson"``: ``sum_z log(denominator(z) / kappa) - sum_j p_D w_j``."""
    if kind == "empty_map":
        return explained.sum(axis=1) - expected_detections
    return np.log(denominator / kappa).sum(axis=1) - expected_detections


def resample_groups(mix: Mixture, group: NDArray, idx: NDArray) -> tuple[Mixture, NDArray]:
    """The mixture of new particle ``j`` a copy of old particle ``idx[j]``'s; ``mix`` sorted by
    ``group``. Returns the new mixture (sorted by group) and its groups."""
    n = len(idx)
    counts = np.bincount(group, minlength=max(n, int(group.max()) + 1 if len(group) else 0))
    starts = np.cumsum(counts) - counts
    lens = counts[idx]
    new_group = np.repeat(np.arange(n), lens)
    within = np.arange(int(lens.sum())) - np.repeat(np.cumsum(lens) - lens, lens)
    src = np.repeat(starts[idx], lens) + within
    return mix.take(src), new_group


@register
class RBPHDSLAM(Estimator):
    name = "rbphd"
    description = "RB-PHD-SLAM: particles over the trajectory, a GM-PHD line map each"
    Config = RBPHDConfig

    def __init__(self, config: RBPHDConfig, context: Context) -> None:
        super().__init__(config, context)
        n = config.particles
        self.poses = np.zeros((n, 3))
        self.logw = np.zeros(n)
        self.mix = Mixture.empty()
        self.group = np.zeros(0, dtype=np.int64)
        self._births = Mixture.empty()
        self._births_group = np.zeros(0, dtype=np.int64)
        self._next_label = 0
        self._step = -1
        self._rng: np.random.Generator | None = None
        density = context.clutter_density if config.clutter_density is None \
            else config.clutter_density
        self.kappa = max(density, config.min_clutter_density)
        self._gate2 = gate(config.gate_probability)
        self._scan: list = []
        self._swept = 0.0
        self._best = 0  # the highest-weight particle while all weights are equal
        self._moments: tuple[NDArray, NDArray] | None = None  # pose mean, covariance
        self.resamples = 0
        self.ess: list[float] = []
        #: the regularisation kernel's bandwidth (in sample standard deviations), 0 without
        self._h = config.jitter_scale * musso_bandwidth(n) if config.jitter == "gaussian" \
            else 0.0

    def _start(self, step: Step) -> None:
        """The generator (``seed`` and a digest of the first step) and the prior particles."""
        m = step.measurements
        digest = zlib.crc32(np.ascontiguousarray(m.z_vehicle).tobytes()
                            + np.float64(step.time).tobytes())
        self._rng = np.random.default_rng(np.random.SeedSequence([self.config.seed, digest]))
        x0 = np.asarray(self.context.initial_pose, float)
        P0 = np.asarray(self.context.initial_pose_cov, float)
        e = self._rng.multivariate_normal(np.zeros(3), P0, size=self.config.particles)
        self.poses = compose(x0[None, :], e)

    def weights(self) -> NDArray[np.float64]:
        """Normalised particle weights (N,)."""
        w = np.exp(self.logw - self.logw.max())
        return w / w.sum()

    def step(self, step: Step) -> None:
        c = self.config
        if self._rng is None:
            self._start(step)
        rng = self._rng
        self._step = step.index
        odo = odometry_of(step)
        if odo is not None:
            u, Q = odo
            e = rng.multivariate_normal(np.zeros(3), c.motion_noise_scale * Q,
                                        size=c.particles)
            self.poses = compose(self.poses, u[None, :] + e)
        if c.use_heading and step.heading is not None:
            psi, std = step.heading
            d = angle_diff(self.poses[:, 2], psi)
            self.logw = self.logw - 0.5 * d * d / max(std, 1e-9) ** 2
        z, R = vehicle_measurements(step)
        part = (z, R, step.measurements.segments_vehicle, self.poses.copy(), step.view)
        moments = None
        if c.scan_update_deg > 0 and isinstance(step.view, SweptView):
            self._scan.append(part)
            self._swept += step.view.fov
            if self._swept >= np.deg2rad(c.scan_update_deg) - 1e-9:
                parts, self._scan, self._swept = self._scan, [], 0.0
                moments = self._update(parts)
        else:
            moments = self._update([part])
        self._moments = self._pose() if moments is None else moments
        self._trajectory.append(self._moments[0].copy())

    def _update(self, parts: list) -> tuple[NDArray, NDArray]:
        """Map update, weights, reduction, resampling and births from the gathered ``parts``
        ``(z, R, segments (vehicle frame), poses (N, 3), view)``. Returns the pose moments of
        the weighted particles before resampling (the posterior's; resampling only adds
        noise, and a particle drawn N times would shrink the covariance to nothing)."""
        c = self.config
        n = c.particles
        zm, Rm, sm = [], [], []
        for z, R, seg, poses, _ in parts:  # each part's lines in each particle's map frame
            t = g(poses[:, None, :], z[None, :, :])
            zm.append(t.line)
            Rm.append(t.J_line @ R[None] @ np.swapaxes(t.J_line, -1, -2))
            sm.append(transform_point_to_map(poses[:, None, None, :], seg[None]))
        z_m, R_m, seg_m = (np.concatenate(a, axis=1) for a in (zm, Rm, sm))
        pred = self.mix.take(slice(None))
        pred.w = pred.w * c.p_survival
        pred = Mixture.concat([pred, self._births])
        group = np.concatenate([self.group, self._births_group])
        visible = np.zeros(len(pred), dtype=bool)
        if c.fov_aware:
            for _, _, _, poses, view in parts:
                visible |= self._detectable(pred, group, poses, view, lookahead=len(parts) == 1)
        else:
            visible[:] = True
        p_d = np.where(visible, c.p_detect, 0.0)
        upd = phd_update_groups(pred, group, z_m, R_m, seg_m, p_d, self.kappa, self._gate2)
        if z_m.shape[1] or len(pred):
            expected = np.bincount(group, p_d * pred.w, minlength=n)
            self.logw = self.logw + c.likelihood_exponent * set_log_likelihood(
                c.likelihood, upd.explained, upd.denominator, expected, self.kappa)
        self.logw -= self.logw.max()
        self.mix, self.group = prune_merge_cap_groups(
            upd.mixture, upd.group, c.prune_threshold, c.merge_threshold, c.max_components)
        w = self.weights()
        ess = effective_sample_size(w)
        self.ess.append(ess)
        explained = upd.explained
        moments = self._pose()
        if ess < c.resample_threshold * n:
            idx = systematic_resample(w, float(self._rng.random()))
            best = int(np.argmax(w))  # its copies are the best particles after resampling
            self._best = int(np.flatnonzero(idx == best)[0]) if np.any(idx == best) else 0
            self.poses = self.poses[idx]
            if c.jitter == "gaussian":
                # the kernel is h^2 times the sample covariance (moments: the kernel density's)
                sample_cov = moments[1] / (1.0 + self._h**2)
                self.poses = regularise(self.poses, sample_cov, self._h, self._rng)
            self.mix, self.group = resample_groups(self.mix, self.group, idx)
            explained, z_m, R_m, seg_m = explained[idx], z_m[idx], R_m[idx], seg_m[idx]
            self.logw = np.zeros(n)
            self.resamples += 1
        self._births, self._births_group = self._birth(parts, explained, z_m, R_m, seg_m)
        return moments

    def _detectable(self, mix: Mixture, group: NDArray, poses: NDArray, view,
                    lookahead: bool) -> NDArray[np.bool_]:
        """Which components the sensor detects from their particle's pose in ``poses``: each
        written in that particle's vehicle frame, seen from the origin."""
        c = self.config
        if view is None or len(mix) == 0:
            return np.ones(len(mix), dtype=bool)
        pg = poses[group]
        lines_v = h(pg, mix.m, signed=True).line
        ext_v = transform_point_to_vehicle(pg[:, None, :], mix.extent)
        occ = self._occluders(poses) if c.occlusion and isinstance(view, SweptView) else None
        return detection_mask(lines_v, ext_v, np.zeros(3), view, c.min_visible_length,
                              c.extent_margin, occ, lookahead, c.view_samples,
                              None if occ is None else group)

    def _occluders(self, poses: NDArray) -> NDArray:
        """Each particle's occluders in its vehicle frame at ``poses`` (N, 3): the observed
        extents of its components above ``extract_threshold`` (``phd``'s rule, from the
        mixture before this update), (N, W, 2, 2) padded with NaN."""
        c = self.config
        heavy = (self.mix.w > c.extract_threshold) & np.all(np.isfinite(self.mix.extent),
                                                            axis=(1, 2))
        gi = self.group[heavy]  # the mixture is sorted by group
        counts = np.bincount(gi, minlength=c.particles)
        occ = np.full((c.particles, int(counts.max(initial=0)), 2, 2), np.nan)
        if len(gi):
            slot = np.arange(len(gi)) - (np.cumsum(counts) - counts)[gi]
            occ[gi, slot] = transform_point_to_vehicle(poses[gi][:, None, :],
                                                       self.mix.extent[heavy])
        return occ

    def _birth(self, parts: list, explained: NDArray, z_m: NDArray, R_m: NDArray,
               seg_m: NDArray) -> tuple[Mixture, NDArray]:
        """Each particle's births at the measurements (``phd``'s rule), labelled per
        measurement (the same label in every particle)."""
        c = self.config
        M = z_m.shape[1]
        bw = c.birth_weight * np.clip(1.0 - explained, 0.0, 1.0)  # (N, M)
        if c.fov_aware and M:
            # a measured line the model cannot see can only be clutter: no birth from it
            ok = np.concatenate([in_buffer(z, seg, np.zeros(3), view, c.min_visible_length)
                                 for z, _, seg, _, view in parts])
            bw = np.where(ok[None, :], bw, 0.0)
        keep = bw > c.prune_threshold
        gi, mi = np.nonzero(keep)
        births = Mixture(bw[gi, mi], z_m[gi, mi].copy(), c.birth_cov_scale * R_m[gi, mi],
                         self._next_label + mi.astype(np.int64), seg_m[gi, mi].copy())
        self._next_label += M
        return births, gi.astype(np.int64)

    def _pose(self) -> tuple[NDArray, NDArray]:
        """Weighted mean pose (circular mean heading) and weighted sample covariance."""
        w = self.weights()
        mean = np.empty(3)
        mean[:2] = w @ self.poses[:, :2]
        mean[2] = circular_mean(self.poses[:, 2], w)
        d = self.poses - mean
        d[:, 2] = angle_diff(self.poses[:, 2], mean[2])
        cov = (w[:, None] * d).T @ d
        cov = (1.0 + self._h**2) * cov  # the kernel density's covariance (h = 0: no kernel)
        return mean, 0.5 * (cov + cov.T)

    def estimate(self) -> Estimate:
        mean, cov = self._moments if self._moments is not None else self._pose()
        best = int(np.argmax(self.logw)) if np.ptp(self.logw) > 0 else self._best
        sel = self.mix.take((self.group == best) & (self.mix.w > self.config.extract_threshold))
        flipped = sel.m[:, 0] < 0
        lines = normalise(sel.m)
        m = MapEstimate(lines, flip_covariance(sel.P, flipped), sel.w.copy(), sel.label.copy(),
                        sel.extent.copy())
        return Estimate(self._step, m, mean, cov)

    def result(self) -> Result:
        res = super().result()
        res.diagnostics.update(resamples=self.resamples,
                               min_ess=float(min(self.ess)) if self.ess else None,
                               particles=self.config.particles)
        return res
