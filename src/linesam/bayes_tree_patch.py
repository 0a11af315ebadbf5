"""An opt-in replacement for GTSAM's Bayes-tree destructor, which makes full iSAM2's update
independent of the number of poses.

``gtsam::BayesTree``'s destructor (GTSAM PR #1441, to avoid deep recursion) walks every clique
below the tree's roots breadth-first. ``ISAM2::recalculateIncremental`` destroys a temporary tree
of the re-eliminated top after *every* update, and the orphaned subtrees hang below that top, so
each update walks the whole Bayes tree (one clique per arena pose) while freeing none of it
(benchmarks/RESULTS.md; the upstream fix: docs/bayes-tree-upstream.md).
``_native/bayes_tree_destructor.cpp`` (built at install if a C++ compiler is there; optional)
defines the same symbol with the same effect: it frees the same cliques, iteratively, but
descends only into a clique it holds the last reference to. Estimates are bit-identical either
way (tests/test_bayes_tree_patch.py).

Nothing happens at ``import linesam``. :func:`enable` switches it on for the whole process:

* it must run before gtsam is first imported: the library is loaded into the process's global
  symbol scope, and libgtsam's calls of the destructor (through its PLT) bind to the first
  definition in that scope, so it has to be there before libgtsam is loaded;
* first a self-test runs in a child process (``sys.executable``), so that a wrong layout can
  crash only the child: it loads the library with the probe on, imports gtsam, builds a small
  iSAM2 and destroys it, and passes only if libgtsam called the replacement, the probe accepted
  every tree (each vector it reads looks like one, each child names its parent), and, at the
  iSAM2's destruction, the cliques the probe reached and those visited and freed all equal
  GTSAM's own count (``ISAM2.size()``), ``nodes_`` holds every variable and glibc's heap in
  use returns to (within a quarter of the iSAM2's footprint) where it was;
* the verdict is cached per (library build, libgtsam file: path, size, mtime, inode, and the
  children offset) in the user cache directory, so later starts only ``stat`` two files and
  read it back.

Where it is on: the ``linesam`` command (after its arguments parsed), linesam's own worker
processes (:mod:`linesam.evaluation.executor`), the test suite, and any process that calls
:func:`enable` or sets ``LINESAM_BAYES_TREE_PATCH=1`` before ``import linesam``.
``LINESAM_BAYES_TREE_PATCH=0`` (or ``off``, ``false``, ``no``) keeps it off everywhere.
Test hook: ``LINESAM_BAYES_TREE_CHILDREN_OFFSET`` (e.g. ``0x80``) sets the clique's children
offset the native code uses, in the self-test and then in this process. Otherwise GTSAM's
destructor runs: same results, slower in long runs. :func:`status` says which one is in use;
the smoothers report it in their diagnostics.

Once enabled, the symbol also binds for any other library loaded later that calls it:
:func:`status` checks that the libgtsam the process loaded is the file the self-test ran on
(``libgtsam_unstable`` of the same wheel calls it too).
"""

from __future__ import annotations

import importlib.machinery
import importlib.util
import os
import sys
from pathlib import Path

# ctypes, json, subprocess, hashlib and platformdirs are imported where they are used: every
# `linesam` start imports this module, and only enable() (or the self-test) needs them

ENV = "LINESAM_BAYES_TREE_PATCH"
OFFSET_ENV = "LINESAM_BAYES_TREE_CHILDREN_OFFSET"
_CHILD_ENV = "LINESAM_BAYES_TREE_SELF_TEST"  # the self-test's child: what to test (JSON)
_OFF = {"0", "off", "false", "no"}
COUNTERS = ("calls", "visits", "frees", "probe_failures", "probed_cliques", "probed_nodes")
SELF_TEST_TIMEOUT_S = 120.0
_SELF_TEST_VERSION = 1  # part of the cache key: a changed self-test does not reuse old verdicts
_CACHE_FILE = "bayes-tree-self-test.json"
_CHILD_CODE = "from linesam.bayes_tree_patch import _self_test_child; _self_test_child()"
_CRASHES = {"SIGSEGV", "SIGBUS", "SIGILL", "SIGFPE", "SIGABRT"}  # deterministic: cached

_library = None  # the loaded ctypes.CDLL once enabled
_reason = ("not enabled in this process (linesam.bayes_tree_patch.enable(); the linesam "
           "command and its worker processes enable it)")
_enabled: str | None = None  # what enable() returned
_confirmed: str | None = None  # status() once checked in this process


def _built_library() -> Path | None:
    # not a package (no __init__.py), so that module walks do not try to import the library
    here = Path(__file__).resolve().parent / "_native"
    for suffix in importlib.machinery.EXTENSION_SUFFIXES:
        path = here / f"bayes_tree_destructor{suffix}"
        if path.is_file():
            return path
    return None


def _libgtsam() -> Path | None:
    """The wheel's libgtsam, found without importing gtsam."""
    spec = importlib.util.find_spec("gtsam")
    if spec is None or not spec.submodule_search_locations:
        return None
    libs = Path(next(iter(spec.submodule_search_locations))).parent / "gtsam.libs"
    found = sorted(p for p in libs.glob("libgtsam-*.so*") if "unstable" not in p.name)
    return found[0].resolve() if found else None


def _mapped_libgtsam() -> list[Path]:
    """The libgtsam files mapped into this process (Linux; empty elsewhere)."""
    try:
        maps = Path("/proc/self/maps").read_text()
    except OSError:
        return []
    found = {line.split(None, 5)[5] for line in maps.splitlines() if line.count(" ") >= 5
             and "/libgtsam-" in line}
    return sorted(Path(p) for p in found if "unstable" not in p)


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return False


def _children_offset() -> int | None:
    """The test hook's children offset (None: the one the library was built with)."""
    text = os.environ.get(OFFSET_ENV, "").strip()
    return int(text, 0) if text else None


def _load(built: Path, children_offset: int | None):
    import ctypes

    library = ctypes.CDLL(str(built), mode=ctypes.RTLD_GLOBAL)
    for name in (*COUNTERS, "children_offset"):
        getattr(library, f"linesam_bayes_tree_{name}").restype = ctypes.c_ulong
    library.linesam_bayes_tree_set_children_offset.argtypes = [ctypes.c_ulong]
    if children_offset is not None:
        library.linesam_bayes_tree_set_children_offset(children_offset)
    return library


def _read(library) -> dict[str, int]:
    return {name: getattr(library, f"linesam_bayes_tree_{name}")() for name in COUNTERS}


def counters() -> dict[str, int] | None:
    """The replacement's counters since it was loaded (None when it is not): destructor calls,
    cliques visited and freed, and the probe's (self-test only) rejected trees and the cliques
    and ``nodes_`` entries of the last tree it accepted."""
    return None if _library is None else _read(_library)


def enable(reason: str = "an explicit call") -> str:
    """Switch the replacement destructor on for this process if its self-test passes; return a
    one-line status: ``active (...)`` or ``inactive: why``. Idempotent (decided once per
    process; later calls return the first answer) and never raises. ``reason`` (who enables it,
    e.g. "linesam run") is recorded in the line.

    Must be called before gtsam is first imported in the process: libgtsam binds its calls of
    the destructor to the first definition in the global symbol scope, when it is loaded (with
    lazy binding at each call site's first call, so a late load would leave some call sites on
    GTSAM's destructor and others on this one). Once gtsam is imported it stays off."""
    global _enabled
    if _enabled is None:
        try:
            _enabled = " ".join(_enable(reason).split())
        except Exception as exc:  # never raises: GTSAM's destructor then runs
            _enabled = _off(f"enable() failed ({type(exc).__name__}: {exc})")
    return _enabled


def _off(why: str) -> str:
    global _reason
    _reason = " ".join(why.split())
    return f"inactive: {_reason}"


def _enable(reason: str) -> str:
    global _library
    setting = os.environ.get(ENV, "").strip().lower()
    if setting in _OFF:
        return _off(f"off ({ENV}={os.environ[ENV]})")
    if _CHILD_ENV in os.environ:
        return _off("inside the self-test's own process")
    if "gtsam" in sys.modules or _mapped_libgtsam():
        return _off("gtsam was imported before enable() (its calls of the destructor are bound "
                    "when it loads)")
    built = _built_library()
    if built is None:
        return _off("not built (no C++ compiler at install)")
    lib = _libgtsam()
    if lib is None:
        return _off("libgtsam not found beside the gtsam package")
    try:
        offset = _children_offset()
    except ValueError:
        return _off(f"{OFFSET_ENV}={os.environ[OFFSET_ENV]!r} is not a number")
    verdict, cached = _verdict(built, lib, offset)
    if not verdict["ok"]:
        hint = f" (cached verdict: delete {_cache_path()} to test again)" if cached else ""
        return _off(f"self-test failed on {lib.name}: {verdict['why']}{hint}")
    try:
        _library = _load(built, offset)
    except (OSError, AttributeError) as exc:  # e.g. built against a newer glibc, noexec mount
        return _off(f"{built.name} did not load ({exc})")
    return (f"active (enabled for {reason}; self-test passed on {lib.name}"
            f"{', cached verdict' if cached else ''})")


def status() -> str:
    """``"active"`` if libgtsam's Bayes-tree destructor is the replacement (checked in this
    process: an iSAM2 update on a 3-pose chain must call it, and the libgtsam loaded must be the
    file the self-test ran on; this imports gtsam), else ``"inactive: why"``."""
    global _confirmed
    if _library is None:
        return f"inactive: {_reason}"
    if _confirmed is None:
        _confirmed = _confirm()
    return _confirmed


def _confirm() -> str:
    import gtsam

    before = _read(_library)["calls"]
    _three_pose_isam2(gtsam)
    if _read(_library)["calls"] == before:
        return "inactive: loaded, but libgtsam does not call it"
    tested = _libgtsam()
    other = [p for p in _mapped_libgtsam() if tested is None or not _same_file(p, tested)]
    if other:
        return f"active on a libgtsam the self-test did not run on ({other[0]})"
    return "active"


def _three_pose_isam2(gtsam) -> None:
    isam = gtsam.ISAM2()
    noise = gtsam.noiseModel.Isotropic.Sigma(3, 0.1)
    for k in range(3):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        if k == 0:
            graph.add(gtsam.PriorFactorPose2(0, gtsam.Pose2(), noise))
        else:
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(1, 0, 0), noise))
        values.insert(k, gtsam.Pose2(k, 0, 0))
        isam.update(graph, values)


# --- the self-test and its cached verdict ------------------------------------------------------


def _cache_path() -> Path:
    import platformdirs

    return Path(platformdirs.user_cache_dir("linesam", appauthor=False)) / _CACHE_FILE


def _identity(path: Path) -> str:
    st = path.stat()
    return f"{path}:{st.st_size}:{st.st_mtime_ns}:{st.st_ino}"


def _verdict(built: Path, lib: Path, offset: int | None) -> tuple[dict, bool]:
    """The self-test's verdict ``{"ok", "why", ...}`` for this pair of files, and whether it
    came from the cache."""
    import json

    key = "|".join((f"v{_SELF_TEST_VERSION}", _identity(built), _identity(lib),
                    f"children_offset={'built-in' if offset is None else hex(offset)}"))
    path = _cache_path()
    try:
        cache = json.loads(path.read_text())
        if isinstance(cache.get(key), dict) and "ok" in cache[key]:
            return cache[key], True
    except (OSError, ValueError, AttributeError):
        cache = {}
    verdict = _self_test(built, lib, offset)
    if verdict.pop("cache", True):
        try:  # best effort: a read-only home only costs a self-test at every start
            cache = {k: v for k, v in cache.items() if isinstance(v, dict)}
            cache[key] = verdict
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps(dict(list(cache.items())[-20:]), indent=1))
            os.replace(tmp, path)
        except OSError:
            pass
    return verdict, False


def _self_test(built: Path, lib: Path, offset: int | None) -> dict:
    """Run :func:`_self_test_child` in a child process; its verdict. ``cache`` (popped by the
    caller) is False for outcomes that may not repeat (a timeout, a kill, a failed start)."""
    import json
    import signal
    import subprocess

    env = {k: v for k, v in os.environ.items() if k not in (ENV, OFFSET_ENV)}
    env[_CHILD_ENV] = json.dumps({"library": str(built), "libgtsam": str(lib),
                                  "children_offset": offset})
    # the child imports this package from where this process did
    root = str(Path(__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(p for p in (root, env.get("PYTHONPATH")) if p)
    try:
        out = subprocess.run([sys.executable, "-c", _CHILD_CODE], env=env, capture_output=True,
                             text=True, timeout=SELF_TEST_TIMEOUT_S, stdin=subprocess.DEVNULL)
    except subprocess.TimeoutExpired:
        return {"ok": False, "why": f"timed out after {SELF_TEST_TIMEOUT_S:.0f} s",
                "cache": False}
    except OSError as exc:
        return {"ok": False, "why": f"could not start it ({exc})", "cache": False}
    if out.returncode < 0:
        name = signal.Signals(-out.returncode).name
        return {"ok": False, "why": f"it crashed ({name})", "cache": name in _CRASHES}
    lines = out.stdout.strip().splitlines()
    try:
        verdict = json.loads(lines[-1])
        return {"ok": bool(verdict["ok"]), "why": str(verdict["why"]),
                "sha256": verdict.get("sha256")}
    except (IndexError, ValueError, KeyError, TypeError):
        err = out.stderr.strip().splitlines()
        return {"ok": False, "why": f"exit status {out.returncode}"
                + (f": {err[-1]}" if err else ""), "cache": False}


def _self_test_child() -> None:
    """The self-test proper (in its own process, see the module docstring): prints one JSON
    line ``{"ok", "why", "sha256"}``."""
    import hashlib
    import json

    spec = json.loads(os.environ[_CHILD_ENV])
    lib = Path(spec["libgtsam"])
    with lib.open("rb") as f:  # for the record (the cache keys on the file's identity)
        sha256 = hashlib.file_digest(f, "sha256").hexdigest()
    library = _load(Path(spec["library"]), spec["children_offset"])
    library.linesam_bayes_tree_set_probe(1)
    why = _check_layout(library, lib)
    print(json.dumps({"ok": why is None, "why": why or "passed", "sha256": sha256}), flush=True)


def _check_layout(library, lib: Path) -> str | None:
    """None if the replacement and GTSAM agree on a small iSAM2 (see the module docstring),
    else what differed."""
    import gtsam

    mapped = _mapped_libgtsam()
    if mapped and not all(_same_file(p, lib) for p in mapped):
        return f"gtsam loaded {mapped[0]}, not {lib}"
    heap = _heap_in_use()
    isam, variables = _small_isam2(gtsam)
    c = _read(library)
    if c["calls"] == 0:
        return "libgtsam does not call the replacement"
    if c["probe_failures"]:
        return (f"the layout probe rejected {c['probe_failures']} of {c['calls']} trees "
                f"(children at {library.linesam_bayes_tree_children_offset():#x})")
    cliques = isam.size()
    footprint = _heap_in_use() - heap
    del isam
    d = {k: v - c[k] for k, v in _read(library).items()}
    after = _read(library)
    if d["calls"] != 1 or d["probe_failures"]:
        return f"destroying iSAM2 made {d['calls']} calls, {d['probe_failures']} rejected"
    found = {"reached": after["probed_cliques"], "visited": d["visits"], "freed": d["frees"]}
    wrong = {k: v for k, v in found.items() if v != cliques}
    if wrong:
        return (", ".join(f"{k} {v}" for k, v in wrong.items())
                + f" of GTSAM's {cliques} cliques")
    if after["probed_nodes"] != variables:
        return f"nodes_ holds {after['probed_nodes']} entries for {variables} variables"
    left = _heap_in_use() - heap  # coarse: Python's own allocations leave 5-15 % here
    if heap >= 0 and left > 0.25 * footprint:
        return f"{left} of {footprint} heap bytes not returned"
    return None


def _small_isam2(gtsam):
    """iSAM2 on a 40-pose chain, each pose seeing its own point and every fifth pose a shared
    one, beside a second, unconnected pose (a second root); with the number of variables."""
    isam = gtsam.ISAM2()
    prior = gtsam.noiseModel.Isotropic.Sigma(3, 0.01)
    odo = gtsam.noiseModel.Diagonal.Sigmas([0.05, 0.05, 0.01])
    seen = gtsam.noiseModel.Diagonal.Sigmas([0.01, 0.1])
    shared = gtsam.Point2(5.0, 5.0)
    variables = 0
    for k in range(40):
        graph, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
        pose = gtsam.Pose2(0.5 * k, 0.1 * k, 0.01 * k)
        if k == 0:
            graph.add(gtsam.PriorFactorPose2(k, pose, prior))
            graph.add(gtsam.PriorFactorPose2(10_000, gtsam.Pose2(), prior))
            values.insert(10_000, gtsam.Pose2())
            values.insert(gtsam.symbol("s", 0), shared)
            variables += 2
        else:
            graph.add(gtsam.BetweenFactorPose2(k - 1, k, gtsam.Pose2(0.5, 0.1, 0.01), odo))
        own = pose.transformFrom(gtsam.Point2(1.0, 0.0))
        values.insert(k, pose)
        values.insert(gtsam.symbol("p", k), own)
        variables += 2
        graph.add(gtsam.BearingRangeFactor2D(k, gtsam.symbol("p", k), pose.bearing(own),
                                             pose.range(own), seen))
        if k % 5 == 0:
            graph.add(gtsam.BearingRangeFactor2D(k, gtsam.symbol("s", 0), pose.bearing(shared),
                                                 pose.range(shared), seen))
        isam.update(graph, values)
    return isam, variables


def _heap_in_use() -> int:
    """glibc's bytes of heap in use (-1 without ``mallinfo2``, glibc < 2.33)."""
    import ctypes

    class Mallinfo2(ctypes.Structure):
        _fields_ = [(name, ctypes.c_size_t) for name in (
            "arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks",
            "fordblks", "keepcost")]

    libc = ctypes.CDLL(None)
    if not hasattr(libc, "mallinfo2"):
        return -1
    libc.mallinfo2.restype = Mallinfo2
    info = libc.mallinfo2()
    return info.uordblks + info.hblkhd
