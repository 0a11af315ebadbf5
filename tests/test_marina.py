import dataclasses
import itertools
import json
from pathlib import Path

import numpy as np
import pytest

from conftest import REAL_LOGS_REASON, marina_logs_folder, real_marina_folder
from linesam.cli import main
from linesam.datasets.marina.logs import (
    LineCounts,
    Table,
    load_logs,
    nmea_to_degrees,
    read_dgps,
    read_dvl,
    read_mti,
    stream_is,
)
from linesam.datasets.marina.navigation import (
    Heading,
    MountingConfig,
    dead_reckoning,
    dgps_ground_truth,
    dr_rmse,
    estimate_mounting,
)
from linesam.datasets.marina.scenario import (
    FrontEndStats,
    MarinaConfig,
    build_scenario,
    marina_steps,
)
from linesam.datasets.marina.sonar_sim import SonarSimConfig, beam_poses, write_is_log
from linesam.datasets.marina.walls import (
    generate_walls,
    load_walls,
    wall_geometry_problems,
)
from linesam.errors import InputError
from linesam.evaluation.marina import with_marina_timing
from linesam.evaluation.runner import run_backend
from linesam.geometry import d_h
from linesam.geometry.segments import segment_lines
from linesam.geometry.transforms import between


@pytest.fixture(scope="module")
def nav():
    """Logs for the format tests: the real ones when at hand, else the synthetic mission."""
    return marina_logs_folder()


@pytest.fixture(scope="module")
def logs(nav):
    return load_logs(nav)


@pytest.fixture(scope="module")
def real_logs():
    """The real logs, for the tests of their numbers (skipped, with the reason, without)."""
    folder = real_marina_folder()
    if folder is None:
        pytest.skip(REAL_LOGS_REASON)
    return load_logs(folder)


def test_every_line_of_the_real_logs_is_accounted_for(real_logs):
    c = real_logs.counts()
    assert c["DVL"]["data"] == 5045 and c["MTI"]["data"] == 33457
    assert c["DGPS"]["data"] == 3342 and c["IS_timestamps"]["data"] == 46259
    for name, fname in (("DVL", "DVL"), ("MTI", "MTI"), ("DGPS", "DGPS")):
        n_lines = len((real_logs.folder / f"_040825_1735_{fname}.log").read_bytes().splitlines())
        assert c[name]["total"] == n_lines
    assert c["DVL"]["invalid_bottom"] == 84 and c["DVL"]["invalid_water"] == 161
    assert real_logs.setup.n_bins == 500 and np.isclose(np.rad2deg(real_logs.setup.step), 1.8)
    assert np.all(np.isnan(real_logs.dvl["bottom_vx_mps"][real_logs.dvl["bottom_valid"] == 0]))
    assert np.nanmax(np.abs(real_logs.dvl["bottom_vx_mps"])) < 2.0  # cm/s -> m/s


def test_nmea_positions():
    np.testing.assert_allclose(nmea_to_degrees([4212.225, 306.2832]),
                               [42 + 12.225 / 60, 3 + 6.2832 / 60])


def test_dgps_frame_and_dead_reckoning(real_logs):
    gt = dgps_ground_truth(real_logs)
    np.testing.assert_allclose(gt.xy[0], 0.0, atol=1e-9)
    assert 600 < np.sum(np.hypot(*np.diff(gt.xy, axis=0).T)) < 800
    m = MountingConfig()
    dr = dead_reckoning(real_logs, m, gt.at(np.array([real_logs.dvl["time"][0]]))[0])
    err = np.hypot(*(dr.at(gt.time)[:, :2] - gt.xy).T)
    assert np.sqrt(np.mean(err**2)) < 4.5  # the default mounting is the joint fit


def test_mounting_joint_fit_on_the_real_logs(real_logs):
    m = MountingConfig()
    est = estimate_mounting(real_logs)
    # the defaults are the fit, and the fit is at the minimum of the DR error
    assert abs(est["compass_offset_deg"] - m.compass_offset_deg) < 0.05
    assert abs(est["dvl_yaw_deg"] - m.dvl_yaw_deg) < 0.05 and est["dvl_flip_y"] == m.dvl_flip_y
    assert est["dr_rmse_m"] <= 4.5
    assert abs(dr_rmse(real_logs, m) - est["dr_rmse_m"]) < 0.01
    for dd in (-1.0, 1.0):  # moving the determined difference raises the error
        assert dr_rmse(real_logs, dataclasses.replace(m, dvl_yaw_deg=m.dvl_yaw_deg + dd)) > \
            est["dr_rmse_m"] + 0.1
    # a common rotation of both angles leaves dead reckoning unchanged: undetermined
    common = dataclasses.replace(m, compass_offset_deg=m.compass_offset_deg + 7.0,
                                 dvl_yaw_deg=m.dvl_yaw_deg + 7.0)
    assert abs(dr_rmse(real_logs, common) - est["dr_rmse_m"]) < 1e-3
    w = est["hessian_eigenvalues"]
    assert abs(w[0]) < 1e-6 * w[1] and w[1] > 1.0
    assert abs(abs(est["hessian_eigenvectors"][0][0]) - np.sqrt(0.5)) < 1e-3


def test_shipped_wall_map_is_the_generated_one(real_logs, tmp_path):
    walls = generate_walls(dgps_ground_truth(real_logs).xy)
    np.testing.assert_allclose(load_walls(), walls, atol=1e-3)
    doc = json.loads((Path(__file__).resolve().parents[1] / "src" / "linesam" / "data"
                      / "marina_walls_synthetic.json").read_text())
    assert doc["synthetic"] is True and "SYNTHETIC" in doc["description"]
    out = tmp_path / "walls.json"
    assert main(["marina-walls", "--nav", str(real_logs.folder), "--out", str(out),
                 "--figure", str(tmp_path / "w.png")]) == 0
    assert json.loads(out.read_text())["walls"] == doc["walls"]
    assert (tmp_path / "w.png").stat().st_size > 10_000


def test_wall_map_geometry(real_logs):
    """No wall crosses (or comes within 2.5 m of) the DGPS track, no two walls cross."""
    from shapely.geometry import LineString

    track = dgps_ground_truth(real_logs).xy
    walls = load_walls()
    assert len(walls) >= 30
    line = LineString(track)
    assert min(LineString(w).distance(line) for w in walls) >= 2.5
    assert wall_geometry_problems(walls, track, 2.5) == []
    segs = [LineString(w) for w in walls]
    for i in range(len(segs)):  # walls meet only at shared end points
        for j in range(i + 1, len(segs)):
            if segs[i].intersects(segs[j]):
                x = segs[i].intersection(segs[j])
                assert x.geom_type == "Point"
                assert min(np.hypot(*(walls[k] - np.array(x.coords[0])).T).min()
                           for k in (i, j)) < 1e-6
    # the check can fail: a wall across the track, and two crossing walls
    across = np.array([[track[500] - [5.0, 0.0], track[500] + [5.0, 0.0]]])
    assert any("from the track" in p for p in wall_geometry_problems(
        np.concatenate([walls, across]), track))
    x = np.array([[[200.0, 0.0], [210.0, 10.0]], [[200.0, 10.0], [210.0, 0.0]]])
    assert any("cross" in p for p in wall_geometry_problems(x, track))


def _short_logs(logs, n):
    ts = logs.is_timestamps
    t0 = logs.dvl["time"][0] + 5.0
    sel = np.flatnonzero(ts["time"] >= t0)[:n]
    cols = {k: v[sel] for k, v in ts.columns.items()}
    return dataclasses.replace(logs, is_timestamps=Table(ts.path, cols, LineCounts(len(sel))))


def test_simulated_log_round_trip_and_wall_recovery(logs, tmp_path):
    short = _short_logs(logs, 1200)
    m = MountingConfig()
    t = short.is_timestamps["time"]
    p = beam_poses(short, t[:1], m)[0]
    # a box of walls 6-9 m around the start: all must be recovered from the simulated sonar
    c = p[:2]
    box = np.array([[c + [-6, -7], c + [8, -7]], [c + [8, -7], c + [8, 9]],
                    [c + [8, 9], c + [-6, 9]], [c + [-6, 9], c + [-6, -7]]], dtype=float)
    path = tmp_path / "_040825_1735_IS.log"
    cfg = SonarSimConfig(seed=3)
    n = write_is_log(short, box, path, m, cfg)
    assert n == 1200
    head = path.read_text(encoding="latin-1").splitlines()
    assert head[0].startswith("%") and len(head[7].split()) == 503
    beams = list(stream_is(path, 500, chunk=500))
    assert sum(len(b) for b in beams) == 1200 and beams[0].bins.dtype == np.uint8
    np.testing.assert_allclose(np.concatenate([b.time for b in beams]), t, atol=1e-3)
    scen, fe = build_scenario(short, path, MarinaConfig(), box)  # scan covariance by default
    assert fe.lines >= 4
    truth = segment_lines(box)
    found = set()
    for s in scen.steps:
        for z in s.measurements.z_map:
            dd = d_h(z[None], truth, np.deg2rad(10))
            if dd.min() < 0.6:
                found.add(int(np.argmin(dd)))
    assert found == {0, 1, 2, 3}
    # the scan-level model: lines of one scan carry a joint covariance whose diagonal blocks
    # are their own covariances and whose cross blocks (the shared motion correction) are not 0
    multi = [s.measurements for s in scen.steps if len(s.measurements) >= 2]
    assert multi
    for ms in multi:
        Rj = ms.R_joint
        assert Rj.shape == (2 * len(ms), 2 * len(ms)) and np.allclose(Rj, Rj.T)
        assert np.linalg.eigvalsh(Rj).min() > 0
        for i in range(len(ms)):
            np.testing.assert_allclose(Rj[2 * i:2 * i + 2, 2 * i:2 * i + 2], ms.R_vehicle[i])
        assert Rj[1, 3] > 0  # the shared heading error: theta-theta covariance
    scen0, _ = build_scenario(short, path, MarinaConfig(scan_covariance=False), box)
    assert all(s.measurements.R_joint is None for s in scen0.steps)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        ("% h\n1093455407.1 2007 3\n", ":2: expected 32 fields, found 3"),
        ("1093455407.1 " + " ".join(["1"] * 20) + " x " + " ".join(["1"] * 10) + "\n",
         ":1: field percent_good: not a number: 'x'"),
        ("", "no data rows"),
        ("% only comments\n\n", "no data rows"),
        # a velocity beyond the sensor's 16-bit cm/s (hypothesis found it: DR went to inf)
        ("1093455408.100 2004 8 25 17 35 1.0 48.0 -2.0 1.0 1 1e308 -1.0 0.5 1 1.8 1.9 1.9 143 "
         "142 149 100 207.7 -0.5 1.6 14.3 1488 12.8 0.5 1.5 0.08 -0.25\n",
         ":1: field bottom_vx: 1e+308 is outside [-32768, 32767] cm/s"),
    ],
)
def test_malformed_dvl(tmp_path, content, message):
    f = tmp_path / "_DVL.log"
    f.write_text(content, encoding="latin-1")
    with pytest.raises(InputError) as exc:
        read_dvl(f)
    assert str(f) in str(exc.value) and message in str(exc.value)


def test_malformed_mti_and_dgps(tmp_path):
    f = tmp_path / "m.log"
    f.write_text("% x\r\n1 2 3 4 5 6 7 8 9\r\n")
    with pytest.raises(InputError, match=r"m.log:2: expected 10 fields, found 9"):
        read_mti(f)
    f.write_text("1 4212.225 306.2832 1 -2.1 51.8 23.6 24 0.1 abc\n")
    with pytest.raises(InputError, match=r"m.log:1: field speed_kmh: not a number"):
        read_dgps(f)


@pytest.mark.parametrize(
    ("row", "message"),
    [
        ("1.0 2 0.1 " + " ".join(["5"] * 499), "expected 503 fields"),
        ("1.0 2 0.1 " + " ".join(["5"] * 498) + " 7 x", "field bin500: not an integer"),
        ("1.0 2 0.1 " + " ".join(["5"] * 499) + " 300", "field bin500: 300 is outside 0-255"),
        ("1.0 2 abc " + " ".join(["5"] * 500), "field transducerAngle: not a number"),
    ],
)
def test_malformed_is_log(tmp_path, row, message):
    f = tmp_path / "_IS.log"
    f.write_text("% header\n" + "1.0 2 0.1 " + " ".join(["5"] * 500) + "\n" + row + "\n")
    with pytest.raises(InputError) as exc:
        list(stream_is(f, 500))
    assert f"{f}:3:" in str(exc.value) and message in str(exc.value)
    f.write_text("")
    with pytest.raises(InputError, match="no sonar beams"):
        list(stream_is(f, 500))


def _tum(path):
    return np.loadtxt(path.read_text().splitlines()[1:])


def _rmse(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def _best_aligned_rmse(est, ref):
    """Smallest position RMSE of ``est`` rotated (scan of 0.05 deg) and translated onto ref."""
    e, r = est - est.mean(axis=0), ref - ref.mean(axis=0)
    th = np.deg2rad(np.arange(-180.0, 180.0, 0.05))
    c, s = np.cos(th)[:, None], np.sin(th)[:, None]
    rot = np.stack([c * e[:, 0] - s * e[:, 1], s * e[:, 0] + c * e[:, 1]], axis=-1)
    return float(np.sqrt(np.mean(np.sum((rot - r) ** 2, axis=-1), axis=1)).min())


def test_marina_command_end_to_end(nav, tmp_path, capsys):
    out = tmp_path / "m"
    code = main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends",
                 "dr,ekf,isam2,kf", "--max-steps", "25", "--out", str(out), "--quiet"])
    assert code == 0
    doc = json.loads((out / "results.json").read_text())
    # every wall-clock number sits in the last, top-level timing block
    assert list(doc)[-1] == "timing" and "seconds" not in doc["front_end"]
    assert all("time_s" not in row for d in doc["backends"].values() for row in d["steps"])
    assert all("real_time_factor" not in d["summary"] for d in doc["backends"].values())
    res = with_marina_timing(doc)
    assert res["steps"] == 25 and "SYNTHETIC" in res["sonar"]
    truth = _tum(out / "traj_marina_truth.tum")
    for b in ("dr", "ekf", "isam2"):
        s = res["backends"][b]["summary"]
        est = _tum(out / f"traj_marina_{b}.tum")
        np.testing.assert_array_equal(est[:, 0], truth[:, 0])
        # the reported ATEs are those of the written trajectory: raw, and after the best
        # rotation + translation, found here independently by a scan over the rotation
        assert s["online_ate_raw_m"] == pytest.approx(_rmse(est[:, 1:3], truth[:, 1:3]))
        best = _best_aligned_rmse(est[:, 1:3], truth[:, 1:3])
        assert s["online_ate_aligned_m"] == pytest.approx(best, abs=1e-3)
        assert s["online_ate_aligned_m"] <= best + 1e-5  # least squares (TUM files: 1e-6 m)
        assert s["real_time_factor"] > 1
    assert res["front_end"]["real_time_factor"] > 10
    for f in ("report.md", "fig_marina_trajectories.png", "fig_marina_error.png",
              "traj_marina_ekf.tum", "_040825_1735_IS.log"):
        assert (out / f).exists()
    assert "ATE SE(2)-aligned" in (out / "report.md").read_text()


def test_marina_command_errors(tmp_path, capsys):
    nowhere = tmp_path / "nowhere"
    nowhere.mkdir()
    code = main(["marina", "--nav", str(nowhere), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "linesam data fetch stpere" in err and "--nav DIR" in err
    nav_only = tmp_path / "nav"  # navigation logs, no recorded sonar log
    nav_only.mkdir()
    (nav_only / "_040825_1735_DGPS.log").write_text("% header\n")
    code = main(["marina", "--nav", str(nav_only), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert code == 2 and "no recorded sonar log" in err and "--data DIR" in err
    assert not (tmp_path / "o").exists()
    empty = tmp_path / "nodata"
    empty.mkdir()
    code = main(["marina", "--data", str(empty), "--out", str(tmp_path / "o2")])
    err = capsys.readouterr().err
    assert code == 2 and "_SETUP.log" in err and err.count("\n") == 1
    assert not (tmp_path / "o2" / "results.json").exists()


def test_marina_with_a_broken_sonar_log_writes_nothing(nav, tmp_path, capsys):
    data = tmp_path / "d"
    data.mkdir()
    for f in nav.iterdir():
        (data / f.name).symlink_to(f)
    (data / "_040825_1735_IS.log").write_text("% h\n1093455407.0 1 0.0 1 2 3\n")
    out = tmp_path / "o"
    code = main(["marina", "--data", str(data), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "_IS.log:2: expected 503 fields" in err
    assert not (out / "results.json").exists() and not (out / "report.md").exists()


def test_pointcloud_route_on_the_marina(logs, tmp_path):
    short = _short_logs(logs, 800)
    m = MountingConfig()
    c = beam_poses(short, short.is_timestamps["time"][:1], m)[0, :2]
    box = np.array([[c + [-6, -7], c + [8, -7]], [c + [8, -7], c + [8, 9]]], dtype=float)
    path = tmp_path / "_040825_1735_IS.log"
    write_is_log(short, box, path, m, SonarSimConfig(seed=1))
    cfg = dataclasses.replace(MarinaConfig(), extractor="pointcloud")
    scen, fe = build_scenario(short, path, cfg, box)
    assert fe.lines >= 2
    truth = segment_lines(box)
    best = [d_h(z[None], truth, np.deg2rad(10)).min() for s in scen.steps
            for z in s.measurements.z_map]
    assert min(best) < 0.5


def test_motion_correction_from_a_backend_estimate(logs, tmp_path):
    from linesam.backends import Context, create

    short = _short_logs(logs, 1000)
    m = MountingConfig()
    c = beam_poses(short, short.is_timestamps["time"][:1], m)[0, :2]
    box = np.array([[c + [-6, -7], c + [8, -7]], [c + [8, -7], c + [8, 9]],
                    [c + [8, 9], c + [-6, 9]]], dtype=float)
    path = tmp_path / "_040825_1735_IS.log"
    write_is_log(short, box, path, m, SonarSimConfig(seed=2))
    cfg = dataclasses.replace(MarinaConfig(), step_beams=50)  # buffer spans two steps
    scen_dr, _ = build_scenario(short, path, cfg, box)
    est = create("ekf", {}, Context(initial_pose=scen_dr.steps[0].true_pose))
    trace = run_backend(est, marina_steps(short, path, cfg, FrontEndStats()))
    assert len(trace.steps) == len(scen_dr.steps)
    assert est.estimate().step == len(scen_dr.steps) - 1
    za = np.concatenate([s.measurements.z_vehicle for s in scen_dr.steps])
    zb = np.concatenate([s.measurements.z_vehicle for s in trace.steps])
    assert len(zb) > 0
    assert len(za) != len(zb) or not np.allclose(za, zb)  # the placement really changed


def test_merged_event_stream(logs, tmp_path):
    from linesam.datasets.marina.logs import event_stream

    short = _short_logs(logs, 300)
    path = tmp_path / "_040825_1735_IS.log"
    write_is_log(short, load_walls(), path, MountingConfig(), SonarSimConfig())
    times, counts = [], {}
    for ev in event_stream(logs, path):
        times.append(ev.time)
        counts[ev.source] = counts.get(ev.source, 0) + 1
        if ev.source == "IS":
            assert ev.beam[1].shape == (500,)
    assert np.all(np.diff(times) >= 0)
    c = logs.counts()
    assert counts == {"DVL": c["DVL"]["data"], "MTI": c["MTI"]["data"],
                      "DGPS": c["DGPS"]["data"], "IS": 300}


def test_marina_command_with_in_loop_motion_correction(nav, tmp_path, capsys):
    # "estimate": the pose back-ends place the beams with their own estimate (their own stream
    # of lines); the baseline keeps the dead-reckoning stream
    res = {}
    for mode in ("dr", "estimate"):
        cfg = tmp_path / f"{mode}.toml"
        cfg.write_text(f'[marina]\nmotion_correction = "{mode}"\n')
        out = tmp_path / mode
        code = main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr,ekf",
                     "--max-steps", "20", "--config", str(cfg), "--out", str(out), "--quiet"])
        assert code == 0
        res[mode] = with_marina_timing(json.loads((out / "results.json").read_text()))
        assert res[mode]["config"]["marina"]["motion_correction"] == mode
    untimed = lambda rows: [{k: v for k, v in r.items() if k != "time_s"} for r in rows]  # noqa: E731
    dr_a, dr_b = (res[m]["backends"]["dr"] for m in ("dr", "estimate"))
    assert untimed(dr_a["steps"]) == untimed(dr_b["steps"])  # the baseline is not in the loop
    ekf_a, ekf_b = (res[m]["backends"]["ekf"] for m in ("dr", "estimate"))
    assert len(ekf_b["steps"]) == 20 and all(r["time_s"] > 0 for r in ekf_b["steps"])
    assert untimed(ekf_a["steps"]) != untimed(ekf_b["steps"])  # its own measurement stream
    assert ekf_a["summary"]["online_ate_raw_m"] != ekf_b["summary"]["online_ate_raw_m"]


def test_marina_results_json_is_identical_across_runs_but_for_timing(nav, tmp_path):
    docs = []
    for k in range(2):
        out = tmp_path / f"r{k}"
        assert main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr,ekf,kf",
                     "--max-steps", "12", "--out", str(out), "--quiet"]) == 0
        text = (out / "results.json").read_text()
        docs.append(text[:text.index(',\n "timing": ')])
    assert docs[0] == docs[1]


def test_odometry_covariance_matches_the_dead_reckoning_error(real_logs):
    """The marina odometry's position variance (DVL + ``position_walk_std``) against the error
    of the dead-reckoned relative motion to DGPS (with the MTi heading) over steps of the marina's
    1.73 s during the sonar log, summed over 1 and 32 steps in the map frame: white (the sums
    grow as the modelled variance does) and of the modelled size (0.075, the former default,
    gives 3.5-4x too little)."""
    m = MountingConfig()
    gt = dgps_ground_truth(real_logs)
    head = Heading(real_logs, m)
    t0 = max(real_logs.dvl["time"][0], real_logs.mti["time"][0], gt.time[0])
    t1 = min(real_logs.dvl["time"][-1], real_logs.mti["time"][-1], gt.time[-1])
    dr = dead_reckoning(real_logs, m, gt.at(np.array([t0]))[0], t0)
    sonar = real_logs.is_timestamps["time"]
    t = np.arange(max(t0, sonar[0]), min(t1, sonar[-1]), 1.73)
    true = np.column_stack([gt.at(t), head.at(t)])
    odo = [dr.odometry(a, b, m) for a, b in itertools.pairwise(t)]
    e = between(true[:-1], true[1:])[:, :2] - np.array([u[:2] for u, _ in odo])
    c, s = np.cos(true[:-1, 2]), np.sin(true[:-1, 2])
    e_map = np.stack([c * e[:, 0] - s * e[:, 1], s * e[:, 0] + c * e[:, 1]], axis=1)
    var = np.array([Q[0, 0] for _, Q in odo])
    for n in (1, 32):
        ce, cv = np.cumsum(e_map, axis=0), np.cumsum(var)
        ratio = np.mean((ce[n:] - ce[:-n]) ** 2) / np.mean(cv[n:] - cv[:-n])
        assert 0.7 < ratio < 1.4, (n, ratio)


def test_marina_backend_defaults_merge_per_table(tmp_path):
    """A run's ``[backends.submap.association]`` keys go over the marina's defaults for that
    table; they do not drop the defaults' other keys (the curvature model error stays off)."""
    from linesam.evaluation.marina import MarinaRunConfig

    cfg = tmp_path / "run.toml"
    cfg.write_text("[backends.submap.association]\ngate_probability = 0.95\n"
                   "[backends.submap]\nmax_lines = 12\n")
    sub = MarinaRunConfig.load(str(cfg)).backends["submap"]
    assert sub["join_method"] == "gnn" and sub["max_lines"] == 12
    assert sub["association"] == {"curvature_inflation": -1.0, "gate_probability": 0.95}
    assert MarinaRunConfig.load(None).backends["submap"]["association"] == {
        "curvature_inflation": -1.0}
