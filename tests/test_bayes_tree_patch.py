"""The replacement Bayes-tree destructor (linesam.bayes_tree_patch): off at ``import linesam``, on
after its self-test where linesam owns the process (the test suite's too: tests/conftest.py),
off with a one-line reason when the self-test fails; it does not walk the tree on an iSAM2
update, frees every clique when iSAM2 goes, and changes no estimate."""

import ctypes
import hashlib
import json
import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import gtsam
import numpy as np
import pytest

from linesam import bayes_tree_patch as patch
from linesam.cli import main

#: SHA-256 of the libgtsam builds the replacement was written for (its offsets read off the
#: disassembly): gtsam 4.3.0, manylinux wheel for CPython 3.11, x86_64
KNOWN_LIBGTSAM = {"9479735e491ccada0d8c06a6bf9ddca3a4851d252b36f013df71a3f1625b82fd"}

lib = patch._libgtsam()
needs_patch = pytest.mark.skipif(
    patch._library is None,
    reason=f"the patch is not on in the test suite ({patch.status()})")
can_patch = pytest.mark.skipif(
    patch._built_library() is None or lib is None
    or os.environ.get(patch.ENV, "").lower() in patch._OFF,
    reason="not built, no libgtsam, or switched off")


def _python(code: str, *, cache: Path, **env: str) -> list[str]:
    """Output lines of ``code`` run in a fresh interpreter with the patch's verdict cache in
    ``cache`` and ``env`` set (``LINESAM_BAYES_TREE_*`` cleared first)."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("LINESAM_BAYES_TREE")}
    out = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True,
                         text=True, check=True, env={**base, "XDG_CACHE_HOME": str(cache), **env})
    return out.stdout.strip().splitlines()


def test_import_linesam_loads_and_hashes_nothing(tmp_path):
    """A plain ``import linesam``: the patch module is not even imported, no file is hashed,
    nothing native is loaded, and ``status()`` says it is not enabled."""
    lines = _python("""
        import hashlib, sys
        hashed = []
        for name in ("sha256", "file_digest", "new"):
            real = getattr(hashlib, name)
            setattr(hashlib, name, lambda *a, real=real, name=name, **k: (hashed.append(name),
                                                                          real(*a, **k))[1])
        import linesam
        print("linesam.bayes_tree_patch" in sys.modules, "gtsam" in sys.modules, hashed)
        import linesam.bayes_tree_patch as p
        maps = open("/proc/self/maps").read()
        print("bayes_tree_destructor" in maps or "libgtsam" in maps)
        print(p.status())
    """, cache=tmp_path)
    assert lines[:2] == ["False False []", "False"]
    assert lines[2].startswith("inactive: not enabled in this process")


@can_patch
def test_on_after_its_self_test_then_cached(tmp_path):
    """enable() before gtsam: active after a self-test in a child process, then from the
    cached verdict (a stat of two files); status() confirms it once gtsam is loaded."""
    code = """
        import time
        import linesam.bayes_tree_patch as p
        t = time.perf_counter()
        print(p.enable("a test"))
        print(time.perf_counter() - t)
        print(p.enable("again"))
        import gtsam
        print(p.status())
    """
    first = _python(code, cache=tmp_path)
    second = _python(code, cache=tmp_path)
    assert first[0].startswith("active (enabled for a test; self-test passed on libgtsam")
    assert first[0] == first[2] and first[3] == "active"
    assert second[0].endswith(", cached verdict)") and second[3] == "active"
    assert float(second[1]) < 0.5 < float(first[1]) + 0.5
    cache = json.loads((tmp_path / "linesam" / patch._CACHE_FILE).read_text())
    (verdict,) = cache.values()
    assert verdict["ok"] and verdict["sha256"] == hashlib.sha256(lib.read_bytes()).hexdigest()


@can_patch
def test_on_in_the_test_suite_on_the_known_wheel():
    """With a compiler at install and the wheel it was written for, the self-test must pass."""
    if hashlib.sha256(lib.read_bytes()).hexdigest() not in KNOWN_LIBGTSAM:
        pytest.skip("not the gtsam wheel the patch was written for")
    assert patch.status() == "active", patch.status()


@can_patch
@pytest.mark.parametrize("offset", ["0x80", "0x70", "0x68"])
def test_wrong_layout_stays_off(tmp_path, offset):
    """The test hook: the native code told to find a clique's children at a wrong offset. The
    self-test's probe rejects the layout, the patch stays off with a one-line reason, and
    GTSAM's destructor runs in this process (nothing of the library is loaded)."""
    lines = _python("""
        import linesam.bayes_tree_patch as p
        print(p.enable("a test"))
        import gtsam
        p._three_pose_isam2(gtsam)
        maps = open("/proc/self/maps").read()
        print(p.status())
        print(p.counters(), "bayes_tree_destructor" in maps)
    """, cache=tmp_path, LINESAM_BAYES_TREE_CHILDREN_OFFSET=offset)
    assert lines[0].startswith("inactive: self-test failed on libgtsam"), lines
    assert f"(children at {offset})" in lines[0]
    assert lines[1] == lines[0] and lines[2] == "None False"


def test_a_crashing_self_test_stays_off(tmp_path, monkeypatch):
    """A self-test that crashes (here a null read in its child) cannot take the caller down:
    the verdict says so in one line, and the crash is cached (it would repeat)."""
    monkeypatch.setattr(patch, "_CHILD_CODE", "import ctypes; ctypes.string_at(0)")
    verdict = patch._self_test(Path("unused.so"), Path("unused"), None)
    assert verdict == {"ok": False, "why": "it crashed (SIGSEGV)", "cache": True}


def test_switched_off_and_too_late(tmp_path):
    """LINESAM_BAYES_TREE_PATCH=0 keeps it off even in the linesam command; after gtsam is
    imported, enable() refuses (the symbol would bind for some call sites only)."""
    off = _python("import linesam.bayes_tree_patch as p; print(p.enable())", cache=tmp_path,
                  LINESAM_BAYES_TREE_PATCH="0")
    late = _python("import gtsam, linesam.bayes_tree_patch as p; print(p.enable()); "
                   "print(p.status())", cache=tmp_path)
    assert off == ["inactive: off (LINESAM_BAYES_TREE_PATCH=0)"]
    assert late[0] == late[1] == ("inactive: gtsam was imported before enable() (its calls of "
                                  "the destructor are bound when it loads)")
    assert not (tmp_path / "linesam").exists()  # no self-test ran


@can_patch
def test_setting_enables_it_at_import(tmp_path):
    lines = _python("import linesam, linesam.bayes_tree_patch as p; print(p.enable())",
                    cache=tmp_path, LINESAM_BAYES_TREE_PATCH="1")
    assert lines[0].startswith("active (enabled for LINESAM_BAYES_TREE_PATCH at import")


def test_command_line_enables_it_only_for_a_command(monkeypatch, tmp_path, capsys):
    """``linesam.cli.main`` enables it after its arguments parsed, before the command runs; not
    for --help or a parse error."""
    calls = []
    monkeypatch.setattr(patch, "enable", lambda reason="": calls.append(reason) or "x")
    for argv in (["--help"], ["run", "--no-such-option"]):
        with pytest.raises(SystemExit):
            main(argv)
    assert calls == []
    assert main(["backends"]) == 0
    assert calls == ["linesam backends"]


@needs_patch
def test_command_and_its_workers_report_it_active(tmp_path):
    """``linesam run`` in its own process, and two local worker processes, each enable it:
    every smoother run's diagnostics say "active"."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LINESAM_BAYES_TREE")}
    out = tmp_path / "o"
    subprocess.run([sys.executable, "-m", "linesam", "run", "--preset", "slam", "--backends",
                    "isam2", "--conditions", "slam", "--steps", "20", "--seeds", "0-1",
                    "--jobs", "2", "--out", str(out), "--quiet"], check=True, env=env)
    for seed in (0, 1):
        run = json.loads((out / "runs" / f"seed-{seed:04d}.json").read_text())
        b = run["conditions"]["slam"]["backends"]["isam2"]
        assert b["summary"]["diag_bayes_tree_destructor"] == "active"


@needs_patch
def test_dask_workers_enable_it():
    """A Dask cluster's worker processes enable it when the executor connects (and the
    status of each is read there, where gtsam is then imported)."""
    distributed = pytest.importorskip("distributed")
    from linesam.evaluation.executor import DaskExecutor

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, \
            distributed.Client(cluster) as client:
        ex = DaskExecutor(scheduler=client)
        got = dict(ex.map_unordered(patch.status, [(0, ()), (1, ())]))
        enabled = client.run(patch.enable)
    assert got == {0: "active", 1: "active"}
    assert len(enabled) == 2 and all(v.startswith("active (enabled for a dask worker")
                                     for v in enabled.values()), enabled


def _chain(n: int, landmarks: int = 3) -> gtsam.ISAM2:
    """iSAM2 on a Pose2 chain of ``n`` poses, each seeing ``landmarks`` points (one update per
    pose)."""
    isam = gtsam.ISAM2()
    odo = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.01])
    br = gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.1])
    pts = [gtsam.Point2(10 * np.cos(a), 10 * np.sin(a)) for a in np.arange(landmarks)]
    for k in range(n):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose = gtsam.Pose2(0.01 * k, 0, 0)
        if k == 0:
            graph.add(gtsam.PriorFactorPose2(k, pose, gtsam.noiseModel.Isotropic.Sigma(3, 1e-3)))
            for j, p in enumerate(pts):
                values.insert(gtsam.symbol("l", j), p)
        else:
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(0.01, 0, 0), odo))
        values.insert(k, pose)
        for j, p in enumerate(pts):
            graph.add(gtsam.BearingRangeFactor2D(k, gtsam.symbol("l", j), pose.bearing(p),
                                                 pose.range(p), br))
        isam.update(graph, values)
    return isam


@needs_patch
def test_update_does_not_walk_the_tree():
    """GTSAM's destructor visits every clique below the re-eliminated top on each update (all of
    them); the replacement only the top's, however long the chain."""
    per_call = {}
    for n in (100, 1500):
        isam = _chain(n)
        before = patch.counters()
        for k in range(n, n + 50):  # 50 more updates on the long tree
            graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(0.01, 0, 0),
                                               gtsam.noiseModel.Isotropic.Sigma(3, 0.05)))
            values.insert(k, gtsam.Pose2(0.01 * k, 0, 0))
            isam.update(graph, values)
        after = patch.counters()
        per_call[n] = (after["visits"] - before["visits"]) / (after["calls"] - before["calls"])
        assert after["frees"] == before["frees"]  # iSAM2 holds every clique: none freed
    assert per_call[1500] <= 3 and per_call[1500] <= per_call[100] + 1, per_call


@needs_patch
def test_every_clique_freed_with_isam2():
    """When iSAM2 itself goes, its tree's destructor frees every clique (GTSAM's count),
    iteratively: destroying a 5,000-pose chain in a thread with a 128 KiB stack does not
    overflow it (a recursive destructor crashed there, even at 256 KiB with 20,000 poses)."""
    isam = [_chain(5000, landmarks=1)]
    cliques = isam[0].size()
    before = patch.counters()
    old = threading.stack_size(128 * 1024)
    try:
        worker = threading.Thread(target=isam.clear)
        worker.start()
        worker.join()
    finally:
        threading.stack_size(old)
    after = patch.counters()
    assert after["frees"] - before["frees"] == after["visits"] - before["visits"] == cliques
    assert cliques >= 5000 * 0.9, cliques


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "mallinfo2"), reason="glibc < 2.33")
def test_isam2_memory_is_returned():
    """glibc's own count of heap in use, independent of the patch's counters: building and
    destroying a 400-pose iSAM2 five times leaves (almost) nothing behind."""
    base = patch._heap_in_use()
    isam = _chain(400)
    footprint = patch._heap_in_use() - base
    del isam
    for _ in range(4):
        del_me = _chain(400)
        del del_me
    assert footprint > 1_000_000
    assert patch._heap_in_use() - base < 0.1 * footprint, (patch._heap_in_use() - base,
                                                           footprint)


def test_library_that_fails_to_load_is_reported(tmp_path, monkeypatch):
    """A built library that cannot be loaded (wrong glibc, noexec mount) leaves linesam usable."""
    junk = tmp_path / "bayes_tree_destructor.so"
    junk.write_bytes(b"not an ELF file")
    monkeypatch.setattr(patch, "_built_library", lambda: junk)
    monkeypatch.setattr(patch, "_verdict", lambda *a: ({"ok": True}, True))
    monkeypatch.setattr(patch, "_mapped_libgtsam", lambda: [])
    monkeypatch.setattr(patch, "_library", None)
    monkeypatch.delitem(sys.modules, "gtsam")
    monkeypatch.delenv(patch.ENV, raising=False)
    if lib is None:
        pytest.skip("no libgtsam")
    assert patch._enable("a test").startswith("inactive: bayes_tree_destructor.so did not load")
    assert patch._library is None


_RUN = textwrap.dedent("""
    import json
    import sys
    from linesam import bayes_tree_patch
    bayes_tree_patch.enable("a test")
    import numpy as np
    from linesam.backends import create
    from linesam.datasets.arena import ArenaConfig, PathConfig, make_arena
    from linesam.evaluation.experiment import context_of
    settings = json.loads(sys.argv[1])
    sc = make_arena(ArenaConfig(path=PathConfig(steps=150, odometry_std=(0.05, 0.05, 2.0))), 3)
    est = create("isam2", settings, context_of(sc))
    poses = []
    for step in sc.steps:
        est.step(step)
        poses.append(est.estimate().pose.tolist())
    r = est.result()
    print(json.dumps({"status": bayes_tree_patch.status(), "poses": poses,
                      "smoothed": np.asarray(r.smoothed_trajectory).tolist(),
                      "cov": np.asarray(r.smoothed_covariances).tolist(),
                      "error": r.diagnostics["final_error"]}))
""")


def _run(env_value: str | None, settings: dict) -> dict:
    env = dict(os.environ)
    env.pop(patch.ENV, None)
    if env_value is not None:
        env[patch.ENV] = env_value
    out = subprocess.run([sys.executable, "-c", _RUN, json.dumps(settings)], env=env,
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


@needs_patch
@pytest.mark.parametrize("settings", [{}, {"fixed_lag_steps": 40}], ids=["full", "fixed_lag"])
def test_estimates_bit_identical_with_and_without(settings):
    """150 arena steps of isam2 (full, and the fixed-lag smoother, whose marginalisation frees
    cliques): online poses, smoothed trajectory, its marginals and the final error are equal to
    the last bit with GTSAM's destructor and with the replacement."""
    with_patch, without = _run(None, settings), _run("0", settings)
    assert with_patch["status"] == "active"
    assert without["status"].startswith("inactive: off")
    for key in ("poses", "smoothed", "cov", "error"):
        assert with_patch[key] == without[key], key


def _without_timing(o):
    """A results.json without what depends on the clock or on the destructor's name."""
    if isinstance(o, dict):
        return {k: _without_timing(v) for k, v in o.items()
                if k != "timing" and "time" not in k and k != "diag_bayes_tree_destructor"}
    if isinstance(o, list):
        return [_without_timing(v) for v in o]
    return o


@pytest.mark.slow
@needs_patch
def test_long_run_bit_identical_with_and_without(tmp_path):
    """5,000 steps of ``--preset slam``'s ``slam`` condition (the curved wall, circle
    landmarks) with isam2 and batch, once with GTSAM's destructor and once with the
    replacement (two processes side by side): every number of results.json but the timings is
    the same."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("LINESAM_BAYES_TREE")}
    runs = {}
    t0 = time.perf_counter()
    for name, setting in (("patch", {}), ("gtsam", {patch.ENV: "0"})):
        runs[name] = subprocess.Popen(
            [sys.executable, "-m", "linesam", "run", "--preset", "slam", "--backends",
             "isam2,batch", "--conditions", "slam", "--steps", "5000", "--seed", "0",
             "--out", str(tmp_path / name), "--quiet"], env={**env, **setting})
    assert all(p.wait() == 0 for p in runs.values())
    print(f"two runs side by side: {time.perf_counter() - t0:.0f} s")
    res = {n: json.loads((tmp_path / n / "results.json").read_text()) for n in runs}
    for name, want in (("patch", "active"), ("gtsam", "inactive: off")):
        for b in res[name]["conditions"]["slam"]["backends"].values():
            assert b["summary"]["diag_bayes_tree_destructor"].startswith(want)
    assert res["patch"]["conditions"]["slam"]["backends"]["isam2"]["summary"][
        "diag_circles"], "no circle landmark in the run"
    assert _without_timing(res["patch"]) == _without_timing(res["gtsam"])
