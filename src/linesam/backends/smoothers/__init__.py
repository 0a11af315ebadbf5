"""Factor-graph smoothing back-ends: ``isam2`` (incremental) and ``batch`` (full smoothing)."""

from linesam.backends.smoothers.batch import BatchSmoother
from linesam.backends.smoothers.config import SmootherConfig
from linesam.backends.smoothers.frames import _body_to_map, pose_marginals_map_frame
from linesam.backends.smoothers.graph_file import solve_graph_file
from linesam.backends.smoothers.online import (
    CIRCLE_ABSORB_MEASUREMENTS,
    ISAM2Smoother,
    _LineSmoother,
)
from linesam.backends.smoothers.realign import (
    _SCORE_CHUNK,
    REALIGN_TIE,
    _d2_to_lines,
    _nearest_lines,
    _odometry_d2s,
    _prefix_prior,
    _rotate_about,
    _rotation_wins,
    _segment_costs,
    _solved,
    _solved_window,
    _without_model_error,
    greedy_by_row,
    realign_segments,
)
from linesam.backends.smoothers.reassociation import (
    circle_measurement_d2,
    measurement_d2,
    merge_candidates,
    reassociate,
)
from linesam.backends.smoothers.records import (
    _circles_of,
    _keep_in_scan,
    _record_until,
    _scan_blocks,
    _values_of,
    _with_first_seen,
    line_numbering,
    renumbered,
)
from linesam.backends.smoothers.solve import optimize
from linesam.backends.smoothers.solvers import (
    COPY_FRACTION,
    _blockdiag_any,
    _copy_index,
    _copy_key,
    _FixedLag,
    _FullISAM2,
)

__all__ = [
    "CIRCLE_ABSORB_MEASUREMENTS",
    "COPY_FRACTION",
    "REALIGN_TIE",
    "_SCORE_CHUNK",
    "BatchSmoother",
    "ISAM2Smoother",
    "SmootherConfig",
    "_FixedLag",
    "_FullISAM2",
    "_LineSmoother",
    "_blockdiag_any",
    "_body_to_map",
    "_circles_of",
    "_copy_index",
    "_copy_key",
    "_d2_to_lines",
    "_keep_in_scan",
    "_nearest_lines",
    "_odometry_d2s",
    "_prefix_prior",
    "_record_until",
    "_rotate_about",
    "_rotation_wins",
    "_scan_blocks",
    "_segment_costs",
    "_solved",
    "_solved_window",
    "_values_of",
    "_with_first_seen",
    "_without_model_error",
    "circle_measurement_d2",
    "greedy_by_row",
    "line_numbering",
    "measurement_d2",
    "merge_candidates",
    "optimize",
    "pose_marginals_map_frame",
    "realign_segments",
    "reassociate",
    "renumbered",
    "solve_graph_file",
]
