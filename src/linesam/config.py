"""Typed, validated configuration sections built from TOML tables.

Each section is a frozen dataclass deriving from :class:`ConfigSection`. ``from_mapping`` takes a
(possibly partial) mapping, rejects unknown keys and wrongly typed values with a
:class:`~linesam.errors.ConfigError` that names the dotted key, fills the rest with the
defaults, then calls ``validate`` for range checks.
"""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any, Self

from linesam.errors import ConfigError


def check_range(where: str, key: str, value: float, lo: float, hi: float) -> None:
    """Raise ConfigError unless ``lo <= value <= hi``."""
    if not (lo <= value <= hi):
        raise ConfigError(f"{where}.{key} = {value!r} is out of range [{lo}, {hi}]")


def _coerce(where: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if isinstance(tp, type) and issubclass(tp, ConfigSection):
        if not isinstance(value, dict):
            raise ConfigError(f"{where} must be a table, got {type(value).__name__}")
        return tp.from_mapping(value, where)
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple) or len(value) != len(args):
            raise ConfigError(f"{where} must be a list of {len(args)} numbers, got {value!r}")
        return tuple(_coerce(f"{where}[{i}]", a, v) for i, (a, v) in enumerate(zip(args, value,
                                                                                    strict=True)))
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None:
            return None
        return _coerce(where, args[0], value)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where} must be a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where} must be an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where} must be true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where} must be a string, got {value!r}")
        return value
    return value


@dataclasses.dataclass(frozen=True)
class ConfigSection:
    """Base of every configuration section."""

    @classmethod
    def from_mapping(cls, data: dict[str, Any] | None = None, where: str = "") -> Self:
        data = dict(data or {})
        hints = typing.get_type_hints(cls)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - names)
        prefix = f"{where}." if where else ""
        if unknown:
            raise ConfigError(
                f"unknown key {prefix}{unknown[0]} (known: {', '.join(sorted(names))})"
            )
        kwargs = {k: _coerce(f"{prefix}{k}", hints[k], v) for k, v in data.items()}
        obj = cls(**kwargs)
        obj.validate(where or cls.__name__)
        return obj

    def validate(self, where: str) -> None:
        """Range checks; override in sections that have any."""

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to_dict() if isinstance(v, ConfigSection) else (
                list(v) if isinstance(v, tuple) else v)
        return out


def load_toml(path: str | Path) -> dict[str, Any]:
    """Read a TOML file; a syntax error becomes a ConfigError naming file and line."""
    p = Path(path)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such configuration file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
