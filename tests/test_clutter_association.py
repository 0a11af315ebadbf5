"""The clutter-aware associator and the tentative lines (linesam.association.clutter): its
weighed hypotheses against a brute force, the M-of-N rule, the field-of-view p_D, the table's
clutter keys, and every pose back-end keeping a line out of its map until it is confirmed."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.association import AssociationConfig, Hypotheses, associator
from linesam.association.clutter import (
    ClutterModel,
    MOfN,
    TentativeLines,
    TrackScore,
    detection_probability,
    measurements_to_map,
    pair_costs,
)
from linesam.errors import ConfigError
from linesam.geometry.footprint import SensorView
from linesam.geometry.transforms import h
from linesam.steps import LineMeasurements, Odometry, Step

GATE = 0.99


def _hyp(d2, log_det, p_d, kappa=0.02, birth=1e-3):
    d2 = np.asarray(d2, float)
    return Hypotheses(d2, d2, GATE, 0.9999, log_det=np.asarray(log_det, float),
                      clutter=ClutterModel(kappa, birth, np.asarray(p_d, float)))


def test_a_wide_or_unseen_landmark_loses_its_measurement_to_clutter():
    """c = 0.5 d2 + log 2 pi + 0.5 log det S - log(p / (1 - p)) + log(kappa + beta), by hand:
    d2 = 4, det S = 0.01, p = 0.9, kappa + beta = 0.021: 2 + 1.838 - 2.303 - 2.197 - 3.863 < 0
    (paired); det S = 1e4 adds 0.5 log 1e6 = 6.9: > 0, clutter wins; so does p = 0.05."""
    c = pair_costs(_hyp([[4.0]], [[np.log(0.01)]], [0.9]), ClutterModel(0.02, 1e-3, [0.9]))
    assert c[0, 0] == pytest.approx(2 + np.log(2 * np.pi) + 0.5 * np.log(0.01)
                                    - np.log(9.0) + np.log(0.021))
    clutter = associator("clutter")
    assert clutter.assign(_hyp([[4.0]], [[np.log(0.01)]], [0.9])).tolist() == [0]
    assert clutter.assign(_hyp([[4.0]], [[np.log(1e4)]], [0.9])).tolist() == [-1]
    assert clutter.assign(_hyp([[4.0]], [[np.log(0.01)]], [0.05])).tolist() == [-1]
    # a gate-only associator pairs all three
    assert associator("gnn").assign(_hyp([[4.0]], [[np.log(1e4)]], [0.05])).tolist() == [0]
    # beyond the individual gate nothing is paired, however likely
    assert clutter.assign(_hyp([[9.5]], [[np.log(1e-6)]], [0.9])).tolist() == [-1]


def _brute_force(c: np.ndarray) -> float:
    """Least total cost of a one-to-one partial assignment (unpaired: 0)."""
    m, n = c.shape
    best = 0.0
    for k in range(1, min(m, n) + 1):
        for rows in itertools.combinations(range(m), k):
            for cols in itertools.permutations(range(n), k):
                best = min(best, sum(c[r, q] for r, q in zip(rows, cols, strict=True)))
    return best


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 4), st.integers(1, 3), st.integers(0, 2**32 - 1))
def test_the_assignment_is_the_most_likely_one_to_one_choice(m, n, seed):
    rng = np.random.default_rng(seed)
    d2 = rng.uniform(0, 12, (m, n))
    d2[rng.random((m, n)) < 0.2] = np.inf  # masked pairs
    hyp = _hyp(d2, rng.uniform(-10, 4, (m, n)), rng.uniform(0.01, 0.99, n),
               kappa=float(rng.uniform(1e-3, 1.0)))
    out = associator("clutter").assign(hyp)
    c = pair_costs(hyp, hyp.clutter)
    paired = out >= 0
    assert len(set(out[paired].tolist())) == int(paired.sum())
    assert np.all(hyp.d2[paired, out[paired]] <= hyp.ic_gate)
    total = float(sum(c[i, out[i]] for i in np.flatnonzero(paired)))
    assert total == pytest.approx(_brute_force(np.where(np.isfinite(c), c, 1e9)), abs=1e-9)


def test_without_a_clutter_model_the_defaults_apply_and_the_contract_holds():
    d2 = np.array([[1.0, 50.0], [50.0, 2.0]])
    hyp = Hypotheses(d2, d2, GATE, 0.9999)
    asg = associator("clutter").associate(hyp)
    assert asg.pairs == [(0, 0), (1, 1)]


def test_m_of_n_confirms_at_the_mth_detection_and_drops_what_cannot_reach_it():
    rule = MOfN(2, 3, 5)
    tent = TentativeLines()
    R = np.diag([0.01, 0.001])[None]
    seg = np.full((1, 2, 2), np.nan)
    wall, other = np.array([[3.0, 0.2]]), np.array([[7.0, -1.0]])
    yes, gate2 = np.array([True]), 9.21
    # scan 1: the wall starts a tentative line; nothing confirmed, nothing in the map
    assert not tent.process(wall, R, seg, yes, np.zeros(0, bool), gate2, rule).any()
    assert len(tent) == 1 and tent.hits.tolist() == [1]
    # scan 2: a far line starts a second one; the first is looked at and missed
    assert not tent.process(other, R, seg, yes, np.array([True]), gate2, rule).any()
    assert tent.hits.tolist() == [1, 1] and tent.looks.tolist() == [2, 1]
    # scan 3: the wall again (its twin, in the other chart): confirmed and removed
    twin = np.array([[-3.02, 0.2 + np.pi]])
    assert tent.process(twin, R, seg, yes, np.array([True, True]), gate2, rule).tolist() == [True]
    assert len(tent) == 1 and tent.confirmed == 1
    # the far line, missed in two more looks (3 looks, 1 hit): dropped, its hit is clutter
    for _ in range(2):
        tent.process(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
                     np.zeros(0, bool), np.ones(len(tent), bool), gate2, rule)
    assert len(tent) == 0 and tent.dropped == 1 and tent.clutter_hits == 1
    # a non-candidate never enters
    assert not tent.process(wall, R, seg, np.array([False]), np.zeros(0, bool), gate2,
                            rule).any() and len(tent) == 0
    # M = 1: confirmed at once
    assert TentativeLines().process(wall, R, seg, yes, np.zeros(0, bool), gate2,
                                    MOfN(1, 1, 5)).tolist() == [True]


def test_unseen_tentative_lines_expire():
    tent = TentativeLines()
    R = np.diag([0.01, 0.001])[None]
    tent.process(np.array([[3.0, 0.2]]), R, np.full((1, 2, 2), np.nan), np.array([True]),
                 np.zeros(0, bool), 9.21, MOfN(2, 3, 2))
    for k in range(3):  # out of view: no looks, only age
        tent.process(np.zeros((0, 2)), np.zeros((0, 2, 2)), np.zeros((0, 2, 2)),
                     np.zeros(0, bool), np.zeros(len(tent), bool), 9.21, MOfN(2, 3, 2))
        assert len(tent) == (1 if k < 2 else 0)  # dropped past 2 scans unseen


def test_unseen_in_view_keeps_a_tentative_line_out_of_view_until_it_is_seen_again():
    # issue 25 (scripts/diag_heavy_tentative.py): a wall detected, out of the sonar's view
    # for more than max_unseen scans, then detected again: with unseen_in_view the scans out
    # of view do not age the line, so the second detection confirms it instead of starting a
    # new tentative line; scans in view without a detection still age it
    R = np.diag([0.01, 0.001])[None]
    seg, wall, none = np.full((1, 2, 2), np.nan), np.array([[3.0, 0.2]]), np.zeros((0, 2))
    for in_view, want in ((False, [True]), (True, [False])):
        rule = MOfN(2, 10, 2, unseen_in_view=True)
        tent = TentativeLines()
        tent.process(wall, R, seg, np.array([True]), np.zeros(0, bool), 9.21, rule)
        for _ in range(5 if not in_view else 3):
            tent.process(none, np.zeros((0, 2, 2)), np.zeros((0, 2, 2)), np.zeros(0, bool),
                         np.full(len(tent), in_view), 9.21, rule)
        assert len(tent) == (0 if in_view else 1)
        assert tent.process(wall + [0.05, 0.01], R, seg, np.array([True]),
                            np.full(len(tent), True), 9.21, rule).tolist() == want


def test_detection_probability_follows_the_field_of_view():
    view = SensorView(0.0, np.deg2rad(60), 10.0, np.deg2rad(80))
    lines = np.array([[5.0, 0.0], [5.0, np.pi], [20.0, 0.0]])  # ahead, behind, out of range
    p = detection_probability(lines, np.full((3, 2, 2), np.nan), np.zeros(3), view, 0.9,
                              0.05, 0.5)
    np.testing.assert_allclose(p, [0.9, 0.05, 0.05])
    # turned around, the line behind is the one in view
    p = detection_probability(lines, np.full((3, 2, 2), np.nan), np.array([0, 0, np.pi]),
                              view, 0.9, 0.05, 0.5)
    np.testing.assert_allclose(p, [0.05, 0.9, 0.05])
    assert detection_probability(lines, np.full((3, 2, 2), np.nan), np.zeros(3), None, 0.9,
                                 0.05, 0.5).tolist() == [0.9] * 3


@settings(max_examples=50, deadline=None)
@given(st.floats(-5, 5), st.floats(-5, 5), st.floats(-3, 3), st.floats(0.1, 8),
       st.floats(-3.1, 3.1))
def test_measurements_to_map_inverts_h_and_gives_a_psd_covariance(x, y, psi, rho, theta):
    pose = np.array([x, y, psi])
    z = np.array([[rho, theta]])
    nv, tv = np.array([np.cos(theta), np.sin(theta)]), np.array([-np.sin(theta), np.cos(theta)])
    seg_v = np.stack([rho * nv - tv, rho * nv + 2 * tv])[None]  # on the vehicle-frame line
    line, cov, seg = measurements_to_map(pose, np.diag([0.01, 0.02, 0.003]), z,
                                         np.diag([0.02, 0.001])[None], seg_v)
    back = h(pose, line, signed=True).line
    assert abs(np.cos(back[0, 1]) * back[0, 0] - np.cos(theta) * rho) < 1e-9
    assert abs(np.sin(back[0, 1]) * back[0, 0] - np.sin(theta) * rho) < 1e-9
    assert np.all(np.linalg.eigvalsh(cov[0]) > 0)
    # the segment's end points lie on the map-frame line
    n = np.array([np.cos(line[0, 1]), np.sin(line[0, 1])])
    np.testing.assert_allclose(seg[0] @ n, line[0, 0], atol=1e-9)


def test_the_tables_clutter_keys():
    c = AssociationConfig.from_mapping({"method": "clutter"})
    assert c.clutter_intensity == "estimate" and c.confirm_rule_counts() == (2, 3)
    assert AssociationConfig().confirm_rule_counts() == (1, 1)  # gnn: no tentative stage
    c = AssociationConfig.from_mapping({"clutter_intensity": 0.05, "confirm_hits": 3}, "a")
    assert c.clutter_intensity == 0.05 and c.confirm_rule_counts() == (3, 3)
    with pytest.raises(ConfigError, match="a.clutter_intensity must be a number"):
        AssociationConfig.from_mapping({"clutter_intensity": "lots"}, "a")
    with pytest.raises(ConfigError, match=r"a.clutter_intensity = -1.0 is out of range"):
        AssociationConfig.from_mapping({"clutter_intensity": -1.0}, "a")
    with pytest.raises(ConfigError, match="a.confirm_looks = 2 must be at least confirm_hits"):
        AssociationConfig.from_mapping({"confirm_hits": 3, "confirm_looks": 2}, "a")


def test_a_bad_clutter_key_in_a_file_names_the_file_and_line(tmp_path):
    from linesam.config import config_file
    from linesam.evaluation.experiment import ExperimentConfig

    p = tmp_path / "c.toml"
    p.write_text('[backends.ekf.association]\nmethod = "clutter"\nclutter_intensity = "x"\n')
    with pytest.raises(ConfigError) as exc:
        with config_file(p):
            ExperimentConfig.load(str(p), "slam").backend_config("ekf")
    assert str(exc.value).startswith(f"{p}:3: backends.ekf.association.clutter_intensity")


VIEW = SensorView(0.0, 2 * np.pi, 50.0, np.pi / 2)
WALLS = np.array([[4.0, 0.0], [5.0, np.pi / 2], [6.0, np.pi]])


def _stream(n_steps: int, flash: int, seed: int = 0):
    """A still vehicle at the origin seeing three walls each step; a fourth line (rho 3, theta
    -pi/2) appears at step ``flash`` only (and again at ``flash + 1`` when asked by the
    caller's second stream)."""
    rng = np.random.default_rng(seed)
    R = np.diag([0.01, np.deg2rad(1.0) ** 2])
    Q = np.diag([1e-6, 1e-6, 1e-8])
    for k in range(n_steps):
        lines = WALLS if k not in flash else np.vstack([WALLS, [[3.0, -np.pi / 2]]])
        z = h(np.zeros(3), lines).line + rng.normal(0, [0.05, 0.005], (len(lines), 2))
        m = LineMeasurements(z, np.broadcast_to(R, (len(z), 2, 2)).copy(),
                             np.full((len(z), 2, 2), np.nan))
        yield Step(k, float(k), Odometry(np.zeros(3), Q) if k else None, m, VIEW, np.zeros(3))


@pytest.mark.parametrize("name", ["ekf", "ukf", "submap", "isam2"])
def test_a_line_seen_once_never_enters_the_map_and_one_seen_twice_does(name):
    from linesam.backends import Context, create

    cfg = {"association": {"method": "clutter", "confirm_hits": 2, "confirm_looks": 3}}
    counts = []
    for flash in ({4}, {4, 5}):
        est = create(name, cfg, Context())
        sizes = []
        for step in _stream(10, flash):
            est.step(step)
            sizes.append(len(est.estimate().map.lines))
        counts.append(sizes)
    once, twice = counts
    # the walls are confirmed at their second scan; the flash seen once never
    assert once[0] == 0 and once[1:] == [3] * 9
    assert twice[:5] == [0, 3, 3, 3, 3] and twice[5:] == [4] * 5
    # without the tentative stage the first scan starts every line at once
    est = create(name, {"association": {"method": "clutter", "confirm_hits": 1}}, Context())
    est.step(next(iter(_stream(1, set()))))
    assert len(est.estimate().map.lines) == 3


# -- the track score (TrackScore) and the smoothers' held-back detections ----------------------

SCORE = TrackScore.from_rates(0.01, 0.1, 5)
R1 = np.diag([0.01, np.deg2rad(1.0) ** 2])[None]
NOSEG = np.full((1, 2, 2), np.nan)


def _look(tent: TentativeLines, z, in_view, rule=SCORE, kappa=0.02):
    z = np.asarray(z, float).reshape(-1, 2)
    m = len(z)
    return tent.process(z, np.broadcast_to(R1, (m, 2, 2)).copy(), np.full((m, 2, 2), np.nan),
                        np.ones(m, bool), np.asarray(in_view, bool), 9.21, rule,
                        clutter=kappa, birth=1e-3, p_detect=0.9)


def test_the_track_score_thresholds_are_walds():
    assert SCORE.confirm == pytest.approx(np.log(0.9 / 0.01))
    assert SCORE.drop == pytest.approx(np.log(0.99 / 0.1))


def test_a_consistent_line_confirms_on_its_score_and_clutter_does_not():
    rng = np.random.default_rng(1)
    tent = TentativeLines()
    wall = np.array([3.0, 0.2])
    # first detection: log(p_D beta / kappa), below the confirm threshold
    assert not _look(tent, wall, []).any()
    assert tent.score.tolist() == pytest.approx([np.log(0.9 * 1e-3 / 0.02)])
    # the second, close to the first: log(p_D N(nu; 0, S) / kappa) by hand
    z2 = wall + np.array([0.01, 0.001])
    S, nu = 2 * R1[0], z2 - wall
    gain = (np.log(0.9) - 0.5 * nu @ np.linalg.solve(S, nu) - np.log(2 * np.pi)
            - 0.5 * np.log(np.linalg.det(S)) - np.log(0.02))
    before = tent.score[0]
    confirmed = _look(tent, z2, [True])
    assert before + gain >= SCORE.confirm and confirmed.tolist() == [True]
    assert len(tent) == 0 and tent.confirmed == 1
    # clutter: a line anywhere at each scan, never twice in one place; nothing confirms
    tent = TentativeLines()
    for _ in range(30):
        z = np.array([rng.uniform(0, 15), rng.uniform(-np.pi, np.pi)])
        assert not _look(tent, z, np.ones(len(tent), bool)).any()
    assert tent.confirmed == 0 and tent.dropped > 0
    # M of N would confirm clutter that lands twice in one place; the score with a wide
    # measurement (kappa large against N(nu; 0, S)) does not
    for rule, want in ((MOfN(2, 3, 5), True), (SCORE, False)):
        tent = TentativeLines()
        _look(tent, wall, [], rule, kappa=5.0)
        assert _look(tent, wall + [0.2, 0.02], [True], rule, kappa=5.0).tolist() == [want]


def test_a_miss_in_view_lowers_the_score_and_out_of_view_changes_nothing():
    rule = TrackScore.from_rates(0.01, 0.01, 5)  # drop log(99) = 4.595: two misses of 2.303
    tent = TentativeLines()
    _look(tent, [3.0, 0.2], [], rule)
    s0, n = tent.score.copy(), np.zeros((0, 2))
    _look(tent, n, [False], rule)  # out of view: no look, the score stays
    assert tent.score.tolist() == s0.tolist() and tent.looks.tolist() == [1]
    _look(tent, n, [True], rule)  # a miss in view: log(1 - p_D)
    assert tent.score.tolist() == pytest.approx((s0 + np.log(0.1)).tolist())
    assert len(tent) == 1
    _look(tent, n, [True], rule)  # the second: 2 log(0.1) below its peak, beyond the drop
    assert len(tent) == 0 and tent.dropped == 1 and tent.clutter_hits == 1
    # with beta = 0.1 (drop log(9.9) = 2.293) one miss in view drops it
    tent = TentativeLines()
    _look(tent, [3.0, 0.2], [])
    _look(tent, n, [True])
    assert len(tent) == 0


def test_the_held_gate_keeps_agreeing_detections_and_rejects_displaced_ones():
    """``held_gate_probability``: a held detection is compared with the confirming measurement
    in the map frame (the two poses' joint marginal); the still stream's walls agree, so every
    held detection is added, and a detection moved 1 m along its normal (10 of its rho std)
    is rejected and counted, as is another wall's."""
    from linesam.backends import Context, create

    cfg = {"association": {"method": "clutter", "tentative_rule": "score"},
           "held_back_factors": True, "held_gate_probability": 0.99}
    est = create("isam2", cfg, Context())
    for step in _stream(6, set()):
        est.step(step)
    assert est.held_factors == 3 and est.held_rejected == 0
    diag = est.result().diagnostics
    assert diag["held_back_factors"] == 3 and diag["held_back_rejected"] == 0
    R = np.diag([0.01, np.deg2rad(1.0) ** 2])
    z = h(np.zeros(3), WALLS).line
    held = [(2, 0, 0, z[0], R), (3, 0, 0, z[0] + [1.0, 0.0], R), (4, 0, 0, z[0], R),
            (5, 1, 0, z[1], R)]  # the last: another wall's detection
    kept = est._gate_held(est.pose, est.pose_cov, z[0], R, held)
    assert [k for k, *_ in kept] == [2, 4] and est.held_rejected == 2
    # the confirming measurement taken at a pose turned 10 deg (the held pose not): rejected
    turned = est.pose + [0.0, 0.0, np.deg2rad(10.0)]
    assert est._gate_held(turned, est.pose_cov, z[0], R, [held[0]]) == []


@pytest.mark.parametrize("held", [True, False])
def test_the_smoothers_add_each_held_back_detection_once(held):
    """Three walls seen from a still vehicle at every step: with the score rule each is held
    back at its first scan and confirmed at its second. With ``held_back_factors`` every
    detection of every wall is in exactly one factor (the first scan's three added at the
    second); without, the first scan's are lost."""
    from linesam.backends import Context, create

    n_steps = 6
    cfg = {"association": {"method": "clutter", "tentative_rule": "score"},
           "held_back_factors": held}
    est = create("isam2", cfg, Context())
    for step in _stream(n_steps, set()):
        est.step(step)
    assert len(est.estimate().map.lines) == 3
    rec = est.rec
    assert est.held_factors == (3 if held else 0)
    assert est.result().diagnostics["held_back_factors"] == est.held_factors
    n_meas = sum(len(ids) for _, ids, _, _ in rec.scans)
    assert n_meas == 3 * n_steps - (0 if held else 3)
    for k, ids, _, _ in rec.scans:  # one wall once per scan, and each row once
        assert len(set(ids)) == len(ids)
        rows = rec.measurement_rows[k]
        assert sorted(rows.tolist()) == sorted(set(rows.tolist())) and len(rows) == len(ids)
    assert len({k for k, _, _, _ in rec.scans}) == len(rec.scans)  # one scan entry per pose
    for j, (k0, _) in rec.first_seen.items():  # a line's first measurement is its earliest
        assert k0 == min(k for k, ids, _, _ in rec.scans if j in ids)
    assert (0 in {k for k, _, _, _ in rec.scans}) == held
    # the online graph: a prior, the odometry, one factor per scan entry and per held detection
    # (a held one is its own factor online, one more row of its pose's scan in the record)
    fg = est.solver.isam.getFactorsUnsafe()
    n_factors = sum(1 for i in range(fg.size()) if fg.at(i) is not None)
    assert n_factors == 1 + (n_steps - 1) + len(rec.scans) - (1 if held else 0) + (
        3 if held else 0)
    # the record's graph has the online graph's cost at the online estimate
    from linesam.factors.graph import build_graph

    assert build_graph(rec).error(est.solver.values()) == pytest.approx(
        fg.error(est.solver.values()), rel=1e-9)
    assert est.dropped == (0 if held else 3)


def test_the_score_rule_in_the_table():
    c = AssociationConfig.from_mapping({"method": "clutter", "tentative_rule": "score",
                                        "false_confirm_probability": 1e-3})
    rule = c.confirm_rule()
    assert isinstance(rule, TrackScore) and c.tentative_stage()
    assert rule.confirm == pytest.approx(np.log(0.99 / 1e-3))  # beta: the default 0.01
    assert not AssociationConfig().tentative_stage()
    # "auto": the score for "clutter" unless M or N is given; M of N (M = 1) for the others
    assert AssociationConfig.from_mapping({"method": "clutter"}).rule_name() == "score"
    assert AssociationConfig.from_mapping({"method": "clutter", "confirm_hits": 2}
                                          ).rule_name() == "m_of_n"
    assert AssociationConfig.from_mapping({"method": "gnn"}).rule_name() == "m_of_n"
    assert not AssociationConfig.from_mapping({"method": "jcbb"}).tentative_stage()
    with pytest.raises(ConfigError, match=r"^a.false_confirm_probability = 0.7 is out of range"):
        AssociationConfig.from_mapping({"false_confirm_probability": 0.7}, "a")
    with pytest.raises(ConfigError, match=r"^a.false_drop_probability = 0.0 is out of range"):
        AssociationConfig.from_mapping({"false_drop_probability": 0.0}, "a")
    with pytest.raises(ConfigError, match=r"^a.tentative_rule"):
        AssociationConfig.from_mapping({"tentative_rule": "sprt"}, "a")
    # M of N's counts beside the score's rule would be silently ignored: refused
    with pytest.raises(ConfigError,
                       match=r'^a.confirm_hits is M of N\'s; tentative_rule = "score"'):
        AssociationConfig.from_mapping({"tentative_rule": "score", "confirm_hits": 3}, "a")
    with pytest.raises(ConfigError, match=r"^a.confirm_looks is M of N's"):
        AssociationConfig.from_mapping({"tentative_rule": "score", "confirm_looks": 3}, "a")


def test_a_score_rule_with_m_of_n_counts_is_a_one_line_error_naming_the_line(tmp_path):
    import subprocess
    import sys

    cfg = tmp_path / "c.toml"
    cfg.write_text('[backends.ekf.association]\nmethod = "clutter"\ntentative_rule = "score"\n'
                   "confirm_hits = 3\n")
    r = subprocess.run([sys.executable, "-m", "linesam", "run", "--backends", "ekf", "--steps",
                        "3", "--config", str(cfg), "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2, r.stderr
    assert r.stderr.count("\n") == 1 and "confirm_hits" in r.stderr, r.stderr
    assert f"{cfg}:4" in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert not (tmp_path / "o").exists()


def test_a_line_born_with_its_held_back_detections_survives_the_circle_search():
    """A strict confirm threshold: each wall is confirmed at its third detection or later, so
    it is born with at least three measurements (enough for a circle to take it); the circle
    search at that very step must skip it (it has no estimate until the step's refresh; it
    raised an IndexError)."""
    from linesam.backends import Context, create

    cfg = {"association": {"method": "clutter", "false_confirm_probability": 1e-6},
           "circle_check_steps": 1, "held_back_factors": True}
    est = create("isam2", cfg, Context())
    n_steps = 8
    for step in _stream(n_steps, set()):
        est.step(step)
    assert len(est.estimate().map.lines) == 3
    assert est.held_factors >= 6 and est._n_measured.min() >= 3
    assert sum(len(ids) for _, ids, _, _ in est.rec.scans) == 3 * n_steps
