"""``ekf``: EKF-SLAM with infinite-line landmarks and the piecewise observation model.

Prediction with the step's odometry (``x (+) u``, covariance ``Q``); update with the
vehicle-frame line measurements through the piecewise ``h`` (see
:mod:`linesam.backends.line_ekf`); association by :mod:`linesam.association` with the masks of
:mod:`linesam.backends.slam_association` (extent-aware: a measured segment that does not
overlap a line's observed extent starts a new line); duplicate lines are merged online
(:class:`~linesam.backends.slam_common.OnlineMerge`).
"""

from __future__ import annotations

from linesam.association import Assignment
from linesam.backends.base import Context, Estimate, Estimator, Result, register
from linesam.backends.line_ekf import LineEKF
from linesam.backends.slam_association import Extents
from linesam.backends.slam_common import (
    OnlineMerge,
    SLAMConfig,
    odometry_of,
    pose_estimate,
    process_with_extents,
)
from linesam.steps import Step


class FilterSLAM(Estimator):
    """A SLAM filter over one :class:`LineEKF`-shaped state (``self.filter``): predict with the
    odometry, merge duplicate lines (:class:`OnlineMerge`, at the predicted heading variance),
    update with the compass heading where there is one, then with the lines. ``self.extents``
    is indexed as the filter's lines (a merge removes both rows); the estimate reports them."""

    def __init__(self, config: SLAMConfig, context: Context, filt: LineEKF) -> None:
        super().__init__(config, context)
        self.filter = filt
        self.extents = Extents()
        self.merge = OnlineMerge(config)
        self._step = -1
        self._nis: tuple[float | None, int] = (None, 0)
        #: what the last step's association decided (``None``: no line measured); diagnostics,
        #: read by nothing here
        self.assignment: Assignment | None = None

    def step(self, step: Step) -> None:
        self._step = step.index
        odo = odometry_of(step)
        if odo is not None:
            self.filter.predict(*odo, step.index)
        self.merge.apply(self.filter, self.extents, float(self.filter.P[2, 2]), step.index)
        if step.heading is not None and self.config.use_heading:
            self.filter.update_heading(*step.heading, step.index)
        n_before = self.filter.n_lines
        nis, dof, asg = process_with_extents(self.filter, self.extents, step,
                                             self.config.association)
        self._nis, self.assignment = (nis, dof), asg
        self.merge.observe(asg, n_before, self.filter.n_lines)
        self._trajectory.append(self.filter.x[:3].copy())

    def result(self) -> Result:
        r = super().result()
        r.diagnostics["online_merges"] = len(self.merge.merged)
        return r

    def estimate(self) -> Estimate:
        f = self.filter
        return pose_estimate(self._step, f.x, f.P, f.ids, self.extents.ends, *self._nis)


@register
class EKFSLAM(FilterSLAM):
    name = "ekf"
    description = "EKF-SLAM, pose + line map, piecewise observation model"
    Config = SLAMConfig

    def __init__(self, config: SLAMConfig, context: Context) -> None:
        super().__init__(config, context, LineEKF(context.initial_pose,
                                                  context.initial_pose_cov))
