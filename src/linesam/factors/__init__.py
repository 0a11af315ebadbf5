"""GTSAM factors for infinite-line landmarks (:mod:`linesam.factors.line_factor`) and for
curved walls as circle landmarks (:mod:`linesam.factors.circle_factor`), graphs as
plain numbers (:mod:`linesam.factors.graph`), their text format
(:mod:`linesam.factors.graph_io`) and the batch solver (:mod:`linesam.factors.solve`). This
layer uses only :mod:`linesam.geometry` and GTSAM.

The line and circle factors are Python callbacks (``gtsam.CustomFactor``). pybind11 hands a
callback the ``Values`` it is evaluated at by *copying* it unless a Python object already wraps
that very C++ object, so inside GTSAM's optimisers (their ``Values`` are internal) every
callback copies the whole problem: measured per callback with gtsam 4.3.0
(``benchmarks/bench_smoothers.py``) 7 us with no other variables, 528 us with 5,000 and 12,000
us with 20,000 inside ``LevenbergMarquardtOptimizer``; 8 / 548 / 15,000 us inside
``ISAM2.update``. Measured alternatives, and what linesam keeps:

* batch: :func:`linesam.factors.solve.levenberg_marquardt`, linesam's own LM around
  ``graph.linearize`` on a Python-owned ``Values`` with GTSAM's sparse solve (4 / 7 / 6 us:
  flat). Kept.
* iSAM2: a Python reference to iSAM2's own linearisation point
  (``ISAM2.getLinearizationPoint()`` returns its member by reference), held for the solver's
  life: pybind11 then finds that object and passes it instead of a copy (8 / 8 / 9 us: flat).
  Kept (``linesam.backends.smoothers``).
* not built (the two flat paths above made them unnecessary, so they were not measured):
  linearising the line factors in Python and feeding iSAM2 ``JacobianFactor``s through
  ``LinearContainerFactor`` (iSAM2 could no longer relinearise them itself), and a native
  formulation (a line as a vertical ``OrientedPlane3`` with ``Pose3`` poses held planar by
  priors).
"""

from linesam.factors.circle_factor import circle_error, circle_factor
from linesam.factors.line_factor import (
    heading_factor,
    line_error,
    line_factor,
    line_factors,
    line_prior,
    odometry_factor,
    pose_prior,
    scan_factor,
)

__all__ = ["circle_error", "circle_factor", "heading_factor", "line_error", "line_factor",
           "line_factors", "line_prior", "odometry_factor", "pose_prior", "scan_factor"]
