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

Every error is an :class:`~linesam.errors.InputError` ``FILE:LINE: field 'NAME': problem``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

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


class _Where:
    def __init__(self, path: Path, line: int) -> None:
        self.path, self.line = path, line

    def fail(self, field: str, why: str) -> InputError:
        return InputError(f"{self.path}:{self.line}: field '{field}': {why}")


def _array(w: _Where, field: str, value: Any, shape: tuple[int, ...]) -> NDArray[np.float64]:
    try:
        a = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise w.fail(field, f"expected numbers of shape {shape}") from None
    if a.shape != shape:
        raise w.fail(field, f"expected shape {list(shape)}, got {list(a.shape)}")
    if not np.all(np.isfinite(a)):
        raise w.fail(field, "non-finite value")
    return a


def _cov(w: _Where, field: str, value: Any, n: int, definite: bool) -> NDArray[np.float64]:
    c = _array(w, field, value, (n, n))
    scale = max(float(np.max(np.abs(c))), 1e-300)
    if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12 * scale):
        raise w.fail(field, "covariance is not symmetric")
    ev = np.linalg.eigvalsh(c)
    if ev.min() < -1e-12 * scale or (definite and ev.min() <= 0):
        kind = "definite" if definite else "semi-definite"
        raise w.fail(field, f"covariance is not positive {kind} (smallest eigenvalue "
                     f"{ev.min():.3g})")
    return 0.5 * (c + c.T)


def _number(w: _Where, field: str, value: Any, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise w.fail(field, f"expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise w.fail(field, f"must be positive, got {value!r}")
    return float(value)


def _unknown(w: _Where, obj: dict, known: set[str], prefix: str) -> None:
    extra = sorted(set(obj) - known)
    if extra:
        name = repr(extra[0])[1:-1]  # a key with a newline stays on one line
        raise w.fail(prefix + name, f"unknown key (known: {', '.join(sorted(known))})")


def _line(w: _Where, k: int, item: Any, pose: NDArray | None):
    f = f"lines[{k}]"
    if not isinstance(item, dict):
        raise w.fail(f, "expected an object with z and R")
    _unknown(w, item, _LINE_KEYS, f + ".")
    for key in ("z", "R"):
        if key not in item:
            raise w.fail(f"{f}.{key}", "missing")
    z = _array(w, f + ".z", item["z"], (2,))
    if z[0] < 0:
        raise w.fail(f + ".z", f"rho must be >= 0 (normal form), got {z[0]}")
    z[1] = wrap_angle(z[1])
    R = _cov(w, f + ".R", item["R"], 2, definite=True)
    seg = (_array(w, f + ".segment", item["segment"], (2, 2)) if "segment" in item
           else np.full((2, 2), np.nan))
    if "z_map" in item:
        zm = _array(w, f + ".z_map", item["z_map"], (2,))
        zm[1] = wrap_angle(zm[1])
        Rm = _cov(w, f + ".R_map", item.get("R_map"), 2, definite=True)
    elif pose is not None:
        tm = g(pose, z)
        zm, Rm = tm.line, tm.J_line @ R @ tm.J_line.T
    else:
        zm = Rm = None
    tid = item.get("truth_id", -1)
    if isinstance(tid, bool) or not isinstance(tid, int) or tid < -1:
        raise w.fail(f + ".truth_id", f"expected an integer >= -1, got {tid!r}")
    return z, R, seg, zm, Rm, tid


def _landmarks(w: _Where, items: Any) -> GroundTruth:
    if not isinstance(items, list):
        raise w.fail("landmarks", "expected a list")
    out = []
    for i, lm in enumerate(items):
        f = f"landmarks[{i}]"
        if not isinstance(lm, dict) or ("segment" in lm) == ("arc" in lm):
            raise w.fail(f, "expected an object with either segment or arc")
        _unknown(w, lm, {"name", "segment", "arc"}, f + ".")
        name = str(lm.get("name", f"L{i + 1}"))
        if "segment" in lm:
            seg = _array(w, f + ".segment", lm["segment"], (2, 2))
            if np.allclose(seg[0], seg[1]):
                raise w.fail(f + ".segment", "the two end points coincide")
            out.append(Landmark(i + 1, name, segment=seg))
        else:
            a = lm["arc"]
            if not isinstance(a, dict):
                raise w.fail(f + ".arc", "expected an object centre, radius, start, span")
            _unknown(w, a, {"centre", "radius", "start", "span"}, f + ".arc.")
            try:
                arc = Arc(tuple(_array(w, f + ".arc.centre", a.get("centre"), (2,))),
                          _number(w, f + ".arc.radius", a.get("radius"), positive=True),
                          _number(w, f + ".arc.start", a.get("start")),
                          _number(w, f + ".arc.span", a.get("span"), positive=True))
            except ValueError as exc:
                raise w.fail(f + ".arc", str(exc)) from None
            out.append(Landmark(i + 1, name, arc=arc))
    return GroundTruth(tuple(out))


def read_steps(path: str | Path) -> Scenario:
    """Parse a step-stream file into a :class:`~linesam.steps.Scenario` (all of it validated
    before anything runs)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise InputError(f"{p}: no such file") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise InputError(f"{p}:{line}: not UTF-8 text (byte {exc.start})") from None
    header: dict | None = None
    steps: list[Step] = []
    last_t = -math.inf
    truth = GroundTruth(())
    for n, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        w = _Where(p, n)
        try:
            obj = json.loads(line, parse_constant=lambda c: float("nan"))
        except json.JSONDecodeError as exc:
            raise InputError(f"{p}:{n}: not JSON ({exc.msg}, column {exc.colno})") from None
        if not isinstance(obj, dict):
            raise InputError(f"{p}:{n}: expected a JSON object")
        if header is None:
            if obj.get("format") != FORMAT:
                raise w.fail("format", f"expected {FORMAT!r} on the first line")
            if obj.get("version") != VERSION:
                raise w.fail("version", f"expected {VERSION}, got {obj.get('version')!r}")
            _unknown(w, obj, _HEADER_KEYS, "")
            header = obj
            if "landmarks" in obj:
                truth = _landmarks(w, obj["landmarks"])
            if "clutter_density" in obj:
                cd = _number(w, "clutter_density", obj["clutter_density"])
                if cd < 0:
                    raise w.fail("clutter_density", "must be >= 0")
            if not isinstance(obj.get("metadata", {}), dict):
                raise w.fail("metadata", "expected an object")
            continue
        _unknown(w, obj, _STEP_KEYS, "")
        if "t" not in obj:
            raise w.fail("t", "missing")
        t = _number(w, "t", obj["t"])
        if t <= last_t:
            raise w.fail("t", f"time must increase (previous step {last_t}, this {t})")
        last_t = t
        odo = None
        if steps:
            if "odom" not in obj:
                raise w.fail("odom", "missing (every step but the first needs odometry)")
            o = obj["odom"]
            if not isinstance(o, dict):
                raise w.fail("odom", "expected an object with delta and cov")
            _unknown(w, o, {"delta", "cov"}, "odom.")
            delta = _array(w, "odom.delta", o.get("delta"), (3,))
            delta[2] = wrap_angle(delta[2])
            odo = Odometry(delta, _cov(w, "odom.cov", o.get("cov"), 3, definite=False))
        pose = None
        if "truth" in obj:
            pose = _array(w, "truth", obj["truth"], (3,))
            pose[2] = wrap_angle(pose[2])
        heading = None
        if "heading" in obj:
            hd = _array(w, "heading", obj["heading"], (2,))
            if hd[1] <= 0:
                raise w.fail("heading", "its standard deviation must be positive")
            heading = (float(wrap_angle(hd[0])), float(hd[1]))
        view = None
        if "view" in obj:
            v = obj["view"]
            if not isinstance(v, dict):
                raise w.fail("view", "expected an object")
            _unknown(w, v, {"pan", "fov", "max_range", "max_incidence"}, "view.")
            view = SensorView(_number(w, "view.pan", v.get("pan", 0.0)),
                              _number(w, "view.fov", v.get("fov"), positive=True),
                              _number(w, "view.max_range", v.get("max_range"), positive=True),
                              _number(w, "view.max_incidence", v.get("max_incidence"),
                                      positive=True))
        items = obj.get("lines", [])
        if not isinstance(items, list):
            raise w.fail("lines", "expected a list")
        parsed = [_line(w, k, it, pose) for k, it in enumerate(items)]
        if parsed:
            z, R, seg, zm, Rm, tid = zip(*parsed, strict=True)
            with_map = all(x is not None for x in zm)
            meas = LineMeasurements(np.array(z), np.array(R), np.array(seg),
                                    np.array(zm) if with_map else None,
                                    np.array(Rm) if with_map else None,
                                    np.array(tid, dtype=np.int64))
        else:
            meas = LineMeasurements.empty(with_map=pose is not None)
        steps.append(Step(len(steps), t, odo, meas, view, pose, heading))
    if header is None:
        raise InputError(f"{p}: empty (expected a header line and steps)")
    if len(steps) < 2:
        raise InputError(f"{p}: fewer than two steps")
    with_truth = [s.true_pose is not None for s in steps]
    if any(with_truth) and not all(with_truth):
        k = with_truth.index(not with_truth[0])
        raise InputError(f"{p}: step {k}: field 'truth': given on some steps only (all or "
                         "none)")
    meta = dict(header.get("metadata", {}))
    meta.update(dataset="steps", file=str(p),
                clutter_density=float(header.get("clutter_density", 0.0)))
    return Scenario(str(header.get("name", p.stem)), steps, truth, meta)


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
    scen = read_steps(source)
    if max_steps is not None:
        scen.steps = scen.steps[:max_steps]
    return scen
