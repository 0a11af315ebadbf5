"""The dataset registry: every dataset linesam can run on, by name, loaded on first use.

A dataset is one module with a loader ``load(source, seed=0, max_steps=None) -> Scenario``
(:class:`Loader`) and one :func:`register_dataset` entry naming it as ``"module:function"``;
the module is imported only when the dataset is loaded, so importing this registry costs no
numpy-heavy, gtsam, open3d or matplotlib import. ``source`` is what follows the name in a
dataset argument ``NAME[:SOURCE]`` (``steps:run.jsonl``: the file; ``marina:DIR``: the logs'
folder); ``seed`` seeds whatever the dataset simulates (the arena's path and noise, the
marina's simulated sonar); ``max_steps`` truncates the stream (``None``: all of it).
``steerable``: the dataset also has a simulator whose sonar pan is chosen step by step (the
closed loop of ``linesam attention``).

``bag:PATH`` reads a ROS bag through ``linesam import-bag``'s defaults; for other topics or a
sonar mounting, ``linesam import-bag`` writes a step-stream file that ``steps:FILE`` runs.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

from linesam.errors import ConfigError

if TYPE_CHECKING:
    from linesam.steps import Scenario


class Loader(Protocol):
    def __call__(self, source: str | None, seed: int = 0,
                 max_steps: int | None = None) -> Scenario: ...


@dataclass(frozen=True)
class DatasetInfo:
    """A registered dataset: its ``name``, a one-line ``summary``, its loader as
    ``"module:function"``, what its source is (``source``, e.g. ``"FILE"``; ``None``: it takes
    none), whether it needs one (``source_required``) and whether it is ``steerable``."""

    name: str
    summary: str
    loader: str
    source: str | None = None
    source_required: bool = False
    steerable: bool = False

    @property
    def usage(self) -> str:
        """How the dataset is named on a command line: ``arena``, ``steps:FILE``,
        ``marina[:DIR]``."""
        if self.source is None:
            return self.name
        return f"{self.name}:{self.source}" if self.source_required \
            else f"{self.name}[:{self.source}]"

    def load(self, source: str | None = None, seed: int = 0,
             max_steps: int | None = None) -> Scenario:
        """The dataset's scenario (imports its module on first use); ``source`` as parsed by
        :func:`dataset_info`."""
        module, fn = self.loader.split(":")
        loader: Loader = getattr(importlib.import_module(module), fn)
        return loader(source, seed, max_steps)


_REGISTRY: dict[str, DatasetInfo] = {}


def register_dataset(name: str, summary: str, loader: str, source: str | None = None,
                     source_required: bool = False, steerable: bool = False) -> DatasetInfo:
    """Register dataset ``name`` with its lazily imported ``loader`` (``"module:function"``)."""
    if ":" in name or not name:
        raise ValueError(f"dataset name {name!r} must be non-empty and contain no ':'")
    info = DatasetInfo(name, summary, loader, source, source_required, steerable)
    if name in _REGISTRY and _REGISTRY[name] != info:
        raise ValueError(f"dataset name {name!r} registered twice")
    _REGISTRY[name] = info
    return info


def available_datasets() -> dict[str, DatasetInfo]:
    """The registered datasets by name, in registration order."""
    return dict(_REGISTRY)


def dataset_info(text: str, steerable: bool = False) -> tuple[DatasetInfo, str | None]:
    """Parse a dataset argument ``NAME[:SOURCE]``: the registered dataset and its source
    (``None`` if none given). ``steerable``: the command needs a steerable one. An unknown
    (or, with ``steerable``, unsteerable) name is a :class:`ConfigError` listing the
    registered ones."""
    name, sep, source = text.partition(":")
    candidates = {n: d for n, d in _REGISTRY.items() if d.steerable or not steerable}
    if name not in candidates:
        kind = "dataset with a steerable sonar" if steerable and name in _REGISTRY \
            else "dataset"
        raise ConfigError(f"unknown {kind} {name!r} (available: "
                          f"{', '.join(d.usage for d in candidates.values())})")
    info = candidates[name]
    if sep and info.source is None:
        raise ConfigError(f"dataset {name!r} takes no source (got {text!r})")
    if info.source_required and not source:
        raise ConfigError(f"dataset {name!r} needs a source: {info.usage}")
    return info, (source if sep else None)


register_dataset("arena", "the thesis's simulated arena: five walls, an arc, a scanning "
                 "sonar with noise and clutter", "linesam.datasets.arena:load", steerable=True)
register_dataset("marina", "the St. Pere Pescador marina: navigation logs (DVL, MTi, DGPS) "
                 "with the recorded sonar log, or without it a sonar simulated over the "
                 "SYNTHETIC wall map", "linesam.datasets.marina.dataset:load", source="DIR",
                 steerable=True)
register_dataset("steps", "a step-stream file (docs/steps-format.md; `linesam import-bag` "
                 "writes one from a ROS bag)", "linesam.datasets.steps_file:load",
                 source="FILE", source_required=True)
register_dataset("bag", "a ROS 1 .bag file or ROS 2 bag folder, imported with `linesam "
                 "import-bag`'s defaults (topics by type; needs linesam[ros])",
                 "linesam.datasets.rosbag:load", source="PATH", source_required=True)

__all__ = ["DatasetInfo", "Loader", "available_datasets", "dataset_info", "register_dataset"]
