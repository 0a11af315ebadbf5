"""The coverage grid of ``joint``'s ``explore = "coverage"`` (linesam.attention.coverage) and
its exploration value (linesam.attention.joint.coverage_gains)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.attention import AttentionConfig, SensorLimits, create_policy
from linesam.attention.coverage import SAMPLES, CoverageGrid, ray_samples
from linesam.attention.joint import coverage_gains, ping_cells, ray_visibility
from linesam.errors import ConfigError
from linesam.steps import Odometry

LIM = SensorLimits(np.deg2rad(30.0), 10.0, np.deg2rad(60.0), np.pi, np.deg2rad(30.0))
R = np.diag([0.15**2, np.deg2rad(2.0) ** 2])


def test_a_cell_is_stale_until_covered_then_ages_back_to_stale():
    g = CoverageGrid(0.5, revisit=4)
    p = np.array([[1.2, -3.4]])
    assert g.value(p, 0)[0] == 1.0  # never covered
    g.mark(p, 10)
    assert g.value(p, 10)[0] == 0.0
    assert g.value(p, 11)[0] == pytest.approx(0.25)
    assert g.value(p, 14)[0] == 1.0 and g.value(p, 30)[0] == 1.0
    # the same cell, another point in it; the neighbouring cell untouched
    assert g.value(np.array([[1.01, -3.01]]), 10)[0] == 0.0
    assert g.value(np.array([[1.6, -3.4]]), 10)[0] == 1.0


@settings(max_examples=40, deadline=None)
@given(st.lists(st.tuples(st.floats(-300, 300), st.floats(-300, 300)), min_size=1,
                max_size=30), st.floats(0.1, 5.0))
def test_marks_survive_the_grid_growing_anywhere(points, cell):
    """Cells marked stay marked however far later marks make the array grow; a cell no mark
    touched stays never covered."""
    g = CoverageGrid(cell, revisit=10)
    pts = np.array(points, float)
    for i, p in enumerate(pts):
        g.mark(p[None], i)
    cells = g.cells(pts)
    for i, p in enumerate(pts):
        later = [j for j in range(len(pts)) if np.all(cells[j] == cells[i])]
        assert g.value(p[None], len(pts))[0] == pytest.approx(
            min(1.0, (len(pts) - max(later)) / 10))
    away = pts.max(axis=0) + 10 * cell
    assert g.value(away[None], len(pts))[0] == 1.0


def test_cell_keys_round_trip():
    g = CoverageGrid(0.7, revisit=3)
    pts = np.array([[0.0, 0.0], [-1e3, 5e2], [12.3, -0.01], [-0.01, -0.01]])
    np.testing.assert_array_equal(g.key_cells(g.keys(pts)), g.cells(pts))
    assert len(set(g.keys(pts).tolist())) == len(pts)


def test_ray_samples_stop_at_the_first_hit():
    pts, reach = ray_samples(np.zeros(2), np.array([0.0, np.pi / 2]), np.array([2.5, np.inf]),
                             10.0)
    assert pts.shape == (2, SAMPLES, 2) and reach.shape == (2, SAMPLES)
    np.testing.assert_allclose(pts[0, :, 1], 0.0, atol=1e-12)
    assert reach[0].sum() == int(np.ceil(2.5 / (10.0 / SAMPLES) - 0.5))  # samples below 2.5 m
    assert reach[1].all()
    assert np.all(pts[0, reach[0], 0] < 2.5)


NO_SEGMENTS = np.zeros((0, 2, 2))


def _gains(grid, poses, pans, seg=NO_SEGMENTS, k=0):
    _, _, bearing, hit = ray_visibility(seg, poses, pans, LIM, ranges=True)
    return coverage_gains(grid, poses, pans, bearing, hit, LIM.max_range, k,
                          ping_cells(LIM, grid))


def test_coverage_values_a_wall_the_vehicle_comes_within_range_of():
    """A ping along x from the origin covers the first 10 m; 8 m further on, a ping along x
    again reaches mostly cells never covered (the bearing bins call that bearing just looked
    along, as from the origin)."""
    g = CoverageGrid(LIM.max_range / SAMPLES, revisit=12)
    origin = np.zeros((1, 3))
    fresh = _gains(g, origin, np.array([[0.0]]))[0]
    assert 0.9 < fresh <= 1.05  # a fully stale, unobstructed ping is worth about 1
    _, _, b, hit = ray_visibility(np.zeros((0, 2, 2)), origin, np.array([[0.0]]), LIM,
                                  ranges=True)
    pts, reach = ray_samples(origin[0, :2], b, hit, LIM.max_range)
    g.mark(pts[reach], 0)
    assert _gains(g, origin, np.array([[0.0]]), k=1)[0] == pytest.approx(fresh / 12)  # age 1
    ahead = np.array([[8.0, 0.0, 0.0]])
    assert _gains(g, ahead, np.array([[0.0]]), k=1)[0] > 0.6


def test_a_known_wall_occludes_the_cells_behind_it():
    g = CoverageGrid(LIM.max_range / SAMPLES, revisit=12)
    wall = np.array([[[2.0, -5.0], [2.0, 5.0]]])
    open_, blocked = (_gains(g, np.zeros((1, 3)), np.array([[np.pi], [0.0]]), wall))
    assert blocked < 0.35 * open_


def test_joint_with_coverage_marks_where_it_looked_and_looks_round_first():
    cfg = AttentionConfig(explore="coverage", pan_rate_deg=30.0)
    pol = create_policy("joint", cfg, LIM, R, np.zeros(3), np.random.default_rng(0))
    assert pol.coverage is not None
    odo = Odometry(np.array([0.1, 0.0, 0.0]), np.diag([1e-4, 1e-4, 1e-5]))
    pans = [pol.choose(odo if i else None) for i in range(6)]
    # an empty map: every ping explores, each a different direction
    assert len({round(float(p), 6) for p in pans}) == 6
    assert np.isfinite(pol.coverage._last).sum() > 3 * ping_cells(LIM, pol.coverage)
    assert create_policy("joint", AttentionConfig(), LIM, R, np.zeros(3),
                         np.random.default_rng(0)).coverage is None  # the default: bins


def test_attention_explore_must_be_bearings_or_coverage():
    with pytest.raises(ConfigError, match="attention.explore must be one of"):
        AttentionConfig.from_mapping({"explore": "cells"}, "attention")
    assert AttentionConfig().for_policy("joint").explore == "bearings"


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 4), st.integers(0, 3), st.integers(0, 2**32 - 1))
def test_coverage_gains_equal_each_sequences_set_of_cells(T, H, n_walls, seed):
    """coverage_gains (distinct pings, a bounding-box bitmap) equals the plain definition: per
    sequence, the set of cells its rays' samples reach before the first hit, each cell's
    staleness summed once."""
    rng = np.random.default_rng(seed)
    g = CoverageGrid(LIM.max_range / SAMPLES, revisit=12)
    g.mark(rng.uniform(-15, 15, (200, 2)), 3)  # covered at step 3, stale by k = 9
    g.mark(rng.uniform(-15, 15, (200, 2)), 8)
    mid = rng.uniform(-8, 8, (n_walls, 2))
    d = rng.normal(size=(n_walls, 2))
    seg = np.stack([mid - 3 * d, mid + 3 * d], 1)
    poses = np.c_[rng.uniform(-2, 2, (H, 2)), rng.uniform(-np.pi, np.pi, H)]
    pans = rng.choice(np.deg2rad([-60.0, -30.0, 0.0, 30.0]), size=(T, H))
    got = _gains(g, poses, pans, seg, k=9)
    _, _, bearing, hit = ray_visibility(seg, poses, pans, LIM, ranges=True)
    for t in range(T):
        keys = set()
        for j in range(H):
            pts, reach = ray_samples(poses[j, :2], bearing[j, t], hit[j, t], LIM.max_range)
            keys |= set(g.keys(pts[reach]).tolist())
        k = np.array(sorted(keys), np.int64)
        want = g.cell_value(g.key_cells(k), 9).sum() if len(k) else 0.0
        assert got[t] == pytest.approx(want / ping_cells(LIM, g), rel=1e-12, abs=1e-12)
