"""Line geometry: normal form, the piecewise transforms g and h, distances, segments and arcs.

Conventions used throughout linesam:

* units: metres and radians (degrees only in configuration files and figures);
* angles wrapped into ``(-pi, pi]`` by :func:`linesam.geometry.angles.wrap_angle` only;
* a line ``(rho, theta)`` is ``{p : p . (cos theta, sin theta) = rho}`` in its frame;
  normal form ``rho >= 0``; ``(-rho, theta + pi)`` is the same line (its *twin*);
* a pose ``(x, y, psi)`` places the vehicle frame (x forward, y left) in the map frame.
"""

from linesam.geometry.angles import angle_diff, circular_mean, wrap_angle
from linesam.geometry.lines import (
    DEFAULT_H,
    Lines,
    align_to,
    d_h,
    flip_covariance,
    line_residual,
    line_through,
    normalise,
    same_line,
    twin,
)
from linesam.geometry.segments import Arc, segment_lines
from linesam.geometry.transforms import between, compose, g, h

__all__ = [
    "DEFAULT_H",
    "Arc",
    "Lines",
    "align_to",
    "angle_diff",
    "between",
    "circular_mean",
    "compose",
    "d_h",
    "flip_covariance",
    "g",
    "h",
    "line_residual",
    "line_through",
    "normalise",
    "same_line",
    "segment_lines",
    "twin",
    "wrap_angle",
]
