"""Estimator back-ends behind one interface (:mod:`linesam.backends.base`), and their registry.

A back-end is one module of this package with a class decorated ``@register``, plus its line in
:data:`BUILTIN`: the registry answers names, descriptions and kinds from that table, and
imports a back-end's module (some import gtsam, which takes a while) only when its class or
config is asked for, so that ``linesam backends`` and every error about a back-end name or a
config value come back at once. ``tests/test_registry.py`` checks that the table and the
decorated classes agree exactly, and prints the line a new back-end needs. ``linesam
backends`` lists them; every default list (presets, the marina run, figure styles) is derived
from the registry.
"""

from __future__ import annotations

import importlib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any

from linesam.backends.base import (
    _REGISTRY,
    Context,
    Estimate,
    Estimator,
    MapEstimate,
    Result,
    register,
)
from linesam.config import ConfigSection
from linesam.errors import ConfigError


@dataclass(frozen=True)
class Declared:
    """A built-in back-end as known before its module is imported: ``target``
    ``"module:Class"`` (the module relative to this package), the class's ``description``,
    ``uses_true_pose`` and ``baseline``, and ``config``: ``"module:Class"`` of its config
    section when that lives in a module lighter to import than the class's (None: the class's
    own ``Config``)."""

    target: str
    description: str
    uses_true_pose: bool = False
    baseline: bool = False
    config: str | None = None


#: every built-in back-end by name (tests/test_registry.py: exactly the ``@register`` classes)
BUILTIN: dict[str, Declared] = {
    "batch": Declared("smoothers.batch:BatchSmoother", "batch smoothing (LM / GN / Dogleg) of "
                      "the whole graph, custom line factors",
                      config="smoothers.config:SmootherConfig"),
    "dr": Declared("dead_reckoning:DeadReckoning", "dead reckoning from odometry (baseline)",
                   baseline=True),
    "ekf": Declared("ekf_slam:EKFSLAM", "EKF-SLAM, pose + line map, piecewise observation "
                    "model"),
    "isam2": Declared("smoothers.online:ISAM2Smoother", "iSAM2 incremental smoothing with "
                      "custom line factors", config="smoothers.config:SmootherConfig"),
    "kf": Declared("kf_map:KFMap", "Kalman-filter line mapping with the true pose (thesis "
                   "Sec. 4.5)", uses_true_pose=True),
    "phd": Declared("gmphd_map:GMPHDMap", "GM-PHD line mapping with the true pose (thesis "
                    "Sec. 4.5)", uses_true_pose=True),
    "rbphd": Declared("rbphd:RBPHDSLAM", "RB-PHD-SLAM: particles over the trajectory, a "
                      "GM-PHD line map each"),
    "submap": Declared("submap_slam:SubmapSLAM", "EKF sub-map SLAM with sequential map "
                       "joining"),
    "ukf": Declared("ukf_slam:UKFSLAM", "UKF-SLAM, pose + line map, branch-aware sigma "
                    "points"),
}


def _attribute(target: str) -> Any:
    """``"module:Name"`` (module relative to this package) imported and looked up."""
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(f"{__name__}.{module}"), attr)


def names() -> list[str]:
    """Every back-end name, built-in or registered, sorted (imports no back-end)."""
    return sorted(BUILTIN.keys() | _REGISTRY.keys())


def _known(name: Any) -> bool:
    try:
        return name in BUILTIN or name in _REGISTRY
    except TypeError:  # a name that is not a string (e.g. a TOML list)
        return False


def check_name(name: Any) -> None:
    """A :class:`ConfigError` listing the names unless back-end ``name`` exists (imports no
    back-end)."""
    if not _known(name):
        raise ConfigError(f"unknown back-end {name!r} (available: {', '.join(names())})")


def backend_class(name: str) -> type[Estimator]:
    """The class of back-end ``name`` (importing its module if it is not imported yet)."""
    check_name(name)
    if name not in _REGISTRY:
        _attribute(BUILTIN[name].target)
    return _REGISTRY[name]


def config_class(name: str) -> type[ConfigSection]:
    """The config section of back-end ``name``, imported without the back-end's module when
    :data:`BUILTIN` names a lighter one."""
    check_name(name)
    declared = BUILTIN.get(name)
    if name in _REGISTRY or declared is None or declared.config is None:
        return backend_class(name).Config
    return _attribute(declared.config)


def description(name: str) -> str:
    """The one-line description of back-end ``name`` (imports no built-in back-end)."""
    check_name(name)
    return BUILTIN[name].description if name in BUILTIN else _REGISTRY[name].description


def _kind(name: str) -> tuple[bool, bool]:
    """``(uses_true_pose, baseline)`` of a known back-end, without importing a built-in."""
    c = BUILTIN.get(name) or _REGISTRY[name]
    return c.uses_true_pose, c.baseline


class _Classes(Mapping[str, type[Estimator]]):
    """Back-end classes by name; a class is imported when it is looked up, so iterating over
    the names (``list(available())``) imports none."""

    def __getitem__(self, name: str) -> type[Estimator]:
        if not _known(name):
            raise KeyError(name)
        return backend_class(name)

    def __iter__(self) -> Iterator[str]:
        return iter(names())

    def __len__(self) -> int:
        return len(names())


def available() -> Mapping[str, type[Estimator]]:
    """Every back-end by name, in name order (a class is imported when it is looked up)."""
    return _Classes()


def mapping_backends() -> list[str]:
    """Mapping-only back-ends (they use the true pose), in name order."""
    return [n for n in names() if _kind(n)[0]]


def pose_backends(include_baseline: bool = False) -> list[str]:
    """Back-ends that estimate the pose from the sonar (and the baseline if asked)."""
    return [n for n in names() if not _kind(n)[0] and (include_baseline or not _kind(n)[1])]


#: scipy modules the back-ends import where they use them (so that the command line starts
#: fast); :func:`create` loads them first, so that no timed step pays their one-off import
#: (about 2 s on this project's machines; it made the arena's kf 4 -> 48 ms per step over 50
#: steps)
LAZY_NUMERICS = ("scipy.optimize", "scipy.special", "scipy.stats")


def create(name: str, config: dict[str, Any] | None, context: Context) -> Estimator:
    """Instantiate back-end ``name`` from a (partial) config mapping, validated, with the
    numerical libraries it loads lazily (:data:`LAZY_NUMERICS`) already imported."""
    cls = backend_class(name)
    est = cls(cls.Config.from_mapping(config or {}, f"backends.{name}"), context)
    for module in LAZY_NUMERICS:
        importlib.import_module(module)
    return est


__all__ = [
    "BUILTIN",
    "Context",
    "Declared",
    "Estimate",
    "Estimator",
    "MapEstimate",
    "Result",
    "available",
    "backend_class",
    "check_name",
    "config_class",
    "create",
    "description",
    "mapping_backends",
    "names",
    "pose_backends",
    "register",
]
