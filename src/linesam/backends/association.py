"""Legacy: the chi-square gate under its old name for the smoothers' module (removed when the
smoothers import :mod:`linesam.association`, where association now lives)."""

from linesam.association.base import gate

__all__ = ["gate"]
