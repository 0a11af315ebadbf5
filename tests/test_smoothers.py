import json

import numpy as np
import pytest

from conftest import run_backend_on
from linesam.backends import Context, create
from linesam.backends.smoothers import solve_graph_file
from linesam.cli import main
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.errors import InputError
from linesam.factors.graph_io import graph_text, read_graph
from linesam.metrics.trajectory import ate


def _scenario(steps=40, seed=0):
    cfg = ArenaConfig(path=PathConfig(steps=steps, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle"))
    return make_arena(cfg, seed)


_run = run_backend_on


def test_smoothers_beat_dead_reckoning_and_agree():
    sc = _scenario()
    truth = np.array([s.true_pose for s in sc.steps])
    dr = np.array(_run("dr", sc).result().trajectory)
    # without a robust kernel (the default) iSAM2 converges to the batch optimum (with a Huber
    # kernel its weights lag until relinearised: batch then has the lower error); the batch's
    # hindsight re-association is off: both solve the same graph
    isam = _run("isam2", sc, robust="none")
    batch = _run("batch", sc, robust="none", reassociation_rounds=0)
    ri, rb = isam.result(), batch.result()
    assert ate(ri.smoothed_trajectory, truth)[0] < 0.5 * ate(dr, truth)[0]
    assert ate(rb.smoothed_trajectory, truth)[0] < 0.5 * ate(dr, truth)[0]
    diff = np.hypot(*(ri.smoothed_trajectory[:, :2] - rb.smoothed_trajectory[:, :2]).T)
    assert diff.max() < 0.02
    assert rb.diagnostics["batch_converged"]
    e = isam.estimate()
    assert np.all(np.linalg.eigvalsh(e.pose_cov) > 0) and len(e.map) >= 3


def test_graph_round_trip_reproduces_the_optimum(tmp_path):
    sc = _scenario(30, 1)
    batch = _run("batch", sc, robust="none")  # a graph file holds the Gaussian graph
    r = batch.result()
    path = tmp_path / "g.txt"
    path.write_text(r.exports["graph.txt"])
    poses, _lines, _info = solve_graph_file(path)
    np.testing.assert_allclose(poses[:, :2], r.smoothed_trajectory[:, :2], atol=1e-4)
    rec, n, _, _ = read_graph(path)
    # the file holds the graph the batch solved last (after its re-association)
    assert n == 30 and len(rec.scans) == len(batch.final_record.scans)
    # from dead reckoning (no estimates in the file) the same optimum is reached
    path2 = tmp_path / "g2.txt"
    path2.write_text(graph_text(batch.final_record))
    poses2, _, _ = solve_graph_file(path2)
    np.testing.assert_allclose(poses2[:, :2], r.smoothed_trajectory[:, :2], atol=1e-4)


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 5 1 0 3.0 0.1 0.01 0 0.001\n",
         "g.txt:3: SCAN references pose 5, which the graph does not have"),
        ("PRIOR 0 0 0 0 1 0 0 1 0\n", "g.txt:2: PRIOR record is missing field c_psipsi"),
        ("PRIOR 0 0 0 x 1 0 0 1 0 1\n", "g.txt:2: PRIOR field psi is not a number: 'x'"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 0 1 0 nan 0.1 0.01 0 0.001\n",
         "g.txt:3: SCAN field rho_1 is not finite"),
        ("ODOM 1 1 0 0 1 0 0 1 0 1\n", "no PRIOR record"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nFOO 1\n", "g.txt:3: unknown record type 'FOO'"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 0 1 0 3.0 0.1 0.01 0 0.001\n"
         "SCAN_COV 0 1 0.01 0\n", "g.txt:4: SCAN_COV record is missing field c_2_2"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 0 1 0 3.0 0.1 0.01 0 0.001\n"
         "SCAN_COV 0 1 0.01 0.5 0.001\n", "g.txt:4: SCAN_COV fields c_1_1..c_2_2: the "
         "covariance is not positive definite"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 0 1 0 3.0 0.1 0.01 0 0.001\n"
         "SCAN_COV 0 2 0.01 0 0 0 0.001 0 0 0.01 0 0.001\n",
         "g.txt:4: SCAN_COV field n = 2: the SCAN at pose 0 has 1 lines"),
        ("PRIOR 0 0 0 0 1 0 0 1 0 1\nSCAN 0 1 0 3.0 0.1 0.01 0 0.001\n"
         "SCAN_COV 3 1 0.01 0 0.001\n", "g.txt:4: SCAN_COV field k: pose 3 has no SCAN"),
    ],
)
def test_malformed_graph_files(tmp_path, body, message):
    path = tmp_path / "g.txt"
    path.write_text("LINESAM_GRAPH 1\n" + body)
    with pytest.raises(InputError) as exc:
        read_graph(path)
    assert message in str(exc.value)
    bad = tmp_path / "h.txt"
    bad.write_text("something else\n")
    with pytest.raises(InputError, match="h.txt:1: expected the header"):
        read_graph(bad)


def test_non_converged_batch_is_reported(tmp_path, capsys):
    out = tmp_path / "o"
    cfg = tmp_path / "c.toml"
    cfg.write_text("[backends.batch]\nmax_iterations = 1\nbatch_init = \"dead_reckoning\"\n")
    code = main(["run", "--preset", "slam", "--conditions", "slam", "--backends", "batch,isam2",
                 "--steps", "25", "--config", str(cfg), "--out", str(out), "--quiet"])
    assert code == 0
    res = json.loads((out / "results.json").read_text())
    summ = res["conditions"]["slam"]["backends"]["batch"]["summary"]
    assert "did not converge" in summ["diag_batch_warning"]
    assert "**Warning** (batch): batch solve did not converge" in (out / "report.md").read_text()
    assert (out / "graph_slam_batch.txt").read_text().startswith("LINESAM_GRAPH 1")
    assert (out / "traj_slam_isam2_final.tum").exists()
    assert "batch-isam2" in res["conditions"]["slam"]["final_trajectory_max_diff_m"]
    code = main(["solve-graph", str(out / "graph_slam_batch.txt"), "--out", str(tmp_path / "s")])
    assert code == 0
    solved = json.loads((tmp_path / "s" / "solve.json").read_text())
    assert solved["poses"] == 25 and solved["converged"]


def test_smoother_needs_odometry():
    sc = _scenario(3)
    est = create("isam2", {}, Context(initial_pose=sc.steps[0].true_pose))
    est.step(sc.steps[0])
    from dataclasses import replace

    from linesam.errors import EstimationError

    with pytest.raises(EstimationError, match="step 1: the smoothers need odometry"):
        est.step(replace(sc.steps[1], odometry=None))


def test_fixed_lag_isam2_bounds_the_window():
    sc = _scenario(120, 2)
    truth = np.array([s.true_pose for s in sc.steps])
    dr = np.array(_run("dr", sc).result().trajectory)
    lag = _run("isam2", sc, fixed_lag_steps=20)
    window_poses = [k for k in lag.solver.window if chr(gtsam_chr(k)) == "x"]
    assert len(window_poses) <= 22
    r = lag.result()
    assert r.smoothed_trajectory.shape == (120, 3)
    assert ate(r.smoothed_trajectory, truth)[0] < ate(dr, truth)[0]
    e = lag.estimate()
    assert np.all(np.isfinite(e.map.covs)) and np.all(np.linalg.eigvalsh(e.pose_cov) > 0)


def gtsam_chr(key):
    import gtsam

    return gtsam.Symbol(key).chr()


def _preset_scenario(condition: str, seed: int, steps: int | None = None):
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.from_mapping({}, "slam")
    arena = cfg.arena_for(condition)
    if steps is not None:
        from dataclasses import replace

        arena = replace(arena, path=replace(arena.path, steps=steps))
    return make_arena(arena, np.random.SeedSequence(seed))


def test_batch_reaches_the_isam2_optimum_on_a_formerly_failing_nonlinear_seed():
    # nonlinear seed 5 (preset slam): LM from dead reckoning (the only start on main) stops in a
    # local minimum at >100x iSAM2's error; from the iSAM2 estimate it reaches iSAM2's optimum
    sc = _preset_scenario("nonlinear", 5)
    truth = np.array([s.true_pose for s in sc.steps])
    ri = _run("isam2", sc).result()
    rb = _run("batch", sc, batch_init="both").result()
    d = rb.diagnostics
    assert d["batch_from_dead_reckoning_final_error"] > 5 * d["isam2_final_error"]
    # the default ladder stops after the converged solve from the iSAM2 estimate
    dl = _run("batch", sc).result().diagnostics
    assert "batch_from_dead_reckoning_final_error" not in dl
    assert dl["batch_final_error"] == pytest.approx(d["batch_final_error"], rel=1e-9)
    assert d["batch_final_error"] <= d["isam2_final_error"]
    assert d["batch_final_error"] <= ri.diagnostics["final_error"]
    assert d["batch_init"] == "isam2" and d["batch_converged"]
    assert d["batch_stop_reason"] in ("relative_decrease_below_tolerance",
                                      "absolute_decrease_below_tolerance",
                                      "no_decrease_at_max_damping")
    assert ate(rb.smoothed_trajectory, truth)[0] <= ate(ri.smoothed_trajectory, truth)[0] + 0.01


def test_own_levenberg_marquardt_matches_gtsam_and_reports_its_stop():
    import gtsam

    from linesam.factors.graph import build_graph, dead_reckoning_values
    from linesam.factors.solve import LMSettings, levenberg_marquardt

    sc = _scenario(40, 3)
    est = _run("isam2", sc)
    graph = build_graph(est.rec)
    init = dead_reckoning_values(est.rec, est.n_poses)
    ours, info = levenberg_marquardt(graph, init)
    ref = gtsam.LevenbergMarquardtOptimizer(graph, init, gtsam.LevenbergMarquardtParams())
    theirs = ref.optimize()
    assert info["final_error"] <= graph.error(theirs) * (1 + 1e-6)
    from linesam.factors.graph import poses_of

    np.testing.assert_allclose(poses_of(ours, 40)[:, :2], poses_of(theirs, 40)[:, :2],
                               atol=1e-3)
    assert info["final_error"] < 0.1 * info["initial_error"] and info["converged"]
    _, one = levenberg_marquardt(graph, init, LMSettings(max_iterations=1))
    assert one["stop_reason"] == "max_iterations" and not one["converged"]
    assert one["final_error"] < one["initial_error"]


def _spy_factor(seen: list, key: int):
    import gtsam

    def error(this, values, H):
        seen.append(values)  # kept alive: a copy per call would give a new object each time
        p = values.atPose2(key)
        if H is not None:
            H[0] = np.eye(3)
        return np.array([p.x() - 0.01, p.y(), p.theta()])

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 10.0), [key], error)


def test_factor_callbacks_are_not_handed_copied_values():
    import gtsam

    from linesam.backends.smoothers import SmootherConfig, optimize
    from linesam.factors.graph import X, build_graph, dead_reckoning_values

    sc = _scenario(30, 4)
    est = _run("isam2", sc)
    # iSAM2 (the back-end's solver): every callback gets the held linearisation point itself
    seen: list = []
    extra = gtsam.NonlinearFactorGraph()
    for k in range(5):
        extra.add(_spy_factor(seen, X(k)))
    est.solver.update(extra, gtsam.Values(), {})
    assert len(seen) == 5 and all(v is est.solver.lp for v in seen)
    # batch LM: all callbacks of one linearisation / error evaluation share one Values object
    graph = build_graph(est.rec)
    seen.clear()
    for k in range(5):
        graph.add(_spy_factor(seen, X(k)))
    optimize(graph, dead_reckoning_values(est.rec, est.n_poses), SmootherConfig())
    distinct = {id(v) for v in seen}
    assert len(seen) >= 10 and len(distinct) <= len(seen) // 5
    # and GTSAM's own optimiser does copy (what this design avoids)
    seen.clear()
    gtsam.LevenbergMarquardtOptimizer(graph, dead_reckoning_values(est.rec, est.n_poses),
                                      gtsam.LevenbergMarquardtParams()).optimize()
    assert len({id(v) for v in seen}) >= 0.8 * len(seen)


def test_smoother_pose_covariance_is_map_frame_like_the_ekf():
    # odometry only (no sonar), heading 90 deg: the filter's map-frame covariance
    # and iSAM2's marginal (body-frame tangent, rotated to the map frame) must agree; the
    # unrotated body-frame marginal has the along- and cross-track variances swapped
    from linesam.backends import Context, create
    from linesam.steps import LineMeasurements, Odometry, Step

    Q = np.diag([0.05**2, 0.01**2, np.deg2rad(0.5)**2])
    steps = [Step(0, 0.0, None, LineMeasurements.empty(False))]
    for k in range(1, 12):
        steps.append(Step(k, float(k), Odometry(np.array([0.5, 0.0, 0.0]), Q),
                          LineMeasurements.empty(False)))
    covs = {}
    for name in ("ekf", "isam2"):
        est = create(name, {}, Context(initial_pose=np.array([1.0, 2.0, np.pi / 2])))
        for st in steps:
            est.step(st)
        covs[name] = est.estimate().pose_cov
    np.testing.assert_allclose(covs["isam2"], covs["ekf"], rtol=0.05, atol=1e-6)
    assert covs["isam2"][1, 1] > 2 * covs["isam2"][0, 0]  # along-track (y) is the larger


def test_reassociation_merges_a_split_line_and_drops_an_outlier():
    """A line split into two ids (never measured in one scan) is merged back and a measurement
    20 sigma off its line is dropped, beyond what the unmodified graph's round does."""
    import copy

    import gtsam

    from linesam.backends.smoothers import SmootherConfig, optimize, reassociate
    from linesam.factors.graph import L, build_graph

    sc = _scenario(30, 1)
    batch = _run("batch", sc, reassociation_rounds=0)
    batch.result()
    rec = copy.deepcopy(batch.final_record)  # the ids of final_values (online merges renumbered)
    counts = {}
    for _, ids, _, _ in rec.scans:
        for j in ids:
            counts[j] = counts.get(j, 0) + 1
    a, b = sorted(counts, key=counts.get)[-2:]  # the two most measured lines
    n = len(rec.first_seen)
    with_a = [s for s, (_, ids, _, _) in enumerate(rec.scans) if a in ids]
    for s in with_a[len(with_a) // 2:]:  # the second half of line a's measurements: line n
        k, ids, z, R = rec.scans[s]
        rec.scans[s] = (k, [n if j == a else j for j in ids], z, R)
    k0, ids0, z0, _ = rec.scans[with_a[len(with_a) // 2]]
    rec.first_seen[n] = (k0, z0[ids0.index(n)].copy())
    s_out = next(s for s, (_, ids, _, _) in enumerate(rec.scans) if b in ids)
    k, ids, z, R = rec.scans[s_out]
    z = z.copy()
    z[ids.index(b), 0] += 20 * np.sqrt(R[ids.index(b)][0, 0])
    rec.scans[s_out] = (k, ids, z, R)
    init = gtsam.Values(batch.final_values)
    init.insert(L(n), batch.final_values.atVector(L(a)))
    graph = build_graph(rec)
    values, _ = optimize(graph, init, SmootherConfig())
    new, stats = reassociate(rec, graph, values, SmootherConfig())
    # the unmodified graph's own merges (a wall the extent check split), if any, plus ours
    _, base = reassociate(batch.final_record, build_graph(batch.final_record),
                          batch.final_values, SmootherConfig())
    assert stats == {"dropped": base["dropped"] + 1, "merged": base["merged"] + 1}
    used = {j for _, ids, _, _ in new.scans for j in ids}
    assert n not in used and a in used and n not in new.first_seen
    assert sum(len(ids) for _, ids, _, _ in new.scans) == sum(counts.values()) - stats["dropped"]


def test_batch_reassociation_is_reported_and_keeps_the_graph_export_consistent(tmp_path):
    sc = _scenario(30, 1)
    r = _run("batch", sc).result()
    assert {"batch_reassociation_dropped", "batch_reassociation_merged"} <= set(r.diagnostics)
    path = tmp_path / "g.txt"
    path.write_text(r.exports["graph.txt"])
    poses, _, _ = solve_graph_file(path)
    np.testing.assert_allclose(poses[:, :2], r.smoothed_trajectory[:, :2], atol=1e-4)


def test_slam_report_counts_batch_below_isam2(tmp_path):
    """The many-seed SLAM report prints, per condition, how often batch's final error on the
    online graph is <= iSAM2's (issue #9 asks for the count) and the smoothed/filter ratio."""
    out = tmp_path / "run"
    assert main(["run", "--preset", "slam", "--backends", "dr,ekf,isam2,batch", "--seeds", "0-1",
                 "--conditions", "slam,slam_no_arc,nonlinear", "--steps", "25", "--jobs", "1",
                 "--out", str(out), "--quiet"]) == 0
    report = (out / "report.md").read_text()
    for cond in ("slam", "slam_no_arc", "nonlinear"):
        line = next(x for x in report.splitlines()
                    if x.startswith(f"- `{cond}`: batch final error"))
        assert "<= iSAM2's on the same graph in 2/2 seeds" in line, line
        div = next(x for x in report.splitlines()
                   if x.startswith(f"- `{cond}`: seeds diverged"))
        assert all(f"{b} " in div for b in ("ekf", "isam2", "batch")) and " dr " not in div
        ratio = next(x for x in report.splitlines()
                     if x.startswith(f"- `{cond}`: batch final (smoothed) ATE below ekf"))
        assert 0.0 < float(ratio.split("ratio ")[1].rstrip(").")) < 2.0


def test_lm_from_the_isam2_estimate_never_ends_above_it():
    """LM only accepts steps that lower the error: the batch from iSAM2's estimate ends at or
    below iSAM2's error on the same graph (what the batch's docstring claims for LM)."""
    for seed in (0, 1):
        d = _run("batch", _scenario(30, seed), reassociation_rounds=0,
                 realign_heading_std_deg=0.0).result().diagnostics
        assert d["batch_init"] == "isam2"
        assert d["batch_final_error"] <= d["isam2_final_error"]


@pytest.mark.parametrize("optimizer", ["gn", "dogleg"])
def test_a_batch_solve_ending_above_isam2_keeps_the_isam2_estimate(optimizer, monkeypatch):
    """Gauss-Newton can end above its start (GTSAM's stops after an increase, keeping it): with
    an optimizer other than LM, a batch solve whose error ends above iSAM2's on the same graph
    is not taken, and iSAM2's estimate is the batch's (a solve that lands 0.5 m off stands in
    for a diverging one)."""
    import gtsam

    from linesam.backends.smoothers import batch

    real = batch.optimize

    def worse(graph, initial, cfg):
        values, info = real(graph, initial, cfg)
        out = gtsam.Values(values)
        for key in values.keys():
            if gtsam.Symbol(key).chr() == ord("x"):
                p = values.atPose2(key)
                out.update(key, gtsam.Pose2(p.x() + 0.5, p.y(), p.theta()))
        return out, {**info, "final_error": float(graph.error(out))}

    monkeypatch.setattr(batch, "optimize", worse)
    est = _run("batch", _scenario(30, 1), optimizer=optimizer, reassociation_rounds=0,
               realign_heading_std_deg=0.0)
    isam = est.smoothed_isam2()
    r = est.result()
    d = r.diagnostics
    assert d["batch_from_isam2_final_error"] > d["isam2_final_error"]  # the solve went up
    assert d["batch_init"] == "isam2_estimate"
    assert d["batch_final_error"] == d["batch_last_final_error"] == d["isam2_final_error"]
    assert "iSAM2's estimate kept" in d["batch_warning"]
    np.testing.assert_allclose(r.smoothed_trajectory, isam, rtol=0, atol=1e-12)


def test_the_last_batch_solve_is_reported(monkeypatch):
    """When re-alignment or re-association changes the graph, the diagnostics describe the
    solve whose values are reported, and a non-converged re-solve is a warning. (The
    realignment's own solves leave its re-solve at an optimum, so a realignment that moves
    every pose by 0.5 m stands in for one the re-solve cannot finish in one iteration.)"""
    import gtsam

    from linesam.backends.smoothers import batch
    from linesam.evaluation.experiment import ExperimentConfig
    from linesam.factors.graph import X

    real = batch.realign_segments

    def shifted(rec, values, n_poses, cfg, retired_at=None):
        rec, values, moved = real(rec, values, n_poses, cfg, retired_at)
        out = gtsam.Values(values)
        for k in range(n_poses):
            p = values.atPose2(X(k))
            out.update(X(k), gtsam.Pose2(p.x() + 0.5, p.y(), p.theta()))
        return rec, out, max(moved, 1)

    cfg = ExperimentConfig.load(None, "slam").arena_for("nonlinear")
    sc = make_arena(cfg, np.random.SeedSequence(1))
    ok = _run("batch", sc).result().diagnostics
    assert ok["batch_realigned_segments"] >= 1
    assert ok["batch_last_converged"] is True and "batch_warning" not in ok
    monkeypatch.setattr(batch, "realign_segments", shifted)
    d = _run("batch", sc, max_iterations=1).result().diagnostics
    assert d["batch_realigned_segments"] >= 1
    assert d["batch_last_converged"] is False and d["batch_last_stop_reason"] == "max_iterations"
    assert "re-solve" in d["batch_warning"]


def test_graph_file_keeps_the_joint_scan_covariance(tmp_path):
    """A scan's joint covariance (the marina's motion correction) is written as SCAN_COV and read
    back exactly, so re-solving the file reaches the run's optimum."""
    from linesam.backends.smoothers import SmootherConfig, optimize
    from linesam.factors.graph import build_graph

    sc = _scenario(20, 3)
    batch = _run("batch", sc, reassociation_rounds=0)
    batch.result()
    rec = batch.final_record
    rng = np.random.default_rng(0)
    for k, ids, _, R in rec.scans:  # a correlated joint covariance around the per-line blocks
        A = rng.normal(size=(2 * len(ids), 2 * len(ids))) * 0.02
        rec.scan_covs[k] = _blockdiag_of(R) + A @ A.T
    path = tmp_path / "g.txt"
    path.write_text(graph_text(rec))
    assert "SCAN_COV" in path.read_text()
    back, n, _, _ = read_graph(path)
    assert set(back.scan_covs) == set(rec.scan_covs)
    for k, C in rec.scan_covs.items():
        np.testing.assert_array_equal(back.scan_covs[k], C)
    values, _ = optimize(build_graph(rec, "none", 1.0), batch.final_values, SmootherConfig())
    from linesam.factors.graph import poses_of

    want = poses_of(values, n)[:, :2]
    poses, _, _ = solve_graph_file(path)
    np.testing.assert_allclose(poses[:, :2], want, atol=1e-4)
    rec.scan_covs.clear()  # without the joint covariances the file describes another optimum
    path.write_text(graph_text(rec))
    poses, _, _ = solve_graph_file(path)
    assert np.abs(poses[:, :2] - want).max() > 1e-3


def _blockdiag_of(R):
    n = len(R)
    out = np.zeros((2 * n, 2 * n))
    for i, Ri in enumerate(R):
        out[2 * i:2 * i + 2, 2 * i:2 * i + 2] = Ri
    return out


def test_one_gross_outlier_drops_only_itself():
    """A 30-sigma error on one measurement pulls its pose and line, so neighbouring measurements
    fail the outlier gate too at that optimum; one round drops only the worst of them, and
    after the re-solve the neighbours are inside the gate again."""
    import copy

    from scipy.stats import chi2

    from linesam.backends.smoothers import SmootherConfig, measurement_d2, optimize, reassociate
    from linesam.factors.graph import build_graph

    est = _run("batch", _scenario(30, 1), reassociation_rounds=0)
    est.result()
    rec = copy.deepcopy(est.final_record)  # the ids of final_values
    s_out = next(s for s, (_, ids, _, _) in enumerate(rec.scans) if len(ids) >= 3 and 5 in ids)
    k, ids, z, R = rec.scans[s_out]
    z = z.copy()
    z[ids.index(5), 0] += 30 * np.sqrt(R[ids.index(5)][0, 0])
    rec.scans[s_out] = (k, ids, z, R)
    cfg = SmootherConfig()
    graph = build_graph(rec)
    values, _ = optimize(graph, est.final_values, cfg)
    gate = chi2.ppf(cfg.outlier_probability, 2)
    failing = sum(int((d > gate).sum()) for d in measurement_d2(rec, values))
    new, counts = reassociate(rec, graph, values, cfg)
    assert failing >= 2 and counts["dropped"] == 1, (failing, counts)
    kept = next(sc for sc in new.scans if sc[0] == k)
    assert 5 not in kept[1] and len(kept[1]) == len(ids) - 1
class _Recorder:
    """Wraps an ``ISAM2`` and records the names of the methods called on it."""

    def __init__(self, isam) -> None:
        self.isam, self.calls = isam, []

    def __getattr__(self, name):
        self.calls.append(name)
        return getattr(self.isam, name)


def test_isam2_step_reads_the_top_of_the_bayes_tree_only():
    """A step must not trigger iSAM2's back-substitution of the whole tree (``getDelta`` /
    per-key ``calculateEstimate``: every arena pose's clique hangs below the lines', so it
    re-solves every pose each step) nor compute an older pose's marginal: it makes one update
    and one joint query on (current pose, lines), whose mean is the exact Gauss-Newton step."""
    import gtsam

    from linesam.factors.graph import L, X

    sc = _scenario(80, 3)
    est = create("isam2", {}, Context(initial_pose=sc.steps[0].true_pose))
    rec = est.solver.isam = _Recorder(est.solver.isam)
    for s in sc.steps:
        rec.calls.clear()
        est.step(s)
        est.estimate()
        assert sorted(set(rec.calls)) in (["jointBayesNet", "update"],
                                          ["getLinearizationPoint", "jointBayesNet", "update"])
        assert rec.calls.count("jointBayesNet") == 1
    # the estimate and joint covariance equal a full back-substitution's and the Bayes tree's
    isam = rec.isam
    k, n = est.n_poses - 1, est.n_lines
    pose, lines, P = est.solver.current(X(k), [L(j) for j in range(n)])
    best = isam.calculateBestEstimate()
    p = best.atPose2(X(k))
    np.testing.assert_allclose(pose, [p.x(), p.y(), p.theta()], atol=1e-9)
    np.testing.assert_allclose(lines, [best.atVector(L(j)) for j in range(n)], atol=1e-9)
    keys = gtsam.KeyVector([X(k)] + [L(j) for j in range(n)])
    np.testing.assert_allclose(P, isam.jointMarginalCovariance(keys).fullMatrix(),
                               rtol=1e-8, atol=1e-14)
