import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from linesam.datasets.arena import arena_truth
from linesam.geometry.footprint import lines_in_view, merge_extent
from linesam.geometry.lines import d_h, signed_distance
from linesam.geometry.segments import (
    Arc,
    arc_tangent_angles,
    point_segment_distance,
    ray_segment_hits,
    segment_segment_distance,
    segments_intersect,
)
from linesam.steps import SensorView

ARC = arena_truth().landmarks[4].arc


def test_arena_arc_geometry():
    np.testing.assert_allclose(ARC.points(ARC.start), [8.0, -7.0], atol=1e-12)
    np.testing.assert_allclose(ARC.points(ARC.start + ARC.span), [8.0, 7.0], atol=1e-12)
    np.testing.assert_allclose(ARC.tangent(0.0), [3 + np.sqrt(74), 0.0])


@given(st.floats(0.0, 1.0))
def test_tangent_touches_circle(u):
    phi = ARC.start + u * ARC.span
    t = ARC.tangent(phi)
    assert abs(signed_distance(t, ARC.points(phi))) < 1e-9
    # every other arc point is on the centre's side of the tangent
    assert np.all(signed_distance(t, ARC.polyline(50)) <= 1e-9)


@given(st.floats(5.0, 14.0), st.floats(-1.5, 1.5))
def test_closest_tangent_beats_brute_force(r, t):
    line = np.array([r, t])
    _tan, dist = ARC.closest_tangent(line)
    brute = d_h(line, ARC.tangent(ARC.start + np.linspace(0, ARC.span, 20001))).min()
    assert dist <= brute + 1e-6


def test_closest_tangent_of_a_tangent_is_itself():
    for phi in np.linspace(ARC.start, ARC.start + ARC.span, 7):
        _tan, dist = ARC.closest_tangent(ARC.tangent(phi))
        assert dist < 1e-6


def test_ray_hits_segment_and_arc():
    seg = np.array([[[2.0, -1.0], [2.0, 1.0]]])
    u = np.array([[1.0, 0.0], [-1.0, 0.0], [np.cos(0.6), np.sin(0.6)]])
    r = ray_segment_hits([0.0, 0.0], u, seg)[:, 0]
    assert np.isclose(r[0], 2.0) and np.isinf(r[1]) and np.isinf(r[2])
    full = Arc((0.0, 0.0), 5.0, 0.0, 2 * np.pi)
    np.testing.assert_allclose(full.ray_hits(np.zeros(2), u), 5.0)
    half = Arc((0.0, 0.0), 5.0, -np.pi / 2, np.pi)  # right half only
    hr = half.ray_hits(np.zeros(2), u)
    assert np.isclose(hr[0], 5.0) and np.isinf(hr[1])


def test_point_segment_distance():
    seg = np.array([[0.0, 0.0], [4.0, 0.0]])
    d = point_segment_distance(np.array([[2.0, 3.0], [-3.0, 4.0], [6.0, 0.0]]), seg)
    np.testing.assert_allclose(d, [3.0, 5.0, 2.0])


def test_arc_split_into_several_tangents():
    phis = np.linspace(-0.5, 0.5, 30)
    assert len(arc_tangent_angles(ARC, phis, np.deg2rad(30))) == 2
    assert len(arc_tangent_angles(ARC, phis[:5], np.deg2rad(30))) == 1


def test_lines_in_view():
    view = SensorView(pan=0.0, fov=np.deg2rad(90), max_range=10.0,
                      max_incidence=np.deg2rad(60))
    wall_ahead = np.array([[5.0, 0.0]])  # x = 5, seen head-on from the origin
    nan_ext = np.full((1, 2, 2), np.nan)
    assert lines_in_view(wall_ahead, nan_ext, np.zeros(3), view)[0]
    assert not lines_in_view(wall_ahead, nan_ext, np.array([0, 0, np.pi]), view)[0]
    far = np.array([[12.0, 0.0]])
    assert not lines_in_view(far, nan_ext, np.zeros(3), view)[0]
    # known extent far to the side is out of the sector
    ext = np.array([[[5.0, 20.0], [5.0, 25.0]]])
    assert not lines_in_view(wall_ahead, ext, np.zeros(3), view)[0]


def test_merge_extent_ignores_nan():
    line = np.array([[2.0, 0.0]])
    pts = np.array([[[2.0, -1.0], [2.0, 3.0], [np.nan, np.nan]]])
    np.testing.assert_allclose(merge_extent(line, pts)[0], [[2.0, -1.0], [2.0, 3.0]])
    assert np.all(np.isnan(merge_extent(line, np.full((1, 2, 2), np.nan))))


_coord = st.floats(-5.0, 5.0, allow_nan=False)


@given(st.lists(_coord, min_size=8, max_size=8))
def test_segment_segment_distance_matches_dense_sampling(c):
    a = np.array(c[:4]).reshape(2, 2)
    b = np.array(c[4:]).reshape(2, 2)
    d = float(segment_segment_distance(a, b))
    u = np.linspace(0.0, 1.0, 2001)[:, None]
    pa = a[0] + u * (a[1] - a[0])
    dense = point_segment_distance(pa, b).min()  # an upper bound, 5e-3 of a's length coarse
    assert d <= dense + 1e-9
    assert d >= dense - np.hypot(*(a[1] - a[0])) / 2000 - 1e-9
    assert float(segment_segment_distance(b, a)) == d
    assert bool(segments_intersect(a, b)) == (d <= 1e-12)


def test_segments_intersect_cases():
    x = np.array([[0.0, 0.0], [2.0, 0.0]])
    assert segments_intersect(x, [[1.0, -1.0], [1.0, 1.0]])  # crossing
    assert segments_intersect(x, [[2.0, 0.0], [3.0, 1.0]])  # touching at an end
    assert segments_intersect(x, [[1.0, 0.0], [3.0, 0.0]])  # collinear overlap
    assert not segments_intersect(x, [[2.5, 0.0], [3.0, 0.0]])  # collinear apart
    assert not segments_intersect(x, [[1.0, 0.5], [1.0, 1.0]])
    assert float(segment_segment_distance(x, [[1.0, 0.5], [1.0, 1.0]])) == 0.5
    many = segment_segment_distance(np.stack([x, x + 1.0])[:, None],
                                    np.stack([x, x + 5.0])[None])
    assert many.shape == (2, 2) and many[0, 0] == 0.0
