"""The --out hygiene of the commands whose output is not a run folder: ``solve-graph`` and
``compare`` (a folder), ``marina-walls`` (a JSON file and a figure) and ``import-bag`` (a
step-stream file). For each: a second invocation into the output of one under way exits 2 with
one line naming the first (pid, command) and touches nothing; a failure half-way leaves
nothing the run created (its new folders neither) and puts back what it replaced; a file of
the user's beside the output survives."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from conftest import synthetic_marina_folder
from linesam.cli import main
from linesam.errors import LinesamError
from linesam.io import lock_path

RUN = ["run", "--steps", "2", "--backends", "kf", "--jobs", "1", "--quiet"]
COMMANDS = ["solve-graph", "compare", "marina-walls", "import-bag"]
#: the writer each command calls last (module, name): the failure is injected there
LAST_WRITE = {"solve-graph": ("linesam.report.graph", "write_json"),
              "compare": ("linesam.report.compare", "write_json"),
              "marina-walls": ("linesam.report.marina", "write_json"),
              "import-bag": ("linesam.io", "write_text")}


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict:
    """What the commands read, made once: a graph file, two run folders, a bag, a mission."""
    from test_validation import GRAPH

    d = tmp_path_factory.mktemp("inputs")
    (d / "g.txt").write_text(GRAPH)
    for name, steps in (("a", "2"), ("b", "3")):
        assert main([*RUN[:2], steps, *RUN[3:], "--seeds", "0-1", "--out", str(d / name)]) == 0
    return {"dir": d}


def _case(command: str, inputs: dict, where: Path) -> tuple[list[str], Path, bool, list[Path]]:
    """``command``'s arguments but --out, its --out under ``where``, whether that is a file,
    and the files a successful run writes."""
    d = inputs["dir"]
    if command == "solve-graph":
        out = where / "o"
        return ["solve-graph", str(d / "g.txt")], out, False, [out / "solve.json"]
    if command == "compare":
        out = where / "o"
        return ["compare", str(d / "a"), str(d / "b"), "--quiet"], out, False, [
            out / "compare.json", out / "report.md"]
    if command == "marina-walls":
        out, fig = where / "walls.json", where / "walls.png"
        return ["marina-walls", "--nav", str(synthetic_marina_folder()), "--figure",
                str(fig)], out, True, [out, fig]
    bag = d / "bag"
    if not bag.exists():
        pytest.importorskip("rosbags")
        from test_rosbag import write_bag

        write_bag(bag, False, False, duration=10.0)
    out = where / "s.jsonl"
    return ["import-bag", str(bag), "--odom", "/odom", "--truth", "/ground_truth",
            "--quiet"], out, True, [out]


def _holder(lock: Path) -> dict | None:
    try:
        return json.loads(lock.read_text()) or None
    except (OSError, ValueError):
        return None


@pytest.mark.parametrize("command", COMMANDS)
def test_a_second_run_into_the_same_output_exits_2_naming_the_first(tmp_path, capsys, inputs,
                                                                    command):
    argv, out, is_file, made = _case(command, inputs, tmp_path / "w")
    lock = lock_path(out.absolute(), is_file)
    first = subprocess.Popen([sys.executable, "-m", "linesam", *argv, "--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        t0 = time.monotonic()
        while _holder(lock) is None and first.poll() is None and time.monotonic() - t0 < 120:
            time.sleep(0.002)
        assert first.poll() is None, first.communicate()[1]
        os.kill(first.pid, signal.SIGSTOP)  # held mid-run while the second one tries
        # kill() returns before the child has stopped (a write of its own may still land in
        # the output after the listing below): wait until it has
        os.waitpid(first.pid, os.WUNTRACED)
        try:
            listing = {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")}
            code = main([*argv, "--out", str(out)])
            err = capsys.readouterr().err
            assert {p: p.stat().st_mtime_ns for p in tmp_path.rglob("*")} == listing
        finally:
            os.kill(first.pid, signal.SIGCONT)
        assert code == 2 and err.count("\n") == 1, err
        assert err.startswith(f"linesam: error: {out} is in use by another linesam run (pid "
                              f"{first.pid}, `linesam {command} "), err
        assert err.rstrip().endswith("wait for it to finish or give another --out"), err
    finally:
        rc = first.wait(timeout=300)
    assert rc == 0, first.stderr.read()
    assert not lock.exists() and all(f.is_file() for f in made)
    # the lock is free again: the same command now runs
    assert main([*argv, "--out", str(out)]) == 0


def _fail_after_writing(monkeypatch, command: str) -> None:
    """The command's last write happens, then the command fails."""
    import importlib

    module, name = LAST_WRITE[command]
    mod = importlib.import_module(module)
    real = getattr(mod, name)

    def write_then_fail(*args, **kwargs):
        real(*args, **kwargs)
        raise LinesamError("the disk is full")

    monkeypatch.setattr(mod, name, write_then_fail)


@pytest.mark.parametrize("command", COMMANDS)
def test_a_failed_run_leaves_nothing_it_created_and_restores_what_it_replaced(
        tmp_path, capsys, monkeypatch, inputs, command):
    # into folders it creates: all gone again
    argv, out, _, made = _case(command, inputs, tmp_path / "new" / "deeper")
    _fail_after_writing(monkeypatch, command)
    assert main([*argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err == "linesam: error: the disk is full\n", err
    assert not (tmp_path / "new").exists()
    # into a folder with a file of the user's and the outputs of an earlier run
    monkeypatch.undo()
    argv, out, _, made = _case(command, inputs, tmp_path / "mine")
    assert main([*argv, "--out", str(out)]) == 0
    notes = tmp_path / "mine" / "notes.txt"
    notes.write_text("mine\n")
    for f in made:
        f.write_text(f"earlier {f.name}\n")  # an earlier run's, recognisable
    before = {p: p.read_bytes() for p in (tmp_path / "mine").rglob("*") if p.is_file()}
    _fail_after_writing(monkeypatch, command)
    capsys.readouterr()
    assert main([*argv, "--out", str(out)]) == 2
    assert capsys.readouterr().err == "linesam: error: the disk is full\n"
    after = {p: p.read_bytes() for p in (tmp_path / "mine").rglob("*") if p.is_file()}
    assert after == before  # nothing new, nothing replaced, no temporary file, no lock


@pytest.mark.parametrize("command", ["marina-walls", "import-bag"])
def test_an_output_file_that_is_a_folder_is_one_line(tmp_path, capsys, inputs, command):
    argv, _, _, _ = _case(command, inputs, tmp_path)
    folder = tmp_path / "afolder"
    folder.mkdir()
    assert main([*argv, "--out", str(folder)]) == 2
    err = capsys.readouterr().err
    assert err == f"linesam: error: {folder} is a folder; give the file to write\n", err
    assert not any(folder.iterdir()) and [p.name for p in tmp_path.iterdir()] == ["afolder"]


def test_a_refused_second_file_releases_the_first(tmp_path, capsys):
    """Two outputs, the second held by another run: refused, the first's lock released and
    the folder it made for it removed."""
    from linesam.io import output_files

    fig = tmp_path / "figs" / "walls.png"
    with output_files([fig], "linesam marina-walls --figure x"):
        assert main(["marina-walls", "--nav", str(synthetic_marina_folder()), "--out",
                     str(tmp_path / "new" / "walls.json"), "--figure", str(fig)]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"linesam: error: {fig} is in use by another linesam run (pid "
                              f"{os.getpid()}, `linesam marina-walls --figure x`"), err
        assert sorted(p.name for p in tmp_path.rglob("*")) == [".walls.png.linesam.lock",
                                                                "figs"]
    assert [p.name for p in tmp_path.rglob("*")] == ["figs"]  # made by the holder, not removed


def test_compare_never_writes_into_a_compared_folder(tmp_path, capsys, inputs):
    a, b = inputs["dir"] / "a", inputs["dir"] / "b"
    before = {p: p.read_bytes() for p in a.rglob("*") if p.is_file()}
    assert main(["compare", str(a), str(b), "--out", str(a)]) == 2
    err = capsys.readouterr().err
    assert err == f"linesam: error: --out {a} is one of the compared folders; give another\n"
    assert {p: p.read_bytes() for p in a.rglob("*") if p.is_file()} == before
