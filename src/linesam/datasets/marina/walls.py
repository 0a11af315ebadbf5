"""A SYNTHETIC wall map for the marina: the outline of the free water swept by the DGPS track.

The real quay-wall positions of the St. Pere Pescador marina are not available here, so the
sonar is simulated against a plausible stand-in that the recorded vehicle never drives through:

1. the free water: the DGPS track (map frame, metres) buffered by ``clearance_m`` (round joins,
   ``shapely``), i.e. every point within that distance of the track is water;
2. its outline simplified into straight walls (Douglas-Peucker with ``simplify_m``, topology
   preserved): every edge of the outer ring is a quay wall, every edge of an inner ring (land
   enclosed by the track, e.g. between the two east-west legs) the wall of a mole;
3. a few piers: on the ``n_piers`` longest outer walls a finger pier from the wall's midpoint
   straight into the water, ``pier_m`` long at most and shortened so that its tip stays
   ``pier_clearance_m`` from the track.

By construction no wall crosses the track (the outline is about ``clearance_m`` from it, up
to ``simplify_m`` closer; the piers' tips ``pier_clearance_m``) and walls meet only at shared
corners (the rings' vertices, a pier's root); ``tests/test_marina.py`` checks both on the
shipped map. The map is kept in ``linesam/data/marina_walls_synthetic.json`` (labelled
synthetic) and regenerated from the DGPS log by ``linesam marina-walls``
(:func:`generate_walls`); a test checks the two agree.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources

import numpy as np
from numpy.typing import NDArray

from linesam.data import WALLS_FILE


@dataclass(frozen=True)
class WallMapConfig:
    """Parameters of :func:`generate_walls` (metres)."""

    clearance_m: float = 8.0
    simplify_m: float = 2.5
    n_piers: int = 4
    pier_m: float = 5.0
    pier_clearance_m: float = 2.5


def _rings(poly) -> list[NDArray]:
    return [np.asarray(r.coords)[:, :2] for r in (poly.exterior, *poly.interiors)]


def generate_walls(track: NDArray, cfg: WallMapConfig = WallMapConfig()) -> NDArray:
    """Wall segments ``(W, 2, 2)`` around ``track`` (N, 2), map frame (see the module doc):
    the outer ring's edges, then the inner rings' edges, then the piers."""
    from shapely.geometry import LineString, Point, Polygon

    track = np.asarray(track, dtype=float)
    line = LineString(track)
    water = line.buffer(cfg.clearance_m, quad_segs=8).simplify(cfg.simplify_m,
                                                                preserve_topology=True)
    if isinstance(water, Polygon):
        polys = [water]
    else:  # a MultiPolygon (a track in pieces): every piece
        polys = list(water.geoms)
    walls: list[NDArray] = []
    outer: list[NDArray] = []
    for pi, poly in enumerate(polys):
        for ri, ring in enumerate(_rings(poly)):
            edges = np.stack([ring[:-1], ring[1:]], axis=1)
            walls += list(edges)
            if ri == 0 and pi == 0:
                outer = list(edges)
    inside = polys[0]
    piers = []
    for e in sorted(outer, key=lambda s: -float(np.hypot(*(s[1] - s[0]))))[:cfg.n_piers]:
        mid = e.mean(axis=0)
        d = (e[1] - e[0]) / np.hypot(*(e[1] - e[0]))
        nrm = np.array([-d[1], d[0]])
        if not inside.contains(Point(mid + 0.1 * nrm)):
            nrm = -nrm  # point into the water
        length = cfg.pier_m
        while length > 1.0:
            tip = mid + length * nrm
            if line.distance(LineString([mid, tip])) >= cfg.pier_clearance_m:
                piers.append(np.array([mid, tip]))
                break
            length -= 0.25
    return np.array(walls + piers, dtype=float).reshape(-1, 2, 2)


def wall_geometry_problems(walls: NDArray, track: NDArray, min_clearance: float = 0.0
                           ) -> list[str]:
    """What is wrong with a wall map for ``track``: walls closer than ``min_clearance`` to (or
    crossing) the track, and pairs of walls that intersect anywhere but at a shared end point.
    Empty when the map is plausible."""
    from shapely import STRtree
    from shapely.geometry import LineString, Point

    line = LineString(np.asarray(track, float))
    segs = [LineString(w) for w in walls]
    out = []
    for i, s in enumerate(segs):
        if s.intersects(line) or s.distance(line) < min_clearance:
            out.append(f"wall {i + 1} is {s.distance(line):.2f} m from the track")
    tree = STRtree(segs)
    for i, j in zip(*tree.query(segs, predicate="intersects"), strict=True):
        if i >= j:
            continue
        x = segs[i].intersection(segs[j])
        ends = [Point(p) for p in (*walls[i], *walls[j])]
        if x.geom_type != "Point" or not any(x.distance(p) < 1e-6 for p in ends):
            out.append(f"walls {i + 1} and {j + 1} cross")
    return out


def load_walls() -> NDArray:
    """The shipped synthetic wall map ``(W, 2, 2)`` (map frame of linesam's marina loader)."""
    data = json.loads(resources.files("linesam.data").joinpath(WALLS_FILE).read_text())
    if not data.get("synthetic"):
        raise ValueError(f"{WALLS_FILE} is not labelled synthetic")
    return np.array(data["walls"], dtype=float).reshape(-1, 2, 2)


def wall_origin() -> tuple[float, float]:
    """The shipped wall map's map-frame origin: (latitude, longitude) [deg] of its first fix."""
    data = json.loads(resources.files("linesam.data").joinpath(WALLS_FILE).read_text())
    lat, lon = data["origin_lat_lon"]
    return float(lat), float(lon)


def walls_document(walls: NDArray, origin: tuple[float, float],
                   cfg: WallMapConfig = WallMapConfig()) -> dict:
    return {
        "synthetic": True,
        "description": "SYNTHETIC quay walls of the St. Pere Pescador marina: the outline of "
                       "the free water swept by the recorded DGPS track (the track buffered by "
                       "clearance_m, simplified into straight walls) plus a few piers, made by "
                       "linesam.datasets.marina.walls.generate_walls (`linesam marina-walls`); "
                       "not the real marina. Map frame: local east-north metres at the first "
                       "DGPS fix.",
        "parameters": {k: getattr(cfg, k) for k in cfg.__dataclass_fields__},
        "origin_lat_lon": list(origin),
        "walls": np.round(walls, 3).reshape(-1, 4).tolist(),
    }
