"""Full iSAM2 with each line split into a chain of copies (``line_copy_steps``)."""

import re
from collections import Counter

import gtsam
import numpy as np
import pytest

from linesam.backends import Context, create
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.factors.graph import C, L, X, build_graph

STEPS, EVERY = 240, 40


@pytest.fixture(scope="module")
def scenario():
    cfg = ArenaConfig(path=PathConfig(steps=STEPS, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle"))
    return make_arena(cfg, 3)


def _run(sc, name="isam2", **cfg):
    est = create(name, cfg, Context(initial_pose=sc.steps[0].true_pose))
    for s in sc.steps:
        est.step(s)
    return est


@pytest.fixture(scope="module")
def runs(scenario):
    # no online merge: the tests index the record's lines 0.. against the solver's
    return {"copies": _run(scenario, line_copy_steps=EVERY, online_merge_probability=0.0),
            "single": _run(scenario, line_copy_steps=0, online_merge_probability=0.0)}


def _factors_per_key(isam) -> tuple[Counter, Counter]:
    """Scan factors and equality factors per variable of iSAM2's own graph."""
    scans, ties = Counter(), Counter()
    graph = isam.getFactorsUnsafe()
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        if isinstance(f, gtsam.BetweenFactorVector):
            ties.update(keys)
        elif len(keys) > 1 and all(gtsam.Symbol(k).chr() != ord("x") for k in keys[1:]):
            scans.update(keys[1:])  # a scan factor: the pose, then its lines
    return scans, ties


def test_no_line_variable_holds_more_than_its_window(runs):
    scans, ties = _factors_per_key(runs["copies"].solver.isam)
    assert max(scans.values()) <= EVERY
    assert max(ties.values()) <= 2 and len(ties) > 0
    # one variable per line: the walls seen all along hold (nearly) every pose's factor
    single, none = _factors_per_key(runs["single"].solver.isam)
    assert max(single.values()) > 2 * EVERY and not none


def _decode(key: int) -> int | None:
    """Line index of a copy key (``m``), else None."""
    sym = gtsam.Symbol(key)
    return sym.index() >> 24 if sym.chr() == ord("m") else None


def _is_vector(key: int) -> bool:
    """A line ``l`` or a circle ``c`` (the arc's, circle_landmarks by default)."""
    return gtsam.Symbol(key).chr() in (ord("l"), ord("c"))


def test_copies_are_hidden_from_callers(runs):
    solver = runs["copies"].solver
    est = solver.isam.calculateEstimate()
    vals = solver.values()
    circles = {"c"} if runs["copies"].circle_priors else set()
    assert {chr(gtsam.Symbol(k).chr()) for k in vals.keys()} == {"x", "l"} | circles
    n = runs["copies"].n_lines
    cur = [solver.key(L(j)) for j in range(n)]
    assert sum(c != L(j) for j, c in enumerate(cur)) >= 3
    for j in range(n):  # a query by L(j) answers for the current copy
        np.testing.assert_allclose(solver.vector(L(j)), est.atVector(cur[j]), atol=1e-12)
        np.testing.assert_allclose(vals.atVector(L(j)), est.atVector(cur[j]), atol=1e-12)
    # the per-step query (association, estimate, NEES) reads the current copies
    k = STEPS - 1
    pose, lines, P = solver.current(X(k), [L(j) for j in range(n)])
    best = solver.isam.calculateBestEstimate()
    np.testing.assert_allclose(lines, np.stack([best.atVector(c) for c in cur]), atol=1e-9)
    p = best.atPose2(X(k))
    np.testing.assert_allclose(pose, [p.x(), p.y(), p.theta()], atol=1e-9)
    joint = solver.isam.jointMarginalCovariance(gtsam.KeyVector([X(k), *cur])).fullMatrix()
    np.testing.assert_allclose(P, joint, rtol=1e-6, atol=1e-10)


def test_the_ties_barely_widen_the_marginals(runs):
    """At one estimate, the joint marginal of the current pose and the lines' current copies
    in the split graph is that of the pose and the lines in the unsplit graph, to 1 %."""
    a = runs["copies"]
    k, n = STEPS - 1, a.n_lines
    est = a.solver.isam.calculateEstimate()
    cur = [a.solver.key(L(j)) for j in range(n)]
    split = gtsam.Marginals(a.solver.isam.getFactorsUnsafe(), est).jointMarginalCovariance(
        gtsam.KeyVector([X(k), *cur])).fullMatrix()
    unsplit = gtsam.Marginals(build_graph(a.rec), a.solver.values()).jointMarginalCovariance(
        gtsam.KeyVector([X(k), *[L(j) for j in range(n)]])).fullMatrix()
    # generalised eigenvalues of (split, unsplit): 1 where they agree
    ratio = np.linalg.eigvals(np.linalg.solve(unsplit, split)).real
    assert 0.99 < ratio.min() and ratio.max() < 1.01
    assert ratio.max() > 1 + 1e-6  # the ties do add (a little) uncertainty


def test_the_split_graph_has_the_unsplit_optimum(runs):
    """Solved to convergence, iSAM2's own (split) graph has every copy of a line equal (to far
    below the measurement noise) and its solution is the optimum of the unsplit graph."""
    a = runs["copies"]
    split = a.solver.isam.getFactorsUnsafe()
    params = gtsam.LevenbergMarquardtParams()
    params.setRelativeErrorTol(1e-12)
    params.setAbsoluteErrorTol(1e-12)
    sol = gtsam.LevenbergMarquardtOptimizer(split, a.solver.isam.calculateEstimate(),
                                            params).optimize()
    worst = 0.0
    for key in sol.keys():
        j = _decode(key)
        if j is not None:
            worst = max(worst, np.abs(sol.atVector(key) - sol.atVector(L(j))).max())
    assert 0 < worst < 1e-5
    unsplit = build_graph(a.rec)
    opt = gtsam.LevenbergMarquardtOptimizer(unsplit, a.solver.values(), params).optimize()
    e_opt = unsplit.error(opt)
    at_split = gtsam.Values()
    for key in opt.keys():
        if _is_vector(key):
            at_split.insert(key, sol.atVector(a.solver.key(key)))
        else:
            at_split.insert(key, sol.atPose2(key))
    assert abs(unsplit.error(at_split) - e_opt) <= 1e-6 * e_opt
    for key in opt.keys():  # the two optima, variable by variable
        if _is_vector(key):
            assert np.abs(opt.atVector(key) - at_split.atVector(key)).max() < 1e-4
        else:
            d = opt.atPose2(key).localCoordinates(at_split.atPose2(key))
            assert np.abs(d).max() < 1e-4
    # online iSAM2 with copies ends near that optimum (seed 3: 0.06 % above it; 0.02 % for
    # one variable per line, whose graph differs: it found 14 lines, not 15)
    assert a.result().diagnostics["final_error"] <= (1 + 2e-3) * e_opt


def test_copies_are_off_in_the_fixed_lag_smoother(scenario):
    lag = _run(scenario, line_copy_steps=EVERY, fixed_lag_steps=30)
    assert lag.solver.line_keys([0, 1]) == [L(0), L(1)]


def test_a_tie_is_a_fraction_of_its_line_covariance():
    from linesam.backends.smoothers import COPY_FRACTION
    from linesam.backends.smoothers.solvers import _FullISAM2

    solver = _FullISAM2(gtsam.ISAM2Params())
    lines = np.array([[5.0, 0.3], [80.0, -1.2]])
    covs = np.array([[[0.01, 0.002], [0.002, 0.001]], [[18.0, 0.2], [0.2, 0.003]]])
    graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    solver.renew(np.arange(2), lines, covs, graph, vals)
    assert graph.size() == 2 and vals.size() == 2
    for j in range(2):
        f = graph.at(j)
        assert list(f.keys()) == [L(j), solver.key(L(j))]
        np.testing.assert_allclose(f.noiseModel().covariance(), COPY_FRACTION * covs[j],
                                   rtol=1e-6, atol=1e-14)
        np.testing.assert_allclose(vals.atVector(solver.key(L(j))), lines[j])


def _depths(isam) -> dict[int, int]:
    """Depth of each variable's clique in iSAM2's Bayes tree (0: a root), from ``ISAM2.dot``
    with the keys written as integers."""
    text = isam.dot(str)
    labels = dict(re.findall(r'^(\d+)\[label="([^"]*)"\];$', text, re.M))
    assert labels, "no clique in the Bayes tree's dot text"
    parent = {c: p for p, c in re.findall(r"^(\d+)->(\d+)$", text, re.M)}
    out = {}
    for node, label in labels.items():
        depth, n = 0, node
        while n in parent:
            n, depth = parent[n], depth + 1
        out.update((int(k), depth) for k in label.split(" : ")[0].split(", "))
    return out


def _deepest_line_per_step(sc, **cfg) -> np.ndarray:
    """After each step: the depth of the deepest current variable of a line that takes
    measurements (not one a circle took over), of a circle, or of the newest pose."""
    est = create("isam2", {"line_copy_steps": EVERY, "online_merge_probability": 0.0, **cfg},
                 Context(initial_pose=sc.steps[0].true_pose))
    worst = []
    for s in sc.steps:
        est.step(s)
        d = _depths(est.solver.isam)
        live = [j for j in range(est.n_lines) if not est.retired[j]]
        keys = (est.solver.line_keys(live) + [X(est.n_poses - 1)]
                + [est.solver.key(C(c)) for c in range(len(est.circles))])
        worst.append(max(d[k] for k in keys))
    return np.array(worst)


def test_every_line_and_the_newest_pose_stay_at_the_root(scenario):
    # lines_last (the default): the step's joint query (the pose and every line) stays at the
    # root, at every step; measured on this scenario: all of them in the root clique after
    # 95.8 % of the steps, one clique below it after the others (GTSAM orders the last group
    # by sparsity, which can split it)
    worst = _deepest_line_per_step(scenario)
    assert worst.max() <= 1 and np.mean(worst == 0) >= 0.9
    # GTSAM's own ordering (only the update's keys last) lets the lines sink (measured: 22
    # cliques deep, deeper than 1 after 237 of the 240 steps)
    free = _deepest_line_per_step(scenario, lines_last=False)
    assert free.max() > 5


def test_lines_last_changes_the_ordering_not_the_estimate(scenario, runs):
    # iSAM2's estimate depends on what each update re-eliminates and relinearises, so the two
    # orderings give two approximations of one graph's optimum: equal final error to 0.1 %
    # (measured: 503.52 against 503.45), the same lines, poses within 5 cm (measured 2.5 cm)
    a = runs["copies"]
    b = _run(scenario, line_copy_steps=EVERY, online_merge_probability=0.0, lines_last=False)
    ra, rb = a.result(), b.result()
    assert a.n_lines == b.n_lines
    ea, eb = ra.diagnostics["final_error"], rb.diagnostics["final_error"]
    assert abs(ea - eb) <= 1e-3 * eb
    np.testing.assert_allclose(np.array(ra.trajectory), np.array(rb.trajectory), atol=0.05)
