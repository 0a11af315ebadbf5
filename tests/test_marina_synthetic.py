"""The SYNTHETIC marina mission (``linesam data synth stpere``): in the log format, labelled,
deterministic, plausible, decoded by the default mounting; the marina commands run on it."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import SYNTHETIC_STEPS, synthetic_marina_folder
from linesam.cli import main
from linesam.datasets.marina import synthetic as S
from linesam.datasets.marina.logs import PREFIX, load_logs
from linesam.datasets.marina.navigation import (
    MountingConfig,
    dgps_ground_truth,
    dr_rmse,
    estimate_mounting,
)
from linesam.datasets.marina.walls import load_walls, wall_origin


@pytest.fixture(scope="module")
def mission():
    return synthetic_marina_folder()


def _bytes(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


def test_deterministic_from_the_seed(tmp_path):
    cfg = S.SyntheticMissionConfig(steps=8)
    a, b, c = (S.write_mission(tmp_path / n, s, cfg) and _bytes(tmp_path / n)
               for n, s in (("a", 4), ("b", 4), ("c", 5)))
    assert a == b
    assert a[f"{PREFIX}DGPS.log"] != c[f"{PREFIX}DGPS.log"]
    assert a[f"{PREFIX}MTI.log"] != c[f"{PREFIX}MTI.log"]


def test_labelled_synthetic_everywhere(mission):
    man = json.loads((mission / S.MANIFEST).read_text())
    assert man["synthetic"] is True and "SYNTHETIC" in man["description"] and man["seed"] == 0
    assert sorted(man["files"]) == sorted(p.name for p in mission.glob(f"{PREFIX}*.log"))
    for name in man["files"]:
        head = (mission / name).read_text(encoding="latin-1").splitlines()[:2]
        assert any("SYNTHETIC" in h and h.startswith("%") for h in head), name
    assert S.is_synthetic(mission) and "SYNTHETIC" in S.mission_label(mission)
    assert S.mission_label(mission.parent) == "recorded"


def test_parses_in_the_published_format(mission):
    logs = load_logs(mission)
    c = logs.counts()
    n_beams = (SYNTHETIC_STEPS + 1) * 25
    assert c["IS_timestamps"]["data"] == n_beams
    span = logs.is_timestamps["time"][-1] - logs.dgps["time"][0]
    # the published rates: DGPS 1 Hz, MTi 10 Hz, DVL ~1.5 Hz, beams ~14.7 Hz
    assert abs(c["DGPS"]["data"] - span) < 10 and abs(c["MTI"]["data"] - 10 * span) < 80
    assert abs(c["DVL"]["data"] - span / 0.66) < 15
    assert 0 < c["DVL"]["invalid_bottom"] < 0.1 * c["DVL"]["data"]
    assert logs.setup.n_bins == 500 and np.isclose(np.rad2deg(logs.setup.step), 1.8)
    for raw in ("DGPS", "DVL", "MTI"):  # CRLF line ends, as published
        assert b"\r\n" in (mission / f"{PREFIX}{raw}.log").read_bytes()[:400]


def test_plausible_track_along_the_walls(mission):
    from shapely.geometry import LineString, Point
    from shapely.ops import polygonize

    logs = load_logs(mission)
    gt = dgps_ground_truth(logs)
    np.testing.assert_allclose(gt.xy[0], 0.0, atol=1e-9)  # the wall map's frame
    assert gt.origin == pytest.approx(wall_origin(), abs=1e-9)
    k = 10  # fixes 10 s apart: the DGPS noise (0.3 m) averages out
    speed = np.hypot(*(gt.xy[k:] - gt.xy[:-k]).T) / (gt.time[k:] - gt.time[:-k])
    assert 0.15 < np.median(speed[len(speed) // 4:]) < 0.35  # the real mission's pace
    walls = load_walls()
    track = LineString(gt.xy)
    clearance = min(LineString(w).distance(track) for w in walls)
    assert clearance > 3.0, clearance  # never through (or against) a wall
    water = [f for f in polygonize([LineString(w) for w in walls]) if f.contains(Point(0, 0))]
    assert len(water) == 1 and water[0].contains(track)  # on the water side of every wall
    # within 12 m of a wall most of the time: it follows the walls
    near = [min(LineString(w).distance(Point(p)) for w in walls) for p in gt.xy[::10]]
    assert np.mean(np.array(near) < 12.0) > 0.8


def test_the_default_mounting_decodes_it(tmp_path):
    """DVL and compass are written through the default mounting: dead reckoning with the
    defaults follows DGPS, and the joint fit finds the defaults back (on the default mission:
    the DVL's y sign shows only in turns, which the tests' short mission hardly has)."""
    S.write_mission(tmp_path, 0)
    logs = load_logs(tmp_path)
    m = MountingConfig()
    assert dr_rmse(logs, m) < 1.5
    assert dr_rmse(logs, MountingConfig(dvl_yaw_deg=m.dvl_yaw_deg + 10.0)) > 2 * dr_rmse(logs, m)
    est = estimate_mounting(logs)
    assert est["dvl_flip_y"] is False
    assert abs(est["dvl_yaw_minus_compass_offset_deg"]
               - (m.dvl_yaw_deg - m.compass_offset_deg)) < 1.5
    assert abs(est["compass_offset_deg"] - m.compass_offset_deg) < 2.0


@settings(max_examples=4, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), steps=st.integers(1, 6))
def test_any_seed_gives_valid_logs(tmp_path_factory, seed, steps):
    folder = tmp_path_factory.mktemp("m")
    S.write_mission(folder, seed, S.SyntheticMissionConfig(steps=steps))
    logs = load_logs(folder)  # times non-decreasing, every field finite, bounds kept
    assert len(logs.is_timestamps) == (steps + 1) * 25
    t_nav0 = max(logs.dvl["time"][0], logs.mti["time"][0], logs.dgps["time"][0])
    t_nav1 = min(logs.dvl["time"][-1], logs.mti["time"][-1], logs.dgps["time"][-1])
    beams = logs.is_timestamps["time"]
    assert t_nav0 <= beams[0] and beams[-1] <= t_nav1  # navigation covers every beam


def test_synth_command_and_refusals(tmp_path, capsys):
    out = tmp_path / "syn"
    assert main(["data", "synth", "stpere", str(out), "--steps", "3", "--seed", "7"]) == 0
    said = capsys.readouterr().out
    assert "SYNTHETIC" in said and "--simulate-sonar --nav" in said
    assert json.loads((out / S.MANIFEST).read_text())["seed"] == 7
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # no temporary files
    assert main(["data", "synth", "stpere", str(out), "--steps", "3", "--quiet"]) == 0
    assert capsys.readouterr().out == ""  # a synthetic folder is rewritten
    real = tmp_path / "real"  # logs without the manifest: never overwritten
    real.mkdir()
    (real / f"{PREFIX}DGPS.log").write_text("1 2 3\n")
    for argv, msg in (([str(real)], "not a synthetic mission"),
                      ([str(out), "--steps", "0"], "--steps must be at least 1"),
                      ([str(out), "--seed", "-1"], "--seed must be at least 0")):
        assert main(["data", "synth", "stpere", *argv]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1
    assert (real / f"{PREFIX}DGPS.log").read_text() == "1 2 3\n"
    assert main(["data", "synth", "nope", str(tmp_path / "x")]) == 2
    assert "available: stpere" in capsys.readouterr().err
    # no recorded sonar log in a synthetic mission: say so, and how to run it
    assert main(["marina", "--nav", str(out), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "a SYNTHETIC mission has none" in err and "--simulate-sonar" in err
    # the shipped wall map is not regenerated from a synthetic track
    assert main(["marina-walls", "--nav", str(out)]) == 2
    assert "SYNTHETIC mission" in capsys.readouterr().err


def test_marina_run_on_it_is_labelled(mission, tmp_path):
    out = tmp_path / "m"
    assert main(["marina", "--simulate-sonar", "--nav", str(mission), "--backends", "dr,ekf",
                 "--max-steps", "10", "--out", str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    assert "SYNTHETIC mission" in res["navigation"] and "SYNTHETIC" in res["sonar"]
    assert res["steps"] == 10
    report = (out / "report.md").read_text()
    assert report.startswith("# linesam: St. Pere Pescador marina (SYNTHETIC mission)")
    assert "Navigation logs: **SYNTHETIC mission" in report
    assert "along the synthetic trajectory" in report and "recorded trajectory" not in report


def test_missing_logs_give_the_fetch_hint(tmp_path, capsys):
    none = tmp_path / "none"
    for argv in (["marina-mounting", "--data", str(none)],
                 ["marina-walls", "--nav", str(none), "--out", str(tmp_path / "w.json")],
                 ["marina", "--simulate-sonar", "--nav", str(none), "--out", str(tmp_path / "o")],
                 ["attention", "--dataset", f"marina:{none}", "--out", str(tmp_path / "a")]):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert "linesam data fetch stpere" in err and "linesam data synth stpere DIR" in err
        assert err.count("\n") == 1 and "cannot read" not in err, err
    assert not (tmp_path / "o").exists() and not (tmp_path / "a").exists()


def test_registry_dataset_on_it_says_synthetic(mission):
    from linesam.datasets.registry import dataset_info

    info, source = dataset_info(f"marina:{mission}")
    scen = info.load(source, seed=1, max_steps=3)
    assert len(scen.steps) == 3 and "SYNTHETIC mission" in scen.metadata["navigation"]


def test_attention_on_it_is_labelled(mission, tmp_path):
    out = tmp_path / "a"
    assert main(["attention", "--dataset", f"marina:{mission}", "--seeds", "0-1", "--steps", "4",
                 "--policies", "salience", "--jobs", "1", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "attention.json").read_text())
    assert "SYNTHETIC mission" in doc["navigation"]
    assert "along the synthetic track" in doc["intro"] and "recorded track" not in doc["intro"]
    assert "are a SYNTHETIC mission" in (out / "report.md").read_text()
