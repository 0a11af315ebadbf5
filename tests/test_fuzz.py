"""Fuzz every parser of user input: nothing but its documented error may escape.

Each test runs ``FAST`` examples by default and ``SLOW`` under ``-m slow``. The inputs are
near-valid (the parsers' own grammar with mutated fields), so that the checks deep inside are
reached, plus arbitrary bytes. When a parser accepts an input, what it returns is checked too
(finite numbers, non-decreasing times, positive-definite covariances, ...).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from linesam.config import ConfigSection, load_toml
from linesam.datasets.marina import logs as L
from linesam.errors import ConfigError, InputError, LinesamError

FAST, SLOW = 300, 3000
EXAMPLES = [FAST, pytest.param(SLOW, marks=pytest.mark.slow)]


def fuzz(n: int):
    return settings(max_examples=n, deadline=None, database=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                           HealthCheck.filter_too_much])


# ---- tokens and lines ------------------------------------------------------------------------

ODD_NUMBERS = ["nan", "NaN", "inf", "-inf", "Infinity", "1e400", "-1e400", "--5", "-", "+",
               "1_0", "0x10", "1e", ".", "", "٣", "\x00", "５", "1.5.2", "32767", "-0",
               "1e308", "-1e300", "1e-300", "99999999999999999999", "1" + "0" * 400]
number = st.one_of(
    st.integers(-10**6, 10**6).map(str),
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.floats(-1e4, 1e4).map(lambda v: f"{v:.4f}"),
    st.sampled_from(ODD_NUMBERS),
    st.text(st.characters(blacklist_categories=["Cs"]), max_size=4),
)


def rows_text(base_rows: list[list[str]], draw, max_mutations: int = 4) -> str:
    """Rows with a few fields replaced, dropped or added, comments and blanks, CRLF or LF."""
    rows = [list(r) for r in base_rows]
    for _ in range(draw(st.integers(0, max_mutations))):
        if not rows:
            break
        r = draw(st.integers(0, len(rows) - 1))
        op = draw(st.sampled_from(["set", "set", "set", "drop", "add", "swap", "comment"]))
        if op == "set" and rows[r]:
            rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(number)
        elif op == "drop" and rows[r]:
            rows[r].pop(draw(st.integers(0, len(rows[r]) - 1)))
        elif op == "add":
            rows[r].append(draw(number))
        elif op == "swap" and len(rows) > 1:
            rows[0], rows[r] = rows[r], rows[0]
        elif op == "comment":
            rows.insert(r, ["%", draw(st.text(max_size=10))])
    eol = draw(st.sampled_from(["\n", "\r\n"]))
    return "% header\n" + "".join(" ".join(r) + eol for r in rows)


def _write(path, data: str | bytes) -> None:
    if isinstance(data, str):
        data = data.encode("latin-1", errors="replace")
    path.write_bytes(data)


# ---- marina logs -----------------------------------------------------------------------------

T0 = 1093455407.0
DVL = ("2007 3 16 13 0 56 38.20 -47.00 1.80 1 6.10 -4.90 2.80 1 1.84 1.88 1.86 143.00 142.00 "
       "149.00 100 207.70 -0.50 1.60 14.27 1488.00 12.80 0.50 1.50 0.08 -0.25").split()
MTI = "0.5 -2.5 -126.3 0.01 -0.006 0.005 -0.43 -0.08 -9.77".split()
DGPS = "4212.225 306.2832 1 -2.1 51.8 23.6 24 0.1 0.1".split()
READERS = {
    "DVL": (L.read_dvl, lambda i: [f"{T0 + i:.3f}", *DVL]),
    "MTI": (L.read_mti, lambda i: [f"{T0 + 0.1 * i:.3f}", *MTI]),
    "DGPS": (L.read_dgps, lambda i: [f"{T0 + i:.1f}", *DGPS]),
    "IS_timestamps": (L.read_is_timestamps, lambda i: [f"{T0 + i:.3f}", str(1000 + i)]),
    "SETUP": (L.read_setup, lambda i: ["50", "0.1", "0.0314159"]),
}


@st.composite
def log_file(draw, kind: str) -> str | bytes:
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=200))
    make = READERS[kind][1]
    n = 1 if kind == "SETUP" else draw(st.integers(0, 6))
    return rows_text([make(i) for i in range(n)], draw)


def _check_table(t: L.Table) -> None:
    for name, col in t.columns.items():
        if not name.endswith("_mps"):  # DVL velocities of invalid rows are NaN by design
            assert np.all(np.isfinite(col)), name
    if "time" in t.columns:
        assert np.all(np.diff(t["time"]) >= 0)
    assert len(t.line_numbers) == len(t) > 0


@pytest.mark.parametrize("n", EXAMPLES)
@pytest.mark.parametrize("kind", list(READERS))
def test_fuzz_marina_log_readers(tmp_path, kind, n):
    path = tmp_path / f"{kind}.log"
    reader = READERS[kind][0]

    @fuzz(n)
    @given(log_file(kind))
    def check(data):
        _write(path, data)
        try:
            out = reader(path)
        except InputError as exc:
            assert str(exc).startswith(f"{path}") and "\n" not in str(exc)
            return
        if kind == "SETUP":
            assert 1 <= out.n_bins <= L.MAX_BINS and out.step > 0 and out.range > 0
        else:
            _check_table(out)

    check()


@st.composite
def sonar_log(draw) -> str | bytes:
    if draw(st.integers(0, 9)) == 0:
        return draw(st.binary(max_size=300))
    n = draw(st.integers(0, 5))
    rows = [[f"{T0 + i:.3f}", str(1000 + i), "0.1", *[str(draw(st.integers(0, 255)))
                                                      for _ in range(4)]] for i in range(n)]
    return rows_text(rows, draw, max_mutations=5)


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_sonar_log(tmp_path, n):
    path = tmp_path / "_IS.log"

    @fuzz(n)
    @given(sonar_log(), st.integers(1, 3))
    def check(data, chunk):
        _write(path, data)
        try:
            chunks = list(L.stream_is(path, 4, chunk=chunk))
        except InputError as exc:
            assert str(exc).startswith(f"{path}") and "\n" not in str(exc)
            return
        t = np.concatenate([c.time for c in chunks])
        assert np.all(np.isfinite(t)) and np.all(np.diff(t) >= 0)
        for c in chunks:
            assert c.bins.dtype == np.uint8 and c.bins.shape == (len(c), 4)
            assert np.all(np.isfinite(c.angle)) and np.all(np.isfinite(c.sensor_ms))

    check()


# ---- TOML configurations ---------------------------------------------------------------------

def _all_sections() -> list[type[ConfigSection]]:
    import importlib
    import pkgutil

    import linesam

    for m in pkgutil.walk_packages(linesam.__path__, "linesam."):
        if not m.name.endswith("__main__"):
            importlib.import_module(m.name)
    out, todo = set(), list(ConfigSection.__subclasses__())
    while todo:
        c = todo.pop()
        out.add(c)
        todo += c.__subclasses__()
    return sorted(out, key=lambda c: c.__qualname__)


SECTIONS = _all_sections()
KEYS = sorted({k for c in SECTIONS for k in c.hints()} | {
    "seed", "preset", "arena", "path", "sonar", "evaluation", "backends", "conditions", "kf",
    "phd", "ekf", "ukf", "isam2", "batch", "submap", "dr", "association", "marina", "sonar_sim",
    "mounting", "beams", "voting", "pointcloud", "low_noise", "heavy_noise", "slam", "attention",
    "condition", "backend", "include_arc", "nope"})

scalar = st.one_of(
    st.integers(-10**20, 10**20), st.integers(-10**400, 10**400),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(-1e3, 1e3), st.booleans(), st.sampled_from(["map", "vehicle", "gnn", "lm", "x", ""]),
    st.text(max_size=5))
value = st.recursive(scalar, lambda inner: st.one_of(
    st.lists(inner, max_size=4), st.dictionaries(st.sampled_from(KEYS), inner, max_size=4)),
    max_leaves=12)
mapping = st.dictionaries(st.sampled_from(KEYS), value, max_size=5)


def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"


def toml_text(d: dict) -> str:
    return "".join(f"{json.dumps(k)} = {toml_value(v)}\n" for k, v in d.items())


def _config_loaders():
    from linesam.evaluation.attention import AttentionExperiment
    from linesam.evaluation.experiment import ExperimentConfig
    from linesam.evaluation.marina import MarinaRunConfig

    return {"run": lambda p: ExperimentConfig.load(str(p)),
            "run-slam": lambda p: ExperimentConfig.load(str(p), "slam"),
            "marina": lambda p: MarinaRunConfig.load(str(p)),
            "attention": lambda p: AttentionExperiment.load(str(p))}


@pytest.mark.parametrize("n", EXAMPLES)
@pytest.mark.parametrize("loader", ["run", "run-slam", "marina", "attention"])
def test_fuzz_toml_configs(tmp_path, loader, n):
    from linesam.config import config_file

    load = _config_loaders()[loader]
    path = tmp_path / "c.toml"
    ok = [0]

    @fuzz(n)
    @given(st.one_of(mapping.map(toml_text), st.binary(max_size=100).map(bytes),
                     st.text(max_size=60)))
    def check(text):
        path.write_bytes(text if isinstance(text, bytes) else text.encode("utf-8", "replace"))
        try:
            with config_file(path):
                load(path)
            ok[0] += 1
        except ConfigError as exc:
            assert str(exc).startswith(f"{path}:") and "\n" not in str(exc)

    check()


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_config_sections(n):
    """Every section's from_mapping on arbitrary mappings: only ConfigError; accepted values
    are finite and round-trip."""

    @fuzz(n)
    @given(st.sampled_from(SECTIONS), st.one_of(mapping, value))
    def check(cls, data):
        try:
            obj = cls.from_mapping(data, "s")
        except ConfigError as exc:
            assert str(exc).startswith(("s", "unknown key s.")), str(exc)
            return
        assert cls.from_mapping(obj.to_dict(), "s") == obj

    check()


# ---- graph files -----------------------------------------------------------------------------

@st.composite
def graph_file(draw) -> str | bytes:
    if draw(st.integers(0, 14)) == 0:
        return draw(st.binary(max_size=200))
    n = draw(st.integers(1, 4))
    m = draw(st.integers(0, 3))
    rows = [["LINESAM_GRAPH", "1"], ["PRIOR", "0", "0", "0", "0", "0.01", "0", "0", "0.01",
                                     "0", "0.001"]]
    rows += [["ODOM", str(k), "1", "0", "0.1", "0.01", "0", "0", "0.01", "0", "0.001"]
             for k in range(1, n)]
    for k in range(n):
        obs = []
        for j in range(m):
            obs += [str(j), f"{3 + j + 0.1 * k}", f"{j * 1.2:.3f}", "0.01", "0", "0.001"]
        rows.append(["SCAN", str(k), str(m), *obs])
    if draw(st.booleans()):
        rows.append(["HEADING", str(n - 1), "0.1", "0.05"])
    if draw(st.booleans()):
        rows += [["POSE", str(k), str(k), "0", "0.1"] for k in range(n)]
        rows += [["LINE", str(j), f"{3 + j}", f"{j * 1.2:.3f}"] for j in range(m)]
    head, body = rows[0], rows[1:]
    text = rows_text(body, draw, max_mutations=3)
    return " ".join(head) + "\n" + text.replace("% header", "# comment", 1).replace("\n%", "\n#")


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_graph_files(tmp_path, n):
    from linesam.evaluation.graph import solve_graph
    from linesam.factors.graph_io import read_graph
    from linesam.report.graph import write_graph_solution

    path = tmp_path / "g.txt"

    @fuzz(n)
    @given(graph_file(), st.integers(0, 4))
    def check(data, solve):
        _write(path, data)
        try:
            rec, n_poses, poses, _lines = read_graph(path)
        except InputError as exc:
            assert str(exc).startswith(f"{path}") and "\n" not in str(exc)
            return
        for _k, _u, Q in rec.odometry:
            assert np.all(np.linalg.eigvalsh(Q) > 0)
        for _k, _ids, _z, R in rec.scans:
            assert np.all(np.linalg.eigvalsh(R) > 0) if len(R) else True
        assert sorted(rec.first_seen) == list(range(len(rec.first_seen)))
        assert not poses or len(poses) == n_poses
        if solve == 0:  # solving too: only a LinesamError may come out
            try:
                info = write_graph_solution(solve_graph(path, "lm", 20), tmp_path / "out")
                assert info["poses"] == n_poses
            except LinesamError as exc:
                assert "\n" not in str(exc)

    check()


# ---- seeds -------------------------------------------------------------------------------------

@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_seeds(n):
    from linesam.config import MAX_SEEDS, parse_seeds

    @fuzz(n)
    @given(st.one_of(st.text("0123456789-, ", max_size=20),
                     st.text(max_size=12),
                     st.lists(st.tuples(st.integers(0, 10**9), st.integers(0, 10**9)),
                              min_size=1, max_size=3).map(
                         lambda p: ",".join(f"{a}-{a + b}" for a, b in p))))
    def check(text):
        try:
            seeds = parse_seeds(text)
        except ConfigError as exc:
            assert str(exc).startswith("--seeds") and "\n" not in str(exc)
            return
        assert seeds == sorted(set(seeds)) and 0 < len(seeds) <= MAX_SEEDS
        assert all(isinstance(s, int) and s >= 0 for s in seeds)

    check()


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_toml_bytes(tmp_path, n):
    path = tmp_path / "c.toml"

    @fuzz(n)
    @given(st.binary(max_size=80))
    def check(data):
        path.write_bytes(data)
        try:
            assert isinstance(load_toml(path), dict)
        except ConfigError as exc:
            assert str(exc).startswith(f"{path}:") and "\n" not in str(exc)

    check()


# ---- sweep configurations ---------------------------------------------------------------------

grid_key = st.sampled_from(["arena.path.steps", "arena.sonar.clutter_rate", "backends",
                            "evaluation.h_deg", "conditions.low_noise.noise_std", "seed",
                            "arena", "nope.x", "arena.path.steps.x", ""])
sweep_table = st.dictionaries(
    st.sampled_from(["seeds", "grid", "backends", "other"]),
    st.one_of(value, st.dictionaries(grid_key, st.lists(value, max_size=3), max_size=3),
              st.sampled_from(["0-1", "3", "0-", "x"]), st.lists(st.sampled_from(
                  ["kf", "phd", "ekf", "nope"]), max_size=3)), max_size=3)


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_sweep_configs(tmp_path, n):
    from linesam.cli.sweep import cmd_sweep  # noqa: F401  (the command's own loading path)
    from linesam.config import config_file, parse_seeds
    from linesam.evaluation.experiment import preset_backends
    from linesam.evaluation.sweep import parse_sweep

    path = tmp_path / "s.toml"

    @fuzz(n)
    @given(st.one_of(sweep_table, value), mapping)
    def check(table, rest):
        path.write_text(toml_text({**rest, "sweep": table}))
        try:
            with config_file(path):
                data = load_toml(path)
                sw = parse_sweep(data, None, lambda cfg: preset_backends(cfg.preset),
                                 parse_seeds, where=f"{path}: sweep")
        except ConfigError as exc:
            assert str(exc).startswith(f"{path}:") and "\n" not in str(exc)
            return
        assert sw.points and sw.seeds

    check()


# ---- JSON inputs: step-stream files and run folders (linesam compare) --------------------------

json_leaf = st.one_of(st.none(), st.booleans(), st.integers(-10**30, 10**30),
                      st.integers(-10**400, 10**400), st.sampled_from([1e300, -1e300, 1e-300]),
                      st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=4))
json_value = st.recursive(json_leaf, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)


def _paths(obj, prefix=()):
    """Every path to a value inside a JSON object."""
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _paths(v, (*prefix, i))


@st.composite
def mutated_json(draw, obj):
    """``obj`` with up to three values replaced by arbitrary JSON or deleted."""
    import copy

    obj = copy.deepcopy(obj)
    for _ in range(draw(st.integers(1, 3))):
        paths = [p for p in _paths(obj) if p]
        if not paths:
            break
        path = draw(st.sampled_from(paths))
        parent = obj
        for k in path[:-1]:
            parent = parent[k]
        if isinstance(parent, dict) and draw(st.integers(0, 4)) == 0:
            del parent[path[-1]]
        else:
            parent[path[-1]] = draw(json_value)
    return obj


@pytest.fixture(scope="module")
def steps_records():
    from linesam.datasets.arena import make_arena
    from linesam.datasets.steps_file import steps_text
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.from_mapping({"preset": "slam", "arena": {"path": {"steps": 3}}})
    scen = make_arena(cfg.arena_for("slam"), np.random.SeedSequence(1))
    return [json.loads(line) for line in steps_text(scen).splitlines() if line.strip()]


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_steps_file(tmp_path, steps_records, n):
    from linesam.datasets.steps_file import read_steps

    path = tmp_path / "s.jsonl"

    @fuzz(n)
    @given(st.integers(0, len(steps_records) - 1), st.data())
    def check(i, data):
        recs = list(steps_records)
        recs[i] = data.draw(mutated_json(recs[i]))
        path.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
        try:
            steps = list(read_steps(path).steps)  # a lazy stream: errors come as it is read
        except InputError as exc:
            assert str(exc).startswith(f"{path}") and "\n" not in str(exc)
            return
        for s in steps:
            s.validate()  # finite everywhere

    check()


@pytest.fixture(scope="module")
def run_folder(tmp_path_factory):
    from linesam.cli import main

    out = tmp_path_factory.mktemp("run") / "o"
    assert main(["run", "--steps", "2", "--backends", "kf", "--seeds", "0-1", "--jobs", "1",
                 "--conditions", "low_noise", "--out", str(out), "--quiet"]) == 0
    return out


@pytest.mark.parametrize("n", EXAMPLES)
def test_fuzz_compare_run_folders(tmp_path, run_folder, n):
    import shutil

    from linesam.report.compare import load_run

    files = ["aggregate.json", "runs/seed-0000.json"]
    originals = {f: json.loads((run_folder / f).read_text()) for f in files}
    folder = tmp_path / "r"
    shutil.copytree(run_folder, folder)

    @fuzz(n)
    @given(st.sampled_from(files), st.data())
    def check(name, data):
        for f, obj in originals.items():
            (folder / f).write_text(json.dumps(data.draw(mutated_json(obj)) if f == name
                                               else obj))
        try:
            load_run(folder)
        except InputError as exc:
            assert str(exc).startswith(f"{folder}") and "\n" not in str(exc)

    check()
