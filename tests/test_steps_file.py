"""The step-stream file format: round trip, every back-end runs on it, one-line errors."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.backends import available
from linesam.cli import main
from linesam.datasets.arena import make_arena
from linesam.datasets.steps_file import read_steps, steps_text
from linesam.errors import InputError
from linesam.evaluation.experiment import ExperimentConfig, run_condition

CFG = ExperimentConfig.from_mapping({"preset": "slam", "arena": {"path": {"steps": 12}}})


@pytest.fixture(scope="module")
def arena_file(tmp_path_factory):
    scen = make_arena(CFG.arena_for("slam"), np.random.SeedSequence(4))
    scen.name = "slam"
    p = tmp_path_factory.mktemp("s") / "arena.jsonl"
    p.write_text(steps_text(scen))
    return scen, p


def _strip(summary):
    return {k: v for k, v in summary.items() if "time" not in k}


def test_round_trip_gives_the_same_numbers_on_every_backend(arena_file):
    scen, path = arena_file
    back = read_steps(path)
    assert len(back.steps) == 12 and len(back.truth.landmarks) == len(scen.truth.landmarks)
    a = run_condition(scen, list(available()), CFG)
    b = run_condition(back, list(available()), CFG)
    for name in available():
        assert _strip(a.backends[name].summary) == _strip(b.backends[name].summary), name
        assert np.array_equal(a.backends[name].estimates[-1].map.lines,
                              b.backends[name].estimates[-1].map.lines)


def test_cli_runs_steps_file_without_truth(arena_file, tmp_path, capsys):
    _, path = arena_file
    lines = path.read_text().splitlines()
    recs = [json.loads(x) for x in lines]
    recs[0].pop("landmarks")
    for r in recs[1:]:
        r.pop("truth")
        for ln in r["lines"]:
            ln.pop("z_map"), ln.pop("R_map"), ln.pop("truth_id", None)
    p = tmp_path / "nt.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    code = main(["run", "--dataset", f"steps:{p}", "--backends", "kf", "--out",
                 str(tmp_path / "x"), "--quiet"])
    assert code == 2 and "needs the true pose" in capsys.readouterr().err
    out = tmp_path / "o"
    assert main(["run", "--dataset", f"steps:{p}", "--backends", "ekf,isam2", "--out",
                 str(out), "--quiet"]) == 0
    res = json.loads((out / "results.json").read_text())
    ekf = res["conditions"]["steps"]["backends"]["ekf"]
    assert ekf["summary"]["final_lines"] > 0 and "ate_pos_m" not in ekf["summary"]
    assert (out / "report.md").exists() and (out / "traj_steps_ekf.tum").exists()


BAD = [
    ('{"format": "x", "version": 1}', 1, "format"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0}\n{"t": 0.5}', 3, "odom"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 1}\n{"t": 0.5, "odom": {}}', 3, "'t'"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0, "lines": [{"z": [1, 0], '
     '"R": [[1, 0], [0, -1]]}]}\n', 2, "lines[0].R"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0, "lines": [{"z": [1, 0], '
     '"R": [[1, 2], [0, 1]]}]}\n', 2, "not symmetric"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0, "lines": [{"z": [-1, 0], '
     '"R": [[1, 0], [0, 1]]}]}\n', 2, "rho must be >= 0"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0}\n{"t": 1, "odom": {"delta": '
     '[0, 0, NaN], "cov": [[1,0,0],[0,1,0],[0,0,1]]}}', 3, "odom.delta"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0, "speed": 3}\n', 2, "speed"),
    ('{"format": "linesam-steps", "version": 1}\n{"t": 0\n', 2, "not JSON"),
]


@pytest.mark.parametrize(("text", "line", "what"), BAD)
def test_bad_input_is_one_line_with_file_line_field(tmp_path, capsys, text, line, what):
    p = tmp_path / "bad.jsonl"
    p.write_text(text)
    code = main(["run", "--dataset", f"steps:{p}", "--out", str(tmp_path / "o"), "--quiet"])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1, err
    assert f"{p}:{line}:" in err and what in err, err
    assert not (tmp_path / "o").exists()  # validated before any output


@given(st.binary(max_size=300) | st.text(max_size=300).map(str.encode))
def test_fuzz_only_input_error_escapes(data):
    import tempfile
    from pathlib import Path

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "f.jsonl"
        p.write_bytes(b'{"format": "linesam-steps", "version": 1}\n' + data)
        try:
            read_steps(p)
        except InputError:
            pass


# ---- the fast path (msgspec, vectorised) against the per-line path ----------------------------

from test_fuzz import fuzz, mutated_json  # noqa: E402

TOKENS = ["NaN", "-Infinity", "1e400", "1" + "0" * 5000, "-0", "true", "null", "1.0e-400",
          "12345678901234567890", "9007199254740993", '"1.5"', "[]", "{}", "1e300", "0",
          "-1", "3", "99"]


@pytest.fixture(scope="module", params=["truth", "no truth"])
def records(request):
    """A 20-step arena file; "no truth": without true poses, and map-frame lines on a few
    lines only (steps with and without ``z_map``)."""
    cfg = ExperimentConfig.from_mapping({"preset": "slam", "arena": {"path": {"steps": 20}}})
    scen = make_arena(cfg.arena_for("slam"), np.random.SeedSequence(7))
    recs = [json.loads(x) for x in steps_text(scen).splitlines()]
    if request.param == "no truth":
        for k, r in enumerate(recs[1:]):
            r.pop("truth")
            for j, ln in enumerate(r["lines"]):
                if (k + j) % 3:
                    ln.pop("z_map"), ln.pop("R_map")
    return recs


def _outcome(path, fast: bool):
    """(error message or None, the steps yielded before it) of a pass over ``path``."""
    from linesam.datasets.steps_file import _read

    got = []
    try:
        _, it = _read(path, None, fast=fast)
        for s in it:
            got.append(s)
    except InputError as exc:
        return str(exc), got
    return None, got


def _bits(a):
    return None if a is None else (np.asarray(a).dtype.str, np.shape(a), np.asarray(a).tobytes())


def _step_bits(s):
    m = s.measurements
    o = s.odometry
    return (s.index, repr(s.time), None if o is None else (_bits(o.delta), _bits(o.cov)),
            tuple(_bits(x) for x in (m.z_vehicle, m.R_vehicle, m.segments_vehicle, m.z_map,
                                     m.R_map, m.truth_id, m.R_joint)),
            s.view, _bits(s.true_pose), s.heading)


def _same_outcome(path):
    fast, slow = _outcome(path, True), _outcome(path, False)
    assert fast[0] == slow[0]
    assert [_step_bits(s) for s in fast[1]] == [_step_bits(s) for s in slow[1]]
    return fast


@pytest.mark.parametrize("n", [200, pytest.param(3000, marks=pytest.mark.slow)])
def test_fast_path_matches_the_per_line_path(tmp_path, records, monkeypatch, n):
    """Mutated files (arbitrary JSON values, deleted keys, raw tokens json reads and msgspec
    refuses or reads alike, repeated keys): the same error, or the same steps bit for bit,
    over several chunks of several batches."""
    from linesam.datasets import steps_file

    monkeypatch.setattr(steps_file, "CHUNK", 6)
    monkeypatch.setattr(steps_file, "FIRST_CHUNK", 4)
    monkeypatch.setattr(steps_file, "_BATCH", 4)  # chunks of two batches
    p = tmp_path / "s.jsonl"

    @fuzz(n)
    @given(st.data())
    def check(data):
        recs = json.loads(json.dumps(records))
        raw: dict[int, str] = {}
        for _ in range(data.draw(st.integers(0, 3))):
            i = data.draw(st.integers(1, len(recs) - 1))
            kind = data.draw(st.sampled_from(["json", "token", "repeat"]))
            if kind == "json":
                recs[i] = data.draw(mutated_json(recs[i]))
                raw.pop(i, None)
            elif kind == "token" and isinstance(recs[i], dict):
                path = data.draw(st.sampled_from(
                    [q for q in _leaf_paths(recs[i]) if q]))
                parent = recs[i]
                for k in path[:-1]:
                    parent = parent[k]
                parent[path[-1]] = "@TOKEN@"
                raw[i] = json.dumps(recs[i]).replace(
                    '"@TOKEN@"', data.draw(st.sampled_from(TOKENS)), 1)
            elif isinstance(recs[i], dict) and recs[i]:
                key = data.draw(st.sampled_from(sorted(recs[i])))
                raw[i] = json.dumps(recs[i])[:-1] + f', "{key}": ' \
                    + data.draw(st.sampled_from(TOKENS)) + "}"
        lines = [raw.get(i, json.dumps(r)) for i, r in enumerate(recs)]
        p.write_text("\n".join(lines) + "\n")
        _same_outcome(p)

    check()


def _leaf_paths(obj, prefix=()):
    yield prefix
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaf_paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield from _leaf_paths(v, (*prefix, i))


@pytest.mark.parametrize(("edit", "error"), [
    (lambda r: r[1].__setitem__("odom", None), None),  # the first step's odometry: ignored
    (lambda r: r[1].__setitem__("odom", {"delta": [1, 2]}), None),
    (lambda r: r[3].__setitem__("view", None), None),
    (lambda r: r[3].__setitem__("truth_id", 1), "unknown key"),
    (lambda r: r[4]["lines"][0].pop("R_map"), "lines[0].R_map"),
    (lambda r: r[5].__setitem__("t", r[4]["t"]), "time must increase"),
    (lambda r: r[5].__setitem__("odom", None), "missing"),
    (lambda r: r[6]["lines"][0].__setitem__("truth_id", 0), "truth_id"),
    (lambda r: r[7].__setitem__("truth", None), "truth"),
    (lambda r: r[8].__setitem__("truth", [1e7, 0, 0]), "truth"),
    (lambda r: r[9].__setitem__("lines", []), None),
    # an integer time ends a chunk (read fast), the next chunk's first line goes back in time
    (lambda r: r[16].__setitem__("t", 99), "time must increase (previous step 99.0, this"),
])
def test_fast_path_edge_cases(tmp_path, records, monkeypatch, edit, error):
    from linesam.datasets import steps_file

    monkeypatch.setattr(steps_file, "CHUNK", 6)
    monkeypatch.setattr(steps_file, "FIRST_CHUNK", 4)
    monkeypatch.setattr(steps_file, "_BATCH", 4)  # chunks of two batches
    recs = json.loads(json.dumps(records))
    edit(recs)
    p = tmp_path / "s.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    msg, got = _same_outcome(p)
    if error is None:
        assert msg is None and len(got) == len(recs) - 1
    else:
        assert msg is not None and error in msg, msg


def test_valid_file_takes_the_fast_path(arena_file, monkeypatch):
    """A valid file never reaches the per-line path (its speed is the fast path's)."""
    from linesam.datasets import steps_file

    def refuse(*a, **k):
        raise AssertionError("per-line path used")

    monkeypatch.setattr(steps_file, "_slow_chunk", refuse)
    _, path = arena_file
    assert len(list(read_steps(path).steps)) == 12


def test_map_frame_lines_only_when_every_line_of_the_step_has_one(tmp_path):
    head = {"format": "linesam-steps", "version": 1}
    line = {"z": [2.0, 0.5], "R": [[0.01, 0], [0, 0.001]]}
    mapped = {**line, "z_map": [3.0, 7.0], "R_map": [[0.02, 0], [0, 0.002]]}
    cov = [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.001]]
    recs = [head, {"t": 0, "lines": [mapped, mapped]},
            {"t": 1, "odom": {"delta": [1, 0, 0], "cov": cov}, "lines": [mapped, line]},
            {"t": 2, "odom": {"delta": [1, 0, 0], "cov": cov}, "lines": []}]
    p = tmp_path / "m.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    a, b, c = read_steps(p).steps
    assert np.allclose(a.measurements.z_map, [[3.0, 7.0 - 2 * np.pi]] * 2)
    assert np.allclose(a.measurements.R_map, [[[0.02, 0], [0, 0.002]]] * 2)
    assert b.measurements.z_map is None and b.measurements.R_map is None
    assert len(c.measurements) == 0 and c.measurements.z_map is None
    assert c.odometry is not None and a.odometry is None


def test_bool_under_a_key_with_a_newline_is_one_line(tmp_path):
    """(found by tests/test_fuzz.py: the key went into the message unescaped)"""
    p = tmp_path / "b.jsonl"
    p.write_text('{"format": "linesam-steps", "version": 1}\n{"t": {"\\n": false}}\n')
    with pytest.raises(InputError) as exc:
        list(read_steps(p).steps)
    assert "\n" not in str(exc.value) and "field 't.\\n'" in str(exc.value), str(exc.value)


def test_each_step_has_its_own_view(tmp_path):
    head = {"format": "linesam-steps", "version": 1}
    cov = [[0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.001]]
    fovs = [1.0, 1.0, 2.0, 1.0, None, 3.0]
    recs = [head]
    for k, fov in enumerate(fovs):
        r = {"t": k} | ({"odom": {"delta": [1, 0, 0], "cov": cov}} if k else {})
        if fov is not None:
            r["view"] = {"pan": 0.1 * (k == 5), "fov": fov, "max_range": 20,
                         "max_incidence": 1}
        recs.append(r)
    p = tmp_path / "v.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in recs) + "\n")
    got = [s.view for s in read_steps(p).steps]
    assert [None if v is None else v.fov for v in got] == fovs
    assert got[5].pan == 0.1 and got[0].pan == 0.0 and got[0] is got[1]
