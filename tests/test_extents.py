"""The back-ends' observed extents (``MapEstimate.extents``) where the contract test
(``tests/test_contracts.py``) does not reach: the sub-map join, and the extent check off."""

import numpy as np
import pytest

from linesam.backends import create


def test_map_joining_carries_the_local_extents_into_the_map_frame():
    """A join takes the local lines' extents (base frame) to the map frame with the base pose:
    a matched wall's extent covers both maps' end points, an unmatched local line brings its
    own, an unmeasured one stays NaN; the per-step (partial) join agrees."""
    from types import SimpleNamespace

    from linesam.backends.submap_slam import GlobalMap, join

    walls = np.array([[4.0, 0.0], [4.0, np.pi / 2]])  # x = 4 and y = 4
    ends = np.array([[[4.0, 0.0], [4.0, 1.0]], [[0.0, 4.0], [1.0, 4.0]]])
    P = np.diag([1e-8, 1e-8, 1e-8, 1e-6, 1e-6, 1e-6, 1e-6])
    glob = GlobalMap(np.r_[1.0, 0.0, 0.0, walls.ravel()], P, np.arange(2), ends=ends)
    # base frame (the base is at x = 1): the wall x = 4 is x = 3; a new wall x = 10 is x = 9
    local = SimpleNamespace(x=np.r_[0.0, 0.0, 0.0, 3.0, 0.0, 9.0, 0.0, 2.0, np.pi / 2],
                            P=np.diag([0.0, 0.0, 0.0] + [1e-6] * 6))
    local_ends = np.array([[[3.0, 2.0], [3.0, 3.0]], [[9.0, -1.0], [9.0, 1.0]],
                           [[np.nan] * 2] * 2])
    gm, _ = join(glob, local, 0.99, 2, "jcbb", local_ends=local_ends)
    assert len(gm.ids) == 4  # the wall x = 4 matched, two new lines
    np.testing.assert_allclose(np.sort(gm.ends[0, :, 1]), [0.0, 3.0], atol=1e-6)
    np.testing.assert_allclose(gm.ends[0, :, 0], [4.0, 4.0], atol=1e-6)
    np.testing.assert_allclose(gm.ends[1][np.argsort(gm.ends[1, :, 0])], ends[1], atol=1e-6)
    np.testing.assert_allclose(np.sort(gm.ends[2, :, 1]), [-1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(gm.ends[2, :, 0], [10.0, 10.0], atol=1e-6)
    assert np.all(np.isnan(gm.ends[3]))
    *_, partial = join(glob, local, 0.99, 2, "jcbb", full=False, local_ends=local_ends)
    np.testing.assert_allclose(partial, gm.ends, atol=1e-9)


@pytest.mark.parametrize("name", ["ekf", "isam2", "submap"])
def test_extents_are_reported_with_the_extent_check_off(name):
    """``extent_tolerance < 0`` switches the extent check off, not the extents: the estimate
    still reports every measured line's extent, on the line."""
    from linesam.datasets.arena import ArenaConfig, PathConfig, make_arena
    from linesam.evaluation.experiment import context_of

    sc = make_arena(ArenaConfig(path=PathConfig(steps=15)), 0)
    est = create(name, {"association": {"extent_tolerance": -1.0}}, context_of(sc))
    for st in sc.steps:
        est.step(st)
    m = est.estimate().map
    assert len(m) > 0 and np.all(np.isfinite(m.extents))
    n = np.stack([np.cos(m.lines[:, 1]), np.sin(m.lines[:, 1])], axis=-1)
    assert np.all(np.abs(np.einsum("kpi,ki->kp", m.extents, n) - m.lines[:, :1]) <= 1e-6)
    assert np.median(np.hypot(*(m.extents[:, 1] - m.extents[:, 0]).T)) > 0.1
