"""The SLAM back-ends' association table and their masks on it (EKF, UKF, sub-maps, smoothers).

The association itself is :mod:`linesam.association`: a hypothesiser's individual distances and
gates, then the configured associator (``method``: any registered name, e.g. ``"gnn"``,
``"nn"``, ``"jcbb"``) returns an :class:`~linesam.association.base.Assignment`
(:func:`associate_scan`). This module adds what the SLAM back-ends put around it: the masks and the
model error below, computed per call from :class:`Extents` and handed to the hypothesiser.

Extent-aware association (:class:`Extents`): every landmark keeps the interval it has been seen
on along its line (the tangential coordinate ``s = p . (-sin theta, cos theta)`` of the measured
segments' end points, map frame). A measurement whose segment, taken to the map frame with the
predicted pose, does not overlap a landmark's interval widened by ``extent_tolerance`` metres
is not compatible with that landmark; if no other landmark takes it, it starts a landmark. So a
curved wall, whose tangents drift along it as the vehicle moves, becomes a few lines instead of
one line dragged along the curve; collinear walls far apart stay apart.

Curvature test (``curvature_probability`` > 0.5, with the extent check on): a curved wall is also
absorbed by a line whose extent overlaps its tangents' segments (a tangent's segment hardly leaves
the curve), but the map-frame theta of its measurements then changes systematically with their
tangent points' position ``s`` along the line (slope ``1 / radius``), which a straight wall's does
not beyond heading drift. Every landmark keeps the weighted least-squares sufficient statistics of
``(s, theta)`` of its measurements (theta and the segment midpoint taken to the map frame with the
pose the association used, i.e. the predicted pose; weight ``1 / (R_theta + max(curvature_jitter^2,
heading variance of the predicted pose))``: the measurement's own theta variance plus a heading
error that differs between the measurements' times; a heading error common to them shifts every
theta alike and does not change the slope. Without the predicted heading variance the test split
straight walls on ``nonlinear`` (10 deg odometry heading noise per step; chosen in-sample,
linesam.evaluation.seed_roles): EKF seeds 0-19, mean /
median ATE 0.873 / 0.346 m with the test off, 0.986 / 0.814 with it, 0.906 / 0.468 with the
variance). A pair whose measurement would make the slope significantly steeper than
``min_curvature`` (one-sided test at ``curvature_probability``, ``(|b| - b0) / se(b) > z``) is not
compatible when its tangent point lies more than ``curvature_margin`` beyond the landmark's own
tangent points: the landmark is kept to the part of the curve already seen and the measurement
starts a new landmark. No ground truth and no geometry of any map is used; a straight wall passes
unless its measured theta drifts with ``s`` faster than ``min_curvature`` beyond the heading noise
above (on ``nonlinear`` it still splits some straight walls: see the numbers above).

Curvature as model error (``curvature_inflation`` >= 0, with the curvature test on): what the
test lets through still bends inside a landmark's span, so a measurement's tangent differs from
the landmark's line by about ``kappa (s - s_bar)`` (``s_bar``: the weighted mean ``s`` of the
landmark's tangent points, where its fitted line is tangent). The pair's measurement covariance
(in association and update) gets ``sigma^2 J J^T`` with ``sigma = kappa |s - s_bar|`` and
``J = (t_v . m_v, 1)``: a rotation of the measured line about its segment's midpoint ``m_v``
(vehicle frame, ``t_v`` the line's direction) moves theta by one and rho by the lever arm
(:meth:`Extents.model_error`). ``kappa`` is the larger of

* the landmark's own slope ``|b| + curvature_inflation * se`` (``se`` its standard error) when
  ``|b|`` exceeds ``min_curvature`` at ``inflation_probability`` (one-sided,
  ``(|b| - b0) / se > z'``), and
* the slope the curvature test found when it kept a measurement from this landmark (which was
  individually compatible with it) and the measurement started a landmark: both keep it
  (:meth:`Extents.record_splits`). A short piece of a curve shows no significant slope of its own,
  but its neighbour's split did.

A landmark with neither (a straight wall) is untouched.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Annotated, NamedTuple

import numpy as np
from numpy.typing import NDArray

from linesam.association import Assignment, AssociationConfig, Hypotheses, associator, gate
from linesam.association.clutter import (
    ClutterModel,
    TentativeLines,
    detection_probability,
    measurements_to_map,
)
from linesam.config import Range, Tunable
from linesam.geometry.angles import wrap_angle


@dataclass(frozen=True)
class SLAMAssociationConfig(AssociationConfig):
    """The association table of the SLAM back-ends: :class:`~linesam.association.config.
    AssociationConfig` (``gate_probability``, ``new_landmark_probability``, ``method``) and
    ``extent_tolerance`` [m]: how far beyond a landmark's observed extent along its line a
    measured segment may lie and still be associated with it (negative: no extent check);
    ``reject_ambiguous``: a measurement individually compatible with more than one landmark is
    neither associated nor a new landmark (dropped); ``curvature_probability`` (<= 0.5: off),
    ``min_curvature`` [deg/m], ``curvature_jitter`` [deg] and ``curvature_margin`` [m]: the
    curvature test of the module docstring (needs the extent check; a negative margin: a
    landmark found curved takes no measurement that keeps it curved, wherever it lies);
    ``curvature_max_heading_std`` [deg]: no test at a step whose predicted heading std is
    larger (chosen in-sample, linesam.evaluation.seed_roles: ``--preset slam --seeds 0-49``,
    EKF: with no limit the test split
    straight walls on ``nonlinear``, whose predicted heading std is >= 10 deg, and the EKF
    diverged in 4 seeds instead of 1, mean ATE 0.808 against 0.755 m without the test; at 8
    deg ``nonlinear`` equals no test and ``slam`` keeps the test's gain, NEES 3.51, ATE 0.269 m;
    at 5 deg ``slam`` loses it, NEES 4.85, ATE 0.302 m);
    ``curvature_inflation`` [standard errors of the slope]: the curvature model error of the
    module docstring (negative: off); ``curvature_rotation_std`` [deg]: in the update only (not
    the gate), a measurement of a landmark found curved gets at least this sd along the
    rotation about its segment's midpoint, i.e. about the curved wall's centre, which it does
    not observe (:meth:`Extents.rotation_error`; 0: off; it needs the curvature test and
    ``curvature_inflation >= 0``, which find the landmarks curved). Off by default: measured
    on 20,000-step isam2 arena runs (``scripts/diag_isam2_failure.py --seed N
    'association={"curvature_rotation_std": 28.65}'``, 0.5 rad), seed 0 then holds (fails at
    15,048 without) and seed 4 fails later (5,017 against 2,798), but seeds 1, 2 and 3 fail at
    13,144, 11,089 and 6,245 (16,051, never, never without): 4 of 5 runs fail against 3 of 5
    (benchmarks/RESULTS.md, session 9). Applied in the gate as well it made arc lines take
    straight walls' measurements (seed 0 failed at 6,425). ``curvature_max_error`` [deg]: cap
    of the curvature model error's theta sd (180: none). Far from a curved landmark's mean
    tangent point ``kappa |s - s_bar|`` grows without bound: on seed 1 at step 16,049 a
    straight wall's measurement was paired with an arc line (d2 5.9) through a model error of
    39.5 deg (7.7 deg/m at 5.15 m; the arc line's extent had grown to 14.2 m), and the run
    failed from there. A cap of 10 deg on the same five runs: seeds 2, 3, 4 hold, seed 0 fails
    at 15,114 and seed 1 at 6,131 (an odometry tail at a return move, -28.8 deg at sd 7 deg,
    then new lines): 2 of 5, not a clear gain, so it is off by default.
    ``unanchored_birth_max_heading_std`` [deg]: a scan none of whose measurements is associated
    starts no landmark while the heading sd of the pose the association uses exceeds it (0:
    off; :func:`associate`).
    At 4 deg seeds 0 and 4 fail later (18,669 and 5,018 against 15,048 and 2,798) and seed 1
    at the same step (16,051); with the cap above (10 deg) seeds 0 and 1 failed at 2,431 and 161
    (benchmarks/RESULTS.md, session 9); off by default. These three "off" defaults were chosen
    in-sample (linesam.evaluation.seed_roles)."""

    extent_tolerance: Annotated[float, Range(-1.0, 1e6),
                                Tunable(0.5, 10.0, "log")] = 3.0  # m; negative: no check
    reject_ambiguous: bool = False
    curvature_probability: Annotated[float, Range(0.0, 1 - 1e-12)] = 0.99  # <= 0.5: no test
    min_curvature: Annotated[float, Range(0.0, 1e3), Tunable(0.5, 8.0, "log")] = 2.0  # deg/m
    curvature_jitter: Annotated[float, Range(0.0, 90.0)] = 1.5  # deg
    curvature_margin: Annotated[float, Range(-1.0, 1e6)] = 0.0  # m
    curvature_inflation: Annotated[float, Range(-1.0, 100.0),
                                   Tunable(0.0, 4.0)] = 1.0  # se; negative: off
    inflation_probability: Annotated[float, Range(0.5 + 1e-6, 1 - 1e-12)] = 0.7
    curvature_max_heading_std: Annotated[float, Range(0.0, 180.0),
                                         Tunable(3.0, 20.0, "log")] = 8.0  # deg
    curvature_rotation_std: Annotated[float, Range(0.0, 180.0)] = 0.0  # deg; 0: off
    curvature_max_error: Annotated[float, Range(0.0, 180.0)] = 180.0  # deg
    unanchored_birth_max_heading_std: Annotated[float, Range(0.0, 180.0)] = 0.0  # deg; 0: off

    @functools.lru_cache(maxsize=64)  # noqa: B019 (frozen, hashable; asked for every step)
    def curvature_test(self) -> CurvatureTest | None:
        """The curvature test's parameters (SI units), ``None`` when it is off."""
        if self.curvature_probability <= 0.5 or self.extent_tolerance < 0:
            return None
        # imported here: scipy.stats takes 0.5-1 s to load, too long for every CLI start
        from scipy.stats import norm

        return CurvatureTest(float(norm.ppf(self.curvature_probability)),
                             float(np.deg2rad(self.min_curvature)), self.curvature_margin,
                             float(np.deg2rad(self.curvature_jitter)) ** 2,
                             self.curvature_inflation,
                             float(norm.ppf(self.inflation_probability)),
                             float(np.deg2rad(self.curvature_max_heading_std)) ** 2,
                             float(np.deg2rad(self.curvature_max_error)) ** 2
                             if self.curvature_max_error < 180.0 else np.inf,
                             float(np.deg2rad(self.curvature_rotation_std)) ** 2)

class CurvatureTest(NamedTuple):
    """``z``: one-sided normal quantile; ``min_slope`` [rad/m]; ``margin`` [m]; ``jitter``
    [rad^2] added to each measurement's theta variance; ``inflation``: standard errors of the
    slope added to it in the model error (negative: none) (module docstring)."""

    z: float
    min_slope: float
    margin: float
    jitter: float = 0.0
    inflation: float = -1.0
    inflation_z: float = 0.5
    max_heading_var: float = np.inf  # [rad^2]: no test at a step whose heading is less sure
    max_error_var: float = np.inf  # [rad^2]: cap of the model error's theta variance
    rotation_var: float = 0.0  # [rad^2]: the update-only rotation error (0: off)


class Scene(NamedTuple):
    """What the clutter model and the tentative lines of a scan's association need beyond its
    hypotheses: the pose of the association (map frame; in sub-maps the local map's frame) and
    its (3, 3) covariance, the landmarks ``lines`` (L, 2, signed chart) as the hypotheses'
    columns, the map's :class:`Extents` (observed extents; its tentative lines), the scan's
    ``z`` (M, 2), ``R`` (M, 2, 2) and segments (M, 2, 2) in the vehicle frame, and the sonar's
    view (``None``: unknown, every landmark in view)."""

    pose: NDArray
    pose_cov: NDArray
    lines: NDArray
    extents: Extents
    z: NDArray
    R: NDArray
    segments: NDArray
    view: object | None
    stamp: int = -1


def clutter_model(cfg: SLAMAssociationConfig, scene: Scene, n_columns: int) -> ClutterModel:
    """The :class:`~linesam.association.clutter.ClutterModel` of a scan: the field-of-view
    aware ``p_D`` of each landmark (columns beyond the lines, e.g. circles: ``p_detect``) and
    the configured or estimated clutter intensity."""
    lines = np.asarray(scene.lines, float).reshape(-1, 2)
    ends = np.full((len(lines), 2, 2), np.nan)
    k = min(len(lines), len(scene.extents))
    ends[:k] = scene.extents.ends[:k]
    p = np.full(n_columns, cfg.p_detect)
    p[:len(lines)] = detection_probability(lines, ends, scene.pose, scene.view, cfg.p_detect,
                                           cfg.p_detect_outside, cfg.min_visible_length)
    return ClutterModel(clutter_intensity(cfg, scene.extents.tentative), cfg.birth_intensity, p)


def clutter_intensity(cfg: SLAMAssociationConfig, tentative: TentativeLines) -> float:
    """``cfg.clutter_intensity``, or its estimate from ``tentative`` where it is
    ``"estimate"`` [1 / (m rad)]."""
    if cfg.clutter_intensity == "estimate":
        return tentative.intensity(cfg.clutter_prior_rate, cfg.clutter_prior_scans,
                                   cfg.clutter_rho_max, cfg.min_clutter_intensity)
    return max(float(cfg.clutter_intensity), cfg.min_clutter_intensity)


def associate_scan(hyp: Hypotheses, cfg: SLAMAssociationConfig, heading_var: float = 0.0,
                   scene: Scene | None = None) -> Assignment:
    """The :class:`~linesam.association.base.Assignment` of ``hyp`` by the configured
    associator (``cfg.method``), with ``reject_ambiguous``; ``heading_var`` [rad^2]: the
    heading variance of the pose the association uses (the predicted pose, after a compass
    update where the step has one; in sub-maps the local map's, which starts at 0 with each
    local map): with ``unanchored_birth_max_heading_std`` on, a scan none of whose
    measurements is paired starts no landmark while it is larger.

    With a ``scene``: the "clutter" method weighs the hypotheses with the scan's
    :func:`clutter_model`, and a measured line not in view of the sonar (its segment, or its
    chord within range where the segment is unknown, in the vehicle frame:
    :func:`~linesam.association.clutter.detection_probability`) is clutter; with a tentative
    stage (``cfg.tentative_stage()``: M > 1, or the track score) a
    measurement that would start a landmark feeds the map's tentative lines
    (:class:`~linesam.association.clutter.TentativeLines`, in ``scene.extents.tentative``)
    and is new only when it confirms one; the others are dropped (held back). The
    assignment's ``held`` gives each confirming measurement the line's earlier detections
    (stamped with ``scene.stamp``)."""
    limit = cfg.unanchored_birth_max_heading_std
    births = not (limit > 0 and heading_var > np.deg2rad(limit) ** 2)
    visible = None
    if scene is not None and cfg.method == "clutter":
        # a measured line the sonar cannot have seen from where it is (vehicle frame: no pose
        # error) can only be clutter: it pairs with nothing and starts nothing
        visible = detection_probability(scene.z, scene.segments, np.zeros(3), scene.view,
                                        1.0, 0.0, cfg.min_visible_length) > 0.5
        hyp = dataclasses.replace(hyp, d2=np.where(visible[:, None], hyp.d2, np.inf),
                                  clutter=clutter_model(cfg, scene, hyp.d2.shape[1]))
    asg = associator(cfg.method).associate(hyp, cfg.reject_ambiguous, births)
    tentative = cfg.tentative_stage()
    if scene is None or (not tentative and visible is None):
        return asg
    tent = scene.extents.tentative
    if visible is not None:
        asg = Assignment(asg.landmark, asg.new & visible, asg.d2, asg.gate)
        tent.clutter_hits += int((~visible).sum())  # for the clutter estimate
    z_m, R_m, seg_m = measurements_to_map(scene.pose, scene.pose_cov, scene.z, scene.R,
                                          scene.segments)
    in_view = detection_probability(tent.mean, tent.ends, scene.pose, scene.view, 1.0, 0.0,
                                    cfg.min_visible_length) > 0.5
    confirmed = tent.process(z_m, R_m, seg_m, asg.new, in_view,
                             gate(cfg.tentative_gate_probability, 2), cfg.confirm_rule(),
                             clutter=clutter_intensity(cfg, tent), birth=cfg.birth_intensity,
                             p_detect=cfg.p_detect, stamp=scene.stamp,
                             vehicle=(scene.z, scene.R))
    return Assignment(asg.landmark, confirmed, asg.d2, asg.gate, tent.released)


def _pair_blocks(var: NDArray, JJ: NDArray, n_lines: int) -> NDArray:
    """(M, L, 2, 2) covariances ``var[i, j] J_i J_i^T`` for the first ``k`` landmarks of
    ``var`` (M, k), zero for the others."""
    out = np.zeros((len(JJ), n_lines, 2, 2))
    out[:, :var.shape[1]] = var[..., None, None] * JJ[:, None]
    return out


def _tangential(lines: NDArray, points: NDArray) -> NDArray:
    """``s`` of map-frame points (..., 2) along each line (L, 2): ``(M, 2, L)`` from
    points (M, 2, 2)."""
    t = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=-1)  # (L, 2)
    return np.einsum("mpi,li->mpl", points, t)


def segments_to_map(pose: NDArray, segments_vehicle: NDArray) -> NDArray:
    """Vehicle-frame segment end points (M, 2, 2) to the map frame with ``pose``."""
    c, s = np.cos(pose[2]), np.sin(pose[2])
    Rm = np.array([[c, -s], [s, c]])
    return segments_vehicle @ Rm.T + np.asarray(pose[:2])


def _half_wrap(a: NDArray) -> NDArray:
    """Angles between line directions, wrapped into ``(-pi/2, pi/2]`` (a line and its twin
    are the same direction)."""
    return 0.5 * wrap_angle(2.0 * np.asarray(a, float))


def _extremes(points: NDArray, t: NDArray) -> NDArray | None:
    """The two of ``points`` (k, 2) with the least and the greatest ``s = p . t`` (rows with a
    NaN skipped); ``None`` when no row is finite."""
    p = points[np.all(np.isfinite(points), axis=1)]
    if len(p) == 0:
        return None
    s = p @ t
    return p[[int(np.argmin(s)), int(np.argmax(s))]]


def grown(M: NDArray, n: int) -> NDArray:
    """Square matrix ``M`` padded with zeros (False) to at least (n, n)."""
    if len(M) >= n:
        return M
    out = np.zeros((n, n), dtype=M.dtype)
    out[:len(M), :len(M)] = M
    return out


class Observed(NamedTuple):
    """A scan's measurements as the curvature statistics take them: ``theta`` (M,) the
    map-frame normal angle [rad], ``w`` (M,) the weight [1/rad^2], ``mid`` (M, 2) the tangent
    point (segment midpoint, map frame), all with the pose of the association."""

    theta: NDArray
    w: NDArray
    mid: NDArray


class ExtentCheck(NamedTuple):
    """What :meth:`Extents.check` found for one scan: ``allowed`` (M, L) pairs (``None``: no
    check), ``observed`` (``None``: no curvature statistics at this step) and ``blocked``
    ``(mask (M, k), |slope| (M, k) [rad/m])``, the pairs the curvature test removed (``None``:
    no test)."""

    allowed: NDArray[np.bool_] | None
    observed: Observed | None
    blocked: tuple[NDArray[np.bool_], NDArray] | None


#: columns of :attr:`Extents.curv`: weight sum, weighted sums of the tangent point ``p`` (map
#: frame), of ``p p^T`` (xx, xy, yy), of theta ``u`` and of ``u p``; then the reference theta
_W, _PX, _PY, _XX, _XY, _YY, _U, _UX, _UY, _REF = range(10)


class Extents:
    """Observed extent of each landmark along its line (see the module docstring).

    ``ends`` (L, 2, 2): the two extreme measured end points of each landmark, map frame (NaN:
    not known yet). They are projected onto the landmark's current line whenever used, so the
    extent follows the estimate (and a wrapped theta changes nothing). Landmarks are indexed as
    in the estimator's state: appended, and removed only when a filter merges one into
    another (:meth:`absorb`, :meth:`remove`).

    For the curvature test: ``curv`` (L, 10) the sufficient statistics of the weighted
    regression of a landmark's measured map-frame theta on its tangent points (columns
    ``_W`` ... ``_REF``; ``s = p . t`` is formed with the current line's direction ``t`` when
    used, so the statistics follow the estimate), ``tangent_ends`` (L, 2, 2) its two extreme
    tangent points (segment midpoints). Both are filled by :meth:`widen` from the scan's
    :meth:`check` (the measurements with the pose of the association).
    """

    def __init__(self) -> None:
        self.ends = np.zeros((0, 2, 2))
        self.curv = np.zeros((0, 10))
        self.tangent_ends = np.zeros((0, 2, 2))
        self.kappa = np.zeros(0)  # (L,) rad/m: curvature found when the landmark split
        #: the map's tentative lines (the clutter-aware association's initiator; in the frame
        #: of ``ends``, not in the estimator's state)
        self.tentative = TentativeLines()

    def __len__(self) -> int:
        return len(self.ends)

    def _interval(self, lines: NDArray) -> tuple[NDArray, NDArray]:
        t = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=-1)  # (L, 2)
        d = np.einsum("lpi,li->lp", self.ends[: len(lines)], t)  # own end points, own line
        return d.min(axis=1), d.max(axis=1)

    def check(self, lines: NDArray, pose: NDArray, segments_vehicle: NDArray,
              tolerance: float, z: NDArray | None = None, R: NDArray | None = None,
              curvature: CurvatureTest | None = None, heading_var: float = 0.0
              ) -> ExtentCheck:
        """The extent check of a scan against the landmarks ``lines`` (L, 2): ``allowed``
        (M, L), the measured segment overlaps the landmark's extent widened by ``tolerance``
        (and, with ``curvature`` and the step's vehicle-frame lines ``z`` (M, 2) and
        covariances ``R`` (M, 2, 2), passes the curvature test), ``None`` when the check is off
        (``tolerance < 0``); with the curvature test, ``observed`` (what :meth:`widen` adds to
        the statistics) and the pairs the test ``blocked`` with their slopes (for
        :meth:`record_splits`). ``pose``: the pose the association uses (predicted);
        ``heading_var`` [rad^2]: its heading variance, the heading error that differs between
        the landmark's measurements where it exceeds ``curvature_jitter^2``."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        if tolerance < 0 or len(segments_vehicle) == 0:
            return ExtentCheck(None, None, None)
        observed = None
        if (curvature is not None and z is not None and R is not None and len(z)
                and heading_var <= curvature.max_heading_var):
            mid = segments_to_map(pose, segments_vehicle).mean(axis=1)  # (M, 2) tangent points
            theta = wrap_angle(np.asarray(z, float)[:, 1] + pose[2])  # map-frame normal angle
            jitter = max(curvature.jitter, float(heading_var))
            observed = Observed(theta, 1.0 / (np.asarray(R, float)[:, 1, 1] + jitter), mid)
        if len(lines) == 0:
            return ExtentCheck(None, observed, None)
        k = min(len(lines), len(self.ends))
        out = np.ones((len(segments_vehicle), len(lines)), dtype=bool)
        if k == 0:
            return ExtentCheck(out, observed, None)
        s = _tangential(lines[:k], segments_to_map(pose, segments_vehicle))  # (M, 2, k)
        smin, smax = s.min(axis=1), s.max(axis=1)  # (M, k)
        lo, hi = self._interval(lines[:k])
        with np.errstate(invalid="ignore"):
            ok = (smax >= lo[None] - tolerance) & (smin <= hi[None] + tolerance)
        unknown = ~np.isfinite(smin) | ~np.isfinite(lo)[None]
        out[:, :k] = ok | unknown
        blocked = None
        if observed is not None and curvature is not None:
            curved, slope = self.curved(lines[:k], *observed, curvature)
            blocked = (curved & out[:, :k], np.abs(slope))
            out[:, :k] &= ~curved
        return ExtentCheck(out, observed, blocked)

    def curved(self, lines: NDArray, theta: NDArray, w: NDArray, mid: NDArray,
               test: CurvatureTest) -> tuple[NDArray[np.bool_], NDArray]:
        """(M, k) twice: whether adding measurement ``i`` (map-frame normal angle ``theta``,
        weight ``w`` [1/rad^2], tangent point ``mid``) to landmark ``j``'s regression makes its
        theta-vs-s slope significantly steeper than ``test.min_slope``, and the tangent point
        lies beyond the landmark's own by more than ``test.margin`` (see the module
        docstring); and that slope [rad/m]."""
        c = self.curv[: len(lines)]
        t = np.stack([-np.sin(lines[:, 1]), np.cos(lines[:, 1])], axis=-1)  # (k, 2)
        u = c[None, :, _REF] + _half_wrap(theta[:, None] - c[None, :, _REF])  # (M, k)
        s_i = mid @ t.T  # (M, k)
        wi = w[:, None]
        W = c[None, :, _W] + wi
        Sp = (c[:, _PX] * t[:, 0] + c[:, _PY] * t[:, 1])[None] + wi * s_i
        Spp = (c[:, _XX] * t[:, 0] ** 2 + 2 * c[:, _XY] * t[:, 0] * t[:, 1]
               + c[:, _YY] * t[:, 1] ** 2)[None] + wi * s_i**2
        Su = c[None, :, _U] + wi * u
        Sup = (c[:, _UX] * t[:, 0] + c[:, _UY] * t[:, 1])[None] + wi * u * s_i
        with np.errstate(invalid="ignore", divide="ignore"):
            Sxx = Spp - Sp**2 / W
            b = (Sup - Sp * Su / W) / Sxx
            zstat = (np.abs(b) - test.min_slope) * np.sqrt(Sxx)
            significant = (c[None, :, _W] > 0) & (Sxx > 0) & (zstat > test.z)
            if test.margin < 0:
                return significant & np.isfinite(s_i), b
            te = np.einsum("lpi,li->lp", self.tangent_ends[: len(lines)], t)  # (k, 2)
            beyond = ((s_i < te.min(axis=1)[None] - test.margin)
                      | (s_i > te.max(axis=1)[None] + test.margin))
        return significant & beyond, b

    def curvature(self, lines: NDArray, test: CurvatureTest) -> tuple[NDArray, NDArray]:
        """Per landmark (``lines`` (k, 2), the current estimates): the curvature ``kappa``
        [rad/m] of the model error (0: none; module docstring) and ``s_bar`` [m], the weighted
        mean tangential position of its tangent points along its line."""
        k = len(lines)
        c = self.curv[:k]
        t = np.stack([-np.sin(lines[:k, 1]), np.cos(lines[:k, 1])], axis=-1)  # (k, 2)
        W = c[:, _W]
        Sp = c[:, _PX] * t[:, 0] + c[:, _PY] * t[:, 1]
        Spp = (c[:, _XX] * t[:, 0] ** 2 + 2 * c[:, _XY] * t[:, 0] * t[:, 1]
               + c[:, _YY] * t[:, 1] ** 2)
        Sup = c[:, _UX] * t[:, 0] + c[:, _UY] * t[:, 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            Sxx = Spp - Sp**2 / W
            b = (Sup - Sp * c[:, _U] / W) / Sxx
            se = 1.0 / np.sqrt(Sxx)
            significant = ((W > 0) & (Sxx > 1e-9 * Spp)
                           & (np.abs(b) - test.min_slope > test.inflation_z * se))
            kappa = np.maximum(np.where(significant, np.abs(b) + test.inflation * se, 0.0),
                               self.kappa[:k])  # (k,) rad/m
            s_bar = np.where(W > 0, Sp / W, 0.0)
        return kappa, s_bar

    def model_error(self, lines: NDArray, pose: NDArray, z: NDArray, segments_vehicle: NDArray,
                    test: CurvatureTest | None) -> NDArray | None:
        """(M, L, 2, 2) covariance of the curvature model error of measurement ``i`` (vehicle
        frame line ``z[i]``, segment ``segments_vehicle[i]``) against landmark ``j`` (module
        docstring), zero where the landmark's slope is not significant or not known; ``None``
        when it is off. ``pose``: the pose of the association (map frame)."""
        parts = self._rotation_parts(lines, pose, z, segments_vehicle, test)
        if parts is None:
            return None
        sigma2, _, JJ, n = parts
        return _pair_blocks(sigma2, JJ, n)

    def rotation_error(self, lines: NDArray, pose: NDArray, z: NDArray,
                       segments_vehicle: NDArray, test: CurvatureTest | None) -> NDArray | None:
        """(M, L, 2, 2): what the update (not the association gate) adds to :meth:`model_error`
        for a landmark found curved (``kappa > 0``), so that the pair's error along a rotation
        of the measured line about its segment's midpoint has a variance of at least
        ``test.rotation_var`` [rad^2] (``SLAMAssociationConfig.curvature_rotation_std``). To first
        order that is the vehicle's rotation about the curved wall's centre (the midpoint lies
        on the wall, where the measured line is tangent), which a measurement of a circle does
        not observe (:mod:`linesam.geometry.circles`) while a line landmark for a piece of it
        would: the landmark then keeps what the measurement says about the distance to the
        wall and drops what it would wrongly say about the heading. ``None`` when off."""
        if test is None or not test.rotation_var > 0:
            return None
        parts = self._rotation_parts(lines, pose, z, segments_vehicle, test)
        if parts is None:
            return None
        sigma2, curved, JJ, n = parts
        extra = np.where(curved[None], np.maximum(test.rotation_var - sigma2, 0.0), 0.0)
        return _pair_blocks(extra, JJ, n)

    def _rotation_parts(self, lines, pose, z, segments_vehicle, test):
        """The pieces of :meth:`model_error`: ``sigma2`` (M, k) [rad^2] for the first ``k``
        landmarks (those with statistics), ``curved`` (k,) (``kappa > 0``), ``J J^T`` (M, 2, 2)
        of the rotation about each segment's midpoint and the number of landmarks ``L``;
        ``None`` when the model error is off."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        if test is None or test.inflation < 0 or len(lines) == 0 or len(z) == 0:
            return None
        z = np.asarray(z, float)
        k = min(len(lines), len(self.curv))
        kappa, s_bar = self.curvature(lines[:k], test) if k else (np.zeros(0), np.zeros(0))
        t = np.stack([-np.sin(lines[:k, 1]), np.cos(lines[:k, 1])], axis=-1)  # (k, 2)
        mid_v = np.asarray(segments_vehicle, float).mean(axis=1)  # (M, 2)
        mid = segments_to_map(pose, segments_vehicle).mean(axis=1)
        d = mid @ t.T - s_bar[None]  # (M, k) m
        sigma2 = np.minimum(np.where(np.isfinite(d), (kappa[None] * d) ** 2, 0.0),
                            test.max_error_var)
        lever = -np.sin(z[:, 1]) * mid_v[:, 0] + np.cos(z[:, 1]) * mid_v[:, 1]  # (M,) m
        J = np.stack([np.where(np.isfinite(lever), lever, 0.0), np.ones(len(z))], axis=-1)
        return sigma2, kappa > 0, J[:, :, None] * J[:, None, :], len(lines)

    def record_splits(self, new_pairs: list[tuple[int, int]], compatible: NDArray,
                      check: ExtentCheck) -> None:
        """After :meth:`add`: measurement ``i`` started landmark ``j`` for each of
        ``new_pairs``; where the scan's ``check`` (:meth:`check`) blocked ``i`` from an
        individually ``compatible`` (M, L) landmark by the curvature test, both that landmark
        and ``j`` keep the slope the test found (:attr:`kappa`, the model error's curvature
        when their own slope is not significant)."""
        if check.blocked is None or not new_pairs:
            return
        mask, slope = check.blocked
        k = min(mask.shape[1], compatible.shape[1])
        for i, j in new_pairs:
            parents = np.flatnonzero(mask[i, :k] & compatible[i, :k])
            if len(parents):
                b = slope[i, parents]
                self.kappa[parents] = np.maximum(self.kappa[parents], b)
                self.kappa[j] = max(self.kappa[j], float(b.max()))

    def absorb(self, a: int, b: int, lines: NDArray) -> None:
        """Landmark ``b`` was merged into ``a`` (the same line in ``a``'s chart,
        :func:`merge_pairs`): ``a``'s extent and tangent points take ``b``'s extremes along
        ``a``'s current line, its curvature statistics add ``b``'s (``b``'s thetas moved to
        ``a``'s reference) and its split curvature is the larger one. ``b``'s are left as they
        were (a merged landmark takes no more measurements)."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        t = np.array([-np.sin(lines[a, 1]), np.cos(lines[a, 1])])
        for arr in (self.ends, self.tangent_ends):
            ext = _extremes(np.concatenate([arr[a], arr[b]]), t)
            if ext is not None:
                arr[a] = ext
        ca, cb = self.curv[a], self.curv[b]
        if np.isfinite(cb[_REF]):
            if not np.isfinite(ca[_REF]):
                ca[:] = cb
            else:  # b's thetas u = ref_b + half_wrap(theta - ref_b), written about ref_a
                shift = ca[_REF] + float(_half_wrap(cb[_REF] - ca[_REF])) - cb[_REF]
                add = cb[[_W, _PX, _PY, _XX, _XY, _YY, _U, _UX, _UY]].copy()
                add[6:] += shift * cb[[_W, _PX, _PY]]
                ca[[_W, _PX, _PY, _XX, _XY, _YY, _U, _UX, _UY]] += add
        self.kappa[a] = max(self.kappa[a], self.kappa[b])

    def remove(self, j: int) -> None:
        """Drop landmark ``j`` (a filter removed it from its state; later ones move down)."""
        self.ends = np.delete(self.ends, j, axis=0)
        self.curv = np.delete(self.curv, j, axis=0)
        self.tangent_ends = np.delete(self.tangent_ends, j, axis=0)
        self.kappa = np.delete(self.kappa, j)

    def add(self, n: int = 1) -> None:
        self.ends = np.concatenate([self.ends, np.full((n, 2, 2), np.nan)])
        self.kappa = np.concatenate([self.kappa, np.zeros(n)])
        c = np.zeros((n, 10))
        c[:, _REF] = np.nan
        self.curv = np.concatenate([self.curv, c])
        self.tangent_ends = np.concatenate([self.tangent_ends, np.full((n, 2, 2), np.nan)])

    def widen(self, lines: NDArray, pose: NDArray, segments_vehicle: NDArray,
              pairs: list[tuple[int, int]], observed: Observed | None = None) -> None:
        """Widen landmark ``j``'s extent by measurement ``i``'s segment for each pair (and add
        the measurement to its curvature statistics from the scan's ``observed``, the
        :meth:`check` of its association)."""
        if not pairs:
            return
        lines = np.asarray(lines, float).reshape(-1, 2)
        pts = segments_to_map(pose, segments_vehicle)
        for i, j in pairs:
            t = np.array([-np.sin(lines[j, 1]), np.cos(lines[j, 1])])
            if (observed is not None and i < len(observed.theta)
                    and np.all(np.isfinite(observed.mid[i]))):
                self._add_curvature(j, observed.theta[i], observed.w[i], observed.mid[i], t)
            ext = _extremes(np.concatenate([self.ends[j], pts[i]]), t)
            if ext is not None:
                self.ends[j] = ext

    def _add_curvature(self, j: int, theta: float, w: float, p: NDArray, t: NDArray) -> None:
        c = self.curv[j]
        if not np.isfinite(c[_REF]):
            c[_REF] = theta
        u = c[_REF] + float(_half_wrap(theta - c[_REF]))
        c[[_W, _PX, _PY, _XX, _XY, _YY, _U, _UX, _UY]] += w * np.array(
            [1.0, p[0], p[1], p[0] ** 2, p[0] * p[1], p[1] ** 2, u, u * p[0], u * p[1]])
        self.tangent_ends[j] = _extremes(np.concatenate([self.tangent_ends[j], p[None]]), t)

    def endpoints(self, lines: NDArray) -> NDArray:
        """(L, 2, 2) map-frame end points of each landmark's observed part on its current
        line (NaN if unknown)."""
        lines = np.asarray(lines, float).reshape(-1, 2)
        k = len(lines)
        if k == 0:
            return np.zeros((0, 2, 2))
        ends = np.full((k, 2, 2), np.nan)
        m = min(k, len(self.ends))
        n = np.stack([np.cos(lines[:, 1]), np.sin(lines[:, 1])], axis=-1)
        t = np.stack([-n[:, 1], n[:, 0]], axis=-1)
        foot = lines[:, :1] * n
        if m:
            lo, hi = self._interval(lines[:m])
            ends[:m] = np.stack([foot[:m] + lo[:, None] * t[:m],
                                 foot[:m] + hi[:, None] * t[:m]], axis=1)
        return ends


def merge_pairs(lines: NDArray, cov: NDArray, alive: NDArray, together: NDArray,
                extents: Extents | None, tolerance: float, probability: float
                ) -> list[tuple[int, int, NDArray]]:
    """Pairs of live landmarks that are the same line, for an online merge: ``(a, b, S)``,
    ``a < b``, ``S`` the (2, 2) covariance of ``b - a``.

    ``lines`` (L, 2) signed-chart estimates, ``cov`` (2L, 2L) their joint covariance, ``alive``
    (L,) which may merge, ``together`` (L, L) which were measured in one scan (never the same
    line: a scan yields one line per landmark). A pair qualifies when ``b`` is not twinned in
    ``a``'s chart, neither landmark was split off a curve (``extents.kappa``; the curvature test
    made them two), their observed extents along ``a``'s line overlap or lie within
    ``tolerance`` metres of each other (negative tolerance or no ``extents``: no extent
    condition; an unknown extent qualifies) and ``(b - a)^T S^-1 (b - a)`` is within the
    chi-square gate of ``probability`` (2 dof). Greedy by that distance; each landmark in at
    most one pair."""
    lines = np.asarray(lines, float).reshape(-1, 2)
    n = len(lines)
    ids = np.flatnonzero(np.asarray(alive, bool)[:n])
    if len(ids) < 2:
        return []
    a_, b_ = np.triu_indices(len(ids), 1)
    a_, b_ = ids[a_], ids[b_]
    d = lines[b_] - lines[a_]
    d[:, 1] = wrap_angle(d[:, 1])
    # b twinned in a's chart: not merged here
    keep = ~np.asarray(together, bool)[a_, b_] & (np.abs(d[:, 1]) < np.pi / 2)
    if not keep.any():
        return []
    a_, b_, d = a_[keep], b_[keep], d[keep]
    C = np.asarray(cov, float)[: 2 * n, : 2 * n].reshape(n, 2, n, 2).transpose(0, 2, 1, 3)
    S = C[a_, a_] + C[b_, b_] - C[a_, b_] - C[b_, a_]
    S = 0.5 * (S + np.swapaxes(S, 1, 2))
    det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] ** 2
    ok = det > 0
    d2 = np.full(len(d), np.inf)
    # (2, 2) inverse in closed form: d^T adj(S) d / det(S)
    d2[ok] = (S[ok, 1, 1] * d[ok, 0] ** 2 - 2 * S[ok, 0, 1] * d[ok, 0] * d[ok, 1]
              + S[ok, 0, 0] * d[ok, 1] ** 2) / det[ok]
    keep = d2 <= gate(probability, 2)
    if extents is not None and len(extents) >= n and keep.any():
        keep &= (extents.kappa[a_] == 0) & (extents.kappa[b_] == 0)
        if tolerance >= 0:
            t = np.stack([-np.sin(lines[a_, 1]), np.cos(lines[a_, 1])], axis=-1)  # (P, 2)
            sa = np.einsum("kpi,ki->kp", extents.ends[a_], t)
            sb = np.einsum("kpi,ki->kp", extents.ends[b_], t)
            gap = np.maximum(sb.min(axis=1) - sa.max(axis=1), sa.min(axis=1) - sb.max(axis=1))
            keep &= ~(gap > tolerance)  # NaN (unknown extent) qualifies
    taken: set[int] = set()
    pairs = []
    for r in np.flatnonzero(keep)[np.argsort(d2[keep], kind="stable")]:
        a, b = int(a_[r]), int(b_[r])
        if a not in taken and b not in taken:
            taken |= {a, b}
            pairs.append((a, b, S[r]))
    return pairs
