"""Estimator back-ends behind one interface (:mod:`linesam.backends.base`).

Importing this package registers the built-in back-ends: ``kf`` (KF line mapping) and ``phd``
(GM-PHD line mapping).
"""

from linesam.backends import gmphd_map, kf_map  # noqa: F401  (registration)
from linesam.backends.base import (
    Context,
    Estimate,
    Estimator,
    MapEstimate,
    Result,
    available,
    backend_class,
    create,
    register,
)

__all__ = [
    "Context",
    "Estimate",
    "Estimator",
    "MapEstimate",
    "Result",
    "available",
    "backend_class",
    "create",
    "register",
]
