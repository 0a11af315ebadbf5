"""``kf``: Kalman-filter line mapping as in the thesis (update only, true pose given).

The state is the map: one independent 2-D Gaussian per line landmark in the map frame. Every
measurement is taken to the map frame with the true pose (``z_map``, ``R_map`` of the step), so
the observation Jacobian is the identity. Each landmark is kept in a signed chart (rho may turn
negative) so that a line through the map origin does not flip; innovations use measurements
aligned to that chart. Association (:mod:`linesam.association`): chi-square gate, then the
configured associator (global nearest neighbour by default); a measurement outside the
new-landmark gate of every landmark starts a new landmark; one inside some gate but unassigned
is discarded as ambiguous. Landmarks are never deleted.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Self

import numpy as np

from linesam.association import AssociationConfig, MapHypothesiser, associator
from linesam.backends.base import Context, Estimate, Estimator, MapEstimate, register
from linesam.backends.mapping import map_frame_measurements
from linesam.config import ConfigSection, keyed_error
from linesam.geometry.footprint import merge_extent
from linesam.geometry.lines import flip_covariance, normalise
from linesam.steps import Step

#: keys of ``[backends.kf]`` that moved into its association table, and their new spelling
MOVED = {"association": "method", "gate_probability": "gate_probability",
         "new_landmark_probability": "new_landmark_probability"}


@dataclass(frozen=True)
class KFMapConfig(ConfigSection):
    """``association``: the association table (``[backends.kf.association]``, the SLAM
    back-ends' table without their extent and curvature checks): ``gate_probability``, the
    chi-square (2 dof) gate; ``new_landmark_probability``, beyond this gate of every landmark a
    measurement starts a landmark; ``method``, the associator ("gnn", "nn", "jcbb": any
    registered one)."""

    association: AssociationConfig = field(default_factory=AssociationConfig)

    @classmethod
    def from_mapping(cls, data: Any = None, where: str = "") -> Self:
        """As :meth:`ConfigSection.from_mapping`; a key that moved into the association table
        is an error that says the new spelling."""
        prefix = f"{where}." if where else ""
        for old, new in MOVED.items():
            if isinstance(data, dict) and old in data and not (
                    old == "association" and isinstance(data[old], dict)):
                value = data[old]
                shown = f'"{value}"' if isinstance(value, str) else repr(value)
                raise keyed_error(f"{prefix}{old}", f"{prefix}{old} moved: write "
                                  f"[{prefix}association] {new} = {shown}")
        return super().from_mapping(data, where)


def joseph_update(P, K, R):
    """Joseph-form covariance update for an identity observation, symmetrised: (..., 2, 2)."""
    ikh = np.eye(2) - K
    out = ikh @ P @ np.swapaxes(ikh, -1, -2) + K @ R @ np.swapaxes(K, -1, -2)
    return 0.5 * (out + np.swapaxes(out, -1, -2))


@register
class KFMap(Estimator):
    name = "kf"
    description = "Kalman-filter line mapping with the true pose (thesis Sec. 4.5)"
    Config = KFMapConfig
    uses_true_pose = True

    def __init__(self, config: KFMapConfig, context: Context) -> None:
        super().__init__(config, context)
        self.means = np.zeros((0, 2))
        self.covs = np.zeros((0, 2, 2))
        self.ids = np.zeros(0, dtype=np.int64)
        self.extents = np.zeros((0, 2, 2))
        self.updates = np.zeros(0, dtype=np.int64)
        self._next_id = 0
        a = config.association
        self._hypothesiser = MapHypothesiser(a.gate_probability, a.new_landmark_probability)
        self._associator = associator(a.method)
        self._step = -1

    def step(self, step: Step) -> None:
        self._step = step.index
        z, R, seg = map_frame_measurements(step)
        if len(z) == 0:
            return
        hyp = self._hypothesiser.hypothesise(self.means, self.covs, z, R)
        asg = self._associator.associate(hyp)
        rows = np.flatnonzero(asg.landmark >= 0)
        cols = asg.landmark[rows]
        if len(rows):
            inn = hyp.model
            P = self.covs[cols]
            K = P @ inn.S_inv[rows, cols]
            self.means[cols] += np.einsum("kij,kj->ki", K, inn.nu[rows, cols])
            self.covs[cols] = joseph_update(P, K, inn.R_aligned[rows, cols])
            self.updates[cols] += 1
            self.extents[cols] = merge_extent(
                self.means[cols], np.concatenate([self.extents[cols], seg[rows]], axis=1)
            )
        new = asg.new
        if np.any(new):
            n = int(new.sum())
            self.means = np.concatenate([self.means, z[new]])
            self.covs = np.concatenate([self.covs, R[new]])
            self.ids = np.concatenate([self.ids, self._next_id + np.arange(n)])
            self.extents = np.concatenate([self.extents, seg[new]])
            self.updates = np.concatenate([self.updates, np.ones(n, dtype=np.int64)])
            self._next_id += n

    def estimate(self) -> Estimate:
        lines = normalise(self.means)
        flipped = self.means[:, 0] < 0
        covs = flip_covariance(self.covs, flipped)
        return Estimate(
            self._step,
            MapEstimate(lines, covs, np.ones(len(lines)), self.ids.copy(),
                        merge_extent(lines, self.extents)),  # on the reported lines
        )
