"""Typed, validated configuration sections built from TOML tables.

Each section is a frozen dataclass deriving from :class:`ConfigSection`; every field declares
its type and its bounds in one place, the annotation:

.. code-block:: python

    @dataclass(frozen=True)
    class BeamConfig(ConfigSection):
        threshold: Annotated[int, Range(0, 255)] = 60
        max_range: Annotated[float, Range(0.0, 1000.0)] = 30.0
        noise_std: tuple[Annotated[float, Range(0, 100)], Annotated[float, Range(0, 180)]] = ...
        frame: Literal["map", "vehicle"] = "map"

``from_mapping`` takes a (possibly partial) mapping, rejects unknown keys, wrongly typed values,
non-finite numbers (TOML has ``nan`` and ``inf``), numbers outside their :class:`Range` (a
number without one is still bounded by :data:`MAGNITUDE`) and
strings outside their ``Literal`` with a :class:`~linesam.errors.ConfigError` naming the dotted
key (``exc.key``), fills the rest with the defaults, then calls ``validate`` for the few checks
that relate two fields. :func:`config_file` adds the file and the key's line to such a message.
:func:`parse_seeds` reads the seed lists of ``--seeds`` and of a sweep's ``seeds``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import re
import tomllib
import types
import typing
from collections.abc import Iterator
from pathlib import Path
from typing import Any, Self

from linesam.errors import ConfigError


def keyed_error(key: str, message: str) -> ConfigError:
    """A ConfigError that remembers its dotted ``key``, so :func:`config_file` can name the
    line that sets it."""
    exc = ConfigError(message)
    exc.key = key  # type: ignore[attr-defined]  # for config_file's line lookup
    return exc


@dataclasses.dataclass(frozen=True)
class Range:
    """Closed bounds ``lo <= value <= hi`` of a numeric field (every number must be finite)."""

    lo: float
    hi: float

    def check(self, key: str, value: float) -> None:
        if not (self.lo <= value <= self.hi):
            raise keyed_error(key, f"{key} = {value!r} is out of range [{self.lo}, {self.hi}]")


@dataclasses.dataclass(frozen=True)
class Tunable:
    """A numeric field ``linesam tune`` may search (``linesam.evaluation.tuning``): from ``lo``
    to ``hi`` (inside the field's :class:`Range`, in the field's own units) on ``scale``
    "linear", "log" (``lo > 0``) or "log1m" (``1 - value`` on a log scale: a probability near
    1, ``hi < 1``); ``backends``: only for these back-ends (empty: every back-end whose section
    has the field); ``policies``: the attention policies that read the field (a field of
    ``[attention]`` is tuned only for these; ``linesam tune --policy``). Declared in the field's
    ``Annotated`` beside its ``Range``; it changes no validation."""

    lo: float
    hi: float
    scale: typing.Literal["linear", "log", "log1m"] = "linear"
    backends: tuple[str, ...] = ()
    policies: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if not (self.lo < self.hi) or (self.scale == "log" and self.lo <= 0) or (
                self.scale == "log1m" and self.hi >= 1):
            raise ValueError(f"Tunable({self.lo}, {self.hi}, {self.scale!r}): empty range or "
                             "one its scale cannot take")  # a declaration bug


def check_range(where: str, key: str, value: float, lo: float, hi: float) -> None:
    """Raise ConfigError unless ``lo <= value <= hi`` (for checks relating two fields)."""
    Range(lo, hi).check(f"{where}.{key}" if where else key, value)


#: the largest magnitude of any configuration number, also of those without a :class:`Range`
#: (far beyond every physical bound; a larger one is a typo that would overflow downstream)
MAGNITUDE = 1e15
#: Python's limit on the digits of an integer it converts from text (``tomllib`` fails past it)
MAX_INT_DIGITS = 4300


def _number(where: str, value: Any, integer: bool, ranged: bool = False) -> int | float:
    """``value`` as a finite number; within :data:`MAGNITUDE` unless ``ranged`` (the field
    declares its own :class:`Range`)."""
    if integer:
        if isinstance(value, bool) or not isinstance(value, int):
            raise keyed_error(where, f"{where} must be an integer, got {value!r}")
        if not ranged and abs(value) > MAGNITUDE:
            raise keyed_error(where, f"{where} = {value:.3e} is beyond the largest "
                              f"configuration magnitude {MAGNITUDE:g}")
        return value
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise keyed_error(where, f"{where} must be a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the float range
        v = math.inf
    if not math.isfinite(v):
        raise keyed_error(where, f"{where} must be a finite number, got {value!r}")
    if not ranged and abs(v) > MAGNITUDE:
        raise keyed_error(where, f"{where} = {v:g} is beyond the largest configuration "
                          f"magnitude {MAGNITUDE:g}")
    return v


def _coerce(where: str, tp: Any, value: Any, ranged: bool = False) -> Any:
    """``value`` converted to the annotation ``tp`` and checked against its bounds
    (``ranged``: ``tp`` is the base of an annotation with a :class:`Range`)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        base, *meta = typing.get_args(tp)
        out = _coerce(where, base, value, any(isinstance(m, Range) for m in meta))
        for m in meta:
            if isinstance(m, Range):
                m.check(where, out)
        return out
    if isinstance(tp, type) and issubclass(tp, ConfigSection):
        return tp.from_mapping(value, where)
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        if isinstance(value, bool) or value not in choices:
            raise keyed_error(where, f"{where} must be one of {', '.join(map(repr, choices))}, "
                         f"got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise keyed_error(where,
                              f"{where} must be a list of {len(args)} numbers, got {value!r}")
        return tuple(_coerce(f"{where}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value,
                                                                                    strict=True)))
    if origin is typing.Union or origin is types.UnionType:
        if value is None:
            return None
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(where, args[0], value)
    if tp is float or tp is int:
        return _number(where, value, tp is int, ranged)
    if tp is bool:
        if not isinstance(value, bool):
            raise keyed_error(where, f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise keyed_error(where, f"{where} must be a string, got {value!r}")
        return value
    if tp is dict or origin is dict:
        if not isinstance(value, dict):
            raise keyed_error(where, f"{where} must be a table, got {type(value).__name__}")
        return value
    raise TypeError(f"{where}: unsupported configuration type {tp!r}")  # a declaration bug


@dataclasses.dataclass(frozen=True)
class ConfigSection:
    """Base of every configuration section."""

    @classmethod
    def hints(cls) -> dict[str, Any]:
        """Field annotations with their ``Annotated`` bounds."""
        return typing.get_type_hints(cls, include_extras=True)

    @classmethod
    def from_mapping(cls, data: Any = None, where: str = "") -> Self:
        if data is None:
            data = {}
        if not isinstance(data, dict):
            raise keyed_error(where, f"{where or cls.__name__} must be a table, got "
                         f"{type(data).__name__} {data!r}")
        hints = cls.hints()
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        prefix = f"{where}." if where else ""
        if unknown:
            raise keyed_error(f"{prefix}{unknown[0]}", f"unknown key {prefix}{unknown[0]} "
                         f"(known: {', '.join(sorted(names))})")
        kwargs = {k: _coerce(f"{prefix}{k}", hints[k], v) for k, v in data.items()}
        obj = cls(**kwargs)
        obj.validate(where)
        return obj

    def validate(self, where: str) -> None:
        """Checks relating two fields; override in the sections that have any (the bounds of
        single fields are declared in the annotations)."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, ConfigSection) else (
                list(v) if isinstance(v, tuple) else v)
        return out


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a syntax or encoding error becomes a ConfigError naming file and line."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such configuration file") from None
    except IsADirectoryError:
        raise ConfigError(f"{p}: is a folder, not a configuration file") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].count(b"\n") + 1
        raise ConfigError(f"{p}:{line}: not UTF-8 text (byte 0x{raw[exc.start]:02x})") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: {exc}") from None
    except ValueError:  # an integer beyond Python's conversion limit (4300 digits)
        long = re.search(r"[0-9_]{%d,}" % MAX_INT_DIGITS, text)  # noqa: UP031
        line = f"{text[:long.start()].count(chr(10)) + 1}:" if long else ""
        raise ConfigError(f"{p}:{line} an integer of more than {MAX_INT_DIGITS} digits "
                          f"(configuration numbers are bounded by {MAGNITUDE:g})") from None


def _key_path(text: str) -> str:
    """``a . "b" .c`` -> ``a.b.c`` (TOML key, quotes and blanks removed)."""
    return ".".join(part.strip().strip("\"'") for part in text.split("."))


def key_line(text: str, key: str) -> int | None:
    """The line (1-based) of TOML ``text`` that sets dotted ``key`` (a table header or a
    ``key = value`` line), else of its nearest enclosing table; None when not found."""
    key = re.sub(r"(\[\d+\])+$", "", key)
    table, found, best = "", {}, None
    for n, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        m = re.match(r"^\[\[?([^\[\]]+)\]\]?\s*(#.*)?$", s)
        if m:
            table = _key_path(m.group(1))
            found.setdefault(table, n)
            continue
        m = re.match(r"^([A-Za-z0-9_\-.\"' ]+?)\s*=", s)
        if m:
            full = _key_path(m.group(1))
            found.setdefault(f"{table}.{full}" if table else full, n)
    parts = key.split(".")
    for i in range(len(parts), 0, -1):
        best = found.get(".".join(parts[:i]))
        if best is not None:
            return best
    return None


@contextlib.contextmanager
def config_file(path: str | Path | None) -> Iterator[None]:
    """Prefix a ConfigError raised inside with ``FILE:LINE:`` (the line that sets its key)."""
    try:
        yield
    except ConfigError as exc:
        msg = str(exc)
        if path is None or msg.startswith(f"{path}:"):
            raise
        line = None
        key = getattr(exc, "key", None)
        if key:
            with contextlib.suppress(OSError, UnicodeDecodeError):
                line = key_line(Path(path).read_text(encoding="utf-8"), key)
        raise ConfigError(f"{path}:{'' if line is None else f'{line}:'} {msg}") from None


#: Physical bounds of the numbers linesam reads from data files (step files, graph files),
#: declared once (the table in ``docs/steps-format.md``) and checked before anything is computed
#: from them: lengths [m], angles [rad] (before wrapping), times [s]. A covariance's variances
#: lie within the squares of the standard deviations' bounds.
DATA_LIMITS: dict[str, float] = {
    "time": 1e10,            # |t|: Unix seconds reach 1.7e9; a tenfold margin
    "length": 1e6,           # |x|, |y|, rho, dx, dy, end points, centres, radii: 1000 km
    "angle": 1e3,            # |angle| before wrapping (about 160 turns)
    "std_length": 1e3,       # largest standard deviation of a length
    "std_angle": math.pi,    # largest standard deviation of an angle
    "std_min": 1e-6,         # smallest standard deviation of a measurement or a heading
    "max_range": 1e4,        # a sonar's range
}


#: most seeds one ``--seeds`` may name (each is a full run; more is a typo, not a plan)
MAX_SEEDS = 100_000


def parse_seeds(text: str) -> list[int]:
    """``"0-19"``, ``"3"`` or ``"0,2,5-7"`` to a sorted list of distinct seeds (at most
    :data:`MAX_SEEDS`, counted before any list is built)."""
    spans: list[tuple[int, int]] = []
    for part in text.split(","):
        m = re.fullmatch(r"\s*(\d+)\s*(?:-\s*(\d+)\s*)?", part, flags=re.ASCII)
        lo = int(m.group(1)) if m else 0
        hi = int(m.group(2)) if m and m.group(2) is not None else lo
        if not m:
            raise ConfigError(f"--seeds {text!r}: {part.strip()!r} is not a seed or a range "
                              "(expected e.g. 0-19 or 0,3,5-7)")
        if hi < lo:
            raise ConfigError(f"--seeds {text!r}: the range {lo}-{hi} ends before it starts")
        if hi >= 2**32:
            raise ConfigError(f"--seeds {text!r}: seed {hi} is beyond 2^32 - 1")
        spans.append((lo, hi))
    count, end = 0, -1  # distinct seeds of the union of the spans
    for lo, hi in sorted(spans):
        if hi > end:
            count += hi - max(lo, end + 1) + 1
            end = hi
    if count > MAX_SEEDS:
        raise ConfigError(f"--seeds {text!r} names {count} seeds; at most {MAX_SEEDS} per run")
    return sorted({s for lo, hi in spans for s in range(lo, hi + 1)})
