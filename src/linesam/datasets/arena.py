"""The simulated five-wall arena after the thesis's Figure 4.8, its vehicle path and sonar.

Map frame: metres, origin at the arena's centre, x to the right, y up. Landmarks (1-based, as
in the thesis's figures; arena coordinates are linesam's own, consistent with the figure):

1. top wall, ``y = +7`` from (-4, 7) to (8, 7);
2. upper-left wall from (-8, 0) to (-4, 7);
3. lower-left wall from (-4, -7) to (-8, 0);
4. bottom wall, ``y = -7`` from (8, -7) to (-4, -7);
5. an arc of the circle with centre (3, 0) and radius sqrt(74) from (8, -7) anticlockwise
   through (3 + sqrt(74), 0) to (8, 7); scored against its closest tangent.

The five-wall arena is convex. ``[arena] layout = "piers"`` adds three free-standing interior
walls (piers, :data:`PIERS`), numbered after the walls and the arc (6-8, or 5-7 without the
arc), which occlude what lies behind them. The vehicle starts at the origin with a random
heading, drives ``leg_steps`` steps forward with random steering, returns to the origin (one
step) with a new random heading, and repeats; every path segment, the returns included, keeps
``wall_margin`` from every pier. A forward-looking sonar (ray cast over its field of view,
nearest hit per beam over all walls, piers and the arc, incidence limit) yields one line per
detected wall or pier and one or more tangent lines per visible piece of the arc.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Annotated, Literal

import numpy as np
from numpy.typing import NDArray

from linesam.config import ConfigSection, Range
from linesam.geometry.angles import wrap_angle
from linesam.geometry.lines import normalise, project_to_line, signed_distance
from linesam.geometry.segments import (
    Arc,
    arc_tangent_angles,
    ray_segment_hits,
    segment_segment_distance,
)
from linesam.geometry.transforms import between, g, h, transform_point_to_vehicle
from linesam.steps import (
    GroundTruth,
    Landmark,
    LineMeasurements,
    Odometry,
    Scenario,
    SensorView,
    Step,
)

ARC_CENTRE = (3.0, 0.0)
ARC_RADIUS = float(np.sqrt(74.0))

Layout = Literal["five_walls", "piers"]
#: The interior walls of each layout: (name, (end point, end point)) in the map frame [m].
#: The piers are placed by geometry, not by results: about 3 m long, their nearest points
#: 3.4 m from the origin (within a 10-step leg's reach) on bearings about 60, 180 and -60 deg,
#: so that each stands about halfway between the start and the walls behind it and, seen
#: from the origin, hides 45-47 deg of them; each is turned 11-15 deg from square to its
#: bearing so that no two piers, and no pier and straight wall, are parallel (pier normals 71,
#: 165 and -45 deg; walls 90, +-150 and -90). Their lines pass 3.4 m from the origin (far
#: from the normal-form ambiguity at rho = 0), they keep at least 2.8 m from the outer walls
#: and 3.9 m from each other, and the start is 3.4 m from each, so a vehicle with the default
#: 1 m ``wall_margin`` can leave the origin in every direction
#: (``scripts/diag_arena_piers.py`` prints these figures and what the piers hide).
PIERS: dict[str, tuple[tuple[str, tuple[tuple[float, float], tuple[float, float]]], ...]] = {
    "five_walls": (),
    "piers": (
        ("north pier", ((0.3, 3.5), (3.2, 2.5))),
        ("west pier", ((-3.9, -1.5), (-3.1, 1.5))),
        ("south pier", ((0.7, -4.1), (2.8, -2.0))),
    ),
}


def _names(layout: str) -> list[str]:
    if layout not in PIERS:
        raise ValueError(f"unknown arena layout {layout!r} (known: {', '.join(PIERS)})")
    return [name for name, _ in PIERS[layout]]


def pier_segments(layout: Layout = "five_walls") -> NDArray[np.float64]:
    """The layout's interior walls as segments ``(P, 2, 2)`` (map frame, metres)."""
    _names(layout)
    return np.array([ends for _, ends in PIERS[layout]], dtype=float).reshape(-1, 2, 2)


def arena_truth(include_arc: bool = True, layout: Layout = "five_walls") -> GroundTruth:
    """The ground-truth landmarks of the arena (map frame, metres): the four walls, the arc
    (landmark 5; left out when ``include_arc`` is false, the right side is then open) and the
    layout's piers (:data:`PIERS`), numbered on from the last of those."""
    phi0 = float(np.arctan2(-7.0, 5.0))
    arc = Arc(ARC_CENTRE, ARC_RADIUS, start=phi0, span=-2.0 * phi0)
    seg = lambda a, b: np.array([a, b], dtype=float)  # noqa: E731
    walls = [
        Landmark(1, "top wall", seg((-4, 7), (8, 7))),
        Landmark(2, "upper-left wall", seg((-8, 0), (-4, 7))),
        Landmark(3, "lower-left wall", seg((-4, -7), (-8, 0))),
        Landmark(4, "bottom wall", seg((8, -7), (-4, -7))),
        *([Landmark(5, "arc", arc=arc)] if include_arc else []),
    ]
    piers = [Landmark(len(walls) + 1 + i, name, ends)
             for i, (name, ends) in enumerate(zip(_names(layout), pier_segments(layout),
                                                  strict=True))]
    return GroundTruth((*walls, *piers))


_OdoStd = Annotated[float, Range(0.0, 10.0)]


@dataclass(frozen=True)
class PathConfig(ConfigSection):
    """Vehicle path: step length [m], steering std [deg], steps per leg, safety margin [m]."""

    steps: Annotated[int, Range(1, 1_000_000)] = 50
    step_length: Annotated[float, Range(1e-3, 3.0)] = 0.5
    steering_std_deg: Annotated[float, Range(0.0, 180.0)] = 20.0
    leg_steps: Annotated[int, Range(1, 1000)] = 10
    wall_margin: Annotated[float, Range(0.0, 5.0)] = 1.0
    dt: Annotated[float, Range(1e-6, 1e6)] = 1.0
    odometry_std: tuple[_OdoStd, _OdoStd, _OdoStd] = (0.05, 0.05, 1.0)  # m, m, deg


@dataclass(frozen=True)
class SonarConfig(ConfigSection):
    """Forward-looking sonar model; angles in degrees, distances in metres.

    ``noise_std`` = (rho [m], theta [deg]); ``noise_frame`` "map" adds the noise after the
    transform to the map frame with the true pose (the thesis's set-up), "vehicle" before it.
    ``clutter_rate`` is the Poisson mean of random clutter lines per step, drawn uniformly in
    ``rho in [0, clutter_rho_max]``, ``theta in (-pi, pi]`` of the noise frame.

    ``arc_lines`` chooses how the arc is measured. "visible": its visible part is split into
    equal pieces of at most ``arc_max_span_deg``, each measured as the tangent at the middle of
    its own hits, so the measured line moves along the curve with what is seen (a model error
    for every line map: tangents a few degrees apart are one landmark). "facets": the whole arc
    is split once into ``ceil(span / arc_max_span_deg)`` equal facets, and a facet is measured
    as the tangent at its fixed middle when that tangent point is among its hits (a polygonal
    curved wall: every arc line is one of a few fixed lines).
    """

    fov_deg: Annotated[float, Range(1.0, 360.0)] = 90.0
    max_range: Annotated[float, Range(0.1, 1000.0)] = 10.0
    max_incidence_deg: Annotated[float, Range(0.0, 90.0)] = 60.0
    beams: Annotated[int, Range(2, 100_000)] = 91
    min_hits: Annotated[int, Range(1, 100_000)] = 3
    p_detect: Annotated[float, Range(0.0, 1.0)] = 0.99
    noise_std: tuple[Annotated[float, Range(0.0, 100.0)],  # m
                     Annotated[float, Range(0.0, 180.0)]] = (0.15, 2.0)  # deg
    noise_frame: Literal["map", "vehicle"] = "map"
    clutter_rate: Annotated[float, Range(0.0, 1000.0)] = 0.0
    clutter_rho_max: Annotated[float, Range(0.1, 1000.0)] = 15.0
    arc_max_span_deg: Annotated[float, Range(1.0, 360.0)] = 30.0
    pan_deg: Annotated[float, Range(-180.0, 180.0)] = 0.0
    arc_lines: Literal["visible", "facets"] = "visible"

    @property
    def noise_cov(self) -> NDArray[np.float64]:
        return np.diag([self.noise_std[0] ** 2, np.deg2rad(self.noise_std[1]) ** 2])

    @property
    def clutter_density(self) -> float:
        """Clutter intensity per unit of measurement space [1 / (m rad)] (uniform clutter)."""
        return self.clutter_rate / (self.clutter_rho_max * 2.0 * np.pi)

    def view(self, pan: float | None = None) -> SensorView:
        return SensorView(
            pan=np.deg2rad(self.pan_deg) if pan is None else pan,
            fov=np.deg2rad(self.fov_deg),
            max_range=self.max_range,
            max_incidence=np.deg2rad(self.max_incidence_deg),
        )


def _inside(truth: GroundTruth, p: NDArray, margin: float) -> bool:
    """Whether ``p`` is at least ``margin`` inside the convex boundary ``truth`` (its straight
    walls with the origin on their inside, its arcs around their centre)."""
    for lm in truth.landmarks:
        if lm.arc is not None:
            if np.hypot(*(p - np.asarray(lm.arc.centre))) > lm.arc.radius - margin:
                return False
        elif signed_distance(lm.line(), p) > -margin:  # the origin side is the inside
            return False
    return True


def _clear(a: NDArray, b: NDArray, piers: NDArray, margin: float) -> bool:
    """Whether the path segment from ``a`` to ``b`` and the straight return from ``b`` to the
    origin both keep at least ``margin`` from every pier segment of ``piers`` (P, 2, 2), and
    neither touches one (also with ``margin`` 0)."""
    if not len(piers):
        return True
    legs = np.array([[a, b], [b, (0.0, 0.0)]])  # (2, 2, 2)
    d = segment_segment_distance(legs[:, None], piers[None])
    return bool(np.all((d >= margin) & (d > 0.0)))


def simulate_path(cfg: PathConfig, truth: GroundTruth, rng: np.random.Generator,
                  piers: NDArray | None = None) -> NDArray:
    """True poses ``(steps, 3)``: legs of ``leg_steps`` forward steps from the origin.

    ``truth`` is the convex boundary (the five-wall arena, :func:`arena_truth` without piers);
    ``piers`` ``(P, 2, 2)`` are interior wall segments (:func:`pier_segments`). Steering that
    would take the vehicle within ``wall_margin`` of a wall, or bring the step or the straight
    line back to the origin (the leg's return) within ``wall_margin`` of a pier, is re-drawn
    (up to 50 times, widening); a vehicle boxed in turns round (and stays where it is if even
    that is not clear of the piers). Without piers the draws are those of the five-wall arena.
    """
    piers = np.zeros((0, 2, 2)) if piers is None else np.asarray(piers, dtype=float)
    poses = np.zeros((cfg.steps, 3))
    poses[0] = (0.0, 0.0, rng.uniform(-np.pi, np.pi))
    in_leg = 0
    steer = np.deg2rad(cfg.steering_std_deg)
    for k in range(1, cfg.steps):
        prev = poses[k - 1]
        if in_leg >= cfg.leg_steps:
            poses[k] = (0.0, 0.0, rng.uniform(-np.pi, np.pi))
            in_leg = 0
            continue
        for attempt in range(50):
            psi = wrap_angle(prev[2] + rng.normal(0.0, steer * (1 + attempt / 5)))
            nxt = prev[:2] + cfg.step_length * np.array([np.cos(psi), np.sin(psi)])
            if _inside(truth, nxt, cfg.wall_margin) and _clear(prev[:2], nxt, piers,
                                                              cfg.wall_margin):
                break
        else:
            psi = wrap_angle(prev[2] + np.pi)
            nxt = prev[:2] + cfg.step_length * np.array([np.cos(psi), np.sin(psi)])
            if not _clear(prev[:2], nxt, piers, cfg.wall_margin):
                nxt = prev[:2].copy()
        poses[k] = (nxt[0], nxt[1], psi)
        in_leg += 1
    return poses


def _ray_cast(truth: GroundTruth, pose: NDArray, view: SensorView, beams: int):
    """Nearest hit per beam: (range (B,), landmark position in truth (B,), points (B, 2),
    incidence (B,), normal angle at the hit (B,)). Beams that hit nothing have range inf."""
    bearings = pose[2] + view.pan + np.linspace(-view.fov / 2, view.fov / 2, beams)
    u = np.stack([np.cos(bearings), np.sin(bearings)], axis=1)
    o = pose[:2]
    lms = truth.landmarks
    ranges = np.full((beams, len(lms)), np.inf)
    straight = [i for i, lm in enumerate(lms) if lm.arc is None]
    if straight:
        segs = np.stack([lms[i].segment for i in straight])
        ranges[:, straight] = ray_segment_hits(o, u, segs)
    for i, lm in enumerate(lms):
        if lm.arc is not None:
            ranges[:, i] = lm.arc.ray_hits(o, u)
    which = np.argmin(ranges, axis=1)
    rng_ = ranges[np.arange(beams), which]
    pts = o + rng_[:, None] * u
    normal_angle = np.zeros(beams)
    for i, lm in enumerate(lms):
        sel = which == i
        if lm.arc is not None:
            d = pts[sel] - np.asarray(lm.arc.centre)
            normal_angle[sel] = np.arctan2(d[:, 1], d[:, 0])
        else:
            normal_angle[sel] = lm.line()[1]
    cos_inc = np.abs(np.cos(bearings - normal_angle))
    incidence = np.arccos(np.clip(cos_inc, 0.0, 1.0))
    return rng_, which, pts, incidence, normal_angle


def observe(
    truth: GroundTruth,
    pose: NDArray,
    cfg: SonarConfig,
    view: SensorView,
    rng: np.random.Generator,
) -> LineMeasurements:
    """Simulate one sonar scan from the true ``pose``; see :class:`SonarConfig`."""
    rng_, which, pts, incidence, _ = _ray_cast(truth, pose, view, cfg.beams)
    ok = (rng_ <= view.max_range) & (incidence <= view.max_incidence)
    true_lines, seg_map, ids = [], [], []
    for i, lm in enumerate(truth.landmarks):
        sel = ok & (which == i)
        if sel.sum() < cfg.min_hits:
            continue
        hit = pts[sel]
        if lm.arc is None:
            pieces = [(lm.line(), hit)]
        else:
            d = hit - np.asarray(lm.arc.centre)
            phi = np.arctan2(d[:, 1], d[:, 0])
            rel = np.mod(phi - lm.arc.start, 2 * np.pi)
            max_span = np.deg2rad(cfg.arc_max_span_deg)
            facets = cfg.arc_lines == "facets"
            if facets:  # fixed pieces of the whole arc
                n = max(1, int(np.ceil(lm.arc.span / max_span - 1e-9)))
                edges = np.linspace(0.0, lm.arc.span, n + 1)
            else:  # pieces of the visible range
                n = len(arc_tangent_angles(lm.arc, phi, max_span))
                edges = np.linspace(rel.min(), rel.max(), n + 1)
            piece = np.clip(np.searchsorted(edges, rel, side="right") - 1, 0, n - 1)
            pieces = []
            for j in range(n):
                own = piece == j
                if own.sum() < cfg.min_hits:
                    continue
                lo, hi = rel[own].min(), rel[own].max()
                # "visible": the tangent at the middle of the piece's own hits (not of its share
                # of the visible range: the visible arc can be two clusters, its two ends)
                mid = 0.5 * (edges[j] + edges[j + 1]) if facets else 0.5 * (lo + hi)
                if lo <= mid <= hi:
                    pieces.append((lm.arc.tangent(lm.arc.start + mid), hit[own]))
        for line, hp in pieces:
            if rng.random() >= cfg.p_detect:
                continue
            s = project_to_line(line, hp)
            ends = line[0] * np.array([np.cos(line[1]), np.sin(line[1])]) + np.outer(
                [s.min(), s.max()], [-np.sin(line[1]), np.cos(line[1])]
            )
            true_lines.append(line)
            seg_map.append(ends)
            ids.append(lm.index)
    n_clutter = rng.poisson(cfg.clutter_rate) if cfg.clutter_rate > 0 else 0
    return _noisy_measurements(
        pose, np.array(true_lines).reshape(-1, 2), np.array(seg_map).reshape(-1, 2, 2),
        np.array(ids, dtype=np.int64), n_clutter, cfg, rng,
    )


def _noisy_measurements(pose, true_map, seg_map, ids, n_clutter, cfg: SonarConfig, rng):
    R = cfg.noise_cov
    std = np.sqrt(np.diag(R))
    m = len(true_map)
    clutter = np.stack(
        [rng.uniform(0.0, cfg.clutter_rho_max, n_clutter), rng.uniform(-np.pi, np.pi, n_clutter)],
        axis=1,
    )
    if cfg.noise_frame == "map":
        z_map = normalise(np.concatenate([true_map + rng.normal(size=(m, 2)) * std, clutter]))
        R_map = np.broadcast_to(R, (len(z_map), 2, 2)).copy()
        tv = h(pose, z_map)
        z_v, R_v = tv.line, tv.J_line @ R_map @ np.swapaxes(tv.J_line, -1, -2)
    else:
        tv = h(pose, true_map).line
        z_v = normalise(np.concatenate([tv + rng.normal(size=(m, 2)) * std, clutter]))
        R_v = np.broadcast_to(R, (len(z_v), 2, 2)).copy()
        tm = g(pose, z_v)
        z_map, R_map = tm.line, tm.J_line @ R_v @ np.swapaxes(tm.J_line, -1, -2)
    seg_v = np.full((len(z_v), 2, 2), np.nan)
    if m:
        seg_v[:m] = transform_point_to_vehicle(pose, seg_map)
    truth_id = np.concatenate([ids, -np.ones(n_clutter, dtype=np.int64)])
    return LineMeasurements(z_v, R_v, seg_v, z_map, R_map, truth_id)


@dataclass(frozen=True)
class ArenaConfig(ConfigSection):
    """The arena dataset: path and sonar sections; ``include_arc = false`` removes landmark 5
    (every wall is then a true line, the setting in which SLAM filters can be consistent; with
    ``sonar.arc_lines = "facets"`` the arc's measured lines are fixed lines too); ``layout``
    "five_walls" (convex, nothing occludes anything) or "piers" (three interior walls that
    occlude the walls behind them and that the path keeps ``wall_margin`` from, :data:`PIERS`).
    """

    path: PathConfig = PathConfig()
    sonar: SonarConfig = SonarConfig()
    include_arc: bool = True
    layout: Layout = "five_walls"


class ArenaSimulator:
    """Step-by-step arena simulation: the pan of each step's sonar ping is chosen by the caller
    (closed-loop sensing), e.g. by a focus-of-attention policy reading the estimate so far.

    The true path and the odometry do not depend on the pan, so they are drawn up front from
    their own streams (the same draws as :func:`make_arena`); only the sonar ping of step ``k``
    is simulated when :meth:`step` is called with that step's pan [rad, relative to the vehicle
    x axis]. Streams: ``SeedSequence(seed).spawn(3)`` -> path, detection/noise, odometry.
    Steps must be taken in order; :attr:`odometry` (step k's odometry, ``None`` for k = 0) is
    known before the ping, so a policy can predict the pose of the ping it chooses.
    :meth:`planned_motion` is the vehicle's commanded path over the coming steps (the legs and
    the returns to the origin), what its planner and controller know.
    """

    def __init__(self, cfg: ArenaConfig, seed: int | np.random.SeedSequence) -> None:
        ss = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
        r_path, self._r_sonar, r_odo = (np.random.default_rng(s) for s in ss.spawn(3))
        self.cfg = cfg
        self.truth = arena_truth(cfg.include_arc, cfg.layout)
        # the boundary with the arc: the path is the same with or without it
        self.poses = simulate_path(cfg.path, arena_truth(), r_path, pier_segments(cfg.layout))
        odo_std = np.array(cfg.path.odometry_std) * np.array([1.0, 1.0, np.pi / 180.0])
        self._odometry: list[Odometry | None] = [None]
        # the commanded motion of each step (step 0: none) with its odometry's covariance
        self._commanded: list[Odometry] = [Odometry(np.zeros(3), np.zeros((3, 3)))]
        for k in range(1, len(self.poses)):
            true_delta = between(self.poses[k - 1], self.poses[k])
            scale = max(1.0, float(np.hypot(*true_delta[:2])) / cfg.path.step_length)
            cov = np.diag(odo_std**2) * scale
            noisy = true_delta + r_odo.normal(size=3) * np.sqrt(np.diag(cov))
            noisy[2] = wrap_angle(noisy[2])
            self._odometry.append(Odometry(noisy, cov))
            self._commanded.append(Odometry(true_delta, cov))
        self.k = 0

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def done(self) -> bool:
        return self.k >= len(self.poses)

    @property
    def odometry(self) -> Odometry | None:
        """The odometry of the next step (from the previous pose to the next ping's pose)."""
        return self._odometry[self.k]

    def planned_motion(self, H: int) -> list[Odometry]:
        """The vehicle's commanded motion of the coming ``H`` steps (fewer at the end of the
        path): the first is step ``k``'s (the interval of :attr:`odometry`), each the relative
        motion from the step's start pose (vehicle frame; [m, m, rad]) with the covariance that
        step's odometry has. The path is the plan (the controller follows it exactly), so the
        commanded motion equals the true relative motion: it is what the vehicle's planner
        knows, not a sensor reading, and it says nothing of the pose the vehicle is at (a
        policy starts from its estimate). The closed loop hands it to the policy
        (:mod:`linesam.attention.loop`)."""
        return self._commanded[self.k:self.k + max(0, int(H))]

    def step(self, pan: float | None = None) -> Step:
        """Ping the sonar at the next pose with ``pan`` [rad] (``None``: ``sonar.pan_deg``)."""
        if self.done:
            raise IndexError(f"the arena has {len(self.poses)} steps")
        k, pose = self.k, self.poses[self.k]
        view = self.cfg.sonar.view(pan)
        meas = observe(self.truth, pose, self.cfg.sonar, view, self._r_sonar)
        self.k += 1
        return Step(k, k * self.cfg.path.dt, self._odometry[k], meas, view, pose.copy())

    def metadata(self) -> dict:
        return {
            "dataset": "arena",
            "clutter_density": self.cfg.sonar.clutter_density,
            "measurement_space": {"rho_max": self.cfg.sonar.clutter_rho_max},
            "noise_frame": self.cfg.sonar.noise_frame,
        }


def make_arena(
    cfg: ArenaConfig, seed: int | np.random.SeedSequence, pans: NDArray | None = None
) -> Scenario:
    """Build the arena scenario. Independent streams for path, detection/noise and odometry are
    spawned from ``numpy.random.SeedSequence(seed)``; the global generator is never used.

    ``pans`` (steps,) optionally sets the sonar pan [rad] per step (default: ``sonar.pan_deg``).
    For a pan chosen step by step from the estimate, see :class:`ArenaSimulator`.
    """
    sim = ArenaSimulator(cfg, seed)
    steps = [sim.step(None if pans is None else float(pans[k])) for k in range(len(sim))]
    return Scenario("arena", steps, sim.truth, sim.metadata())


def load(source: str | None = None, seed: int = 0, max_steps: int | None = None) -> Scenario:
    """The dataset registry's loader (:mod:`linesam.datasets.registry`): the arena of the
    default :class:`ArenaConfig` on ``seed``, ``max_steps`` steps if given; no source."""
    cfg = ArenaConfig()
    if max_steps is not None:
        cfg = dataclasses.replace(cfg, path=dataclasses.replace(cfg.path, steps=max_steps))
    return make_arena(cfg, np.random.SeedSequence(seed))


__all__ = [
    "PIERS",
    "ArenaConfig",
    "ArenaSimulator",
    "PathConfig",
    "SonarConfig",
    "arena_truth",
    "load",
    "make_arena",
    "observe",
    "pier_segments",
    "simulate_path",
]
