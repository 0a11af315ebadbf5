"""Diagnostics (uses the truth): what the piers of ``[arena] layout = "piers"`` hide, and where.

Prints, for the arena of ``--config`` (an attention or run TOML; its ``[arena]`` sections) with
the layout forced to "piers":

* the geometry of each pier (its normal-form line, its distance from the origin, from the
  outer walls and from the other piers, its length, the bearings it spans from the origin),
  the figures :data:`linesam.datasets.arena.PIERS` is chosen by;
* over the true paths of ``--seeds`` (the piers layout's own paths): the least distance of
  any path segment (returns included) from a pier, and how far from the origin the vehicle
  drives;
* occlusion at the same poses, with and without the piers in the ray cast (nearest hit per
  beam, range and incidence limits, ``min_hits``): per landmark of the five-wall arena the share
  of poses from which it is visible to a 360 deg scan without piers but hidden with them; the
  mean number of outer landmarks visible to a 360 deg scan and to one ping of the configured
  sector at a sweep's pans (``k * pan_rate``), and the share of such pings that see no
  landmark at all.

    PYTHONPATH=src python scripts/diag_arena_piers.py --config docs/attention-piers.toml \\
        --seeds 100000-100019
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from linesam.config import parse_seeds
from linesam.datasets.arena import (
    ArenaConfig,
    ArenaSimulator,
    _ray_cast,
    arena_truth,
    pier_segments,
)
from linesam.evaluation.attention import AttentionExperiment
from linesam.geometry.angles import wrap_angle
from linesam.geometry.segments import point_segment_distance, segment_segment_distance
from linesam.steps import GroundTruth, SensorView


def visible(truth: GroundTruth, pose: np.ndarray, view: SensorView, beams: int,
            min_hits: int) -> set[int]:
    """Landmark numbers with at least ``min_hits`` beams whose nearest hit is on them, within
    range and the incidence limit (the sonar's detection rule before p_D and noise)."""
    rng_, which, _, incidence, _ = _ray_cast(truth, pose, view, beams)
    ok = (rng_ <= view.max_range) & (incidence <= view.max_incidence)
    counts = np.bincount(which[ok], minlength=len(truth.landmarks))
    return {truth.landmarks[i].index for i in np.flatnonzero(counts >= min_hits)}


def geometry() -> None:
    truth = arena_truth(True, "piers")
    outer = np.stack([lm.segment for lm in truth.landmarks[:4]])
    piers = pier_segments("piers")
    print("pier | rho [m] | theta [deg] | from origin [m] | from outer walls [m] | "
          "from other piers [m] | length [m] | bearings from origin [deg]")
    for i, lm in enumerate(truth.landmarks[5:]):
        rho, theta = lm.line()
        others = np.delete(piers, i, axis=0)
        b = np.rad2deg(np.arctan2(lm.segment[:, 1], lm.segment[:, 0]))
        span = abs(np.rad2deg(wrap_angle(np.deg2rad(b[1] - b[0]))))
        print(f"{lm.index} {lm.name} | {rho:.2f} | {np.rad2deg(theta):.1f} | "
              f"{float(point_segment_distance([0.0, 0.0], lm.segment)):.2f} | "
              f"{float(segment_segment_distance(lm.segment[None], outer).min()):.2f} | "
              f"{float(segment_segment_distance(lm.segment[None], others).min()):.2f} | "
              f"{float(np.hypot(*(lm.segment[1] - lm.segment[0]))):.2f} | "
              f"{b[0]:.1f} to {b[1]:.1f} (spans {span:.1f})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="docs/attention-piers.toml")
    ap.add_argument("--seeds", default="100000-100019")
    args = ap.parse_args()
    exp = AttentionExperiment.load(args.config)
    arena: ArenaConfig = dataclasses.replace(exp.arena, layout="piers")
    sonar = arena.sonar
    rate = np.deg2rad(exp.attention.pan_rate_deg)
    with_piers = arena_truth(arena.include_arc, "piers")
    without = arena_truth(arena.include_arc, "five_walls")
    outer_ids = [lm.index for lm in without.landmarks]
    piers = pier_segments("piers")
    geometry()

    hidden = {i: [0, 0] for i in outer_ids}  # visible without piers: [poses, of them hidden]
    n360 = {"without": [], "with": []}
    nping = {"without": [], "with": []}
    blind = {"without": 0, "with": 0}
    min_gap, reach, pings = np.inf, [], 0
    full = SensorView(0.0, 2 * np.pi, sonar.max_range, np.deg2rad(sonar.max_incidence_deg))
    for seed in parse_seeds(args.seeds):
        poses = ArenaSimulator(arena, np.random.SeedSequence(seed)).poses
        segs = np.stack([poses[:-1, :2], poses[1:, :2]], axis=1)
        min_gap = min(min_gap, float(segment_segment_distance(segs[:, None], piers[None]).min()))
        reach.append(float(np.hypot(poses[:, 0], poses[:, 1]).max()))
        for k, pose in enumerate(poses):
            v0 = visible(without, pose, full, 4 * 360, sonar.min_hits)
            v1 = visible(with_piers, pose, full, 4 * 360, sonar.min_hits)
            for i in v0:
                hidden[i][0] += 1
                hidden[i][1] += i not in v1
            n360["without"].append(len(v0))
            n360["with"].append(len(v1 & set(outer_ids)))
            view = sonar.view(float(wrap_angle(k * rate)))
            p0 = visible(without, pose, view, sonar.beams, sonar.min_hits)
            p1 = visible(with_piers, pose, view, sonar.beams, sonar.min_hits)
            nping["without"].append(len(p0))
            nping["with"].append(len(p1 & set(outer_ids)))
            blind["without"] += not p0
            blind["with"] += not p1
            pings += 1
    print(f"\nseeds {args.seeds}: {pings} poses; least distance of a path segment (returns "
          f"included) from a pier {min_gap:.3f} m (wall_margin {arena.path.wall_margin} m); "
          f"farthest from the origin: median {np.median(reach):.2f} m, max {max(reach):.2f} m")
    print("\nouter landmark | poses it is visible from (360 deg, no piers) | hidden by the "
          "piers")
    for i, (n, h) in hidden.items():
        print(f"{i} {without.landmarks[outer_ids.index(i)].name} | {n} | "
              f"{h} ({100 * h / max(n, 1):.1f} %)")
    print(f"\nouter landmarks visible per pose, 360 deg scan: {np.mean(n360['without']):.2f} "
          f"without piers, {np.mean(n360['with']):.2f} with")
    print(f"outer landmarks per ping of the {sonar.fov_deg:g} deg sector at a sweep's pans "
          f"({exp.attention.pan_rate_deg:g} deg per step): {np.mean(nping['without']):.2f} "
          f"without piers, {np.mean(nping['with']):.2f} with (piers too: "
          f"{pings - blind['with']} of {pings} pings see something)")
    print(f"pings that see no landmark: {100 * blind['without'] / pings:.1f} % without piers, "
          f"{100 * blind['with'] / pings:.1f} % with")


if __name__ == "__main__":
    main()
