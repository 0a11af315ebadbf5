"""Results that cannot be mixed: sealed seed files verified on resume, one run per --out, an
aggregate only over its own configuration, and --out clean-up that removes only what the run
created."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from linesam.cli import main
from linesam.errors import LinesamError
from linesam.evaluation.executor import SerialExecutor
from linesam.evaluation.experiment import ExperimentConfig
from linesam.evaluation.sweep import SEAL, RunTask, check_run, execute, run_path, sealed
from linesam.io import LOCK_NAME, output_run

# --- execute() with a cheap stand-in for a run ------------------------------------------------

DIGEST = "d" * 16


def fake_run(cfg: dict, backends: list[str], seed: int) -> dict:
    """A deterministic stand-in for a seed's run (the shape of a results document)."""
    return {"seed": seed, "config_digest": cfg["digest"],
            "conditions": {"c": {"backends": {b: {"summary": {"ate": 0.5 + seed, "found": 3}}
                                              for b in backends}}},
            "timing": {"c": {"kf": {"step_time_s": [0.001, 0.002]}}}}


def _tasks(folder: Path, seeds=(0, 1, 2), digest: str = DIGEST) -> list[RunTask]:
    return [RunTask(run_path(folder, s), digest, {"digest": digest}, ("kf",), s) for s in seeds]


def _execute(tasks: list[RunTask]) -> dict[str, int]:
    return execute(tasks, SerialExecutor(), quiet=True, fn=fake_run)


def _edit(path: Path, change) -> None:
    doc = json.loads(path.read_text())
    change(doc)
    path.write_text(json.dumps(doc, indent=1) + "\n")


def _set_ate(doc, value):
    doc["conditions"]["c"]["backends"]["kf"]["summary"]["ate"] = value


MUTATIONS = {
    "edited number": lambda d: _set_ate(d, 166.58),
    "removed key": lambda d: d["conditions"]["c"]["backends"]["kf"]["summary"].pop("found"),
    "string value": lambda d: _set_ate(d, "0.5"),
    "other digest, resealed": lambda d: d.update(sealed({**d, "config_digest": "e" * 16})),
    "other seed, resealed": lambda d: d.update(sealed({**d, "seed": 7})),
    "no seal": lambda d: d.pop(SEAL),
}
WHY = {"edited number": "does not match its content hash",
       "removed key": "does not match its content hash",
       "string value": "does not match its content hash",
       "other digest, resealed": "was made with another configuration (digest eeee",
       "other seed, resealed": "holds seed 7, not 0",
       "no seal": f"has no {SEAL}"}


def test_a_sealed_file_is_reused_and_its_seal_is_the_last_key(tmp_path, capsys):
    tasks = _tasks(tmp_path)
    assert _execute(tasks) == {"total": 3, "skipped": 0, "computed": 3}
    text = tasks[0].path.read_text()
    assert list(json.loads(text))[-1] == SEAL
    doc, why = check_run(tasks[0].path, DIGEST, 0)
    assert why is None and doc == fake_run({"digest": DIGEST}, ["kf"], 0)
    assert _execute(tasks) == {"total": 3, "skipped": 3, "computed": 0}
    assert capsys.readouterr().err == ""
    # whitespace is not content: a re-indented file is still intact
    tasks[1].path.write_text(json.dumps(json.loads(tasks[1].path.read_text())))
    assert _execute(tasks)["skipped"] == 3


@pytest.mark.parametrize("case", list(MUTATIONS))
def test_a_mutated_seed_file_is_recomputed_with_one_warning(tmp_path, capsys, case):
    tasks = _tasks(tmp_path)
    _execute(tasks)
    good = tasks[0].path.read_text()
    _edit(tasks[0].path, MUTATIONS[case])
    assert _execute(tasks) == {"total": 3, "skipped": 2, "computed": 1}
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"linesam: warning: {tasks[0].path} "), err
    assert WHY[case] in err and err.rstrip().endswith("; recomputing"), err
    assert tasks[0].path.read_text() == good  # recomputed, not trusted


@pytest.mark.parametrize("content", [b"", b'{"seed": 0, "config_', b"[]", b"\xff\xfe",
                                     b'{"seed": NaN, "content_sha256": "x"}', b"[" * 100_000])
def test_a_damaged_seed_file_is_recomputed(tmp_path, capsys, content):
    tasks = _tasks(tmp_path, seeds=(0,))
    tmp_path.mkdir(exist_ok=True)
    tasks[0].path.write_bytes(content)
    assert _execute(tasks)["computed"] == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "recomputing" in err and "Traceback" not in err
    assert check_run(tasks[0].path, DIGEST, 0)[1] is None


# --- the same through the resume path, mutated at random --------------------------------------

def _mutate(doc: dict, data) -> dict | None:
    """``doc`` changed at one random place (``None``: the file is cut instead)."""
    kind = data.draw(st.sampled_from(["number", "string", "remove", "add", "digest", "seed",
                                      "seal", "truncate", "same"]))
    if kind == "truncate":
        return None
    d = json.loads(json.dumps(doc))
    if kind in ("digest", "seed", "seal"):
        key = {"digest": "config_digest", "seed": "seed", "seal": SEAL}[kind]
        d[key] = data.draw(st.one_of(st.integers(), st.text(max_size=20), st.none()))
        return d
    if kind == "same":
        return d
    # a random leaf or dict of the nested document
    node, path = d, []
    while isinstance(node, dict) and node and data.draw(st.booleans()):
        k = data.draw(st.sampled_from(sorted(node)))
        if not isinstance(node[k], dict):
            break
        path.append(k)
        node = node[k]
    keys = sorted(node)
    k = data.draw(st.sampled_from(keys))
    if kind == "remove":
        node.pop(k)
    elif kind == "add":
        node[data.draw(st.text(min_size=1, max_size=5))] = data.draw(st.integers())
    elif kind == "number":
        node[k] = data.draw(st.one_of(st.integers(-10**6, 10**6),
                                      st.floats(allow_nan=False, allow_infinity=False)))
    else:
        node[k] = data.draw(st.text(max_size=10))
    return d


def _resume_property(tmp_path: Path, data) -> None:
    folder = tmp_path / f"r{time.monotonic_ns()}"
    tasks = _tasks(folder, seeds=(0, 1))
    _execute(tasks)
    original = tasks[0].path.read_text()
    doc = json.loads(original)
    mutated = _mutate(doc, data)
    if mutated is None:
        cut = data.draw(st.integers(0, len(original) - 2))
        tasks[0].path.write_text(original[:cut])
    else:
        tasks[0].path.write_text(json.dumps(mutated, indent=data.draw(st.sampled_from([None, 1]))))
    # changed as JSON (0.0 for 0 and true for 1 are changes, though Python's == says not)
    changed = mutated is None or (json.dumps(mutated, sort_keys=True)
                                  != json.dumps(doc, sort_keys=True))
    counts = execute(tasks, SerialExecutor(), quiet=True, fn=fake_run)
    assert counts["computed"] == (1 if changed else 0), (mutated, counts)
    if changed:
        assert tasks[0].path.read_text() == original
    assert check_run(tasks[0].path, DIGEST, 0)[0] == fake_run({"digest": DIGEST}, ["kf"], 0)


@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_resume_never_trusts_a_mutated_file_fast(tmp_path, data, capsys):
    _resume_property(tmp_path, data)


@pytest.mark.slow
@settings(max_examples=1000, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_resume_never_trusts_a_mutated_file(tmp_path, data, capsys):
    _resume_property(tmp_path, data)


# --- through the command line -----------------------------------------------------------------

RUN = ["run", "--steps", "2", "--backends", "kf", "--jobs", "1", "--quiet"]


def _digest(steps: int) -> str:
    return ExperimentConfig.from_mapping({"arena": {"path": {"steps": steps}}}).digest(["kf"])


@pytest.mark.parametrize("case", ["edited number", "removed key", "string value"])
def test_cli_resume_recomputes_an_edited_seed_file(tmp_path, capsys, case):
    out = tmp_path / "o"
    assert main([*RUN, "--seeds", "0-1", "--out", str(out)]) == 0
    agg = json.loads((out / "aggregate.json").read_text())
    seed0 = out / "runs" / "seed-0000.json"
    before = json.loads(seed0.read_text())
    summary = before["conditions"]["low_noise"]["backends"]["kf"]["summary"]

    def change(d):
        s = d["conditions"]["low_noise"]["backends"]["kf"]["summary"]
        if case == "edited number":
            s["final_found"] = 166
        elif case == "removed key":
            s.pop("final_found")
        else:
            s["final_found"] = str(summary["final_found"])

    _edit(seed0, change)
    capsys.readouterr()
    assert main([*RUN, "--seeds", "0-1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "does not match its content hash" in err, err
    after = json.loads(seed0.read_text())
    assert {k: v for k, v in after.items() if k not in ("timing", SEAL)} == {
        k: v for k, v in before.items() if k not in ("timing", SEAL)}
    agg2 = json.loads((out / "aggregate.json").read_text())
    key = agg2["conditions"]["low_noise"]["kf"]["final_found"]
    assert key == agg["conditions"]["low_noise"]["kf"]["final_found"]


def test_cli_sequential_other_config_aggregates_only_its_own_digest(tmp_path, capsys):
    out = tmp_path / "o"
    a, b = _digest(2), _digest(3)
    assert main([*RUN, "--seeds", "0-2", "--out", str(out)]) == 0
    capsys.readouterr()
    assert main([*RUN[:1], "--steps", "3", *RUN[3:], "--seeds", "0-1", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert err.count("another configuration") == 2 and err.count("\n") == 2, err
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["config_digest"] == b and agg["seeds"] == [0, 1]
    digests = {f.name: json.loads(f.read_text())["config_digest"]
               for f in sorted((out / "runs").iterdir())}
    assert digests == {"seed-0000.json": b, "seed-0001.json": b, "seed-0002.json": a}
    # back to the first configuration: seeds 0 and 1 recomputed, seed 2 reused
    seed2 = (out / "runs" / "seed-0002.json").stat().st_mtime_ns
    assert main([*RUN, "--seeds", "0-2", "--out", str(out)]) == 0
    assert capsys.readouterr().err.count("another configuration") == 2
    assert (out / "runs" / "seed-0002.json").stat().st_mtime_ns == seed2
    assert json.loads((out / "aggregate.json").read_text())["config_digest"] == a


def _popen(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "linesam", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"},
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def test_cli_two_configs_concurrently_the_second_gets_the_lock_error(tmp_path, capsys):
    out = tmp_path / "o"
    first = _popen(["run", "--seeds", "0-3", "--steps", "40", "--backends", "kf", "--jobs", "1",
                    "--out", str(out), "--quiet"])
    try:
        t0 = time.monotonic()
        while not (out / LOCK_NAME).exists() and time.monotonic() - t0 < 120:
            time.sleep(0.02)
        assert first.poll() is None, first.communicate()
        code = main([*RUN[:1], "--steps", "3", *RUN[3:], "--seeds", "0-1", "--out", str(out)])
        err = capsys.readouterr().err
        assert code == 2 and err.count("\n") == 1, err
        assert err.startswith(f"linesam: error: {out} is in use by another linesam run (pid "
                              f"{first.pid}, `linesam run --seeds 0-3 --steps 40"), err
        assert " started 20" in err and " UTC)" in err and "Traceback" not in err
    finally:
        rc = first.wait(timeout=300)
    assert rc == 0, first.communicate()
    assert not (out / LOCK_NAME).exists()
    agg = json.loads((out / "aggregate.json").read_text())
    assert agg["config_digest"] == _digest(40) and agg["n_seeds"] == 4
    for f in (out / "runs").iterdir():  # nothing of the refused run's configuration
        assert json.loads(f.read_text())["config_digest"] == _digest(40)


def test_a_held_lock_is_refused_and_a_stale_one_taken_over(tmp_path, capsys):
    out = tmp_path / "o"
    with output_run(out, "linesam sweep --config x.toml"):
        assert main([*RUN, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert f"(pid {os.getpid()}, `linesam sweep --config x.toml`, started " in err, err
        assert err.count("\n") == 1
        assert [p.name for p in out.iterdir()] == [LOCK_NAME]  # the refused run wrote nothing
    assert not any(out.iterdir())  # the holder's lock went with it
    # a lock file left by a dead process: taken over with a note, removed after the run
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    (out / LOCK_NAME).write_text(json.dumps({"pid": int(dead), "command": "linesam run",
                                             "started": "2026-01-01 00:00:00 UTC"}))
    assert main([*RUN, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"taking over the stale lock of pid {dead}" in err, err
    assert not (out / LOCK_NAME).exists() and (out / "results.json").exists()


def test_user_files_that_look_temporary_are_never_touched(tmp_path):
    out = tmp_path / "o"
    (out / "runs").mkdir(parents=True)
    mine = [out / "runs" / ".seed-0000.json.abc", out / ".report.md.x", out / ".probe-1"]
    for p in mine:
        p.write_text("mine\n")
    assert main([*RUN, "--seeds", "0-1", "--out", str(out)]) == 0
    for p in mine:
        assert p.read_text() == "mine\n"
    assert not [p for p in out.rglob(".*") if p not in mine]  # no temporary file left


def test_a_failed_run_removes_what_it_created_and_nothing_else(tmp_path, monkeypatch, capsys):
    import linesam.report.outputs as outputs

    def broken(*args, **kwargs):
        raise LinesamError("the report failed")

    monkeypatch.setattr(outputs, "write_report", broken)
    out = tmp_path / "new" / "o"
    assert main([*RUN, "--out", str(out)]) == 2
    assert "the report failed" in capsys.readouterr().err
    assert not (tmp_path / "new").exists()  # created by the run, empty again: removed
    # into a folder that exists, with a file of the user's and one of an earlier run
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep\n")
    (out / "results.json").write_text("{}\n")
    assert main([*RUN, "--out", str(out)]) == 2
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt", "results.json"]
    # many seeds, failing after the runs: everything goes, the complete seed files too (the
    # error says so, in its one line) ...
    seeds = tmp_path / "seeds"
    capsys.readouterr()
    assert main([*RUN, "--seeds", "0-1", "--out", str(seeds)]) == 2
    err = capsys.readouterr().err
    assert err == ("linesam: error: the report failed; removed the 2 complete result files it "
                   "wrote with the rest (--keep-runs keeps them for the same command to "
                   "resume)\n"), err
    assert not seeds.exists()
    # ... unless --keep-runs: then they stay, and the same command resumes from them
    assert main([*RUN, "--seeds", "0-1", "--keep-runs", "--out", str(seeds)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.endswith("; kept the 2 complete result files it wrote "
                                                 "(--keep-runs): the same command resumes "
                                                 "from them\n"), err
    assert sorted(p.relative_to(seeds).as_posix() for p in seeds.rglob("*")) == [
        "runs", "runs/seed-0000.json", "runs/seed-0001.json"]
    monkeypatch.undo()
    assert main([*RUN, "--seeds", "0-1", "--out", str(seeds)]) == 0
    assert capsys.readouterr().err == ""  # both reused, no warning


def test_a_failed_run_puts_back_the_files_it_replaced(tmp_path, monkeypatch, capsys):
    """A second run into a finished run's folder that fails half-way leaves the first run's
    files as they were (content and all), and removes the ones only it wrote."""
    import linesam.report.outputs as outputs

    out = tmp_path / "o"
    assert main([*RUN, "--seeds", "0-1", "--out", str(out)]) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    (out / "runs" / "seed-0001.json").unlink()  # recomputed by the next run

    def broken(*args, **kwargs):
        raise LinesamError("the report failed")

    monkeypatch.setattr(outputs, "write_report", broken)
    # another configuration: every seed file and aggregate.json is replaced, then it fails
    assert main([*RUN[:1], "--steps", "3", *RUN[3:], "--seeds", "0-1", "--out", str(out)]) == 2
    assert "the report failed" in capsys.readouterr().err
    after = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    del before[out / "runs" / "seed-0001.json"]
    assert after == before  # seed 0 and aggregate.json back as they were; seed 1 removed
    assert not [p for p in out.rglob(".*")]  # no copy of an old content left behind


def test_a_failed_marina_run_removes_its_simulated_sonar_log(tmp_path, monkeypatch, capsys):
    import linesam.evaluation.marina as marina
    from test_validation import write_mission

    nav = write_mission(tmp_path / "nav")
    seen = {}

    def fail(logs, is_path, *args, **kwargs):
        seen["size"] = Path(is_path).stat().st_size
        raise LinesamError("front-end failed")

    monkeypatch.setattr(marina, "build_scenario", fail)
    out = tmp_path / "m"
    assert main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr",
                 "--out", str(out), "--quiet"]) == 2
    assert seen["size"] > 0  # it was simulated, then removed with the folder
    assert not out.exists()
    # a sonar log linesam did not write is never overwritten
    out.mkdir()
    real = out / "_040825_1735_IS.log"
    real.write_text("% recorded\n1 2 3\n")
    assert main(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr",
                 "--out", str(out), "--quiet"]) == 2
    assert "did not simulate" in capsys.readouterr().err
    assert real.read_text() == "% recorded\n1 2 3\n"


def test_the_stream_default_back_ends_are_as_documented():
    """`linesam run --dataset steps:FILE` without --backends: every registered back-end when
    the steps carry true poses, only the pose-estimating ones otherwise (as `--help` and the
    README say)."""
    import dataclasses

    from linesam.backends import available, pose_backends
    from linesam.cli import build_parser
    from linesam.datasets.registry import dataset_info
    from linesam.evaluation.runs import stream_backends

    info, source = dataset_info("arena")
    scen = info.load(source, 0, 3)
    assert stream_backends(scen, None, "x") == list(available())
    blind = dataclasses.replace(scen, steps=[dataclasses.replace(s, true_pose=None)
                                             for s in scen.steps])
    assert stream_backends(blind, None, "x") == list(pose_backends())
    assert set(pose_backends()) < set(available())  # the two defaults differ
    run = build_parser()._subparsers._group_actions[0].choices["run"]
    help_text = " ".join(run.format_help().split())
    assert ("on any other dataset: every registered back-end, only the pose-estimating ones "
            "when its steps have no true pose") in help_text
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    assert ("by default every registered back-end, only the\npose-estimating ones when the "
            "file has no true poses") in readme
