"""Online merge of duplicate lines in full iSAM2 (``online_merge_probability``) and its parts
(:func:`merge_pairs`, :meth:`Extents.absorb`)."""

import gtsam
import numpy as np
import pytest

from linesam.backends import Context, create
from linesam.backends.slam_association import Extents, merge_pairs
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.factors.graph import L, build_graph
from linesam.factors.graph_io import read_graph

P99 = 0.99  # gate 9.21


def _extents(ends):
    e = Extents()
    e.add(len(ends))
    e.ends[:] = np.asarray(ends, float)
    return e


def _cov(blocks, cross=None):
    n = len(blocks)
    C = np.zeros((2 * n, 2 * n))
    for j, b in enumerate(blocks):
        C[2 * j:2 * j + 2, 2 * j:2 * j + 2] = b
    for (a, b), X in (cross or {}).items():
        C[2 * a:2 * a + 2, 2 * b:2 * b + 2] = X
        C[2 * b:2 * b + 2, 2 * a:2 * a + 2] = X.T
    return C


WALL = [[[-4.0, 7.0], [0.0, 7.0]], [[1.0, 7.0], [8.0, 7.0]]]  # two pieces of y = 7


def test_two_pieces_of_one_wall_merge_with_the_covariance_of_their_difference():
    lines = np.array([[7.0, np.pi / 2], [7.2, np.pi / 2 + 0.01]])
    V = np.diag([0.01, 1e-4])
    pairs = merge_pairs(lines, _cov([V, V]), np.ones(2, bool), np.zeros((2, 2), bool),
                        _extents(WALL), 3.0, P99)
    assert [(a, b) for a, b, _ in pairs] == [(0, 1)]
    np.testing.assert_allclose(pairs[0][2], 2 * V)
    # d2 = 0.04 / 0.02 + 1e-4 / 2e-4 = 2.5; correlated (the same pose error) the difference is
    # sure enough to tell them apart
    corr = {(0, 1): 0.9 * V}
    assert merge_pairs(lines, _cov([V, V], corr), np.ones(2, bool), np.zeros((2, 2), bool),
                       _extents(WALL), 3.0, P99) == []


@pytest.mark.parametrize("case", ["together", "far", "extent gap", "curved", "curved a",
                                  "twin", "dead", "no overlap"])
def test_what_never_merges(case):
    lines = np.array([[7.0, np.pi / 2], [7.05, np.pi / 2]])
    V = np.diag([0.01, 1e-4])
    alive, together, ends, tol = np.ones(2, bool), np.zeros((2, 2), bool), WALL, 3.0
    if case == "together":
        together[:] = True
    elif case == "far":
        lines[1, 0] = 7.5  # d2 25
    elif case == "extent gap":
        ends = [WALL[0], [[4.0, 7.0], [8.0, 7.0]]]  # 4 m apart
    elif case == "twin":
        lines[1] = [-7.05, -np.pi / 2]  # the same line, written as the twin
    elif case == "dead":
        alive[1] = False
    elif case == "no overlap":  # WALL's pieces are 1 m apart: merged within 3 m, not at 0
        tol = 0.0
    ext = _extents(ends)
    if case.startswith("curved"):
        ext.kappa[0 if case == "curved a" else 1] = 0.02
    assert merge_pairs(lines, _cov([V, V]), alive, together, ext, tol, P99) == []
    if case == "extent gap":  # within a tolerance of 5 m they do merge
        assert len(merge_pairs(lines, _cov([V, V]), alive, together, ext, 5.0, P99)) == 1


def test_each_line_is_in_at_most_one_merge_the_closest_first():
    lines = np.array([[7.0, np.pi / 2], [7.1, np.pi / 2], [7.02, np.pi / 2]])
    V = np.diag([0.01, 1e-4])
    pairs = merge_pairs(lines, _cov([V, V, V]), np.ones(3, bool), np.zeros((3, 3), bool),
                        _extents([WALL[0]] * 3), 3.0, P99)
    assert [(a, b) for a, b, _ in pairs] == [(0, 2)]


def test_absorb_equals_one_landmark_that_took_both_measurement_sets():
    rng = np.random.default_rng(1)
    lines = np.array([[7.0, np.pi / 2], [7.0, np.pi / 2]])
    t = np.array([-1.0, 0.0])  # direction of y = 7 for theta = pi / 2
    obs = [(rng.uniform(-4, 8), np.pi / 2 + rng.normal(0, 0.02), rng.uniform(50, 100))
           for _ in range(12)]
    one, two = Extents(), Extents()
    one.add(1)
    two.add(2)
    for n, (x, theta, w) in enumerate(obs):
        p = np.array([x, 7.0])
        one._add_curvature(0, theta, w, p, t)
        two._add_curvature(0 if n < 5 else 1, theta + (2 * np.pi if n == 5 else 0), w, p, t)
        seg = np.array([p - [0.5, 0], p + [0.5, 0]])
        for e, j in ((one, 0), (two, 0 if n < 5 else 1)):
            cand = np.concatenate([e.ends[j], seg])
            cand = cand[np.all(np.isfinite(cand), axis=1)]
            s = cand @ t
            e.ends[j] = cand[[int(np.argmin(s)), int(np.argmax(s))]]
    two.kappa[1] = 0.01
    assert abs(two.curv[1, -1] - two.curv[0, -1]) > 6  # references 2 pi apart: shifted
    two.absorb(0, 1, lines)
    np.testing.assert_allclose(two.curv[0], one.curv[0], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(np.sort(two.ends[0] @ t), np.sort(one.ends[0] @ t))
    np.testing.assert_allclose(np.sort(two.tangent_ends[0] @ t), np.sort(one.tangent_ends[0] @ t))
    assert two.kappa[0] == 0.01


# -- full iSAM2 on the arena without its arc (four straight walls) -----------------------------

@pytest.fixture(scope="module")
def arena():
    cfg = ArenaConfig(path=PathConfig(steps=120, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle"), include_arc=False)
    return make_arena(cfg, 0)


ON = 0.99  # the merge is off by default; the gate to use when on


def _run(sc, name="isam2", **cfg):
    cfg.setdefault("online_merge_probability", ON)
    est = create(name, cfg, Context(initial_pose=sc.steps[0].true_pose))
    for s in sc.steps:
        est.step(s)
    return est


def test_the_split_walls_are_merged_online_and_the_map_has_one_line_per_wall(arena):
    on, off = _run(arena), _run(arena, online_merge_probability=0.0)
    default = create("isam2", {}, Context(initial_pose=arena.steps[0].true_pose))
    assert default.config.online_merge_probability <= 0.5  # off by default
    # the extent check splits two of the four walls (their ends first seen apart)
    assert off.n_lines == 6 and not off.merged
    assert on.n_lines == 6 and len(on.merged) == 2 and on.alive.sum() == 4
    assert len(on.estimate().map.lines) == 4
    np.testing.assert_array_equal(on.estimate().map.ids, np.flatnonzero(on.alive))
    gone = {b for _, _, b, _ in on.merged}
    # the record is the merged graph (a merged line's measurements are renumbered) and a merged
    # line takes no measurement after its merge: none of it is left in the record
    assert not gone & {j for _, ids, _, _ in on.rec.scans for j in ids}
    assert not gone & set(on.rec.first_seen)
    # iSAM2 solved that graph: its tie makes the merged line equal to the one it joined
    vals = on.solver.values()
    for _, a, b, _ in on.merged:
        np.testing.assert_allclose(vals.atVector(L(b)), vals.atVector(L(a)), atol=1e-3)


def test_merged_record_is_what_batch_solves_and_exports(arena, tmp_path):
    isam = _run(arena)
    batch = _run(arena, "batch", reassociation_rounds=0)
    ri, rb = isam.result(), batch.result()
    assert ri.diagnostics["online_merges"] == rb.diagnostics["online_merges"] == 2
    # the same graph: batch starts at iSAM2's estimate and ends below its error (it solves:
    # with the merged line left in its values it would stop at once, no decrease)
    assert rb.diagnostics["batch_final_error"] < rb.diagnostics["isam2_final_error"]
    assert rb.diagnostics["batch_stop_reason"] != "no_decrease_at_max_damping"
    assert len(batch.final_record.first_seen) == 4
    assert sum(gtsam.Symbol(k).chr() == ord("l") for k in batch.final_values.keys()) == 4
    assert rb.diagnostics["isam2_final_error"] == pytest.approx(ri.diagnostics["final_error"])
    diff = np.hypot(*(ri.smoothed_trajectory[:, :2] - rb.smoothed_trajectory[:, :2]).T)
    assert diff.max() < 0.02
    # the exports number the lines 0.. (merges leave gaps online) and parse
    for name, r in (("isam2", ri), ("batch", rb)):
        path = tmp_path / f"{name}.txt"
        path.write_text(r.exports["graph.txt"])
        rec = read_graph(path)[0]
        assert sorted(rec.first_seen) == list(range(4))
        assert build_graph(rec).size() == build_graph(isam.rec).size()


def test_no_merge_while_the_heading_is_unsure(arena):
    """The arena's odometry adds 2 deg of heading std per step: with a 1-deg limit nothing is
    merged, and the run is the run without merges."""
    unsure = _run(arena, online_merge_max_heading_std=1.0)
    off = _run(arena, online_merge_probability=0.0)
    assert not unsure.merged and unsure.alive.all()
    np.testing.assert_array_equal(unsure.result().trajectory, off.result().trajectory)


# -- the filters: LineEKF.merge and OnlineMerge -----------------------------------------------

def _ekf_state(theta_a=np.pi / 2, theta_b=np.pi / 2 + 0.02):
    from linesam.backends.line_ekf import LineEKF

    f = LineEKF(np.zeros(3), np.diag([0.01, 0.02, 1e-3]))
    f.x = np.array([0.1, -0.2, 0.05, 7.0, theta_a, 3.0, 0.4, 7.1, theta_b])
    rng = np.random.default_rng(4)
    A = rng.normal(size=(9, 9)) * 0.05
    f.P = A @ A.T + np.diag([0.01, 0.02, 1e-3, 0.02, 1e-3, 0.03, 2e-3, 0.04, 2e-3])
    f.ids = np.array([10, 11, 12])
    return f


@pytest.mark.parametrize("thetas", [(np.pi / 2, np.pi / 2 + 0.02),
                                    (np.pi - 0.01, -np.pi + 0.01)])  # across the wrap
def test_ekf_merge_is_the_exact_conditional_on_equality(thetas):
    from linesam.geometry.angles import wrap_angle

    f = _ekf_state(*thetas)
    x, P = f.x.copy(), f.P.copy()
    f.merge(0, 2)
    assert f.x.shape == (7,) and f.P.shape == (7, 7)
    np.testing.assert_array_equal(f.ids, [10, 11])
    # the conditional of a Gaussian on x_b - x_a = 0, by the information form: the mean
    # minimises the Mahalanobis distance to x on that subspace
    T = np.zeros((9, 7))  # x = T y: b's rows copy a's
    T[:7, :7] = np.eye(7)
    T[7:9, 3:5] = np.eye(2)
    xb = x.copy()
    xb[8] = x[4] + wrap_angle(x[8] - x[4])  # b in a's chart
    W = np.linalg.inv(P)
    Py = np.linalg.inv(T.T @ W @ T)
    y = Py @ T.T @ W @ xb
    np.testing.assert_allclose(f.P, Py, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(f.x[[0, 1, 2, 3, 5, 6]], y[[0, 1, 2, 3, 5, 6]], atol=1e-10)
    np.testing.assert_allclose(wrap_angle(f.x[4] - y[4]), 0.0, atol=1e-10)
    assert -np.pi < f.x[4] <= np.pi
    assert np.linalg.eigvalsh(f.P).min() > 0 and np.allclose(f.P, f.P.T)


def test_filters_merge_the_split_walls_like_the_smoother(arena):
    for name in ("ekf", "ukf"):
        on, off = _run(arena, name), _run(arena, name, online_merge_probability=0.0)
        assert len(off.estimate().map.lines) == 6 and not off.merge.merged
        assert len(on.estimate().map.lines) == 4
        assert [(a, b) for _, a, b, _ in on.merge.merged] == [(3, 4), (0, 5)]
        np.testing.assert_array_equal(on.estimate().map.ids, [0, 1, 2, 3])
        # extents and the measured-together matrix follow the state
        assert len(on.extents) == on.filter.n_lines == len(on.merge.together)
        # the merged ones are those the smoother merges
        isam = _run(arena)
        assert [(a, b) for _, a, b, _ in isam.merged] == [(a, b) for _, a, b, _ in
                                                          on.merge.merged]


def test_merges_with_line_copies_keep_the_tie_through_renewals(arena):
    """Copies every 20 poses: the merged line is not renewed, the kept one is, and the tie
    still holds them together; batch on the merged record stays below iSAM2."""
    isam = _run(arena, line_copy_steps=20)
    assert len(isam.merged) == 2
    vals = isam.solver.values()
    for _, a, b, _ in isam.merged:
        np.testing.assert_allclose(vals.atVector(L(b)), vals.atVector(L(a)), atol=1e-3)
    cur = isam.solver._current
    for _, a, b, _ in isam.merged:  # b stopped at its copy of the merge step, a went on
        assert cur.get(L(a), L(a)) != L(a) and _copy(cur.get(L(b), L(b))) < _copy(cur[L(a)])
    rb = _run(arena, "batch", line_copy_steps=20, reassociation_rounds=0).result()
    assert rb.diagnostics["batch_final_error"] < rb.diagnostics["isam2_final_error"]


def _copy(key):
    from linesam.backends.smoothers.solvers import _copy_index

    return _copy_index(key)


def test_two_merges_in_one_step_are_the_joint_conditional():
    """Lines (0, 2) and (1, 3) merged in one :meth:`OnlineMerge.apply`: the state is the
    Gaussian conditioned on both equalities, and ids, extents and the measured-together matrix
    follow."""
    from linesam.backends.line_ekf import LineEKF
    from linesam.backends.slam_common import OnlineMerge, SLAMConfig

    f = LineEKF(np.zeros(3), np.eye(3) * 1e-3)
    f.x = np.array([0.0, 0.0, 0.0, 7.0, 1.57, 5.0, 0.0, 7.05, 1.575, 5.1, 0.01])
    rng = np.random.default_rng(2)
    A = rng.normal(size=(11, 11)) * 0.02
    f.P = A @ A.T + np.diag([1e-3] * 3 + [0.02, 1e-3] * 4)
    f.ids = np.array([0, 1, 2, 3])
    x, P = f.x.copy(), f.P.copy()
    ends = [WALL[0], [[5.0, -2.0], [5.0, 2.0]], WALL[0], [[5.1, -1.0], [5.1, 3.0]]]
    ext = _extents(ends)
    m = OnlineMerge(SLAMConfig(online_merge_probability=ON))
    m.together = np.zeros((4, 4), dtype=bool)
    m.together[3, 0] = m.together[0, 3] = True  # line 3 was seen with line 0 once
    m.apply(f, ext, 0.0, 7)
    assert sorted((a, b) for _, a, b, _ in m.merged) == [(0, 2), (1, 3)]
    np.testing.assert_array_equal(f.ids, [0, 1])
    assert len(ext) == 2 and m.together.shape == (2, 2)
    assert m.together[1, 0] and m.together[0, 1]  # 3's companion is now 1's
    T = np.zeros((11, 7))
    T[:7, :7] = np.eye(7)
    T[7:9, 3:5] = np.eye(2)
    T[9:11, 5:7] = np.eye(2)
    W = np.linalg.inv(P)
    Py = np.linalg.inv(T.T @ W @ T)
    np.testing.assert_allclose(f.P, Py, rtol=1e-7, atol=1e-12)
    np.testing.assert_allclose(f.x, Py @ T.T @ W @ x, atol=1e-9)


def test_submap_merges_inside_its_local_map(arena):
    """One local map for the whole run (never closed): the submap's local EKF merges the two
    split walls as the EKF does, and the result reports it."""
    one = dict(max_lines=1000, max_distance=1e6, close_on_move=0.0)
    est = _run(arena, "submap", **one)
    assert est.n_joins == 0
    assert [(a, b) for _, a, b, _ in est.merge.merged] == [(3, 4), (0, 5)]
    assert est.local.n_lines == 4 and len(est.extents) == 4
    assert est.result().diagnostics["online_merges"] == 2
    off = _run(arena, "submap", online_merge_probability=0.0, **one)
    assert off.local.n_lines == 6 and not off.merge.merged
