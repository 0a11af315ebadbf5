"""The association table every back-end that associates reads (``[backends.NAME.association]``).

The SLAM back-ends extend it with their extent and curvature checks
(:class:`linesam.backends.slam_association.SLAMAssociationConfig`); the method is one of the
registered associators (:func:`linesam.association.base.available`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Literal

from linesam.association.base import available
from linesam.config import ConfigSection, Range, Tunable, check_range

#: the names of the registered associators, as the configuration's choices (the package
#: registers its associators before this module is imported)
Method = Literal[tuple(available())]  # type: ignore[valid-type]


@dataclass(frozen=True)
class AssociationConfig(ConfigSection):
    """``gate_probability``: the chi-square gate of individual compatibility (2 dof; JCBB's
    joint gates, 2k dof for k pairs, use the same probability); ``new_landmark_probability``:
    beyond this gate of every landmark an unpaired measurement starts a landmark; ``method``:
    the associator, one of the registered names (``linesam.association.available()``: "gnn",
    global nearest neighbour; "nn", greedy; "jcbb", joint compatibility branch and bound)."""

    gate_probability: Annotated[float, Range(0.5, 1 - 1e-12), Tunable(0.9, 0.999, "log1m")] = 0.99
    new_landmark_probability: Annotated[float, Range(0.5, 1 - 1e-12),
                                        Tunable(0.999, 1 - 1e-6, "log1m")] = 0.9999
    method: Method = "gnn"

    def validate(self, where: str) -> None:
        check_range(where, "new_landmark_probability", self.new_landmark_probability,
                    self.gate_probability, 1 - 1e-12)
