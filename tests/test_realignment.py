"""Hindsight realignment of the smoothers (backends/smoothers/realign.py): segment costs, the
vectorised rigid score, the prefix prior, ties and the margin a rotation must beat."""

import numpy as np
import pytest

from linesam.datasets.arena import make_arena
from linesam.geometry.angles import wrap_angle
from linesam.metrics.trajectory import ate
from test_smoothers import _preset_scenario, _run, _scenario


def test_realignment_undoes_a_rotated_association_after_a_weak_heading_step():
    """Arena ``nonlinear``, seed 1: after the return to the origin at step 22 (heading std 25
    deg, drawn +40 deg) the association locks onto the map rotated by about 60 deg; the
    realignment finds the rotation and the smoothed trajectory follows the truth again."""
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.load(None, "slam").arena_for("nonlinear")
    sc = make_arena(cfg, np.random.SeedSequence(1))
    truth = np.array([s.true_pose for s in sc.steps])
    off = _run("batch", sc, realign_heading_std_deg=0.0).result()
    on = _run("batch", sc).result()
    assert on.diagnostics["batch_realigned_segments"] >= 1
    assert off.diagnostics["batch_realigned_segments"] == 0
    assert ate(off.smoothed_trajectory, truth)[0] > 1.0
    assert ate(on.smoothed_trajectory, truth)[0] < 0.5
    # steady odometry (slam condition): no step is weak, nothing moves
    r = _run("batch", _scenario(30, 1)).result()
    assert r.diagnostics["batch_realigned_segments"] == 0


def test_screened_realignment_takes_the_whole_graph_decisions():
    """``realign_window`` (hypotheses screened against the prefix's marginal, the whole graph
    deciding) moves the same segments to the same trajectory as solving every hypothesis on
    the whole graph (nonlinear seed 1)."""
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.load(None, "slam").arena_for("nonlinear")
    sc = make_arena(cfg, np.random.SeedSequence(1))
    on = _run("batch", sc).result()
    off = _run("batch", sc, realign_window=False).result()
    assert on.diagnostics["batch_realigned_segments"] >= 1
    assert on.diagnostics["batch_realigned_segments"] == \
        off.diagnostics["batch_realigned_segments"]
    np.testing.assert_allclose(on.smoothed_trajectory[:, :2], off.smoothed_trajectory[:, :2],
                               atol=1e-6)


def test_realignment_hypotheses_recover_a_segment_the_batch_optimum_had_absorbed():
    """Arena ``nonlinear``, seed 16: after the returns to the origin at steps 33 and 44
    (heading std 21 and 27 deg) every estimator locks onto the arena rotated by about 60 deg,
    and the rigid rotations scored against the whole-graph optimum (the former realignment)
    kept it (final ATE 1.03 m). Rotation hypotheses scored against the map built before each
    segment, each re-associated, find the truth's rotation."""
    from linesam.evaluation.experiment import ExperimentConfig

    cfg = ExperimentConfig.load(None, "slam").arena_for("nonlinear")
    sc = make_arena(cfg, np.random.SeedSequence(16))
    truth = np.array([s.true_pose for s in sc.steps])
    off = _run("batch", sc, realign_heading_std_deg=0.0).result()
    on = _run("batch", sc).result()
    assert ate(off.smoothed_trajectory, truth)[0] > 0.8
    assert on.diagnostics["batch_realigned_segments"] >= 1
    assert ate(on.smoothed_trajectory, truth)[0] < 0.3
    err = np.rad2deg(np.abs(wrap_angle(on.smoothed_trajectory[:, 2] - truth[:, 2])))
    # the two poses right after the weak step at 22 stay 62 deg off (measured with the
    # curvature model error on; their scans re-pair wrongly); every other heading follows
    assert np.mean(err < 20.0) >= 0.95 and np.median(err) < 5.0


def _segment_cost(P, a, b, d, odo, seg, ref, new_gate, headings=None):
    """Per-rotation reference for :func:`linesam.backends.smoothers._segment_costs`, written
    out term by term: the odometry into and out of the rotated poses ``a..b-1``, the compass
    readings inside them and each measurement's capped distance to its nearest ``ref`` line.
    Returns ``(cost, rotated poses)``."""
    from linesam.backends.smoothers.realign import _d2_to_lines, _rotate_about
    from linesam.geometry.transforms import between

    Pn = P.copy()
    Pn[a:b] = _rotate_about(P[a:b], P[a, :2], d)
    c = 0.0
    for k in (a, b):
        if k in odo:
            u, Q = odo[k]
            r = between(Pn[k - 1], Pn[k]) - u
            r[2] = wrap_angle(r[2])
            c += float(r @ np.linalg.solve(Q, r))
    if headings is not None and len(headings):
        hd = headings[(headings[:, 0] >= a) & (headings[:, 0] < b)]
        c += float(np.sum((wrap_angle(Pn[hd[:, 0].astype(int), 2] - hd[:, 1]) / hd[:, 2]) ** 2))
    for k, z, R in seg:
        c += float(np.minimum(_d2_to_lines(Pn[k], z, R, ref).min(axis=1), new_gate).sum())
    return c, Pn


def test_realignment_cost_counts_the_compass():
    """Rotating a segment away from its compass readings costs (d / sigma)^2 per reading."""
    from linesam.backends.smoothers.realign import _segment_costs

    def one(P, a, b, d, *args):  # the production (vectorised) cost of one rotation
        return float(_segment_costs(P, a, b, [d], *args)[0])

    P = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0], [3.0, 0.0, 0.0]])
    u, Q = np.array([1.0, 0.0, 0.0]), np.diag([0.01, 0.01, 0.3 ** 2])
    odo = {1: (u, Q), 2: (u, Q), 3: (u, Q)}
    heads = np.array([[1, 0.0, 0.02], [2, 0.0, 0.02], [3, 0.0, 0.02]])
    d = np.deg2rad(5.0)
    c_off = one(P, 1, 4, d, odo, [], np.zeros((0, 2)), 9.0)
    c_on = one(P, 1, 4, d, odo, [], np.zeros((0, 2)), 9.0, heads)
    assert c_on - c_off == pytest.approx(3 * (d / 0.02) ** 2, rel=1e-9)
    assert one(P, 1, 4, 0.0, odo, [], np.zeros((0, 2)), 9.0, heads) == \
        pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("b_inside", [True, False])
def test_vectorised_rigid_score_equals_the_per_rotation_one(b_inside, monkeypatch):
    """The realignment's rigid score over the whole grid (one vectorised call) equals the
    per-rotation cost, with measurements, lines through the origin, compass readings and an
    odometry step after the segment (or none)."""
    from linesam.backends.smoothers import realign
    from linesam.backends.smoothers.realign import _segment_costs

    rng = np.random.default_rng(5)
    n, a, b = 12, 4, 9 if b_inside else 12
    P = np.cumsum(rng.normal(0.0, 0.6, (n, 3)), axis=0)
    odo = {k: (rng.normal(0.0, 0.5, 3), np.diag(rng.uniform(0.01, 0.2, 3)))
           for k in range(1, n)}
    ref = np.column_stack([rng.uniform(-4.0, 9.0, 7), rng.uniform(-np.pi, np.pi, 7)])
    ref[0, 0] = 0.0  # through the origin
    seg = []
    for k in range(a, b, 2):
        m = int(rng.integers(1, 4))
        z = np.column_stack([rng.uniform(0.5, 8.0, m), rng.uniform(-np.pi, np.pi, m)])
        A = rng.normal(0.0, 0.2, (m, 2, 2))
        seg.append((k, z, A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(2)))
    heads = np.array([[a, 0.2, 0.1], [a + 1, 0.3, 0.05], [b - 1, -1.0, 0.1], [b, 0.4, 0.1],
                      [a - 1, 0.0, 0.1]])  # readings at a and b - 1 count, at a - 1 and b not
    grid = np.deg2rad(2.5) * np.arange(-71, 73)
    loop = np.array([_segment_cost(P, a, b, d, odo, seg, ref, 18.4, heads)[0] for d in grid])
    np.testing.assert_allclose(_segment_costs(P, a, b, grid, odo, seg, ref, 18.4, heads),
                               loop, rtol=1e-10, atol=1e-9)
    monkeypatch.setattr(realign, "_SCORE_CHUNK", 300)  # a few measurements per chunk
    np.testing.assert_allclose(_segment_costs(P, a, b, grid, odo, seg, ref, 18.4, heads),
                               loop, rtol=1e-10, atol=1e-9)
    assert np.ptp(loop) > 1.0  # the score does depend on the rotation
    np.testing.assert_allclose(_segment_costs(P, a, b, grid, odo, [], ref, 18.4),
                               [_segment_cost(P, a, b, d, odo, [], ref, 18.4)[0] for d in grid],
                               rtol=1e-10, atol=1e-9)


def test_the_prefix_prior_reproduces_the_whole_graph_solve():
    """A segment solved with the prefix replaced by its marginal at the prefix optimum
    (the realignment's screening solve) lands where the whole-graph solve lands, at the same
    cost to within a small fraction."""
    from linesam.backends.smoothers import optimize
    from linesam.backends.smoothers.realign import _prefix_prior, _solved, _solved_window
    from linesam.backends.smoothers.records import _record_until, _values_of, _with_first_seen
    from linesam.factors.graph import L, build_graph, poses_of

    sc = _preset_scenario("slam", 2, 60)
    est = _run("batch", sc)
    rec, cfg, n = est.rec, est.config, est.n_poses
    # compass readings (the truth's heading) around the window's boundary and inside it
    rec.headings = [(k, float(sc.steps[k].true_pose[2]), 0.02) for k in (28, 29, 30, 31, 40)]
    vals = est.solver.values()
    P = poses_of(vals, n)
    lines = {j: vals.atVector(L(j)) for j in rec.first_seen}
    a, b = 30, 45
    pre = _record_until(_with_first_seen(rec), a)
    pre_graph = build_graph(pre, cfg.robust, cfg.robust_k)
    pv, info = optimize(pre_graph, _values_of(P[:a], lines, pre.first_seen), cfg)
    prior = _prefix_prior(pre_graph, pv, a, list(pre.first_seen))
    head = _record_until(_with_first_seen(rec), b)
    seg = [sc_ for sc_ in head.scans if sc_[0] >= a]
    P0 = P[:b].copy()
    P0[:a] = poses_of(pv, a)
    L_pre = {j: pv.atVector(L(j)) for j in pre.first_seen}
    c_full, P_full, _, _ = _solved(head, P0, {**lines, **L_pre}, a, 18.4, cfg)
    c_win, P_win, _, _ = _solved_window(seg, head, prior, info["final_error"], P0,
                                        {**lines, **L_pre}, a, b, set(L_pre), 18.4, cfg)
    assert c_win == pytest.approx(c_full, rel=2e-3)
    assert np.abs(P_win[a:b, :2] - P_full[a:b, :2]).max() < 0.01
    # the segment's own terms are a real part of the cost (not only the prefix's constant)
    assert len(seg) > 5 and c_full - 2.0 * info["final_error"] > 10.0


def test_realignment_ties_do_not_follow_rounding_noise():
    # nonlinear seed 47 (preset slam): at the segment of poses 11-22 a rotation hypothesis
    # converges back to no rotation (the same cost to 1e-13). With lines_last on and off
    # (iSAM2 estimates 1e-13 apart) the tie once went either way, and the runs ended at 2.03 m
    # and at 0.94 m final ATE; a tie within the solves' resolution now keeps no rotation (both
    # 0.94 m on the machine of session 8). Whether the noise lands on both sides of a tie
    # depends on the platform, so the decision rule is tested directly as well (below).
    sc = _preset_scenario("nonlinear", 47)
    a = _run("batch", sc).result()
    b = _run("batch", sc, lines_last=False).result()
    assert a.diagnostics["batch_realigned_segments"] == b.diagnostics["batch_realigned_segments"]
    np.testing.assert_allclose(a.smoothed_trajectory, b.smoothed_trajectory, atol=1e-6)


def test_a_rotation_must_beat_no_rotation_beyond_the_solves_resolution():
    from linesam.backends.smoothers import REALIGN_TIE
    from linesam.backends.smoothers.realign import _rotation_wins

    assert REALIGN_TIE == pytest.approx(1e-5)
    c = 182.328871  # the tie of seed 47 (segment 11-22)
    assert not _rotation_wins(c, c - 1e-10, 0.0)  # rounding noise: no rotation kept
    assert not _rotation_wins(c, c * (1 - 0.5e-5), 0.0)  # within LM's resolution
    assert _rotation_wins(200.52469, c, 0.0)  # a real alternative (seed 47's next candidate)
    assert not _rotation_wins(200.52469, c, 20.0)  # unless the margin asks for more
