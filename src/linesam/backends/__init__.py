"""Estimator back-ends behind one interface (:mod:`linesam.backends.base`).

Importing this package registers the built-in back-ends: ``kf`` (KF line mapping), ``phd``
(GM-PHD line mapping), ``dr`` (dead reckoning), ``ekf`` (EKF-SLAM), ``ukf`` (UKF-SLAM) and
``submap`` (EKF sub-map SLAM with sequential map joining).
"""

from linesam.backends import (  # noqa: F401  (registration)
    dead_reckoning,
    ekf_slam,
    gmphd_map,
    kf_map,
    smoothers,
    submap_slam,
    ukf_slam,
)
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
