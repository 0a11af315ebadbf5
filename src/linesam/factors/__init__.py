"""GTSAM factors for infinite-line landmarks (see :mod:`linesam.factors.line_factor`)."""

from linesam.factors.line_factor import (
    heading_factor,
    line_error,
    line_factor,
    line_prior,
    odometry_factor,
    pose_prior,
    scan_factor,
)

__all__ = ["heading_factor", "line_error", "line_factor", "line_prior", "odometry_factor",
           "pose_prior", "scan_factor"]
