"""The replacement Bayes-tree destructor (linesam.bayes_tree_patch): in use where it applies, does
not walk the tree on an iSAM2 update, frees every clique when iSAM2 goes, and changes no
estimate."""

import ctypes
import json
import os
import shutil
import subprocess
import sys
import textwrap
import threading

import gtsam
import numpy as np
import pytest

from linesam import bayes_tree_patch as patch

lib = patch._libgtsam()
known = lib is not None and patch.sha256_of(lib) in patch.KNOWN_LIBGTSAM
needs_patch = pytest.mark.skipif(
    patch._library is None,
    reason="the patch is not loaded (another gtsam build, not built, or switched off)")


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


@pytest.mark.skipif(not known or shutil.which("c++") is None
                    or os.environ.get(patch.ENV, "1").lower() in patch._OFF,
                    reason="not the gtsam wheel the patch was written for, no C++ compiler, or "
                           "switched off")
def test_active_on_the_known_wheel():
    """With a compiler at install and the known wheel, the patch must be built and in use."""
    assert patch._built_library() is not None, "the native part was not built"
    assert patch.status() == "active"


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
    """When iSAM2 itself goes, its tree's destructor frees every clique (one per pose here),
    iteratively: destroying a 5,000-pose chain in a thread with a 128 KiB stack does not
    overflow it (a recursive destructor crashed there, even at 256 KiB with 20,000 poses)."""
    isam = [_chain(5000, landmarks=1)]
    before = patch.counters()
    old = threading.stack_size(128 * 1024)
    try:
        worker = threading.Thread(target=isam.clear)
        worker.start()
        worker.join()
    finally:
        threading.stack_size(old)
    after = patch.counters()
    freed = after["frees"] - before["frees"]
    assert freed == after["visits"] - before["visits"]
    assert freed >= 5000 * 0.9, freed


class _Mallinfo2(ctypes.Structure):
    _fields_ = [(name, ctypes.c_size_t) for name in (
        "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
        "fordblks", "keepcost")]


def _heap_in_use() -> int:
    libc = ctypes.CDLL(None)
    libc.mallinfo2.restype = _Mallinfo2
    info = libc.mallinfo2()
    return info.uordblks + info.hblkhd


@pytest.mark.skipif(not hasattr(ctypes.CDLL(None), "mallinfo2"), reason="glibc < 2.33")
def test_isam2_memory_is_returned():
    """glibc's own count of heap in use, independent of the patch's counters: building and
    destroying a 400-pose iSAM2 five times leaves (almost) nothing behind."""
    base = _heap_in_use()
    isam = _chain(400)
    footprint = _heap_in_use() - base
    del isam
    for _ in range(4):
        del_me = _chain(400)
        del del_me
    assert footprint > 1_000_000
    assert _heap_in_use() - base < 0.1 * footprint, (_heap_in_use() - base, footprint)


@pytest.fixture
def fresh_loader(monkeypatch):
    """The loader as before its first call (restored afterwards), gtsam not yet imported."""
    monkeypatch.delenv(patch.ENV, raising=False)
    monkeypatch.setattr(patch, "_library", None)
    monkeypatch.setattr(patch, "_reason", patch._reason)
    monkeypatch.setattr(patch, "_gtsam_imported", lambda: False)
    return monkeypatch


def test_library_that_fails_to_load_is_reported(tmp_path, fresh_loader):
    """A built library that cannot be loaded (wrong glibc, noexec mount) leaves linesam usable."""
    junk = tmp_path / "bayes_tree_destructor.so"
    junk.write_bytes(b"not an ELF file")
    fresh_loader.setattr(patch, "_built_library", lambda: junk)
    if lib is not None and known:
        patch.load()
        assert patch._library is None
        assert patch._reason.startswith("bayes_tree_destructor.so did not load")


_RUN = textwrap.dedent("""
    import json
    import sys
    import numpy as np
    from linesam import bayes_tree_patch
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


def test_gtsam_imported_first_is_reported():
    env = {k: v for k, v in os.environ.items() if k != patch.ENV}
    out = subprocess.run(
        [sys.executable, "-c", "import gtsam, linesam.bayes_tree_patch as p; print(p.status())"],
        capture_output=True, text=True, check=True, env=env)
    assert out.stdout.strip() == "inactive: gtsam was imported before linesam"
    assert "import linesam first" in out.stderr


def test_unknown_libgtsam_is_not_patched(tmp_path, fresh_loader):
    """The gate: a libgtsam whose SHA-256 is not known keeps GTSAM's destructor."""
    fake = tmp_path / "libgtsam-0.so.4.3.0"
    fake.write_bytes(b"not the wheel")
    fresh_loader.setattr(patch, "_libgtsam", lambda: fake)
    fresh_loader.setattr(patch, "_built_library", lambda: tmp_path / "built.so")
    patch.load()
    assert patch._library is None
    assert patch._reason.startswith("unknown libgtsam build")
