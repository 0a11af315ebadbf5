"""Makes full iSAM2's update independent of the number of poses on the gtsam 4.3.0 wheel.

``gtsam::BayesTree``'s destructor (GTSAM PR #1441, to avoid deep recursion) walks every clique
below the tree's roots breadth-first. ``ISAM2::recalculateIncremental`` destroys a temporary tree
of the re-eliminated top after *every* update, and the orphaned subtrees hang below that top, so
each update walks the whole Bayes tree (one clique per arena pose) while freeing none of it.
``perf record`` of ``benchmarks/trace_isam2.py 20000 --no-arc`` at 17,000-18,000 poses: 39 % of
all samples in ``BayesTree<ISAM2Clique>::~BayesTree`` (benchmarks/RESULTS.md).

``_native/bayes_tree_destructor.cpp`` (built at install if a C++ compiler is there; optional)
defines the same symbol with the same effect: it frees the same cliques, iteratively, but
descends only into a clique it holds the last reference to. :func:`load`, run by ``import
linesam`` before anything imports gtsam, loads it into the process's global symbol scope, so
that libgtsam's calls of the destructor (through its PLT) bind to it. It does so only if

* the library was built,
* gtsam is not imported yet (its symbols are bound when it is loaded),
* libgtsam is the exact file whose layout the replacement was written for (:data:`KNOWN_LIBGTSAM`:
  its SHA-256; the gtsam 4.3.0 wheel for CPython 3.11 on x86_64), and
* ``LINESAM_BAYES_TREE_PATCH`` is not ``0`` (or ``off``, ``false``, ``no``).

Otherwise GTSAM's own destructor runs, which gives the same results, only slower in long runs.
:func:`status` says which one is in use (and checks it on a small iSAM2 problem); the smoothers
report it in their diagnostics. Estimates are bit-identical either way
(tests/test_bayes_tree_patch.py).

Loaded with ``RTLD_GLOBAL``, the symbol also binds for any other library loaded later in the
process that calls it (another gtsam build would not be checked by the hash). A worker process
that imports gtsam before linesam (say, by unpickling a gtsam object first) keeps GTSAM's
destructor and warns; linesam's own executors import linesam first.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.machinery
import importlib.util
import os
import sys
import warnings
from pathlib import Path

#: SHA-256 of each libgtsam build the replacement destructor matches (offsets read off its
#: disassembly): gtsam 4.3.0, manylinux wheel for CPython 3.11, x86_64.
KNOWN_LIBGTSAM = frozenset({
    "9479735e491ccada0d8c06a6bf9ddca3a4851d252b36f013df71a3f1625b82fd",
})
ENV = "LINESAM_BAYES_TREE_PATCH"
_COUNTERS = ("calls", "visits", "frees")
_OFF = {"0", "off", "false", "no"}

_library: ctypes.CDLL | None = None
_reason = "not loaded yet"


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
    return found[0] if found else None


def _gtsam_imported() -> bool:
    return "gtsam" in sys.modules


def sha256_of(path: Path) -> str:
    with path.open("rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def load() -> None:
    """Load the replacement destructor if every condition of the module docstring holds;
    records why not otherwise. Idempotent."""
    global _library, _reason
    if _library is not None:
        return
    if os.environ.get(ENV, "1").strip().lower() in _OFF:
        _reason = f"off ({ENV}={os.environ[ENV]})"
        return
    if _gtsam_imported():
        _reason = "gtsam was imported before linesam"
        warnings.warn("gtsam was imported before linesam, so full iSAM2 keeps GTSAM's Bayes-tree "
                      "destructor (same results, slower in long runs): import linesam first "
                      "(see linesam.bayes_tree_patch)", RuntimeWarning, stacklevel=2)
        return
    built = _built_library()
    if built is None:
        _reason = "not built (no C++ compiler at install)"
        return
    lib = _libgtsam()
    if lib is None:
        _reason = "libgtsam not found beside the gtsam package"
        return
    if sha256_of(lib) not in KNOWN_LIBGTSAM:
        _reason = f"unknown libgtsam build ({lib.name}); GTSAM's destructor is used"
        return
    try:
        library = ctypes.CDLL(str(built), mode=ctypes.RTLD_GLOBAL)
        for name in _COUNTERS:
            getattr(library, f"linesam_bayes_tree_{name}").restype = ctypes.c_ulong
    except (OSError, AttributeError) as exc:  # e.g. built against a newer glibc, noexec mount
        _reason = f"{built.name} did not load ({exc})"
        return
    _library, _reason = library, "loaded"


def counters() -> dict[str, int] | None:
    """Calls of the replacement destructor, cliques it visited and cliques it freed since it was
    loaded (None when it is not loaded)."""
    if _library is None:
        return None
    return {name: getattr(_library, f"linesam_bayes_tree_{name}")() for name in _COUNTERS}


@functools.lru_cache(maxsize=1)
def status() -> str:
    """The string "active" if libgtsam's Bayes-tree destructor is the replacement (checked: an iSAM2
    update on a 3-pose chain must call it), else GTSAM's and why."""
    if _library is None:
        return f"inactive: {_reason}"
    import gtsam

    before = counters()["calls"]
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
    if counters()["calls"] == before:
        return "inactive: loaded, but libgtsam does not call it"
    return "active"
