"""The back-end registry: its declared table (``linesam.backends.BUILTIN``) and the
``@register`` classes of ``linesam.backends`` agree exactly, so that names, descriptions and
kinds can be answered without importing a back-end (tests/test_cli_start.py)."""

from __future__ import annotations

import importlib
import json
import pkgutil
import subprocess
import sys

import pytest

import linesam.backends as B
from linesam.backends.base import _REGISTRY, Estimator
from linesam.backends.dead_reckoning import DeadReckoning
from linesam.errors import ConfigError

TABLE = "BUILTIN in src/linesam/backends/__init__.py"
HEAVY = ("gtsam", "open3d", "matplotlib", "scipy.stats")


def _registered() -> dict[str, type[Estimator]]:
    """Every class that a module of the package registers (each module imported)."""
    for mod in pkgutil.walk_packages(B.__path__, f"{B.__name__}."):
        importlib.import_module(mod.name)
    return {n: c for n, c in _REGISTRY.items() if c.__module__.startswith(f"{B.__name__}.")}


def _declaration(cls: type[Estimator]) -> str:
    """The line of :data:`BUILTIN` that declares ``cls``."""
    module = cls.__module__.removeprefix(f"{B.__name__}.")
    flags = "".join(f", {f}=True" for f in ("uses_true_pose", "baseline") if getattr(cls, f))
    target = json.dumps(f"{module}:{cls.__qualname__}")
    return f'"{cls.name}": Declared({target}, {json.dumps(cls.description)}{flags}),'


def test_every_registered_backend_is_declared():
    missing = [c for n, c in _registered().items() if n not in B.BUILTIN]
    assert not missing, f"add to {TABLE}:\n" + "\n".join(_declaration(c) for c in missing)


def test_every_declared_backend_is_registered():
    registered = _registered()
    extra = sorted(set(B.BUILTIN) - set(registered))
    assert not extra, (f"{TABLE} declares {extra}, but no module of linesam.backends registers "
                       "a back-end of that name: remove the line, or fix the name")


@pytest.mark.parametrize("name", sorted(B.BUILTIN))
def test_declaration_matches_the_class(name):
    cls = _registered()[name]
    d = B.BUILTIN[name]
    fix = f"in {TABLE}, write\n{_declaration(cls)}"
    assert B._attribute(d.target) is cls, fix
    assert (d.description, d.uses_true_pose, d.baseline) == (
        cls.description, cls.uses_true_pose, cls.baseline), fix
    assert B.config_class(name) is cls.Config, (
        f"{TABLE}: config of {name!r} must name {cls.Config.__module__}:"
        f"{cls.Config.__qualname__} (the class's Config)")
    assert B.backend_class(name) is cls and B.available()[name] is cls
    assert B.description(name) == cls.description


def test_kinds_from_the_table():
    assert B.mapping_backends() == ["kf", "phd"]
    assert "dr" not in B.pose_backends() and "dr" in B.pose_backends(include_baseline=True)
    assert set(B.pose_backends(True)) | set(B.mapping_backends()) == set(B.names())
    assert list(B.available()) == B.names() == sorted(B.BUILTIN)


@pytest.mark.parametrize("bad", ["nope", ["kf"], 3])
def test_unknown_name_lists_the_names(bad):
    for ask in (B.check_name, B.backend_class, B.config_class, B.description):
        with pytest.raises(ConfigError, match=r"unknown back-end .* \(available: batch, dr, "):
            ask(bad)
    assert B.available().get(bad) is None


def test_a_backend_registered_outside_the_table_is_available(monkeypatch):
    class Renamed(DeadReckoning):
        name = "dr_renamed"
        description = "dead reckoning under another name"

    monkeypatch.setitem(_REGISTRY, Renamed.name, Renamed)
    assert "dr_renamed" in B.names() and B.available()["dr_renamed"] is Renamed
    assert B.description("dr_renamed") == Renamed.description
    assert B.config_class("dr_renamed") is DeadReckoning.Config
    assert "dr_renamed" in B.pose_backends(include_baseline=True)
    assert "dr_renamed" not in B.pose_backends()


def test_config_classes_import_no_heavy_library():
    # a config is validated before anything runs: for a back-end whose module imports a heavy
    # library, BUILTIN names a config module that does not
    probe = ("import json, sys\nfrom linesam.backends import config_class, names\n"
             "out = {}\nfor n in names():\n    config_class(n)\n"
             f"    out[n] = [m for m in {HEAVY!r} if m in sys.modules]\n"
             "print(json.dumps(out))")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    loaded = {n: m for n, m in json.loads(r.stdout).items() if m}
    assert not loaded, (f"the config classes of {sorted(loaded)} import {loaded}: in {TABLE}, "
                        "give config='module:Class' of a module that does not")
