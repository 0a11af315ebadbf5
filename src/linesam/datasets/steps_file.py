"""The step-stream file: your own vehicle's data as a linesam scenario (``docs/steps-format.md``).

JSON Lines, UTF-8. Line 1 is a header object, every further non-blank line one step, in time
order. Frames and units as in :mod:`linesam.steps`: metres, radians, poses ``(x, y, psi)`` in
the map frame, lines ``(rho, theta)`` in normal form (``rho >= 0``; ``theta`` is wrapped).

Header: ``{"format": "linesam-steps", "version": 1}`` plus optional ``name``,
``clutter_density`` (expected clutter lines per unit of measurement space), ``landmarks``
(ground-truth walls ``{"name", "segment": [[x0, y0], [x1, y1]]}`` or arcs ``{"name", "arc":
{"centre": [x, y], "radius", "start", "span"}}``, map frame) and ``metadata`` (an object).

Step: ``t`` [s] (strictly increasing); ``odom`` (every step but the first): ``{"delta": [dx,
dy, dpsi], "cov": 3x3}`` in the previous vehicle frame; ``lines``: a list of ``{"z": [rho,
theta], "R": 2x2}`` in the vehicle frame, each with optional ``segment`` (end points, vehicle
frame), ``z_map``/``R_map`` (the same line in the map frame, if the producer has it) and
``truth_id`` (1-based landmark number, -1 clutter); optional ``heading`` ``[psi, std]``
(compass), ``truth`` ``[x, y, psi]`` (true pose) and ``view`` ``{"pan", "fov", "max_range",
"max_incidence"}``. Covariances must be symmetric positive semi-definite (``R`` definite).
Every magnitude is bounded (:data:`LIMITS`, the table in ``docs/steps-format.md``), so nothing
a back-end computes from a valid file overflows.

The file is read as a stream (:class:`StepStream`): :func:`read_steps` checks the header and the
first two steps, then every pass over ``Scenario.steps`` reads the file again line by line,
in chunks of :data:`CHUNK` steps validated together (vectorised), and yields each step as its
chunk is checked; memory does not grow with the file. A bad line stops the pass there.

Two paths read a chunk. The fast one decodes and type-checks its lines with ``msgspec`` (in C,
batch by batch) and checks keys, times and truth ids over the whole chunk at once; when any
line fails there, the per-line path (``json``, :meth:`_Chunk.add`) reads the chunk again and
names the first failure. Both feed the same numeric checks (:meth:`_Chunk.checked`), so they
accept the same files, give the same errors and make the same steps
(``tests/test_steps_file.py`` compares them on mutated files).

Every error is an :class:`~linesam.errors.InputError` ``FILE:LINE: field 'NAME': problem``.
"""

from __future__ import annotations

import contextlib
import gc
import io
import itertools
import json
import math
from collections.abc import Iterator
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
from numpy.typing import NDArray

from linesam.config import DATA_LIMITS
from linesam.errors import InputError
from linesam.geometry import wrap_angle
from linesam.geometry.footprint import SensorView
from linesam.geometry.segments import Arc
from linesam.geometry.transforms import g
from linesam.steps import GroundTruth, Landmark, LineMeasurements, Odometry, Scenario, Step

FORMAT = "linesam-steps"
VERSION = 1
_STEP_KEYS = {"t", "odom", "lines", "heading", "truth", "view"}
_LINE_KEYS = {"z", "R", "segment", "z_map", "R_map", "truth_id"}
_HEADER_KEYS = {"format", "version", "name", "clutter_density", "landmarks", "metadata"}
_VIEW_KEYS = {"pan", "fov", "max_range", "max_incidence"}

#: The bounds of every number and size (``docs/steps-format.md``, "Bounds"): the data files'
#: physical bounds (:data:`linesam.config.DATA_LIMITS`) plus the file's own sizes.
LIMITS: dict[str, float] = {
    **DATA_LIMITS,
    "clutter_density": 1e6,  # header clutter_density
    "lines": 10_000,         # line measurements in one step
    "landmarks": 100_000,    # landmarks in the header
    "line_bytes": 16 * 2**20,  # bytes in one line of the file
}
_INT_DIGITS = 15  # longer JSON integers are read as floats (beyond LIMITS anyway)
#: view fields and their bounds: pan in [lo, hi], the others in (lo, hi]
_VIEW_BOUNDS = (("pan", -LIMITS["angle"], LIMITS["angle"]), ("fov", 0.0, 2 * math.pi),
                ("max_range", 0.0, LIMITS["max_range"]), ("max_incidence", 0.0, math.pi))
#: steps validated together (vectorised checks); memory of a pass is O(CHUNK)
CHUNK = 2048
#: the first chunk's size: loading a file checks its header and first steps at once
FIRST_CHUNK = 16


class _Where:
    __slots__ = ("line", "path")

    def __init__(self, path: Path, line: int) -> None:
        self.path, self.line = path, line

    def fail(self, field: str, why: str) -> InputError:
        return InputError(f"{self.path}:{self.line}: field '{field}': {why}")


def _loads(text: str) -> Any:
    """JSON with ``NaN``/``Infinity`` read as NaN (rejected later as non-finite) and integers
    of more than ``_INT_DIGITS`` digits read as floats (no 4300-digit conversion error)."""
    return json.loads(text, parse_constant=lambda c: math.nan,
                      parse_int=lambda s: int(s) if len(s) <= _INT_DIGITS else float(s))


_NUM = (int, float)


def _vec(w: _Where, field: str, v: Any, n: int) -> list:
    """``v`` as a list of ``n`` JSON numbers (bools and strings are not numbers)."""
    if type(v) is not list or len(v) != n or not all(type(x) in _NUM for x in v):
        raise w.fail(field, f"expected a list of {n} numbers, got {_short(v)}")
    return v


def _mat(w: _Where, field: str, v: Any, n: int) -> list:
    """``v`` as ``n`` lists of ``n`` JSON numbers."""
    if type(v) is not list or len(v) != n or not all(
            type(r) is list and len(r) == n and all(type(x) in _NUM for x in r) for r in v):
        raise w.fail(field, f"expected a {n}x{n} matrix of numbers, got {_short(v)}")
    return v


def _short(v: Any) -> str:
    text = json.dumps(v, allow_nan=True) if not isinstance(v, float | int) else repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


def _number(w: _Where, field: str, value: Any, lo: float, hi: float,
            open_lo: bool = False) -> float:
    """A finite JSON number in ``[lo, hi]`` (``(lo, hi]`` with ``open_lo``)."""
    if type(value) not in _NUM or not math.isfinite(value):
        raise w.fail(field, f"expected a finite number, got {_short(value)}")
    v = float(value)
    if not (lo < v <= hi if open_lo else lo <= v <= hi):
        raise w.fail(field, f"{v!r} is outside {'(' if open_lo else '['}{lo:g}, {hi:g}]")
    return v


def _unknown(w: _Where, obj: dict, known: set[str], prefix: str) -> None:
    extra = sorted(set(obj) - known)
    if extra:
        name = repr(extra[0])[1:-1]  # a key with a newline stays on one line
        raise w.fail(prefix + name, f"unknown key (known: {', '.join(sorted(known))})")


def _array(w: _Where, field: str, value: Any, shape: tuple[int, ...], bound: float
           ) -> NDArray[np.float64]:
    """A header array (landmarks): numbers of ``shape``, finite, ``|v| <= bound``."""
    a = _vec(w, field, value, shape[0]) if len(shape) == 1 else None
    if a is None:
        if type(value) is not list or len(value) != shape[0]:
            raise w.fail(field, f"expected shape {list(shape)}, got {_short(value)}")
        for i, r in enumerate(value):
            _vec(w, f"{field}[{i}]", r, shape[1])
        a = value
    out = np.array(a, dtype=float)
    if not np.all(np.isfinite(out)) or np.any(np.abs(out) > bound):
        raise w.fail(field, f"every value must be finite and within +-{bound:g}")
    return out


def _landmarks(w: _Where, items: Any) -> GroundTruth:
    if not isinstance(items, list):
        raise w.fail("landmarks", "expected a list")
    if len(items) > LIMITS["landmarks"]:
        raise w.fail("landmarks", f"{len(items)} landmarks (at most {LIMITS['landmarks']:g})")
    L, A = LIMITS["length"], LIMITS["angle"]
    out = []
    for i, lm in enumerate(items):
        f = f"landmarks[{i}]"
        if not isinstance(lm, dict) or ("segment" in lm) == ("arc" in lm):
            raise w.fail(f, "expected an object with either segment or arc")
        _unknown(w, lm, {"name", "segment", "arc"}, f + ".")
        name = str(lm.get("name", f"L{i + 1}"))
        if "segment" in lm:
            seg = _array(w, f + ".segment", lm["segment"], (2, 2), L)
            if np.allclose(seg[0], seg[1]):
                raise w.fail(f + ".segment", "the two end points coincide")
            out.append(Landmark(i + 1, name, segment=seg))
        else:
            a = lm["arc"]
            if not isinstance(a, dict):
                raise w.fail(f + ".arc", "expected an object centre, radius, start, span")
            _unknown(w, a, {"centre", "radius", "start", "span"}, f + ".arc.")
            try:
                arc = Arc(tuple(_array(w, f + ".arc.centre", a.get("centre"), (2,), L)),
                          _number(w, f + ".arc.radius", a.get("radius"), 0.0, L, open_lo=True),
                          _number(w, f + ".arc.start", a.get("start"), -A, A),
                          _number(w, f + ".arc.span", a.get("span"), 0.0, 2 * math.pi,
                                  open_lo=True))
            except ValueError as exc:
                raise w.fail(f + ".arc", str(exc)) from None
            out.append(Landmark(i + 1, name, arc=arc))
    return GroundTruth(tuple(out))


@dataclass(frozen=True)
class _Header:
    name: str
    truth: GroundTruth
    clutter_density: float
    metadata: dict[str, Any]


def _header(w: _Where, obj: dict, stem: str) -> _Header:
    if obj.get("format") != FORMAT:
        raise w.fail("format", f"expected {FORMAT!r} on the first line")
    if obj.get("version") != VERSION:
        raise w.fail("version", f"expected {VERSION}, got {_short(obj.get('version'))}")
    _unknown(w, obj, _HEADER_KEYS, "")
    truth = _landmarks(w, obj["landmarks"]) if "landmarks" in obj else GroundTruth(())
    cd = (_number(w, "clutter_density", obj["clutter_density"], 0.0,
                  LIMITS["clutter_density"]) if "clutter_density" in obj else 0.0)
    if not isinstance(obj.get("metadata", {}), dict):
        raise w.fail("metadata", "expected an object")
    return _Header(str(obj.get("name", stem)), truth, cd, dict(obj.get("metadata", {})))


def _line_error(w: _Where, k: int, item: Any, n_landmarks: int) -> None:
    """Raise the structural error of line measurement ``k`` (``item``)."""
    f = f"lines[{k}]"
    if not isinstance(item, dict):
        raise w.fail(f, "expected an object with z and R")
    _unknown(w, item, _LINE_KEYS, f + ".")
    if "z" not in item or "R" not in item:
        raise w.fail(f + (".R" if "z" in item else ".z"), "missing")
    if ("z_map" in item) != ("R_map" in item):
        raise w.fail(f + (".R_map" if "z_map" in item else ".z_map"),
                     "missing (z_map and R_map come together)")
    allowed = f"-1 or 1..{n_landmarks}" if n_landmarks else "-1 (no landmarks)"
    raise w.fail(f + ".truth_id", f"expected {allowed}, got {_short(item.get('truth_id'))}")


def _ok(v: Any, shape: tuple[int, ...]) -> bool:
    """``v`` is nested lists of JSON numbers of ``shape`` (bools and strings are not)."""
    if type(v) is not list or len(v) != shape[0]:
        return False
    if len(shape) == 1:
        return all(type(x) in _NUM for x in v)
    return all(_ok(r, shape[1:]) for r in v)


_SHAPE_TEXT = {(2,): "a list of 2 numbers", (3,): "a list of 3 numbers", (4,): "4 numbers",
               (2, 2): "a 2x2 matrix of numbers", (3, 3): "a 3x3 matrix of numbers"}


class _Chunk:
    """The raw values of up to :data:`CHUNK` steps. :meth:`add` checks a step's structure
    (keys, objects, integers, time order); :meth:`steps` converts and checks every number of
    the chunk at once (shapes, types, bounds, covariances) and builds the steps."""

    def __init__(self, last_t: float) -> None:
        self.last_t = last_t             # time of the step before the chunk's first
        self.lineno: list[int] = []
        self.t: list[float] = []
        self.odom: list[int] = []        # chunk rows with odometry
        self.delta: list[Any] = []
        self.qcov: list[Any] = []
        self.pose: list[int] = []        # rows with a true pose
        self.truth: list[Any] = []
        self.head: list[int] = []
        self.heading: list[Any] = []
        self.vrow: list[int] = []
        self.views: list[list] = []
        self.n_lines: list[int] = []
        self.l_row: list[int] = []       # per line: its row and its index in the step
        self.l_k: list[int] = []
        self.z: list[Any] = []
        self.R: list[Any] = []
        self.seg: list[int] = []         # lines with a segment
        self.segs: list[Any] = []
        self.zm: list[int] = []          # lines with z_map / R_map
        self.zms: list[Any] = []
        self.Rms: list[Any] = []
        self.tid: list[int] = []

    def __len__(self) -> int:
        return len(self.t)

    def add(self, w: _Where, obj: dict, first: bool, n_landmarks: int) -> None:
        """Structural checks of one step; its numbers are kept for :meth:`steps`."""
        if not obj.keys() <= _STEP_KEYS:
            _unknown(w, obj, _STEP_KEYS, "")
        t = obj.get("t")
        if t is None:
            raise w.fail("t", "missing")
        if type(t) not in _NUM or not abs(t) <= LIMITS["time"]:
            raise w.fail("t", f"expected a finite time within +-{LIMITS['time']:g} s, got "
                         f"{_short(t)}")
        if t <= self.last_t:
            raise w.fail("t", f"time must increase (previous step {self.last_t}, this {t})")
        row = len(self.t)
        o = obj.get("odom")
        if not first:
            if o is None:
                raise w.fail("odom", "missing (every step but the first needs odometry)")
            if type(o) is not dict:
                raise w.fail("odom", "expected an object with delta and cov")
            if not o.keys() <= {"delta", "cov"}:
                _unknown(w, o, {"delta", "cov"}, "odom.")
        v = obj.get("view")
        if v is not None:
            if type(v) is not dict:
                raise w.fail("view", "expected an object")
            if not v.keys() <= _VIEW_KEYS:
                _unknown(w, v, _VIEW_KEYS, "view.")
        items = obj.get("lines", [])
        if type(items) is not list:
            raise w.fail("lines", "expected a list")
        if len(items) > LIMITS["lines"]:
            raise w.fail("lines", f"{len(items)} lines (at most {LIMITS['lines']:g} per step)")
        for k, item in enumerate(items):
            if (type(item) is not dict or not item.keys() <= _LINE_KEYS or "z" not in item
                    or "R" not in item or ("z_map" in item) != ("R_map" in item)):
                _line_error(w, k, item, n_landmarks)
            tid = item.get("truth_id", -1)
            if type(tid) is not int or not (tid == -1 or 0 < tid <= n_landmarks):
                _line_error(w, k, item, n_landmarks)
        # the structure is sound: record the step
        self.lineno.append(w.line)
        self.t.append(t)
        self.last_t = float(t)  # as the fast path keeps it (the next error prints it)
        if not first:
            self.odom.append(row)
            self.delta.append(o.get("delta"))
            self.qcov.append(o.get("cov"))
        if "truth" in obj:
            self.pose.append(row)
            self.truth.append(obj["truth"])
        if "heading" in obj:
            self.head.append(row)
            self.heading.append(obj["heading"])
        if v is not None:
            self.vrow.append(row)
            self.views.append([v.get("pan", 0.0), v.get("fov"), v.get("max_range"),
                               v.get("max_incidence")])
        self.n_lines.append(len(items))
        for k, item in enumerate(items):
            j = len(self.z)
            self.l_row.append(row)
            self.l_k.append(k)
            self.z.append(item["z"])
            self.R.append(item["R"])
            if "segment" in item:
                self.seg.append(j)
                self.segs.append(item["segment"])
            if "z_map" in item:
                self.zm.append(j)
                self.zms.append(item["z_map"])
                self.Rms.append(item["R_map"])
            self.tid.append(item.get("truth_id", -1))

    def steps(self, path: Path, first_index: int) -> Iterator[Step]:
        """Check every number of the chunk (the first bad one, in file order, is the error)
        and build its steps; ``first_index`` is the index of the chunk's first step."""
        fails: list[tuple[int, int, str, str]] = []  # (row, rank, field, why) of each failure

        def arr(values: list, shape: tuple[int, ...], rows: Any, field: Any, rank: int
                ) -> NDArray:
            """``values`` as a float array (len, *shape); an item of another shape or with
            a value that is not a number is a failure (and NaN in the array)."""
            if not values:
                return np.zeros((0, *shape))
            try:
                a = np.array(values)
            except (ValueError, OverflowError):
                a = None
            if a is not None and a.dtype.kind in "fiu" and a.shape == (len(values), *shape):
                return a.astype(float, copy=False)
            good = [_ok(v, shape) for v in values]
            i = good.index(False)
            fails.append((int(rows[i]), rank, field(i) if callable(field) else field,
                          f"expected {_SHAPE_TEXT.get(shape, shape)}, got {_short(values[i])}"))
            nan = np.full(shape, np.nan).tolist()
            return np.array([v if ok else nan for v, ok in zip(values, good, strict=True)],
                            dtype=float)

        lrow = np.array(self.l_row, dtype=np.int64)
        lf = self._field
        zr = lrow[self.zm]
        return self.checked(
            path, first_index, fails, np.array(self.t, dtype=float),
            arr(self.delta, (3,), self.odom, "odom.delta", 0),
            arr(self.qcov, (3, 3), self.odom, "odom.cov", 1),
            arr(self.truth, (3,), self.pose, "truth", 4),
            arr(self.heading, (2,), self.head, "heading", 6),
            arr(self.views, (4,), self.vrow, "view", 8),
            arr(self.z, (2,), lrow, lf("z"), 10), arr(self.R, (2, 2), lrow, lf("R"), 11),
            arr(self.segs, (2, 2), lrow[self.seg], lf("segment", self.seg), 14),
            arr(self.zms, (2,), zr, lf("z_map", self.zm), 16),
            arr(self.Rms, (2, 2), zr, lf("R_map", self.zm), 17),
            np.array(self.tid, dtype=np.int64))

    def _field(self, name: str, sel: Any = None) -> Any:
        """The field name of line ``i`` (of ``sel`` if given) as a function of ``i``."""
        lk = self.l_k
        return lambda i: f"lines[{lk[i if sel is None else sel[i]]}].{name}"

    def checked(self, path: Path, first_index: int, fails: list[tuple[int, int, str, str]],
                t: NDArray, delta: NDArray, q: NDArray, truth: NDArray, heading: NDArray,
                views: NDArray, z: NDArray, R: NDArray, segs: NDArray, zms: NDArray,
                Rms: NDArray, tid: NDArray) -> Iterator[Step]:
        """The numeric checks of the chunk's float arrays (rows as the index lists say;
        ``fails`` holds the conversion's failures) and its steps; raises the failure of the
        earliest line (of a line's failures, the first in the order of the checks, ``rank``:
        a field's conversion, then its bounds, field by field)."""

        def check(rows: Any, bad: NDArray, field: Any, why: Any, rank: int) -> None:
            """``bad`` per item of ``rows``; ``field``/``why``: text or a function of the
            item's index."""
            if not len(bad):
                return
            idx = np.flatnonzero(bad.reshape(len(bad), -1).any(axis=1))
            if len(idx):
                i = int(idx[0])
                fails.append((int(rows[i]), rank, field(i) if callable(field) else field,
                              why(i) if callable(why) else why))

        L, A = LIMITS["length"], LIMITS["angle"]
        sl2, sa2 = LIMITS["std_length"] ** 2, LIMITS["std_angle"] ** 2
        smin2 = LIMITS["std_min"] ** 2
        lim3 = np.array([L, L, A])
        check(self.odom, ~(np.abs(delta) <= lim3), "odom.delta",
              f"must be finite with |dx|, |dy| <= {L:g} m and |dpsi| <= {A:g} rad", 2)
        _cov_checks(partial(check, rank=3), self.odom, q, "odom.cov",
                    np.array([sl2, sl2, sa2]), 0.0, definite=False)
        check(self.pose, ~(np.abs(truth) <= lim3), "truth",
              f"must be finite with |x|, |y| <= {L:g} m and |psi| <= {A:g} rad", 5)
        check(self.head, ~(np.abs(heading[:, 0]) <= A), "heading",
              f"psi must be finite, |psi| <= {A:g} rad", 7)
        check(self.head, ~((heading[:, 1] >= LIMITS["std_min"])
                           & (heading[:, 1] <= LIMITS["std_angle"])), "heading",
              lambda i: f"its standard deviation {float(heading[i, 1])!r} is outside "
              f"[{LIMITS['std_min']:g}, {LIMITS['std_angle']:g}] rad", 7)
        for col, (name, lo, hi) in enumerate(_VIEW_BOUNDS):
            x = views[:, col]
            check(self.vrow, ~((x > lo if name != "pan" else x >= lo) & (x <= hi)),
                  f"view.{name}", lambda i, x=x, lo=lo, hi=hi, name=name:
                  f"{float(x[i])!r} is outside {'[' if name == 'pan' else '('}{lo:g}, {hi:g}]",
                  9)
        # lines
        lrow = np.asarray(self.l_row, dtype=np.int64)
        lf = self._field
        lim2 = np.array([L, A])
        check(lrow, ~(np.abs(z) <= lim2), lf("z"),
              f"must be finite with rho <= {L:g} m and |theta| <= {A:g} rad", 12)
        check(lrow, z[:, 0] < 0, lf("z"), lambda i: f"rho must be >= 0 (normal form), got "
              f"{float(z[i, 0])!r}", 12)
        _cov_checks(partial(check, rank=13), lrow, R, lf("R"), np.array([sl2, sa2]), smin2,
                    definite=True)
        seg = np.full((len(z), 2, 2), np.nan)
        if len(self.seg):
            check(lrow[self.seg], ~(np.abs(segs) <= L), lf("segment", self.seg),
                  f"every value must be finite and within +-{L:g} m", 15)
            seg[self.seg] = segs
        if len(self.zm):
            zr = lrow[self.zm]
            check(zr, ~(np.abs(zms) <= lim2), lf("z_map", self.zm),
                  f"must be finite with rho <= {L:g} m and |theta| <= {A:g} rad", 18)
            check(zr, zms[:, 0] < 0, lf("z_map", self.zm), "rho must be >= 0 (normal "
                  "form)", 18)
            _cov_checks(partial(check, rank=19), zr, Rms, lf("R_map", self.zm),
                        np.array([sl2, sa2]), smin2, definite=True)
        if fails:
            row, _, field, why = min(fails, key=lambda f: f[:2])
            raise _Where(path, self.lineno[row]).fail(field, why)
        return self._build(first_index, t, delta, q, truth, heading, views, z, R, seg, lrow,
                           zms, Rms, tid)

    def _build(self, first_index: int, t, delta, q, truth, heading, views, z, R, seg, lrow,
               zms, Rms, tid) -> Iterator[Step]:
        """The steps of a checked chunk, each made as it is taken (few are alive at once, so
        the garbage collector's passes stay short): angles wrapped, covariances symmetrised,
        lines taken to the map frame with the true pose where the file gives no ``z_map``."""
        n = len(t)
        delta[:, 2] = wrap_angle(delta[:, 2])
        truth[:, 2] = wrap_angle(truth[:, 2])
        z[:, 1] = wrap_angle(z[:, 1])
        R = 0.5 * (R + np.swapaxes(R, 1, 2))
        q = 0.5 * (q + np.swapaxes(q, 1, 2))
        pose_row = np.full(n, -1, dtype=np.int64)
        pose_row[self.pose] = np.arange(len(self.pose))
        zm = np.full((len(z), 2), np.nan)
        Rm = np.full((len(z), 2, 2), np.nan)
        has_map = np.zeros(len(z), dtype=bool)
        if len(self.zm):
            zg = zms.copy()
            zg[:, 1] = wrap_angle(zg[:, 1])
            zm[self.zm] = zg
            Rm[self.zm] = 0.5 * (Rms + np.swapaxes(Rms, 1, 2))
            has_map[self.zm] = True
        need = ~has_map & (pose_row[lrow] >= 0) if len(z) else has_map
        if np.any(need):
            tm = g(truth[pose_row[lrow[need]]], z[need])
            zm[need] = tm.line
            Rm[need] = tm.J_line @ R[need] @ np.swapaxes(tm.J_line, 1, 2)
            has_map[need] = True
        # the per-step objects, from per-row lists (row views of the arrays)
        odo: list[Odometry | None] = [None] * n
        for r, d, c in zip(self.odom, delta, q, strict=True):
            odo[r] = Odometry(d, c)
        pose: list[NDArray | None] = [None] * n
        for r, x in zip(self.pose, truth, strict=True):
            pose[r] = x
        head: list[tuple[float, float] | None] = [None] * n
        for r, hp, hs in zip(self.head, wrap_angle(heading[:, 0]).tolist(),
                             heading[:, 1].tolist(), strict=True):
            head[r] = (hp, hs)
        view: list[SensorView | None] = [None] * n
        last: tuple[list[float], SensorView | None] = ([], None)
        for r, v in zip(self.vrow, views.tolist(), strict=True):
            if v != last[0]:  # a fixed sonar's view repeats: one (frozen) object for the run
                last = (v, SensorView(*v))
            view[r] = last[1]
        counts = np.asarray(self.n_lines, dtype=np.int64)
        ends = np.cumsum(counts)
        full = (np.bincount(lrow[~has_map], minlength=n) == 0).tolist()  # every line in map
        for row, a, b, ts in zip(range(n), (ends - counts).tolist(), ends.tolist(), t.tolist(),
                                 strict=True):
            if b > a:
                meas = LineMeasurements(z[a:b], R[a:b], seg[a:b], zm[a:b] if full[row] else None,
                                        Rm[a:b] if full[row] else None, tid[a:b])
            else:
                meas = LineMeasurements.empty(with_map=pose[row] is not None)
            yield Step(first_index + row, ts, odo[row], meas, view[row], pose[row], head[row])


def _cov_checks(check, rows, c: NDArray, field: Any, max_var: NDArray, min_var: float,
                definite: bool) -> None:
    """Symmetric, diagonal in ``[min_var, max_var]`` (per axis), positive (semi-)definite."""
    if not len(c):
        return
    finite = np.all(np.isfinite(c), axis=(1, 2))
    check(rows, ~finite, field, "non-finite value in a covariance")
    d = np.diagonal(c, axis1=1, axis2=2)
    check(rows, ~((d >= min_var) & (d <= max_var)), field,
          f"variances must lie in [{min_var:g}, {'/'.join(f'{v:.4g}' for v in max_var)}] "
          "(the standard deviations of docs/steps-format.md's bounds)")
    # a PSD matrix has |c_ij| <= sqrt(c_ii c_jj): larger entries are refused before eigvalsh,
    # which would overflow on them
    inside = finite & np.all(np.abs(np.where(finite[:, None, None], c, 0.0)) <= max_var.max(),
                             axis=(1, 2))
    check(rows, ~inside, field, f"an entry beyond +-{max_var.max():.4g}")
    cf = np.where(inside[:, None, None], c, np.eye(c.shape[-1]))
    scale = np.maximum(np.abs(cf).max(axis=(1, 2)), 1e-300)
    asym = np.abs(cf - np.swapaxes(cf, 1, 2)).max(axis=(1, 2))
    check(rows, asym > 1e-9 * scale, field, "covariance is not symmetric")
    ev = np.linalg.eigvalsh(0.5 * (cf + np.swapaxes(cf, 1, 2)))[:, 0]
    bad = ev <= 0 if definite else ev < -1e-12 * scale
    kind = "definite" if definite else "semi-definite"
    check(rows, bad, field, lambda i: f"covariance is not positive {kind} (smallest eigenvalue "
          f"{ev[i]:.3g})")


class StepStream:
    """The steps of a step-stream file, read lazily: each iteration reads the file again from
    the start (chunk by chunk, memory O(:data:`CHUNK`)) and raises the file's first error when
    it reaches it. ``max_steps`` stops the stream early. ``len()`` counts the non-blank lines
    without parsing them (the first full pass corrects it); indexing reads up to the index.
    ``prevalidated``: every step yielded passed checks stricter than
    :meth:`~linesam.steps.Step.validate` (so :meth:`Scenario.validate` skips them)."""

    prevalidated = True

    def __init__(self, path: Path, max_steps: int | None = None) -> None:
        self.path, self.max_steps = path, max_steps
        self._len: int | None = None

    def __iter__(self) -> Iterator[Step]:
        return _read(self.path, self.max_steps)[1]

    def __len__(self) -> int:
        if self._len is None:
            count = -1  # the header
            with _open(self.path) as fh:
                for raw in fh:
                    count += bool(raw.strip())
            self._len = max(count, 0) if self.max_steps is None \
                else min(max(count, 0), self.max_steps)
        return self._len

    def __getitem__(self, k: int | slice) -> Any:
        if isinstance(k, slice):
            if (k.start or 0) >= 0 and (k.stop is None or k.stop >= 0) and (k.step or 1) > 0:
                return list(itertools.islice(self, k.start, k.stop, k.step))
            return list(self)[k]
        if k < 0:
            return list(self)[k]
        for i, st in enumerate(self):
            if i == k:
                return st
        raise IndexError(k)


def _open(p: Path):
    try:
        return p.open("rb")
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None


def _bool_path(v: Any, prefix: str = "") -> str | None:
    """The field of the first JSON ``true``/``false`` inside ``v`` (a step has none)."""
    if type(v) is bool:
        return prefix or "(value)"
    items = v.items() if type(v) is dict else enumerate(v) if type(v) is list else ()
    for k, x in items:
        name = repr(k)[1:-1] if type(k) is str else k  # a key with a newline stays on one line
        found = _bool_path(x, f"{prefix}[{k}]" if type(k) is int else
                           (f"{prefix}.{name}" if prefix else name))
        if found:
            return found
    return None


class _Lines:
    """The non-blank lines of file ``p`` (of ``data`` if given), read in order, each at most
    ``LIMITS["line_bytes"]`` long (read with that limit: a huge line is never held whole)."""

    def __init__(self, p: Path, data: bytes | None = None) -> None:
        self.p, self.n = p, 0
        self.fh = _open(p) if data is None else io.BytesIO(data)

    def take(self, k: int) -> tuple[list[tuple[int, bytes]], InputError | None]:
        """Up to ``k`` more ``(line number, bytes)``; and the error of the line after them
        if it is too long (then nothing more is read)."""
        limit = int(LIMITS["line_bytes"])
        readline, n, out = self.fh.readline, self.n, []
        while len(out) < k:
            raw = readline(limit + 1)
            if not raw:
                break
            n += 1
            if len(raw) > limit and not raw.endswith(b"\n"):
                self.n = n
                return out, InputError(f"{self.p}:{n}: line longer than {limit} bytes")
            if not raw.isspace():
                out.append((n, raw))
        self.n = n
        return out, None

    def close(self) -> None:
        self.fh.close()


def _object(p: Path, n: int, raw: bytes) -> dict:
    """Line ``n`` (``raw``) as a JSON object (:func:`_loads`)."""
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"{p}:{n}: not UTF-8 text (byte {exc.start} of the line)") from None
    try:
        obj = _loads(text)
    except json.JSONDecodeError as exc:
        raise InputError(f"{p}:{n}: not JSON ({exc.msg}, column {exc.colno})") from None
    except (ValueError, RecursionError) as exc:
        raise InputError(f"{p}:{n}: not JSON ({type(exc).__name__})") from None
    if not isinstance(obj, dict):
        raise InputError(f"{p}:{n}: expected a JSON object")
    return obj


# The fast path: a step as msgspec decodes and type-checks it in C. It accepts a subset of what
# the per-line path (:func:`_object`, :meth:`_Chunk.add`) accepts, with the same numbers (JSON
# integers as floats, the last of repeated keys); whatever it refuses goes to that path, which
# names the error. No NaN/Infinity, no bools, no strings, no numbers beyond the float range;
# "absent" and ``null`` differ where the per-line path tells them apart (UNSET).
_V2 = tuple[float, float]
_V3 = tuple[float, float, float]
_M2 = tuple[_V2, _V2]
_M3 = tuple[_V3, _V3, _V3]


class _JOdom(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    delta: _V3
    cov: _M3


class _JView(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    fov: float
    max_range: float
    max_incidence: float
    pan: float = 0.0


class _JLine(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    z: _V2
    R: _M2
    segment: _M2 | msgspec.UnsetType = msgspec.UNSET
    z_map: _V2 | msgspec.UnsetType = msgspec.UNSET
    R_map: _M2 | msgspec.UnsetType = msgspec.UNSET
    truth_id: int = -1


class _JStep(msgspec.Struct, forbid_unknown_fields=True, gc=False):
    t: float
    odom: _JOdom | None = None  # null: as absent (the per-line path's obj.get)
    lines: list[_JLine] = []
    heading: _V2 | msgspec.UnsetType = msgspec.UNSET
    truth: _V3 | msgspec.UnsetType = msgspec.UNSET
    view: _JView | None = None


_decode = msgspec.json.Decoder(_JStep).decode
_UNSET = msgspec.UNSET
_chain = itertools.chain.from_iterable


def _flat(values: list, shape: tuple[int, ...]) -> NDArray[np.float64]:
    """Fixed-shape tuples of floats as one array (len, *shape)."""
    it = _chain(values) if len(shape) == 1 else _chain(_chain(values))
    return np.fromiter(it, dtype=float, count=len(values) * math.prod(shape)).reshape(
        len(values), *shape)


@contextlib.contextmanager
def _gc_paused() -> Iterator[None]:
    """The cyclic garbage collector paused (if it runs) inside the block."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


def _fast_steps(p: Path, group: list[tuple[int, bytes]], first_index: int, last_t: float,
                n_landmarks: int) -> tuple[_Chunk, Iterator[Step]] | None:
    """The steps of ``group`` by the fast path (:func:`_fast_decode`, then the checks of
    :meth:`_Chunk.checked`; the steps are made as they are taken), or ``None`` for the
    per-line path. The garbage collector is paused meanwhile: the decoded objects (about 90 a
    step, no cycles among them, all freed before it returns) would otherwise trigger a
    collection every few steps, each scanning every object still alive."""
    with _gc_paused():
        got = _fast_decode(group, first_index == 0, last_t, n_landmarks)
        if got is None:
            return None
        return got[0], got[0].checked(p, first_index, [], *got[1])


def _fast_batch(group: list[tuple[int, bytes]], first: bool, n_landmarks: int
                ) -> list | None:
    """Up to :data:`_BATCH` lines decoded (:data:`_decode`) and turned into float arrays, or
    ``None`` when a line fails a check of :meth:`_Chunk.add` (but the time order, which the
    caller checks). Returns ``[t, odometry rows, delta, cov, pose rows, truth, heading rows,
    heading, view rows, views, lines per step, z, R, rows of lines with a segment (line
    index), segments, map-frame lines (line index), z_map, R_map, truth ids]``."""
    try:
        S = [_decode(raw) for _, raw in group]
    except (msgspec.DecodeError, RecursionError):
        return None
    n = len(S)
    o0 = 1 if first else 0
    odoms = [s.odom for s in S[o0:]]
    if any(o is None for o in odoms):
        return None
    per_step = [s.lines for s in S]
    n_lines = [len(x) for x in per_step]
    if max(n_lines) > LIMITS["lines"]:
        return None
    flat = list(_chain(per_step))
    tids = [ln.truth_id for ln in flat]
    if tids and (min(tids) < -1 or max(tids) > n_landmarks or 0 in tids):
        return None
    seg = [j for j, ln in enumerate(flat) if ln.segment is not _UNSET]
    zm = [j for j, ln in enumerate(flat) if ln.z_map is not _UNSET]
    if zm != [j for j, ln in enumerate(flat) if ln.R_map is not _UNSET]:
        return None
    pose = [i for i, s in enumerate(S) if s.truth is not _UNSET]
    head = [i for i, s in enumerate(S) if s.heading is not _UNSET]
    vrow = [i for i, s in enumerate(S) if s.view is not None]
    views = [S[i].view for i in vrow]
    return [
        np.array([s.t for s in S], dtype=float), np.arange(o0, n),
        _flat([o.delta for o in odoms], (3,)), _flat([o.cov for o in odoms], (3, 3)),
        np.array(pose, dtype=np.int64), _flat([S[i].truth for i in pose], (3,)),
        np.array(head, dtype=np.int64), _flat([S[i].heading for i in head], (2,)),
        np.array(vrow, dtype=np.int64),
        _flat([(v.pan, v.fov, v.max_range, v.max_incidence) for v in views], (4,)),
        np.array(n_lines, dtype=np.int64),
        _flat([ln.z for ln in flat], (2,)), _flat([ln.R for ln in flat], (2, 2)),
        np.array(seg, dtype=np.int64), _flat([flat[j].segment for j in seg], (2, 2)),
        np.array(zm, dtype=np.int64), _flat([flat[j].z_map for j in zm], (2,)),
        _flat([flat[j].R_map for j in zm], (2, 2)), np.array(tids, dtype=np.int64)]


#: lines decoded at a time by the fast path: its objects stay in the CPU caches (32 was the
#: fastest of 8-512 on the benchmark file, 128 about 20 % slower, 512 about 60 %)
_BATCH = 32
_ROW_INDEX, _LINE_INDEX = (1, 4, 6, 8), (13, 15)  # the index columns of _fast_batch


def _fast_decode(group: list[tuple[int, bytes]], first: bool, last_t: float, n_landmarks: int
                 ) -> tuple[_Chunk, tuple[NDArray, ...]] | None:
    """The lines of ``group`` decoded (:func:`_fast_batch`, batch by batch) with
    :meth:`_Chunk.add`'s checks vectorised: a chunk and the float arrays
    :meth:`_Chunk.checked` takes, or ``None`` when a line fails any of them (the per-line
    path then finds and names the failure). ``first``: the group starts with the file's first
    step (no odometry needed, any ignored)."""
    parts = []
    rows = lines = 0
    for b in range(0, len(group), _BATCH):
        part = _fast_batch(group[b:b + _BATCH], first and b == 0, n_landmarks)
        if part is None:
            return None
        for k in _ROW_INDEX:
            part[k] += rows
        for k in _LINE_INDEX:
            part[k] += lines
        rows += len(part[0])
        lines += len(part[11])
        parts.append(part)
    (t, odom, delta, q, pose, truth, head, heading, vrow, views, counts, z, R, seg, segs, zm,
     zms, Rms, tid) = (np.concatenate(col) for col in zip(*parts, strict=True))
    if not (t[0] > last_t and np.all(np.abs(t) <= LIMITS["time"]) and np.all(t[1:] > t[:-1])):
        return None
    c = _Chunk(float(t[-1]))
    c.lineno = [ln for ln, _ in group]
    c.t = t  # type: ignore[assignment]
    c.odom, c.pose, c.head, c.vrow = odom.tolist(), pose.tolist(), head.tolist(), vrow.tolist()
    c.n_lines = counts.tolist()
    c.l_row = np.repeat(np.arange(len(t)), counts)  # type: ignore[assignment]
    c.l_k = (np.arange(len(z)) - np.repeat(np.cumsum(counts) - counts, counts)).tolist()
    c.seg, c.zm = seg, zm
    return c, (t, delta, q, truth, heading, views, z, R, segs, zms, Rms, tid)


def _slow_chunk(p: Path, group: list[tuple[int, bytes]], chunk: _Chunk, first: bool,
                n_landmarks: int) -> InputError | None:
    """The per-line path: each line of ``group`` parsed and structure-checked into ``chunk``
    up to the first failure, which it returns (the chunk's numbers are checked after)."""
    for n, raw in group:
        w = _Where(p, n)
        try:
            obj = _object(p, n, raw)
            bad = _bool_path(obj) if b"true" in raw or b"false" in raw else None
            if bad:  # numpy would read a bool as 0 or 1
                raise w.fail(bad, "expected a number, got true or false")
            chunk.add(w, obj, first and not len(chunk), n_landmarks)
        except InputError as exc:
            return exc
    return None


def _read(p: Path, max_steps: int | None, fast: bool = True, data: bytes | None = None
          ) -> tuple[_Header, Iterator[Step]]:
    """The header (read at once) and an iterator over the steps (lazy, in chunks) of file
    ``p`` (of ``data``, named ``p``, if given). ``fast``: try :func:`_fast_steps` on each
    chunk before the per-line path (``False``: the per-line path only, for tests comparing
    the two)."""
    lines = _Lines(p, data)
    try:
        first, error = lines.take(1)
        if error is not None:
            raise error
        if not first:
            raise InputError(f"{p}: empty (expected a header line and steps)")
        header = _header(_Where(p, first[0][0]), _object(p, *first[0]), p.stem)
    except BaseException:
        lines.close()
        raise

    def steps() -> Iterator[Step]:
        try:
            yield from chunks()
        finally:
            lines.close()

    def chunks() -> Iterator[Step]:
        n_lm = len(header.truth.landmarks)
        count, truth0, last_t = 0, None, -math.inf
        limit = math.inf if max_steps is None else max_steps
        while count < limit:
            # an unreadable line waits for the chunk's earlier lines
            group, pending = lines.take(min(CHUNK if count else FIRST_CHUNK, limit - count))
            if not group:
                if pending is not None:
                    raise pending
                break
            got = _fast_steps(p, group, count, last_t, n_lm) if fast else None
            if got is not None:
                chunk, out = got
            else:
                chunk = _Chunk(last_t)
                pending = _slow_chunk(p, group, chunk, count == 0, n_lm) or pending
                if not len(chunk):
                    raise pending  # type: ignore[misc]
                out = chunk.steps(p, count)  # the chunk's errors come before a pending one
            rows = len(chunk.lineno)
            has = np.zeros(rows, dtype=bool)
            has[chunk.pose] = True
            truth0 = bool(has[0]) if truth0 is None else truth0
            odd = np.flatnonzero(has != truth0)
            # not ``yield from``: a value sent in (the runner sends estimates) is ignored
            for st in itertools.islice(out, int(odd[0]) if len(odd) else None):  # noqa: UP028
                yield st
            if len(odd):
                raise _Where(p, chunk.lineno[odd[0]]).fail(
                    "truth", f"given on some steps only (all or none; the first step "
                    f"{'has' if truth0 else 'has none'})")
            count += rows
            last_t = chunk.last_t
            if pending is not None:
                raise pending
        if count < 2 and count < limit:
            raise InputError(f"{p}: fewer than two steps")

    return header, steps()


def read_steps(path: str | Path, max_steps: int | None = None) -> Scenario:
    """A step-stream file as a :class:`~linesam.steps.Scenario` whose ``steps`` is a lazy
    :class:`StepStream` (at most ``max_steps`` steps). The header and the first two steps are
    checked here; the rest as a pass over ``steps`` reaches them."""
    p = Path(path)
    header, it = _read(p, max_steps)
    for _ in itertools.islice(it, 2):  # a file of fewer than two steps fails here
        pass
    meta = dict(header.metadata)
    meta.update(dataset="steps", file=str(p), clutter_density=header.clutter_density)
    return Scenario(header.name, StepStream(p, max_steps), header.truth, meta)  # type: ignore[arg-type]


def check_steps_data(data: bytes, name: str | Path) -> int:
    """Check step-stream file content ``data`` (not yet written) as :func:`read_steps` and a
    whole pass over its steps would, every line and every bound: its number of steps, or the
    :class:`~linesam.errors.InputError` the reader would raise, naming ``name`` as the file."""
    _, it = _read(Path(name), None, data=data)
    return sum(1 for _ in it)


def _f(a: Any) -> Any:
    return np.asarray(a, dtype=float).tolist()


def step_record(st: Step) -> dict[str, Any]:
    """One step as the file's JSON object."""
    rec: dict[str, Any] = {"t": float(st.time)}
    if st.odometry is not None:
        rec["odom"] = {"delta": _f(st.odometry.delta), "cov": _f(st.odometry.cov)}
    m = st.measurements
    lines = []
    for k in range(len(m)):
        item: dict[str, Any] = {"z": _f(m.z_vehicle[k]), "R": _f(m.R_vehicle[k])}
        if np.all(np.isfinite(m.segments_vehicle[k])):
            item["segment"] = _f(m.segments_vehicle[k])
        if m.z_map is not None:
            item["z_map"], item["R_map"] = _f(m.z_map[k]), _f(m.R_map[k])
        if m.truth_id is not None and int(m.truth_id[k]) != -1:
            item["truth_id"] = int(m.truth_id[k])
        lines.append(item)
    rec["lines"] = lines
    if st.heading is not None:
        rec["heading"] = [float(st.heading[0]), float(st.heading[1])]
    if st.true_pose is not None:
        rec["truth"] = _f(st.true_pose)
    if st.view is not None:
        v = st.view
        rec["view"] = {"pan": v.pan, "fov": v.fov, "max_range": v.max_range,
                       "max_incidence": v.max_incidence}
    return rec


def header_record(name: str, truth: GroundTruth | None = None, clutter_density: float = 0.0,
                  metadata: dict[str, Any] | None = None) -> dict[str, Any]:
    rec: dict[str, Any] = {"format": FORMAT, "version": VERSION, "name": name,
                           "clutter_density": float(clutter_density)}
    if truth is not None and truth.landmarks:
        lms = []
        for lm in truth.landmarks:
            if lm.arc is not None:
                a = lm.arc
                lms.append({"name": lm.name, "arc": {"centre": _f(a.centre), "radius": a.radius,
                                                     "start": a.start, "span": a.span}})
            else:
                lms.append({"name": lm.name, "segment": _f(lm.segment)})
        rec["landmarks"] = lms
    if metadata:
        rec["metadata"] = metadata
    return rec


def steps_text(scenario: Scenario) -> str:
    """A scenario as step-stream text (what :func:`read_steps` reads back)."""
    head = header_record(scenario.name, scenario.truth,
                         scenario.metadata.get("clutter_density", 0.0))
    return "\n".join(json.dumps(r) for r in [head, *map(step_record, scenario.steps)]) + "\n"


def load(source: str | None, seed: int = 0, max_steps: int | None = None) -> Scenario:
    """The dataset registry's loader (:mod:`linesam.datasets.registry`): the step-stream file
    ``source`` (``seed`` unused: nothing is simulated), its first ``max_steps`` steps if given."""
    if not source:
        raise InputError("steps: needs a file (steps:FILE)")
    return read_steps(source, max_steps)
