"""Ctrl-C on `run`, `sweep` (local and Dask executors), `marina` and `attention`: exit 130
within 0.5 s of SIGINT, with no process of the command alive at exit, and nothing partial left
in --out.

Each case starts the real command in a subprocess, waits until it is in the middle of its work
(a first result file, or for the marina the sonar simulation under way), records the command's
descendants, sends SIGINT and times the exit. The marina case needs navigation logs:
``$LINESAM_TEST_MARINA`` (any folder of marina logs), the dataset cache or
``shared/datasets/stpere-marina`` (``conftest.marina_logs_folder``); without them it is skipped.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

from conftest import marina_logs_folder
from linesam.evaluation.sweep import check_run

#: the budget from SIGINT to the command's exit [s]
BUDGET_S = 0.5

SWEEP_TOML = """
[arena.path]
steps = 40
[sweep]
seeds = "0-5"
backends = ["kf"]
[sweep.grid]
"conditions.heavy_noise.clutter_rate" = [0.0, 5.0]
"""


def _started(out: Path) -> bool:
    return any(out.glob("runs/seed-*.json")) or any(out.glob("points/*/runs/seed-*.json"))


def _simulating(out: Path) -> bool:
    return any(out.glob("._040825_1735_IS.log.*"))


def interrupt(args: list[str], out: Path, ready=_started, timeout: float = 300.0
              ) -> tuple[int, float, list[psutil.Process], str]:
    """Run ``linesam ARGS --out OUT``, SIGINT it once ``ready(out)``; the exit status, the
    seconds from SIGINT to exit, the descendants it had then, and its stderr."""
    cmd = [sys.executable, "-m", "linesam", *args, "--out", str(out), "--quiet"]
    # a shell's background job inherits SIGINT ignored; give the child the default disposition
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1", MARK: str(out)},
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        t0 = time.monotonic()
        while not ready(out) and p.poll() is None and time.monotonic() - t0 < timeout:
            time.sleep(0.01)
        assert p.poll() is None, f"finished before the interrupt: {p.communicate()[1]}"
        assert ready(out), "did not get under way in time"
        kids = psutil.Process(p.pid).children(recursive=True)
        assert p.pid in _marked(str(out)), "the environment mark is not seen: no check"
        t = time.monotonic()
        p.send_signal(signal.SIGINT)
        rc = p.wait(timeout=30)
        took = time.monotonic() - t
    finally:
        if p.poll() is None:
            p.kill()
    return rc, took, kids, p.stderr.read()


#: an environment variable every process the command starts inherits (any start method)
MARK = "LINESAM_TEST_INTERRUPT"


def _marked(value: str) -> list[int]:
    """The live processes whose environment has ``MARK=value``: the command's descendants,
    also those it started after the interrupt (a relaunched resource tracker) or whose
    parent died (re-parented)."""
    found = []
    for proc in psutil.process_iter():
        try:
            if (proc.environ().get(MARK) == value
                    and proc.status() != psutil.STATUS_ZOMBIE):
                found.append(proc.pid)
        except psutil.Error:
            pass
    return found


def _alive(procs: list[psutil.Process]) -> list[int]:
    out = []
    for k in procs:
        try:
            if k.is_running() and k.status() != psutil.STATUS_ZOMBIE:
                out.append(k.pid)
        except psutil.NoSuchProcess:
            pass
    return out


def _check(rc: int, took: float, kids: list[psutil.Process], err: str, out: Path,
           workers: bool) -> None:
    alive = _alive(kids) + _marked(str(out))  # at once: the command has exited
    print(f"SIGINT -> exit {took:.3f} s, {len(kids)} descendants, alive {alive}")
    assert rc == 130, err
    assert took < BUDGET_S, (took, err)
    assert not alive, (alive, err)
    assert not workers or kids, "no worker processes: the case does not test the pool"
    assert "Traceback" not in err, err
    left = [p for p in out.rglob(".*")] if out.exists() else []
    assert not left, left  # no temporary file, no lock
    if workers:  # the complete seed files stay (the interrupt came after the first), intact
        files = sorted(out.glob("runs/seed-*.json")) + sorted(out.glob("points/*/runs/*.json"))
        assert files, err
        for f in files:
            doc = json.loads(f.read_text())
            assert check_run(f, doc["config_digest"], doc["seed"])[0] is not None, f


def test_ctrl_c_run(tmp_path):
    out = tmp_path / "o"
    res = interrupt(["run", "--seeds", "0-7", "--steps", "30", "--backends", "kf,phd",
                     "--jobs", "2"], out)
    _check(*res, out, workers=True)
    assert "runs complete; the same command resumes" in res[3]
    # it does: the kept seed files are reused, not recomputed
    from linesam.cli import main

    kept = {f: f.stat().st_mtime_ns for f in out.glob("runs/seed-*.json")}
    assert main(["run", "--seeds", "0-7", "--steps", "30", "--backends", "kf,phd", "--jobs",
                 "1", "--out", str(out), "--quiet"]) == 0
    assert {f: f.stat().st_mtime_ns for f in kept} == kept
    assert len(list(out.glob("runs/seed-*.json"))) == 8


def test_ctrl_c_sweep(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(SWEEP_TOML)
    out = tmp_path / "o"
    res = interrupt(["sweep", "--config", str(cfg), "--jobs", "2"], out)
    _check(*res, out, workers=True)


def test_ctrl_c_attention(tmp_path):
    out = tmp_path / "o"
    res = interrupt(["attention", "--seeds", "0-5", "--steps", "40", "--policies", "salience",
                     "--jobs", "2"], out)
    _check(*res, out, workers=True)


def test_ctrl_c_marina(tmp_path):
    nav = marina_logs_folder()
    if not (nav / "_040825_1735_DGPS.log").exists():
        pytest.skip(f"no marina navigation logs in {nav} (set LINESAM_TEST_MARINA)")
    out = tmp_path / "m"
    res = interrupt(["marina", "--simulate-sonar", "--nav", str(nav), "--backends", "dr",
                     "--max-steps", "20"], out, ready=_simulating)
    _check(*res, out, workers=False)
    assert not out.exists()  # created by the run, interrupted: removed with the partial log


def test_ctrl_c_sweep_dask(tmp_path):
    """The local Dask cluster: its worker processes (started by in-process nannies) are
    killed, the resource tracker stopped, and no log line of Dask's is printed."""
    pytest.importorskip("distributed")
    cfg = tmp_path / "s.toml"
    cfg.write_text(SWEEP_TOML)
    out = tmp_path / "o"
    res = interrupt(["sweep", "--config", str(cfg), "--executor", "dask", "--jobs", "2"], out)
    _check(*res, out, workers=True)
    lines = res[3].splitlines()
    assert len(lines) == 2 and lines[0].endswith(" of 12 runs complete; the same command "
                                                 "resumes"), res[3]  # nothing of Dask's



def test_a_failed_task_on_the_local_dask_cluster_leaves_no_worker():
    """A task's error aborts the Dask executor: the local cluster's workers are killed and
    reaped, and closing it after takes well under Dask's own 4 s wait for a busy worker."""
    pytest.importorskip("distributed")
    import operator

    from linesam.evaluation.executor import DaskExecutor

    before = {p.pid for p in psutil.Process().children(recursive=True)}
    ex = DaskExecutor(jobs=2)
    try:
        assert len(psutil.Process().children(recursive=True)) > len(before)  # workers up
        with pytest.raises(ZeroDivisionError):
            list(ex.map_unordered(operator.truediv, [(0, (1, 1)), (1, (1, 0))]))
    finally:
        t = time.monotonic()
        ex.close()
        took = time.monotonic() - t
    left = [p for p in psutil.Process().children(recursive=True)
            if p.pid not in before and p.status() != psutil.STATUS_ZOMBIE]
    print(f"close after the abort: {took:.3f} s")
    assert not left, left
    assert took < 2.0, took


def test_a_failed_task_on_the_local_dask_cluster_prints_nothing_of_dasks(capfd):
    """The task's exception reaches the caller (linesam's one-line error); the worker does not
    print Dask's own "Compute Failed" traceback to the shared stderr beside it."""
    pytest.importorskip("distributed")
    import operator

    from linesam.evaluation.executor import DaskExecutor

    ex = DaskExecutor(jobs=1)
    try:
        with pytest.raises(ZeroDivisionError):
            list(ex.map_unordered(operator.truediv, [(0, (1, 0))]))
    finally:
        ex.close()
    err = capfd.readouterr().err
    assert "Compute Failed" not in err and "Traceback" not in err, err


def test_two_local_dask_clusters_side_by_side_print_nothing_of_dasks(capfd):
    """Two runs on one machine (e.g. CI beside a clean-clone check): the second local cluster's
    scheduler takes its own free local HTTP port instead of Dask's default 8787, so neither
    prints Dask's "Port 8787 is already in use" warning into the run's stderr; closing the first
    leaves the second working (the shared resource tracker is stopped only by the last)."""
    pytest.importorskip("distributed")
    import operator
    import warnings

    from linesam.evaluation.executor import DaskExecutor

    opened = []
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            a = DaskExecutor(jobs=1)
            opened.append(a)
            b = DaskExecutor(jobs=1)
            opened.append(b)
            ports = [ex.client.scheduler_info()["services"].get("dashboard") for ex in (a, b)]
            opened.remove(a)
            a.close()
            assert list(b.map_unordered(operator.add, [(0, (1, 2))])) == [(0, 3)]
        finally:
            for ex in opened:
                ex.close()
    said = [str(w.message) for w in caught] + [capfd.readouterr().err]
    assert not any("already in use" in s for s in said), said
    assert 8787 not in ports and ports[0] != ports[1], ports
