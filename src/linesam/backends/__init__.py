"""Estimator back-ends behind one interface (:mod:`linesam.backends.base`).

Importing this package imports every module in it and in its sub-packages (the smoothers are
one, :mod:`linesam.backends.smoothers`), so each back-end registers itself with ``@register``:
a new back-end is one module plus that decorator. ``linesam backends`` lists them; every
default list (presets, the marina run, figure styles) is derived from the registry.
"""

import importlib
import pkgutil

from linesam.backends.base import (
    Context,
    Estimate,
    Estimator,
    MapEstimate,
    Result,
    available,
    backend_class,
    create,
    mapping_backends,
    pose_backends,
    register,
)

for _mod in pkgutil.walk_packages(__path__, f"{__name__}."):
    importlib.import_module(_mod.name)

__all__ = [
    "Context",
    "Estimate",
    "Estimator",
    "MapEstimate",
    "Result",
    "available",
    "backend_class",
    "create",
    "mapping_backends",
    "pose_backends",
    "register",
]
