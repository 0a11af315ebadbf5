"""Inputs that crash or lie (issue 26): one regression per reported class, and property tests
per input class (marina navigation, ROS bags, graph files, step files and TOML at their
magnitude bounds). Each property runs ``FAST`` examples by default and ``SLOW`` (>= 1000)
under ``-m slow``; the property: the input is refused with a one-line error naming the file
(exit 2 through the CLI), or everything computed from it is finite.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.cli import main
from linesam.errors import InputError, LinesamError
from test_fuzz import fuzz, rows_text

FAST, SLOW = 25, 1000
EXAMPLES = [FAST, pytest.param(SLOW, marks=pytest.mark.slow)]
PREFIX = "_040825_1735_"


def _one_line_error(capsys, code: int, *names: str) -> str:
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "Traceback" not in err, err
    for name in names:
        assert name in err, err
    return err


# ---- synthetic marina navigation logs --------------------------------------------------------

T0 = 1093455407.0


def marina_rows(seconds: int = 90) -> dict[str, list[list[str]]]:
    """Rows of a small mission: the vehicle on a circle of 20 m at 0.5 m/s, DVL 1 Hz, MTi 4 Hz,
    DGPS 1 Hz (NMEA positions), in the logs' column layouts (``linesam.datasets.marina.logs``)."""
    w = 0.5 / 20.0  # rad/s
    dvl, mti, dgps = [], [], []
    for k in range(seconds):
        t = T0 + k + 0.1
        dvl.append([f"{t:.3f}", "2004", "8", "25", "17", "35", f"{k % 60}.0",
                    "48.0", "-2.0", "1.0", "1", "50.0", "-1.0", "0.5", "1", "1.8", "1.9", "1.9",
                    "143", "142", "149", "100", "207.7", "-0.5", "1.6", "14.3", "1488", "12.8",
                    "0.5", "1.5", "0.08", "-0.25"])
        lat = 42 * 100 + 12.225 + (20 * math.sin(w * k)) / 1852.0
        lon = 3 * 100 + 6.2832 + (20 * (1 - math.cos(w * k))) / 1852.0 / math.cos(0.737)
        dgps.append([f"{T0 + k:.1f}", f"{lat:.6f}", f"{lon:.6f}", "1", "-2.1", "51.8", "23.6",
                     "24", "0.1", "0.1"])
    for k in range(4 * seconds):
        yaw = -math.degrees(w * k / 4) % 360 - 180
        mti.append([f"{T0 + k / 4:.3f}", "0.5", "-2.5", f"{yaw:.3f}", "0.01", "-0.006",
                    "0.005", "-0.43", "-0.08", "-9.77"])
    return {"DVL": dvl, "MTI": mti, "DGPS": dgps, "SETUP": [["50", "0.1", "0.0314159"]]}


def write_logs(folder: Path, texts: dict[str, str]) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    for kind, text in texts.items():
        (folder / f"{PREFIX}{kind}.log").write_bytes(text.encode("latin-1", "replace"))
    return folder


def _plain(rows: list[list[str]]) -> str:
    return "% header\r\n" + "".join(" ".join(r) + "\r\n" for r in rows)


def _column(rows: list[list[str]], col: int, f) -> list[list[str]]:
    return [[f(v, k) if i == col else v for i, v in enumerate(r)] for k, r in enumerate(rows)]


#: the reported marina classes, as mutations of a valid mission
MARINA_CASES = {
    "single DGPS row": ("DGPS", lambda r: r[:1], "DGPS.log"),
    "identical DGPS times": ("DGPS", lambda r: _column(r, 0, lambda v, k: f"{T0:.1f}"),
                             "repeats"),
    "DVL and DGPS times apart": ("DGPS", lambda r: _column(r, 0, lambda v, k: f"{T0 + 1e5 + k}"),
                                 "does not overlap"),
    "every DVL row invalid": ("DVL", lambda r: _column(_column(r, 10, lambda v, k: "0"), 14,
                                                       lambda v, k: "0"), "no row has a valid"),
    "a single DVL row": ("DVL", lambda r: r[:1], "DVL.log"),
    "the vehicle never moves": ("DGPS", lambda r: [[*x[:1], *r[0][1:3], *x[3:]] for x in r],
                                "never moves"),
}


def test_synthetic_marina_logs_give_a_finite_mounting_fit(tmp_path, capsys):
    rows = marina_rows()
    folder = write_logs(tmp_path / "m", {k: _plain(v) for k, v in rows.items()})
    assert main(["marina-mounting", "--data", str(folder)]) == 0
    fit = json.loads(capsys.readouterr().out)
    assert all(np.all(np.isfinite(v)) for v in fit.values() if not isinstance(v, str | bool))


@pytest.mark.parametrize("case", list(MARINA_CASES))
def test_marina_mounting_regressions(tmp_path, capsys, case):
    kind, mutate, what = MARINA_CASES[case]
    rows = marina_rows()
    rows[kind] = mutate(rows[kind])
    folder = write_logs(tmp_path / "m", {k: _plain(v) for k, v in rows.items()})
    _one_line_error(capsys, main(["marina-mounting", "--data", str(folder)]), str(folder), what)


@st.composite
def marina_logs(draw):
    """A mission with one log mutated: rows dropped, times shifted or frozen, statuses off,
    fields replaced (test_fuzz's row mutations)."""
    rows = marina_rows(draw(st.integers(2, 40)))
    kind = draw(st.sampled_from(["DVL", "MTI", "DGPS"]))
    r = rows[kind]
    op = draw(st.sampled_from(["fields", "truncate", "shift", "freeze", "status", "none"]))
    if op == "truncate":
        r = r[:draw(st.integers(0, 3))]
    elif op == "shift":
        dt = draw(st.sampled_from([1e5, -1e5, 30.0, 1e-3]))
        r = _column(r, 0, lambda v, k: f"{float(v) + dt:.3f}")
    elif op == "freeze":
        r = _column(r, 0, lambda v, k: r[0][0])
    elif op == "status" and kind != "MTI":
        col = 3 if kind == "DGPS" else draw(st.sampled_from([10, 14]))
        r = _column(r, col, lambda v, k: draw(st.sampled_from(["0", "1", "32767"])))
    texts = {k: _plain(v) for k, v in rows.items()}
    texts[kind] = rows_text(r, draw, max_mutations=3) if op == "fields" else _plain(r)
    return texts, draw(st.integers(0, 9)) == 0


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_marina_navigation(tmp_path, n):
    """Logs -> ground truth, dead reckoning, DR error (and, one in ten, the mounting fit):
    an InputError naming the folder's file, or finite numbers."""
    from linesam.datasets.marina import navigation as N
    from linesam.datasets.marina.logs import load_logs

    folder = tmp_path / "m"

    calls: list[int] = []

    @fuzz(n)
    @given(marina_logs())
    def check(case):
        calls.append(1)
        texts, fit = case
        write_logs(folder, texts)
        try:
            logs = load_logs(folder)
            m = N.MountingConfig()
            gt = N.dgps_ground_truth(logs)
            dr = N.dead_reckoning(logs, m, gt.at(np.array([logs.dvl["time"][0]]))[0])
            out = [gt.xy, dr.pose, N.dr_rmse(logs, m, gt)]
            if fit:
                res = N.estimate_mounting(logs)
                out += [v for v in res.values() if not isinstance(v, str | bool)]
        except InputError as exc:
            assert str(exc).startswith(str(folder)) and "\n" not in str(exc), str(exc)
            return
        for v in out:
            assert np.all(np.isfinite(v))

    check()
    assert len(calls) >= n  # every example ran (none filtered away)


# ---- ROS bags ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def bag_bytes(tmp_path_factory):
    pytest.importorskip("rosbags")
    from test_rosbag import write_bag

    p = tmp_path_factory.mktemp("bag") / "run.bag"
    write_bag(p, ros1=True, cloud=False, duration=6.0)
    return p.read_bytes()


#: corruptions of a bag: (operation, position as a fraction of the file, value)
CORRUPTIONS = st.lists(st.tuples(st.sampled_from(["truncate", "flip", "int32", "zero"]),
                                 st.floats(0.0, 1.0),
                                 st.sampled_from([0, 7, 255, 2**31 - 1, 2**32 - 1, 10**6])),
                       min_size=1, max_size=3)


def corrupt(data: bytes, ops: list[tuple[str, float, int]]) -> bytes:
    """``data`` truncated, with a byte changed, a 32-bit (length) field overwritten or 64
    bytes zeroed, at the given positions."""
    b = bytearray(data)
    for op, where, value in ops:
        if not b:
            break
        i = min(int(where * len(b)), len(b) - 1)
        if op == "truncate":
            b = b[:i]
        elif op == "flip":
            b[i] = value % 256
        elif op == "int32":
            b[i:i + 4] = value.to_bytes(4, "little")
        else:
            b[i:i + 64] = bytes(min(64, len(b) - i))
    return bytes(b)


def test_corrupt_ros1_bag_regression(tmp_path, capsys, bag_bytes):
    bag = tmp_path / "c.bag"
    bag.write_bytes(bag_bytes[:len(bag_bytes) * 2 // 3])  # broken off inside a chunk
    code = main(["import-bag", str(bag), "--out", str(tmp_path / "o.jsonl")])
    _one_line_error(capsys, code, str(bag))
    assert not (tmp_path / "o.jsonl").exists()


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_ros1_bags(tmp_path, bag_bytes, n):
    """A corrupt bag is an InputError naming it; an imported one reads back as valid steps."""
    from linesam.datasets.rosbag import BagImportConfig, bag_to_steps
    from linesam.datasets.steps_file import read_steps

    bag, out = tmp_path / "c.bag", tmp_path / "c.jsonl"

    calls: list[int] = []

    @fuzz(n)
    @given(CORRUPTIONS)
    def check(ops):
        calls.append(1)
        bag.write_bytes(corrupt(bag_bytes, ops))
        out.unlink(missing_ok=True)
        try:
            bag_to_steps(bag, out, BagImportConfig(truth="/ground_truth"))
            steps = list(read_steps(out).steps)
        except InputError as exc:
            assert str(exc).startswith((str(bag), str(out))) and "\n" not in str(exc)
            return
        assert len(steps) >= 2 and all(np.all(np.isfinite(s.odometry.cov))
                                       for s in steps[1:])

    check()
    assert len(calls) >= n  # every example ran (none filtered away)


# ---- graph files -------------------------------------------------------------------------------

GRAPH = ["LINESAM_GRAPH 1", "PRIOR 0 0 0 0 0.01 0 0 0.01 0 0.001",
         *[f"ODOM {k} 1 0 0.1 0.01 0 0 0.01 0 0.001" for k in range(1, 4)],
         *[f"SCAN {k} 2 0 {3 + 0.1 * k} 0 0.01 0 0.001 1 {4 + 0.1 * k} 1.2 0.01 0 0.001"
           for k in range(4)]]


def test_graph_scan_cov_declared_size_regression(tmp_path, capsys):
    """A 28-byte SCAN_COV record declaring 10000 lines: refused before the 3.2 GB matrix."""
    import resource

    g = tmp_path / "g.txt"
    g.write_text("\n".join([*GRAPH, "SCAN_COV 0 10000"]) + "\n")
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    _one_line_error(capsys, main(["solve-graph", str(g), "--out", str(tmp_path / "o")]),
                    f"{g}:10:", "SCAN_COV")
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before < 200_000  # kB
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("record", ["PRIOR 0 1e308 0 0 0.01 0 0 0.01 0 0.001",
                                    "PRIOR 0 0 0 0 1e300 0 0 1e300 0 1e300"])
def test_graph_huge_values_regression(tmp_path, capsys, record):
    g = tmp_path / "g.txt"
    g.write_text("\n".join([GRAPH[0], record, *GRAPH[2:]]) + "\n")
    _one_line_error(capsys, main(["solve-graph", str(g), "--out", str(tmp_path / "o")]),
                    f"{g}:2:", "outside")


def test_solve_graph_refuses_non_finite_solution(tmp_path):
    from linesam.cli.graph import _require_finite
    from linesam.evaluation.graph import GraphSolution

    ok = GraphSolution(np.zeros((2, 3)), np.ones((1, 2)), {"initial_error": 1.0,
                                                          "final_error": 0.5})
    _require_finite("g.txt", ok)
    for bad in (GraphSolution(ok.poses, ok.lines, {"initial_error": math.inf,
                                                   "final_error": math.inf}),
                GraphSolution(np.array([[0, 0, 0], [np.nan, 0, 0]]), ok.lines, ok.info)):
        with pytest.raises(LinesamError, match="^g.txt: the solve"):
            _require_finite("g.txt", bad)


HUGE = ["1e308", "-1e308", "1e300", "1e-300", "99999999999999999999", "1e6", "1000001", "1e15"]


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_graph_magnitudes(tmp_path, n):
    """Graph fields replaced by huge or tiny numbers, solved through the CLI: exit 2 with one
    line, or exit 0 with finite files."""
    import contextlib
    import io

    g, out = tmp_path / "g.txt", tmp_path / "o"

    calls: list[int] = []

    @fuzz(n)
    @given(st.lists(st.tuples(st.integers(1, len(GRAPH) - 1), st.integers(1, 14),
                              st.sampled_from(HUGE)), min_size=1, max_size=3))
    def check(edits):
        calls.append(1)
        rows = [r.split() for r in GRAPH]
        for r, f, v in edits:
            if f < len(rows[r]):
                rows[r][f] = v
        g.write_text("\n".join(" ".join(r) for r in rows) + "\n")
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["solve-graph", str(g), "--out", str(out)])
        if code == 2:
            assert err.getvalue().count("\n") == 1 and "Traceback" not in err.getvalue()
            return
        assert code == 0
        solve = json.loads((out / "solve.json").read_text())
        assert np.isfinite(solve["final_error"]) and np.isfinite(solve["initial_error"])
        for name in ("trajectory.tum", "map.csv"):
            text = (out / name).read_text().lower()
            assert "inf" not in text and "nan" not in text, name

    check()
    assert len(calls) >= n  # every example ran (none filtered away)


# ---- step files --------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def steps_lines():
    from linesam.datasets.arena import make_arena
    from linesam.datasets.steps_file import steps_text
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.from_mapping({"preset": "slam", "arena": {"path": {"steps": 5}}})
    scen = make_arena(cfg.arena_for("slam"), np.random.SeedSequence(3))
    return [json.loads(x) for x in steps_text(scen).splitlines()]


def _write_steps(path: Path, recs: list, raw: dict[int, str] | None = None) -> None:
    lines = [json.dumps(r) for r in recs]
    for i, text in (raw or {}).items():
        lines[i] = text
    path.write_text("\n".join(lines) + "\n")


STEP_CASES = {  # the reported classes: (record, mutation, field named)
    "huge integer time": (3, lambda r: r.__setitem__("t", "HUGE"), "'t'"),
    "huge integer in a line": (3, lambda r: r["lines"][0].__setitem__("z", ["HUGE", 0.1]),
                               "lines[0].z"),
    "1e300 heading sd": (3, lambda r: r.__setitem__("heading", [0.1, 1e300]), "heading"),
    "1e300 field of view": (3, lambda r: r.__setitem__("view", {
        "pan": 0, "fov": 1e300, "max_range": 20, "max_incidence": 1}), "view.fov"),
    "1e300 measurement covariance": (3, lambda r: r["lines"][0].__setitem__(
        "R", [[1e300, 0], [0, 1e300]]), "lines[0].R"),
    "truth_id outside the landmarks": (3, lambda r: r["lines"][0].__setitem__("truth_id", 99),
                                       "lines[0].truth_id"),
    "truth_id 0": (3, lambda r: r["lines"][0].__setitem__("truth_id", 0), "truth_id"),
    "1e300 odometry": (2, lambda r: r["odom"].__setitem__("delta", [1e300, 0, 0]),
                       "odom.delta"),
    "8.99e307 variance (eigvalsh overflowed)": (2, lambda r: r["odom"]["cov"][1].__setitem__(
        1, 8.98846567431158e+307), "odom.cov"),
    "1e307 covariance entry": (2, lambda r: r["odom"]["cov"][0].__setitem__(1, 1e307),
                               "odom.cov"),
    "boolean in a covariance": (2, lambda r: r["odom"]["cov"][0].__setitem__(0, True),
                                "odom.cov"),
    "string number": (2, lambda r: r["truth"].__setitem__(0, "1.5"), "truth"),
}


@pytest.mark.parametrize("case", list(STEP_CASES))
def test_steps_file_regressions(tmp_path, capsys, steps_lines, case):
    i, mutate, field = STEP_CASES[case]
    recs = json.loads(json.dumps(steps_lines))
    mutate(recs[i])
    p = tmp_path / "s.jsonl"
    _write_steps(p, recs, {i: json.dumps(recs[i]).replace('"HUGE"', "1" + "0" * 5000)})
    code = main(["run", "--dataset", f"steps:{p}", "--backends", "ekf", "--out",
                 str(tmp_path / "o"), "--quiet"])
    _one_line_error(capsys, code, f"{p}:{i + 1}:", field)
    assert not (tmp_path / "o").exists()  # the clean-up ran


NUMS = st.one_of(st.sampled_from([1e300, -1e300, 1e-300, 1e6, 1e7, 0.0, -1.0, 1e10, 3.2,
                                  2 * math.pi + 0.1, 1e3 + 1]),
                 st.floats(allow_nan=False, allow_infinity=False, width=64),
                 st.integers(-10**18, 10**18))


def _number_paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _number_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _number_paths(v, (*prefix, i))
    elif isinstance(obj, int | float) and not isinstance(obj, bool):
        yield prefix


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_steps_magnitudes(tmp_path, steps_lines, n):
    """Numbers of a step file replaced by huge, tiny or arbitrary ones: an InputError naming
    file and line, or steps within the bounds that ``dr`` and ``ekf`` turn into finite
    estimates."""
    from linesam.backends import create
    from linesam.datasets.steps_file import LIMITS, read_steps
    from linesam.evaluation.experiment import context_of
    from linesam.evaluation.runner import run_backend

    p = tmp_path / "s.jsonl"

    calls: list[int] = []

    @fuzz(n)
    @given(st.data())
    def check(data):
        calls.append(1)
        recs = json.loads(json.dumps(steps_lines))
        for _ in range(data.draw(st.integers(1, 3))):
            i = data.draw(st.integers(1, len(recs) - 1))
            path = data.draw(st.sampled_from(list(_number_paths(recs[i]))))
            parent = recs[i]
            for k in path[:-1]:
                parent = parent[k]
            parent[path[-1]] = data.draw(NUMS)
        _write_steps(p, recs)
        try:
            scen = read_steps(p)
            steps = list(scen.steps)
        except InputError as exc:
            assert str(exc).startswith(f"{p}:") and "\n" not in str(exc), str(exc)
            return
        for s in steps:
            s.validate()
            assert np.all(np.abs(s.measurements.z_vehicle[:, 0]) <= LIMITS["length"])
            if s.heading is not None:
                assert s.heading[1] <= LIMITS["std_angle"]
        for name in ("dr", "ekf"):
            try:
                trace = run_backend(create(name, {}, context_of(scen)), steps)
            except LinesamError as exc:  # an estimator's refusal is one line too
                assert "\n" not in str(exc)
                continue
            for e in trace.estimates:
                assert np.all(np.isfinite(e.pose)) and np.all(np.isfinite(e.pose_cov))
                assert np.all(np.isfinite(e.map.lines))

    check()
    assert len(calls) >= n  # every example ran (none filtered away)


def test_steps_stream_yields_before_reading_the_end(tmp_path, steps_lines):
    """A file whose tail is broken: the first steps come out, the error comes at its line."""
    from linesam.datasets.steps_file import CHUNK, read_steps

    recs = [steps_lines[0]]
    t = 0.0
    for k in range(CHUNK + 10):
        r = dict(steps_lines[1 + min(k, 1)])
        t += 0.5
        r["t"] = t
        recs.append(r)
    p = tmp_path / "s.jsonl"
    _write_steps(p, recs)
    with p.open("a") as fh:
        fh.write("{broken\n")
    scen = read_steps(p)
    it = iter(scen.steps)
    first = [next(it) for _ in range(CHUNK)]
    assert [s.index for s in first] == list(range(CHUNK))
    with pytest.raises(InputError, match=rf"^{p}:{CHUNK + 12}: not JSON"):
        list(it)
    assert len(list(read_steps(p, max_steps=5).steps)) == 5  # never reaches the broken line
    # a back-end runs on the first steps before the stream reaches the broken line
    from linesam.backends import create
    from linesam.evaluation.experiment import context_of
    from linesam.evaluation.runner import run_backend

    done = []
    with pytest.raises(InputError, match=rf"^{p}:{CHUNK + 12}:"):
        run_backend(create("dr", {}, context_of(scen)), scen.steps,
                    lambda st, est, dt: done.append(st.index))
    assert done == list(range(CHUNK + 10))


def test_steps_truth_on_some_steps_names_the_line(tmp_path, steps_lines):
    from linesam.datasets.steps_file import read_steps

    recs = json.loads(json.dumps(steps_lines))
    recs[4].pop("truth")
    for ln in recs[4]["lines"]:
        ln.pop("z_map", None), ln.pop("R_map", None)
    p = tmp_path / "s.jsonl"
    _write_steps(p, recs)
    with pytest.raises(InputError, match=rf"^{p}:5: field 'truth': given on some steps only"):
        list(read_steps(p).steps)


# ---- TOML --------------------------------------------------------------------------------------

@pytest.mark.parametrize("text", ["seed = " + "9" * 5000, "[arena]\nseed = " + "1" * 4301])
def test_toml_huge_integer_regression(tmp_path, capsys, text):
    c = tmp_path / "c.toml"
    c.write_text(text + "\n")
    _one_line_error(capsys, main(["run", "--config", str(c), "--out", str(tmp_path / "o"),
                                  "--quiet"]), f"{c}:", "4300 digits")
    assert not (tmp_path / "o").exists()


def test_config_numbers_without_range_are_bounded():
    """A field without a declared Range is still bounded by MAGNITUDE; one with a Range only by
    its Range (``_coerce`` is what ``from_mapping`` applies to each field)."""
    from typing import Annotated

    from linesam.config import MAGNITUDE, Range, _coerce
    from linesam.errors import ConfigError

    assert _coerce("s.x", float, 1e12) == 1e12 and _coerce("s.n", int, -10**15) == -10**15
    assert _coerce("s.seed", Annotated[int, Range(0, 2**63 - 1)], 2**62) == 2**62
    for tp, v in ((float, 1e300), (float, -1e16), (int, 10**30), (int, -(10**16))):
        with pytest.raises(ConfigError, match="^s.x = .* beyond the largest configuration "
                           + re.escape(f"magnitude {MAGNITUDE:g}")):
            _coerce("s.x", tp, v)


@given(st.integers(1, 40), st.data())
def test_scan_cov_missing_field_names_match_the_triangle(d, data):
    from linesam.factors.graph_io import _tri_name

    iu = np.triu_indices(d)
    i = data.draw(st.integers(0, len(iu[0]) - 1))
    assert _tri_name(d, i) == f"c_{iu[0][i] + 1}_{iu[1][i] + 1}"
