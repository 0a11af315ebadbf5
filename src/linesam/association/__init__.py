"""Measurement-to-landmark association as components (the Stone Soup pattern).

A *hypothesiser* (:mod:`~linesam.association.hypothesiser`) gives the distances and gates of a
scan against a prediction; an *associator* (:mod:`~linesam.association.nearest`,
:mod:`~linesam.association.jcbb`), chosen by its registered name, turns them into an immutable
:class:`~linesam.association.base.Assignment`; :mod:`~linesam.association.clutter` weighs
the hypotheses against clutter and keeps tentative lines. Back-ends (filters and smoothers)
receive the assignment; nothing passes through their attributes. This package imports no back-end.
"""

from linesam.association import clutter, jcbb, nearest  # noqa: F401  (registers the associators)
from linesam.association.base import (
    Assignment,
    Associator,
    associator,
    available,
    gate,
    inv2,
    register,
)
from linesam.association.config import AssociationConfig
from linesam.association.hypothesiser import (
    Hypotheses,
    JointModel,
    Linearisation,
    LineHypothesiser,
    MapHypothesiser,
    MapInnovations,
)

__all__ = [
    "Assignment",
    "AssociationConfig",
    "Associator",
    "Hypotheses",
    "JointModel",
    "LineHypothesiser",
    "Linearisation",
    "MapHypothesiser",
    "MapInnovations",
    "associator",
    "available",
    "gate",
    "inv2",
    "register",
]
