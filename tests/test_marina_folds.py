"""The marina on a time window (``linesam marina --window``) and the two folds by time
(``linesam marina-folds``, linesam.evaluation.marina_folds), on SYNTHETIC missions."""

import json
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from conftest import synthetic_marina_folder
from linesam.cli import main
from linesam.datasets.marina.logs import PREFIX, load_logs, read_table, window_logs
from linesam.datasets.marina.navigation import MountingConfig, dgps_ground_truth
from linesam.datasets.marina.scenario import mission_span, mission_window, parse_window
from linesam.datasets.marina.synthetic import SyntheticMissionConfig, write_mission
from linesam.errors import ConfigError, InputError
from linesam.evaluation import marina_folds as MF
from linesam.evaluation.marina import MarinaRunConfig, with_marina_timing


@pytest.fixture(scope="module")
def nav():
    """The tests' 60-step synthetic mission."""
    return synthetic_marina_folder()


@pytest.fixture(scope="module")
def long_nav(tmp_path_factory):
    """A 300-step synthetic mission (~510 s): halves long enough to determine the mounting."""
    folder = tmp_path_factory.mktemp("synthetic300")
    write_mission(folder, 0, SyntheticMissionConfig(steps=300))
    return folder


@pytest.mark.parametrize("spec, msg", [("half", "not first-half"), ("3:", "not first-half"),
                                       ("5:2", "0 <= T0 < T1"), ("-1:4", "0 <= T0 < T1"),
                                       ("nan:4", "not first-half")])
def test_parse_window_refuses(spec, msg):
    with pytest.raises(ValueError, match=msg):
        parse_window(spec)


def test_windows_split_the_mission_span(nav):
    logs = load_logs(nav)
    n0, n1 = mission_span(logs)
    assert n0 >= logs.dgps["time"][0] and n1 <= logs.is_timestamps["time"][-1]
    a, b = mission_window(logs, "first-half")
    c, d = mission_window(logs, "second-half")
    assert (a, d) == (n0, n1) and b == c == pytest.approx(0.5 * (n0 + n1))
    assert mission_window(logs, "2:10") == (n0 + 2, n0 + 10)
    with pytest.raises(InputError, match=r"--window: '0:1e4' ends after the mission"):
        mission_window(logs, "0:1e4", "--window")


def test_window_logs_keep_the_whole_missions_frame(nav):
    logs = load_logs(nav)
    t0, t1 = mission_window(logs, "second-half")
    half = window_logs(logs, t0, t1)
    for t in (half.dvl, half.mti, half.dgps, half.is_timestamps):
        assert len(t) > 0 and t["time"].min() >= t0 and t["time"].max() <= t1
        assert len(t["time"]) == len(t) == len(t.line_numbers)
    whole, part = dgps_ground_truth(logs), dgps_ground_truth(half)
    inside = (whole.time >= t0) & (whole.time <= t1)
    np.testing.assert_array_equal(part.time, whole.time[inside])
    np.testing.assert_allclose(part.xy, whole.xy[inside], atol=1e-9)  # not re-centred
    assert np.hypot(*part.xy[0]) > 1.0  # the half starts away from the origin
    with pytest.raises(InputError, match="is empty"):
        window_logs(logs, t1, t0)


def test_marina_window_errors_are_one_line(nav, tmp_path, capsys):
    for args, msg in ((["--window", "middle"], "--window: 'middle' is not first-half"),
                      (["--window", "9:2"], "--window: '9:2': needs 0 <= T0 < T1"),
                      (["--window", "0:99999"], "--window: '0:99999' ends after the mission")):
        out = tmp_path / "o"
        code = main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr",
                     "--out", str(out), "--quiet", *args])
        err = capsys.readouterr().err
        assert code == 2 and msg in err and err.count("\n") == 1, err
        assert not (out / "results.json").exists() and not (out / f"{PREFIX}IS.log").exists()
    cfg = tmp_path / "w.toml"  # the window is the command line's, not the configuration's
    cfg.write_text('[sonar_sim]\nseed = 3\n[marina]\nwindow = "first-half"\n')
    code = main(["marina", "--simulate-sonar", "--nav", str(nav), "--config", str(cfg),
                 "--out", str(tmp_path / "o2"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and f"{cfg}:4" in err and "unknown key marina.window" in err
    assert err.count("\n") == 1


def test_marina_on_a_window_scores_inside_it(nav, tmp_path, capsys):
    out = tmp_path / "w"
    code = main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr,ekf,kf",
                 "--window", "second-half", "--out", str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    res = with_marina_timing(json.loads((out / "results.json").read_text()))
    logs = load_logs(nav)
    t0, t1 = mission_window(logs, "second-half")
    n0 = mission_span(logs)[0]
    assert res["window"]["spec"] == "second-half"
    assert res["window"]["mission_s"] == pytest.approx([t0 - n0, t1 - n0])
    # the simulated sonar covers the window only
    beams = read_table(out / f"{PREFIX}IS.log", ["time"], min_fields=1)["time"]
    assert beams.min() >= t0 and beams.max() <= t1
    ts = logs.is_timestamps["time"]
    assert len(beams) == int(np.sum((ts >= t0) & (ts <= t1)))
    truth = np.loadtxt(out / "traj_marina_truth.tum")
    assert truth[:, 0].min() >= t0 and truth[:, 0].max() <= t1
    assert res["steps"] == len(truth) and 20 <= res["steps"] <= 31  # half of 60 steps
    # dead reckoning starts on the DGPS track at the start of the window, not at the origin
    gt = dgps_ground_truth(logs)
    dr = np.loadtxt(out / "traj_marina_dr.tum")
    first = gt.at(np.array([truth[0, 0]]))[0]
    assert np.hypot(*(truth[0, 1:3] - first)) < 1e-3
    assert np.hypot(*(dr[0, 1:3] - first)) < 1.0 and np.hypot(*first) > 1.0
    # the reported ATE is over the window's steps (the written trajectories)
    s = res["backends"]["dr"]["summary"]
    assert s["online_ate_raw_m"] == pytest.approx(
        float(np.sqrt(np.mean(np.sum((dr[:, 1:3] - truth[:, 1:3]) ** 2, axis=1)))), abs=1e-5)


def test_reference_heading_is_the_world_not_the_estimate(nav, tmp_path):
    """A fitted compass offset changes the compass observations and dead reckoning, not the
    steps' reference heading (``[marina] reference_compass_offset_deg``)."""
    from linesam.datasets.marina.scenario import FrontEndStats, MarinaConfig, marina_steps
    from linesam.datasets.marina.sonar_sim import SonarSimConfig, write_is_log
    from linesam.datasets.marina.walls import load_walls

    logs = load_logs(nav)
    base = MarinaConfig(max_steps=5)
    path = tmp_path / f"{PREFIX}IS.log"
    write_is_log(logs, load_walls(), path, base.mounting, SonarSimConfig(seed=1))
    shifted = MountingConfig(compass_offset_deg=base.mounting.compass_offset_deg + 4.0)
    a = list(marina_steps(logs, path, base, FrontEndStats()))
    b = list(marina_steps(logs, path, MarinaConfig(max_steps=5, mounting=shifted,
                                                   reference_compass_offset_deg=base.mounting
                                                   .compass_offset_deg), FrontEndStats()))
    c = list(marina_steps(logs, path, MarinaConfig(max_steps=5, mounting=shifted),
                          FrontEndStats()))
    for sa, sb, sc in zip(a, b, c, strict=True):
        np.testing.assert_allclose(sb.true_pose, sa.true_pose, atol=1e-12)
        assert np.rad2deg(sa.true_pose[2] - sc.true_pose[2]) == pytest.approx(4.0, abs=1e-6)
        assert np.rad2deg(sa.heading[0] - sb.heading[0]) == pytest.approx(4.0, abs=1e-6)


def test_fit_seeds_must_be_tuning_seeds(nav, tmp_path, capsys):
    for bad in ([0], [1000], [100_000, 99_999], [500]):
        with pytest.raises(ConfigError, match="not a tuning seed"):
            MF.check_fit_seeds(bad)
    MF.check_fit_seeds([100_000, 100_001])
    with pytest.raises(ConfigError, match="not a tuning seed"):
        MF.fit_fold(nav, "first-half", MarinaRunConfig.load(None), [1000], tmp_path / "f")
    out = tmp_path / "o"
    code = main(["marina-folds", "--nav", str(nav), "--fit-seeds", "1000", "--out", str(out),
                 "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and "--fit-seeds: seed 1000 is not a tuning seed" in err
    assert err.count("\n") == 1 and not out.exists()


def test_fold_fit_recovers_the_synthetic_mounting_on_each_half(long_nav, tmp_path,
                                                               monkeypatch):
    """The synthetic mission is encoded through the default mounting: each half's fit finds
    it again (compass offset from the course over ground, DVL yaw through their difference),
    and the fold's TOML gives those settings to ``linesam marina --config``."""
    monkeypatch.setattr(MF, "P_DETECT_GRID", (0.3, 0.6))
    monkeypatch.setattr(MF, "CURVATURE_GRID", (-1.0,))
    monkeypatch.setattr(MF, "join_methods", lambda: ["gnn"])
    truth = MountingConfig()
    base = MarinaRunConfig.load(None)
    for half in ("first-half", "second-half"):
        fit = MF.fit_fold(long_nav, half, base, [100_000], tmp_path / half)
        m = fit["mounting"]
        assert m["dvl_flip_y"] is False
        assert m["compass_offset_deg"] == pytest.approx(truth.compass_offset_deg, abs=1.5)
        assert m["dvl_yaw_deg"] - m["compass_offset_deg"] == pytest.approx(
            truth.dvl_yaw_deg - truth.compass_offset_deg, abs=2.0)
        assert 0.05 < m["position_walk_std"] < 0.5
        assert fit["p_detect"] in (0.3, 0.6) and len(fit["phd_grid"]) == 2
        assert (fit["join_method"], fit["curvature_inflation"]) == ("gnn", -1.0)
        assert all(np.isfinite(r["ate_aligned_m"]) for r in fit["submap_grid"])
        assert not (tmp_path / half / f"{PREFIX}IS.log").exists()
        toml = tmp_path / f"{half}.toml"
        MF.fold_toml(toml, fit, base)
        raw = tomllib.loads(toml.read_text())
        assert raw["marina"]["reference_compass_offset_deg"] == truth.compass_offset_deg
        assert "window" not in raw["marina"]
        cfg = MarinaRunConfig.load(str(toml))
        for k in MF.MOUNTING_KEYS:
            assert getattr(cfg.marina.mounting, k) == m[k]
        assert cfg.backends["phd"]["p_detect"] == fit["p_detect"]
        assert cfg.backends["submap"]["join_method"] == "gnn"
        assert cfg.backends["submap"]["association"]["curvature_inflation"] == -1.0
        assert cfg.marina.reference_mounting().compass_offset_deg == truth.compass_offset_deg


def test_choosers_break_ties_by_grid_order():
    rows = [{"p_detect": 0.2, "walls_found": 4.0, "ghosts": 2.0},
            {"p_detect": 0.3, "walls_found": 5.0, "ghosts": 3.0},
            {"p_detect": 0.4, "walls_found": 5.0, "ghosts": 1.0},
            {"p_detect": 0.6, "walls_found": 5.0, "ghosts": 1.0}]
    assert MF._choose_p_detect(rows) == 0.4
    sub = [{"join_method": "jcbb", "curvature_inflation": -1.0, "ate_aligned_m": 2.0},
           {"join_method": "gnn", "curvature_inflation": -1.0, "ate_aligned_m": 2.0 - 1e-9},
           {"join_method": "nn", "curvature_inflation": 0.0, "ate_aligned_m": float("nan")}]
    assert MF._choose_submap(sub) == ("jcbb", -1.0)  # 1 nm is no difference
    sub[1]["ate_aligned_m"] = 1.5
    assert MF._choose_submap(sub) == ("gnn", -1.0)
    assert MF.join_methods()[0] == "jcbb"


def test_make_results_knows_the_folds_document():
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
    import make_results

    dataset, seeds, components = make_results.evaluation_of(
        make_results.DOCS["marina-folds"][0][0])
    assert dataset == "marina" and seeds == [1000] and {"phd", "submap", "ekf"} <= components
    make_results.check_seed_roles(["marina-folds"])


def test_marina_folds_command_end_to_end(nav, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(MF, "P_DETECT_GRID", (0.3,))
    monkeypatch.setattr(MF, "CURVATURE_GRID", (-1.0,))
    monkeypatch.setattr(MF, "join_methods", lambda: ["gnn"])
    out = tmp_path / "f"
    code = main(["marina-folds", "--nav", str(nav), "--backends", "dr,kf,submap", "--out",
                 str(out), "--quiet"])
    assert code == 0, capsys.readouterr().err
    res = json.loads((out / "folds.json").read_text())
    assert set(res["scores"]) == {f"{h}/{k}" for h in ("first-half", "second-half")
                                  for k in ("fold", "in-sample")}
    for h in ("first-half", "second-half"):
        fold, ins = res["scores"][f"{h}/fold"], res["scores"][f"{h}/in-sample"]
        assert fold["sonar_log_sha256"] == ins["sonar_log_sha256"]  # one world per half
        assert fold["window"]["spec"] == h and fold["steps"] == ins["steps"]
        assert fold["config_digest"] != ins["config_digest"]
        # dead reckoning with the in-sample mounting scores what that run's results say
        run = json.loads((out / f"score-{h}-in-sample" / "results.json").read_text())
        assert ins["backends"]["dr"]["ate_aligned_m"] == \
            run["backends"]["dr"]["summary"]["online_ate_aligned_m"]
    assert res["fits"]["first-half"]["scored_on"] == "second-half"
    for i in (1, 2):
        assert MarinaRunConfig.load(str(out / f"fold{i}.toml")).sonar_sim.seed == 0
    text = (out / "report.md").read_text()
    assert "## Fold 1: fitted on the first-half, scored on the second-half" in text
    assert "| submap |" in text and "saw the same simulated sonar log" in text
    assert (out / "fig_marina_folds.png").stat().st_size > 10_000
