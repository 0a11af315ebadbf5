"""linesam: underwater SLAM with sonar line features.

Lines are infinite 2-D lines in normal form ``(rho, theta)``; see :mod:`linesam.geometry` for the
conventions every module follows.
"""

__version__ = "0.1.0"
