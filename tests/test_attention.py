"""Sonar focus of attention: salience weights, local map, policies, closed loop, CLI."""

import dataclasses
import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.attention import (
    AttentionConfig,
    LocalMap,
    SensorLimits,
    available_policies,
    create_policy,
    grid_points,
    keep_in_range,
    local_map,
    pose_information,
    salience_map,
    strip_truth,
)
from linesam.attention.salience import reach, segment_weights
from linesam.backends import Estimate, MapEstimate, pose_backends
from linesam.cli import main
from linesam.datasets.arena import ArenaSimulator, make_arena
from linesam.errors import ConfigError, LinesamError
from linesam.evaluation.attention import (
    AttentionExperiment,
    closed_loop,
    paired,
    policy_names,
    rank_biserial,
)
from linesam.geometry.footprint import SensorView, visible_length
from linesam.geometry.segments import segment_lines
from linesam.steps import LineMeasurements, Step

LIM = SensorLimits(fov=np.pi / 2, max_range=10.0, max_incidence=np.deg2rad(60),
                   pan_limit=np.pi, pan_rate=np.pi / 2)


def _lmap(segs):
    segs = np.asarray(segs, float).reshape(-1, 2, 2)
    n = len(segs)
    return LocalMap(segs, np.arange(n), np.tile(np.eye(2) * 1e-2, (n, 1, 1)),
                    segment_lines(segs), np.zeros(3))


AHEAD = [[5.0, -3.0], [5.0, 3.0]]  # a wall straight ahead, normal to the x axis
GRAZING = [[1.0, 2.0], [9.0, 2.0]]  # a wall along the x axis, 2 m to the left


def test_incidence_weight_normal_beats_grazing():
    pts = np.array([[5.0, 0.0], [5.0, 2.0]])  # foot of AHEAD; a point on GRAZING
    w_inc, _w_ov, w_d = segment_weights(pts, np.array([AHEAD, GRAZING]), LIM)
    assert w_inc[0, 0] == pytest.approx(1.0, abs=1e-6)
    # pointing at (5, 2) the central beam is 22 deg off the x axis: 68 deg off GRAZING's normal
    assert w_inc[1, 1] == pytest.approx(np.cos(np.deg2rad(90 - 21.8)), abs=1e-3)
    assert w_inc[1, 1] < 0.4 < w_inc[0, 0]
    assert w_d[0, 0] == pytest.approx(1.0) and w_d[1, 1] == pytest.approx(1.0)
    sal = salience_map(grid_points(0.5, 10.0), _lmap([AHEAD, GRAZING]), LIM, 0.0)
    best = sal.points[sal.best()]
    assert abs(best[0] - 5.0) <= 0.5 and abs(best[1]) <= 3.0  # on the wall ahead


def test_overlap_of_wall_ahead_is_the_part_inside_the_sector():
    # pointing straight ahead with a 90 deg fov and 60 deg incidence limit, all of AHEAD
    # (bearings within +-31 deg) is seen: 6 m; l_0 = 2 m caps the weight at 1
    _, w_ov, _ = segment_weights(np.array([[5.0, 0.0]]), np.array([AHEAD]), LIM,
                                 overlap_length=100.0)
    assert w_ov[0, 0] * 100.0 == pytest.approx(6.0, rel=1e-4)
    # pointing 90 deg left: nothing of it inside the sector
    _, w_ov, _ = segment_weights(np.array([[0.0, 5.0]]), np.array([AHEAD]), LIM)
    assert w_ov[0, 0] == 0.0


def test_wall_out_of_range_has_no_salience_and_is_pruned():
    far = [[12.0, -3.0], [12.0, 3.0]]
    w_inc, w_ov, w_d = segment_weights(grid_points(0.5, 10.0), np.array([far]), LIM)
    assert np.all(w_inc * w_ov * w_d == 0.0)
    assert not keep_in_range(np.array([far]), 10.0)[0]
    sal = salience_map(grid_points(0.5, 10.0), _lmap([far]), LIM, 0.0)
    assert sal.best() == -1


def test_wall_behind_the_pan_limit_is_unreachable():
    behind = [[-5.0, 3.0], [-5.0, -3.0]]
    limited = dataclasses.replace(LIM, pan_limit=np.deg2rad(90))
    pts = grid_points(0.5, 10.0)
    sal = salience_map(pts, _lmap([behind]), limited, 0.0)
    assert sal.best() == -1
    free = salience_map(pts, _lmap([behind]), LIM, np.pi)  # continuous head, already behind
    assert free.best() >= 0 and free.points[free.best()][0] < -4.0


def test_reach_weight_follows_pan_rate():
    r = reach(LIM, 0.0, np.array([0.3, np.pi / 2, np.pi]))
    np.testing.assert_allclose(r, [1.0, 1.0, 0.5])
    limited = dataclasses.replace(LIM, pan_limit=np.deg2rad(90))
    assert reach(limited, 0.0, np.array([np.deg2rad(100)]))[0] == 0.0
    # across the back: the continuous head turns the short way, the limited one cannot
    assert reach(LIM, np.deg2rad(170), np.array([np.deg2rad(-170)]))[0] == 1.0


@given(x=st.floats(2.0, 9.0), y0=st.floats(-8.0, 0.0), length=st.floats(0.5, 8.0),
       tilt=st.floats(-1.0, 1.0), pan=st.floats(-np.pi, np.pi))
def test_closed_form_overlap_matches_sampled_visible_length(x, y0, length, tilt, pan):
    d = np.array([np.sin(tilt), np.cos(tilt)])
    a = np.array([x, y0])
    seg = np.array([[a, a + length * d]])
    p = 3.0 * np.array([[np.cos(pan), np.sin(pan)]])
    _, w_ov, _ = segment_weights(p, seg, LIM, overlap_length=1e6)
    view = SensorView(pan, LIM.fov, LIM.max_range, LIM.max_incidence)
    vis, _ = visible_length(segment_lines(seg), seg, np.zeros(3), view, samples=4001)
    assert w_ov[0, 0] * 1e6 == pytest.approx(vis[0], abs=0.01 + 0.01 * length)


def test_local_map_pruning_rule():
    segs = np.array([
        [[-12.0, 5.0], [12.0, 5.0]],   # crosses the range circle, both end points outside
        [[11.0, 1.0], [15.0, 1.0]],    # its line passes 1 m away, the foot is off the segment
        [[9.0, 0.0], [9.0, 30.0]],     # one end point within range
        [[0.0, 10.5], [5.0, 10.5]],    # every distance beyond 10 m
    ])
    np.testing.assert_array_equal(keep_in_range(segs, 10.0), [True, False, True, False])


def test_local_map_in_predicted_frame_uses_extents():
    lines = segment_lines(np.array([AHEAD]))
    est = Estimate(0, MapEstimate(lines, np.eye(2)[None] * 1e-2, np.ones(1),
                                  np.array([7]), np.array([AHEAD])), np.zeros(3), np.eye(3))
    pose = np.array([1.0, 0.0, np.pi / 2])  # 1 m forward, facing +y
    lm = local_map(est, pose, 10.0)
    assert len(lm) == 1 and lm.ids[0] == 7
    # the wall x = 5 is 4 m to the vehicle's right: vehicle-frame y = -4
    np.testing.assert_allclose(lm.segments[0, :, 1], [-4.0, -4.0], atol=1e-12)
    assert len(local_map(est, np.array([20.0, 0, 0]), 10.0)) == 0


def test_local_map_represents_a_line_of_unknown_extent_by_its_chord_in_range():
    est = Estimate(0, MapEstimate(np.array([[5.0, 0.0]]), np.eye(2)[None] * 1e-2, np.ones(1),
                                  np.array([1]), np.full((1, 2, 2), np.nan)), np.zeros(3),
                   np.eye(3))
    lm = local_map(est, np.zeros(3), 10.0)
    # the wall x = 5 within 10 m of the origin: y from -sqrt(75) to +sqrt(75)
    np.testing.assert_allclose(np.sort(lm.segments[0, :, 1]), [-np.sqrt(75), np.sqrt(75)])


def test_the_policys_local_map_is_the_backends_observed_extent():
    """Two scans of the wall x = 5 (segments y in [-1, 0.5], then [0, 2]) through the EKF: its
    estimate reports the wall's extent [-1, 2], and the salience policy's local map is that
    segment in the vehicle frame (the back-end's association, no second one)."""
    from linesam.backends import Context, create
    from linesam.steps import Odometry

    ekf = create("ekf", {}, Context())
    pol = create_policy("salience", AttentionConfig(), LIM, np.eye(2) * 1e-3, np.zeros(3),
                        np.random.default_rng(0))
    odo = Odometry(np.zeros(3), np.eye(3) * 1e-8)
    for k, ys in enumerate(([-1.0, 0.5], [0.0, 2.0])):
        seg = np.array([[[5.0, ys[0]], [5.0, ys[1]]]])
        st_ = Step(k, float(k), odo if k else None,
                   LineMeasurements(segment_lines(seg), np.eye(2)[None] * 1e-3, seg))
        ekf.step(st_)
        est = ekf.estimate()
        pol.observe(strip_truth(st_), est)
    assert len(est.map) == 1
    np.testing.assert_allclose(np.sort(est.map.extents[0, :, 1]), [-1.0, 2.0], atol=1e-6)
    pol.choose(odo)
    lm = pol.last.local_map
    assert len(lm) == 1 and lm.ids[0] == est.map.ids[0]
    np.testing.assert_allclose(np.sort(lm.segments[0, :, 1]), [-1.0, 2.0], atol=1e-6)
    np.testing.assert_allclose(lm.segments[0, :, 0], [5.0, 5.0], atol=1e-6)


def test_information_gain_prefers_well_known_walls():
    P = np.diag([0.5, 0.5, 0.01])
    R = np.diag([0.15**2, np.deg2rad(2) ** 2])
    line = np.array([[5.0, 0.0]])
    sharp = pose_information(np.zeros(3), P, line, np.eye(2)[None] * 1e-4, R)[0]
    vague = pose_information(np.zeros(3), P, line, np.eye(2)[None] * 10.0, R)[0]
    assert sharp > 1.0 > vague > 0.0
    # brute force: the posterior pose covariance of a Kalman update with the same S
    J = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
    S = J @ P @ J.T + np.eye(2) * 1e-4 + R
    post = P - P @ J.T @ np.linalg.solve(S, J @ P)
    assert sharp == pytest.approx(0.5 * np.log(np.linalg.det(P) / np.linalg.det(post)))


def _exp(**over):
    return AttentionExperiment.from_mapping(
        {"arena": {"path": {"steps": 16}}, "condition": {"noise_frame": "vehicle",
                                                          "path": {"steps": 16}}, **over})


def test_closed_loop_reproducible_from_seed_and_pans_respect_the_rate():
    exp = _exp()
    a, _ = closed_loop(exp, "random", 3)
    b, _ = closed_loop(exp, "random", 3)
    c, _ = closed_loop(exp, "random", 4)
    np.testing.assert_array_equal(a.pans, b.pans)
    np.testing.assert_array_equal(a.estimates[-1].pose, b.estimates[-1].pose)
    assert not np.array_equal(a.pans, c.pans)
    s, _ = closed_loop(exp, "salience", 3)
    s2, _ = closed_loop(exp, "salience", 3)
    np.testing.assert_array_equal(s.pans, s2.pans)
    steps = np.abs(np.angle(np.exp(1j * np.diff(np.r_[0.0, s.pans]))))
    assert np.all(steps <= np.pi / 2 + 1e-9)
    assert s.modes[0] == "scan"  # empty map: a deliberate full scan first
    assert len(set(np.round(s.pans, 6))) > 2  # it does point the sonar around


def test_fixed_policy_reproduces_the_open_loop_arena():
    exp = _exp()
    run, scen = closed_loop(exp, "fixed", 5)
    ref = make_arena(exp.arena, np.random.SeedSequence(5))
    assert len(scen.steps) == len(ref.steps) == 16
    for x, y in zip(scen.steps, ref.steps, strict=True):
        np.testing.assert_array_equal(x.measurements.z_vehicle, y.measurements.z_vehicle)
        np.testing.assert_array_equal(x.true_pose, y.true_pose)
    np.testing.assert_array_equal(run.pans, 0.0)


def test_stepwise_simulator_matches_make_arena_with_pans():
    exp = _exp()
    pans = np.linspace(-2.0, 2.0, 16)
    ref = make_arena(exp.arena, 9, pans)
    sim = ArenaSimulator(exp.arena, 9)
    for k, want in enumerate(ref.steps):
        odo = sim.odometry
        got = sim.step(float(pans[k]))
        assert (odo is None) == (want.odometry is None)
        if odo is not None:
            np.testing.assert_array_equal(odo.delta, want.odometry.delta)
        np.testing.assert_array_equal(got.measurements.z_vehicle, want.measurements.z_vehicle)
        assert got.view == want.view
    assert sim.done
    with pytest.raises(IndexError):
        sim.step(0.0)


class _PoisonedSim:
    """The arena with garbage in every truth field of the steps it returns."""

    def __init__(self, sim, rng):
        self.sim, self.rng = sim, rng

    @property
    def done(self):
        return self.sim.done

    @property
    def odometry(self):
        return self.sim.odometry

    def planned_motion(self, H):  # a declared input (the commanded motion), not a step's truth
        return self.sim.planned_motion(H)

    def step(self, pan=None):
        s = self.sim.step(pan)
        m = s.measurements
        bad = LineMeasurements(m.z_vehicle, m.R_vehicle, m.segments_vehicle,
                               self.rng.normal(size=m.z_vehicle.shape) * 50,
                               m.R_vehicle, self.rng.integers(-1, 9, len(m)))
        return dataclasses.replace(s, true_pose=self.rng.normal(size=3) * 50, measurements=bad)


@pytest.mark.parametrize("policy", ["salience", "information", "plan", "joint"])
def test_policy_never_reads_the_truth(policy):
    from linesam.backends import Context, create
    from linesam.evaluation.attention import run_closed_loop

    exp = _exp()
    outs = []
    for poison in (False, True):
        sim = ArenaSimulator(exp.arena, 2)
        ctx = Context(initial_pose=sim.poses[0].copy())
        est = create("ekf", {}, ctx)
        pol = create_policy(policy, exp.attention, exp.limits(), exp.arena.sonar.noise_cov,
                            ctx.initial_pose, np.random.default_rng(0))
        src = _PoisonedSim(sim, np.random.default_rng(1)) if poison else sim
        outs.append(run_closed_loop(src, est, pol).pans)
    np.testing.assert_array_equal(outs[0], outs[1])
    # and a policy refuses a step that still carries the truth
    sim = ArenaSimulator(exp.arena, 2)
    pol = create_policy(policy, exp.attention, exp.limits(), exp.arena.sonar.noise_cov,
                        np.zeros(3), np.random.default_rng(0))
    step = sim.step(0.0)
    e = Estimate(0, MapEstimate.empty(), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="truth"):
        pol.observe(step, e)
    stripped = strip_truth(step)
    assert stripped.true_pose is None and stripped.measurements.truth_id is None
    assert stripped.measurements.z_map is None
    pol.observe(stripped, e)


def test_paired_statistics():
    rng = np.random.default_rng(0)
    fixed = rng.uniform(1.0, 2.0, 60)
    better = fixed * 0.7 + rng.normal(0, 0.01, 60)
    c = paired(better, fixed)
    assert c["p_value"] < 1e-6 and c["rank_biserial"] == -1.0 and c["wins"] == 60
    assert c["median_diff_ci95"][0] <= c["median_diff"] <= c["median_diff_ci95"][1] < 0
    assert c["relative_median_change"] == pytest.approx(-0.3, abs=0.02)
    same = paired(fixed + rng.normal(0, 0.1, 60), fixed)
    assert same["p_value"] > 0.01 and abs(same["rank_biserial"]) < 0.5
    assert rank_biserial(np.array([1.0, -2.0, 0.0])) == pytest.approx((1 - 2) / 3)


def test_policy_registry_and_names():
    assert available_policies()[:5] == ["fixed", "sweep", "random", "salience", "information"]
    assert policy_names("salience,random") == ["fixed", "salience", "random"]
    with pytest.raises(ConfigError, match="unknown policy"):
        policy_names("salience,nope")
    with pytest.raises(ConfigError, match="does not estimate the pose"):
        AttentionExperiment.from_mapping({"backend": "kf"})
    with pytest.raises(ConfigError, match="grid_spacing"):
        AttentionConfig.from_mapping({"grid_spacing": 0.0}, "attention")


def test_linesam_attention_end_to_end(tmp_path, capsys):
    out = tmp_path / "att"
    code = main(["attention", "--seeds", "0-2", "--steps", "12", "--policies",
                 "salience,information", "--jobs", "1", "--out", str(out), "--quiet"])
    assert code == 0
    data = json.loads((out / "attention.json").read_text())
    assert data["policies"] == ["fixed", "salience", "information"] and data["n_seeds"] == 3
    for p in data["policies"]:
        rows = data["per_seed"][p]
        assert len(rows) == 3 and [r["seed"] for r in rows] == [0, 1, 2]
        for r in rows:
            assert r["pings"] == 12 and len(r["pans_deg"]) == 12
            assert r["ate_m"] > 0 and 0 <= r["walls_found"] <= 5
            for k in ("final_pose_cov_trace", "final_pose_cov_logdet", "map_entropy",
                      "mean_nees", "first_detection_step"):
                assert k in r
    for p in ("salience", "information"):
        c = data["comparisons"][p]["ate_m"]
        assert c["n"] == 3 and "p_value" in c and "rank_biserial" in c
        assert p in data["goal"]
    for f in data["figures"]:
        assert (out / f).stat().st_size > 5000
    assert "attention_pans.png" in data["figures"]
    assert any(f.startswith("attention_salience_") for f in data["figures"])
    rep = (out / "report.md").read_text()
    assert "Equal ping budget" in rep and ("NOT met" in rep or "**met**" in rep)
    # a second call reuses the per-seed files
    code = main(["attention", "--seeds", "0-2", "--steps", "12", "--policies",
                 "salience,information", "--jobs", "1", "--out", str(out), "--quiet"])
    assert code == 0


def test_linesam_attention_bad_input(tmp_path, capsys):
    assert main(["attention", "--policies", "nope", "--out", str(tmp_path / "x")]) == 2
    assert "unknown policy" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("[attention]\npan_rate_deg = -1\n")
    assert main(["attention", "--config", str(bad), "--out", str(tmp_path / "y")]) == 2
    assert "pan_rate_deg" in capsys.readouterr().err
    assert main(["attention", "--seeds", "3", "--out", str(tmp_path / "z")]) == 2


@pytest.mark.parametrize("backend", pose_backends())
def test_closed_loop_runs_with_every_pose_backend(backend):
    exp = dataclasses.replace(_exp(), backend=backend)
    run, scen = closed_loop(exp, "salience", 1)
    assert len(run.estimates) == len(scen.steps) == 16
    assert np.all(np.isfinite(run.estimates[-1].pose))
    assert any(m == "salience" for m in run.modes)  # it leaves the initial full scan


def test_a_failed_attention_run_keeps_its_seed_files_only_with_keep_runs(tmp_path, capsys,
                                                                          monkeypatch):
    import linesam.report.attention as report

    def broken(*args, **kwargs):
        raise LinesamError("the report failed")

    monkeypatch.setattr(report, "write_attention", broken)
    args = ["attention", "--seeds", "0-1", "--steps", "6", "--policies", "salience",
            "--jobs", "1", "--quiet"]
    out = tmp_path / "a"
    assert main([*args, "--out", str(out)]) == 2
    assert "the report failed; removed the" in capsys.readouterr().err
    assert not out.exists()
    assert main([*args, "--keep-runs", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "kept the" in err and "(--keep-runs)" in err, err
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["seed-0000.json",
                                                               "seed-0001.json"]
