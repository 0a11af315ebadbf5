import numpy as np
import pytest

from linesam.datasets.arena import arena_truth
from linesam.evaluation.experiment import _lifecycle
from linesam.metrics.maps import EvaluationConfig, associate, ospa, score_map

TRUTH = arena_truth()
CFG = EvaluationConfig()


def test_ospa_known_values():
    assert ospa(np.zeros((0, 0)), 2.0, 2.0) == 0.0
    assert ospa(np.zeros((0, 3)), 2.0, 2.0) == 2.0
    D = np.array([[0.3, 5.0], [5.0, 0.4]])
    assert np.isclose(ospa(D, 2.0, 2.0), np.sqrt((0.09 + 0.16) / 2))
    # one missing: cut-off paid for the cardinality error
    assert np.isclose(ospa(D[:1], 2.0, 2.0), np.sqrt((0.09 + 4.0) / 2))
    assert np.isclose(ospa(D.T[:1], 2.0, 1.0), (0.3 + 2.0) / 2)


def _seen_where(lines, truth=TRUTH):
    """Extents (N, 2, 2) of ``lines`` where each one's closest landmark is: the wall segment
    (or the arc's closest tangent point) projected on the line."""
    from linesam.geometry.footprint import merge_extent
    from linesam.geometry.lines import normal

    j, _, _ = associate(lines, truth, CFG.h)
    pts = []
    for line, k in zip(lines, j, strict=True):
        lm = truth.landmarks[k]
        if lm.arc is None:
            pts.append(lm.segment)
        else:  # the tangent point: the centre's foot on the closest tangent
            (rho, theta), = lm.arc.closest_tangent(line[None], CFG.h)[0]
            c, n = np.asarray(lm.arc.centre, float), normal(theta)
            pts.append(np.stack([c + (rho - n @ c) * n] * 2))
    return merge_extent(lines, np.array(pts))


def test_score_map_counts():
    exact = np.stack([lm.line() for lm in TRUTH.landmarks[:4]])
    arc_tangent = TRUTH.landmarks[4].arc.tangent(0.2)
    ghost = np.array([7.0, 0.0])
    dup = exact[0] + [0.05, 0.0]
    lines = np.vstack([exact, arc_tangent, ghost, dup])
    s = score_map(lines, TRUTH, {1, 2, 3, 4, 5}, CFG, _seen_where(lines))
    assert s.found == 5 and s.spurious == 1 and s.duplicates == 1 and s.missed_seen == 0
    assert s.n_lines == 7 and s.represented == (1, 2, 3, 4, 5)
    j, d, _ = associate(lines, TRUTH, CFG.h)
    assert d[4] < 1e-6 and j[4] == 4  # a tangent of the arc is exact
    expected = np.sqrt(np.mean(d**2))
    assert np.isclose(s.rmse_dh, expected)
    s2 = score_map(exact[:2], TRUTH, {1, 2, 3}, CFG, _seen_where(exact[:2]))
    assert s2.missed_seen == 1 and s2.found == 2
    empty = score_map(np.zeros((0, 2)), TRUTH, set(), CFG, np.zeros((0, 2, 2)))
    assert np.isnan(empty.rmse_dh) and empty.ospa == 0.0


def test_lifecycle_counts_deaths_and_rebirths():
    rep = [(1,), (1, 2), (2,), (2,), (1, 2), ()]
    assert _lifecycle(rep, 5) == (3, 1)


def test_eval_config_validation():
    from linesam.errors import ConfigError

    with pytest.raises(ConfigError, match="evaluation.h_deg"):
        EvaluationConfig.from_mapping({"h_deg": -1}, "evaluation")


def test_local_d_h_removes_the_lever_arm():
    from linesam.geometry.segments import segment_lines
    from linesam.steps import GroundTruth, Landmark

    wall = np.array([[200.0, -5.0], [200.0, 5.0]])  # far from the origin
    truth = GroundTruth((Landmark(1, "w", segment=wall),))
    line = segment_lines(wall)
    tilted = np.array([line[0] + 200.0 * np.deg2rad(1.0) * 0, line[1] + np.deg2rad(1.0)])
    # the same wall seen with 1 deg of angle error about its midpoint:
    mid = wall.mean(0)
    tilted[0] = mid @ np.array([np.cos(tilted[1]), np.sin(tilted[1])])
    far = truth.distance_matrix(tilted[None], np.deg2rad(10))[0, 0]
    near = truth.distance_matrix(tilted[None], np.deg2rad(10), local=True)[0, 0]
    assert np.isclose(near, 0.1, atol=1e-6) and far > near


def _extent_at(line, s_mid, half=0.5):
    """End points on ``line`` from ``s_mid - half`` to ``s_mid + half`` along it (map frame)."""
    from linesam.geometry.lines import point_on_line

    return point_on_line(np.asarray(line)[None], np.array([s_mid - half, s_mid + half]))


def test_an_arc_is_represented_only_by_a_line_at_its_tangent_point():
    from linesam.geometry.lines import project_to_line

    arc = TRUTH.landmarks[4].arc
    phi = 0.2
    tan = arc.tangent(phi)
    s_t = project_to_line(tan, arc.points(phi))  # the tangent point, along the tangent
    real = _extent_at(tan, s_t)
    clutter = _extent_at(tan, s_t + 4.0)  # the same line, seen 4 m from the tangent point
    lines = np.stack([tan, tan])
    s = score_map(lines, TRUTH, {5}, CFG, np.stack([real, clutter]))
    assert s.represented == (5,) and s.found == 1 and s.spurious == 1 and s.duplicates == 0
    # a clutter-like line near the tangent family (d_h 0.3 m) but away from the tangent point
    near = tan + [0.3, 0.0]
    s = score_map(near[None], TRUTH, {5}, CFG, _extent_at(near, s_t - 3.0)[None])
    assert s.found == 0 and s.spurious == 1
    s = score_map(near[None], TRUTH, {5}, CFG, _extent_at(near, s_t + 0.2)[None])
    assert s.found == 1 and s.spurious == 0


def test_a_wall_is_represented_only_by_an_overlapping_extent():
    wall = TRUTH.landmarks[0]
    a, b = wall.segment
    line = wall.line()
    u = (b - a) / np.linalg.norm(b - a)
    on = np.stack([a + 0.2 * (b - a), a + 0.4 * (b - a)])
    beyond = np.stack([b + 2.0 * u, b + 3.0 * u])  # on the wall's infinite extension
    just = np.stack([b + 0.3 * u, b + 1.0 * u])  # within the 0.5 m tolerance of its end
    for ext, found in ((on, 1), (beyond, 0), (just, 1)):
        s = score_map(line[None], TRUTH, {1}, CFG, ext[None])
        assert s.found == found and s.spurious == 1 - found
    cfg0 = EvaluationConfig(overlap_tolerance=0.0)
    assert score_map(line[None], TRUTH, {1}, cfg0, just[None]).found == 0


def test_a_line_without_an_observed_extent_represents_nothing():
    line = TRUTH.landmarks[0].line()
    nan = np.full((1, 2, 2), np.nan)
    s = score_map(line[None], TRUTH, {1}, CFG, nan)
    assert s.found == 0 and s.spurious == 1 and s.missed_seen == 1
    assert score_map(line[None], TRUTH, {1}, CFG, _seen_where(line[None])).found == 1


def test_heavy_noise_clutter_does_not_represent_the_arc_before_it_is_measured():
    from linesam.datasets.arena import make_arena
    from linesam.evaluation.experiment import ExperimentConfig, run_condition, seen_landmarks

    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 30}}}, "mapping")
    sc = make_arena(cfg.arena_for("heavy_noise"), np.random.SeedSequence(0))
    first = next(k for k, s in enumerate(seen_landmarks(sc)) if 5 in s)
    assert first >= 20  # seed 0: the arc is first measured at step 24
    run = run_condition(sc, ["kf"], cfg)
    rows = run.backends["kf"].steps
    assert not [r["step"] for r in rows[:first] if 5 in r["represented"]]  # 21 steps before
    assert all(5 in r["represented"] for r in rows[first + 1:])



def test_simulated_arc_lines_are_tangent_where_their_points_are():
    # a measured arc piece's tangent point lies on its observed segment (the visible arc can be
    # two clusters, both ends of the arc: the piece's tangent must follow its own points)
    from linesam.datasets.arena import ArenaConfig, SonarConfig, make_arena
    from linesam.geometry.lines import project_to_line
    from linesam.geometry.segments import segment_lines
    from linesam.geometry.transforms import transform_point_to_map

    c = np.asarray(TRUTH.landmarks[4].arc.centre)
    checked = 0
    # seed 2, step 24 sees both ends of the arc (the old bug put that tangent 0.2 rad away)
    for seed, mode in ((0, "visible"), (2, "visible"), (2, "facets")):
        for st in make_arena(ArenaConfig(sonar=SonarConfig(arc_lines=mode)), seed).steps:
            m = st.measurements
            for i in np.where(m.truth_id == 5)[0]:
                seg = transform_point_to_map(st.true_pose, m.segments_vehicle[i])
                true = segment_lines(seg)  # the noise-free tangent the segment lies on
                n = np.array([np.cos(true[1]), np.sin(true[1])])
                tangent_point = c + (true[0] - n @ c) * n
                s_seg = project_to_line(true, seg)
                s_tp = project_to_line(true, tangent_point)
                assert s_seg.min() - 1e-6 <= s_tp <= s_seg.max() + 1e-6, (seed, mode, st.index)
                checked += 1
    assert checked > 30


def test_arc_facets_are_a_few_fixed_lines():
    # "facets": every measured arc line is the middle tangent of one of ceil(109 / 30) = 4 fixed
    # facets; "visible": the tangent moves with what is seen (many distinct lines)
    from linesam.datasets.arena import ArenaConfig, SonarConfig, make_arena
    from linesam.geometry.segments import segment_lines
    from linesam.geometry.transforms import transform_point_to_map

    arc = TRUTH.landmarks[4].arc
    facet_thetas = arc.start + arc.span * (np.arange(4) + 0.5) / 4
    distinct = {}
    for mode in ("visible", "facets"):
        thetas = []
        for st in make_arena(ArenaConfig(sonar=SonarConfig(arc_lines=mode)), 6).steps:
            m = st.measurements
            for i in np.where(m.truth_id == 5)[0]:
                seg = transform_point_to_map(st.true_pose, m.segments_vehicle[i])
                thetas.append(segment_lines(seg)[1])
        thetas = np.array(thetas)
        distinct[mode] = len(np.unique(np.round(thetas, 6)))
        if mode == "facets":
            gap = np.abs(np.angle(np.exp(1j * (thetas[:, None] - facet_thetas[None])))).min(1)
            assert gap.max() < 1e-6
    assert distinct["facets"] <= 4 < 10 < distinct["visible"]
