"""Multiple hypotheses at weak heading steps (backends/smoothers/hypotheses.py): the rigid score
and its candidates, the solver copy, the pruning and swap on constructed hypotheses, and runs
on the arena's ``nonlinear`` condition (a seed that locks onto the rotated map without them)."""

import numpy as np
import pytest

from linesam.backends.smoothers import hypotheses as H
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import h as observe
from test_smoothers import _preset_scenario, _run

#: tuning seed (seed_roles: chosen nothing) whose isam2 locks onto the alias at step 11
LOCKING_SEED = 100008


def _heading_err_deg(est, step) -> float:
    return float(np.rad2deg(wrap_angle(est.pose[2] - step.true_pose[2])))


def test_candidate_rotations_are_separated_minima_within_the_margin():
    cost = np.full(len(H.GRID), 50.0)
    at = {0.0: 10.0, 60.0: 8.0, 65.0: 7.0, -60.0: 12.0, 120.0: 40.0, 30.0: 45.0}
    for deg, c in at.items():
        cost[np.argmin(np.abs(H.GRID - np.deg2rad(deg)))] = c
    got = np.rad2deg(H.candidate_rotations(cost, 3, np.deg2rad(20.0), margin=20.0))
    # 65 (lowest) hides 60 (within the separation); 120 is beyond the margin (10 + 20);
    # no rotation itself is never a candidate
    np.testing.assert_allclose(got, [65.0, -60.0], atol=1e-9)
    assert H.candidate_rotations(cost, 1, np.deg2rad(20.0), 20.0) == [np.deg2rad(65.0)]


def test_rigid_score_finds_the_true_rotation_and_the_symmetric_alias():
    """A square room seen from its centre: a scan fits the map at the true heading and at the
    room's 90 deg symmetry; the prior on the rotation orders them."""
    lines = np.array([[5.0, 0.0], [5.0, np.pi / 2], [5.0, np.pi], [5.0, -np.pi / 2]])
    true = np.array([0.0, 0.0, 0.3])
    z = observe(true, lines[:2]).line  # two walls seen
    R = np.tile(np.diag([0.01, 1e-3]), (2, 1, 1))
    pred = true.copy()
    pred[2] -= np.deg2rad(10.0)  # the prediction 10 deg off
    cost = H.rigid_costs(pred, np.deg2rad(30.0) ** 2, np.zeros((2, 2)), z, R, lines, 13.8)
    best = np.rad2deg(H.GRID[np.argmin(cost)])
    assert abs(best - 10.0) <= 2.5
    cands = np.rad2deg(H.candidate_rotations(cost, 3, np.deg2rad(20.0), 100.0))
    assert any(abs(c - 10.0) <= 2.5 for c in cands)
    assert any(abs(c - 100.0) <= 2.5 for c in cands) or any(abs(c + 80.0) <= 2.5 for c in cands)


class _Fake:
    """A hypothesis of known score (chi-square only)."""

    def __init__(self, chi2: float, heading: float) -> None:
        self.solver = type("S", (), {"chi2": lambda s, v=chi2: v})()
        self.n_lines, self.dropped = 0, 0
        self.assoc_terms = np.zeros(len(H.TERMS))
        self._lineage: tuple = ()
        self.pose = np.array([0.0, 0.0, heading])
        self._trajectory = [np.zeros(3), self.pose.copy()]
        self._mh = None
        self.n_poses = 2


def test_pruning_drops_the_unlikely_and_swaps_the_best_into_the_smoother():
    from linesam.backends.smoothers.config import SmootherConfig

    mh = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_prune=20.0))
    host, good, bad = _Fake(30.0, 0.0), _Fake(10.0, 1.0), _Fake(60.0, 2.0)
    host._mh = mh
    reported = host._trajectory
    mh.alts = [good, bad]
    mh._prune(host)
    # the best (10) is the smoother's state now; the old host (30) is within 20 of it and
    # lives on; 60 is beyond and leaves
    assert host.solver.chi2() == 10.0 and host.pose[2] == 1.0
    assert [a.solver.chi2() for a in mh.alts] == [30.0]
    assert host._mh is mh and mh.alts[0]._mh is None
    assert host._trajectory is reported and reported[-1][2] == 1.0  # what was reported
    assert mh.switches == 1 and mh.pruned == 1
    # ``hypothesis_steps`` poses after the two parted (both born at 0) only the best is kept
    host.n_poses = mh.cfg.hypothesis_steps + 1
    mh._prune(host)
    assert mh.alts == [] and host.solver.chi2() == 10.0


def test_a_copy_of_the_smoother_is_independent():
    """A copy advanced with the same steps ends where the original does; advancing a copy
    differently leaves the original as a smoother never copied."""
    sc = _preset_scenario("nonlinear", LOCKING_SEED, 30)
    ref = _run("isam2", sc)
    a = _run("isam2", _preset_scenario("nonlinear", LOCKING_SEED, 15))
    b = a.clone()
    c = a.clone()
    c._rotation = 1.0  # a rotated hypothesis
    c.advance(sc.steps[15])
    for st in sc.steps[15:]:
        a.advance(st)
        b.advance(st)
    np.testing.assert_array_equal(a.smoothed_isam2(), ref.smoothed_isam2())
    np.testing.assert_array_equal(b.smoothed_isam2(), ref.smoothed_isam2())
    assert abs(wrap_angle(c.pose[2] - a.solver.all_poses(16)[15, 2])) > 0.1


def test_hypotheses_undo_the_lock_onto_the_rotated_map_and_batch_keeps_the_survivor():
    """Without hypotheses isam2 locks onto the map rotated by about 60 deg at the return to
    the origin of step 11 and stays there; with three, the rotated hypothesis loses as the
    later scans arrive and the estimate ends on the truth. The covariances reported are
    symmetric PSD; batch's online smoother keeps the same survivor (its record)."""
    sc = _preset_scenario("nonlinear", LOCKING_SEED)
    off = _run("isam2", sc)
    assert abs(_heading_err_deg(off, sc.steps[-1])) > 30.0
    from linesam.backends import Context, create

    on = create("isam2", {"hypotheses": 3}, Context(initial_pose=sc.steps[0].true_pose))
    for st in sc.steps:
        on.step(st)
        P = on.estimate().pose_cov
        np.testing.assert_allclose(P, P.T, atol=1e-12)
        assert np.linalg.eigvalsh(P).min() > 0.0
    assert abs(_heading_err_deg(on, sc.steps[-1])) < 10.0
    r = on.result()
    assert r.diagnostics["mh_branches"] >= 1 and r.diagnostics["mh_switches"] >= 1
    assert len(r.trajectory) == len(sc.steps)
    for P in r.smoothed_covariances:
        np.testing.assert_allclose(P, P.T, atol=1e-9)
        assert np.linalg.eigvalsh(P).min() > 0.0
    batch = _run("batch", sc, hypotheses=3)
    assert [ids for _, ids, _, _ in batch.rec.scans] == [ids for _, ids, _, _ in on.rec.scans]
    assert [ids for _, ids, _, _ in off.rec.scans] != [ids for _, ids, _, _ in on.rec.scans]
    br = batch.result()
    assert abs(np.rad2deg(wrap_angle(br.smoothed_trajectory[-1, 2]
                                     - sc.steps[-1].true_pose[2]))) < 10.0


def test_no_weak_step_no_hypothesis():
    """The ``slam`` condition (odometry heading std 2 deg per step) has no weak step: with
    hypotheses on, the estimates are those without, bit for bit."""
    sc = _preset_scenario("slam", 3, 30)
    off, on = _run("isam2", sc), _run("isam2", sc, hypotheses=3)
    np.testing.assert_array_equal(off.smoothed_isam2(), on.smoothed_isam2())
    assert on.result().diagnostics["mh_branches"] == 0


@pytest.mark.parametrize("lag", [5])
def test_the_fixed_lag_smoother_runs_one_hypothesis(lag):
    sc = _preset_scenario("nonlinear", LOCKING_SEED, 15)
    r = _run("isam2", sc, hypotheses=3, fixed_lag_steps=lag).result()
    assert "hypotheses_note" in r.diagnostics and "mh_branches" not in r.diagnostics


def test_the_reported_hypothesis_changes_only_for_a_clear_margin():
    """``hypothesis_switch``: a hypothesis lower by less than the margin is kept alive but
    does not become the smoother's state; lower by more, it does."""
    from linesam.backends.smoothers.config import SmootherConfig

    mh = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_prune=50.0, hypothesis_switch=25.0))
    host, close = _Fake(30.0, 0.0), _Fake(10.0, 1.0)
    host._mh = mh
    mh.alts = [close]
    mh._prune(host)
    assert host.solver.chi2() == 30.0 and mh.alts == [close] and mh.switches == 0
    clear = _Fake(1.0, 2.0)
    mh.alts = [close, clear]
    mh._prune(host)
    assert host.solver.chi2() == 1.0 and mh.switches == 1
    assert sorted(a.solver.chi2() for a in mh.alts) == [10.0, 30.0]


def test_association_terms_of_a_hand_made_scan():
    """Three usable lines, in view (p_D 0.9, 0.9) and out of view (0.05); measurement 0 pairs
    with line 0, 1 starts a line, one more is dropped: each term as written by hand."""
    p = np.array([0.9, 0.9, 0.05])
    t = H.association_terms(np.array([0, -1]), np.array([False, True]), 1, 0, -7.0,
                            np.ones(3, bool), p, 0.9, 1e-4, 1e-3)
    want = [-7.0, -2 * np.log(0.9), -2 * (np.log(0.1) + np.log(0.95)), 0.0,
            -2 * np.log(1e-3), -2 * np.log(1.1e-3)]
    np.testing.assert_allclose(t, want, rtol=1e-12)
    # a line that may not take measurements (not usable) is no missed detection
    t2 = H.association_terms(np.array([0, -1]), np.array([False, True]), 1, 0, -7.0,
                             np.array([True, False, True]), p, 0.9, 1e-4, 1e-3)
    assert t2[2] == pytest.approx(-2 * np.log(0.95))


def test_the_likelihood_prefers_the_association_that_explains_the_lines_in_view():
    """Two walls in view, two measurements. The truth pairs both (distances 1 and 2, each
    innovation covariance diag(0.01, 1e-3)); an alias pairs one of them better (distance 0.5)
    and starts a line from the other, leaving a wall in view unmeasured. The chi-square alone
    (the pairs' distances) prefers the alias; the likelihood the truth."""
    S = np.diag([0.01, 1e-3])
    chi2_truth, chi2_alias = 1.0 + 2.0, 0.5
    ld1 = float(np.linalg.slogdet(2 * np.pi * S)[1])
    p = np.array([0.9, 0.9])
    truth = chi2_truth + H.association_terms(np.array([0, 1]), np.zeros(2, bool), 0, 0,
                                            2 * ld1, np.ones(2, bool), p, 0.9, 1e-4,
                                            1e-3).sum()
    alias = chi2_alias + H.association_terms(np.array([0, -1]), np.array([False, True]), 0, 0, ld1,
                                      np.ones(2, bool), p, 0.9, 1e-4, 1e-3).sum()
    assert chi2_alias < chi2_truth and truth < alias
    # the missed wall alone costs -2 log(1 - 0.9) = 4.6, the new line -2 log(1e-3) = 13.8
    assert alias - truth == pytest.approx(0.5 - 3.0 - ld1 + 2 * np.log(0.9) - 2 * np.log(0.1)
                                          - 2 * np.log(1e-3))


def test_score_is_the_chi_square_plus_the_weighted_terms():
    from linesam.backends.smoothers.config import SmootherConfig

    h = _Fake(10.0, 0.0)
    h.assoc_terms = np.array([-5.0, 1.0, 4.0, 0.0, 13.8, 0.0])
    h.n_lines, h.dropped = 2, 1
    assert H.score(h, SmootherConfig()) == pytest.approx(10.0 + 13.8)
    assert H.score(h, SmootherConfig(hypothesis_missed_weight=0.5)) == pytest.approx(21.8)
    assert H.score(h, SmootherConfig(hypothesis_score="chi2", hypothesis_new_cost=13.8)) \
        == pytest.approx(10.0 + 3 * 13.8)


def test_sequential_pruning_keeps_a_close_hypothesis_until_its_maximum_age():
    """A hypothesis within ``hypothesis_prune`` of the best lives on while the evidence has not
    separated them, and leaves ``hypothesis_steps`` poses after it and the best parted; one
    beyond the margin leaves at once."""
    from linesam.backends.smoothers.config import SmootherConfig

    mh = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_prune=20.0, hypothesis_steps=20))
    host, close, far = _Fake(10.0, 0.0), _Fake(15.0, 1.0), _Fake(31.0, 2.0)
    host._mh = mh
    close._lineage, far._lineage = ((11, 1),), ((11, 2),)
    host.n_poses = 12
    mh.alts = [close, far]
    mh._prune(host)
    assert mh.alts == [close] and mh.pruned == 1  # 31 - 10 > 20: separated
    host.n_poses = 31  # 20 poses after the branch: still undecided, still alive
    mh._prune(host)
    assert mh.alts == [close]
    host.n_poses = 32  # beyond the maximum age: only the best
    mh._prune(host)
    assert mh.alts == [] and host.solver.chi2() == 10.0 and mh.pruned == 2


def test_the_maximum_age_counts_from_where_the_lineages_parted():
    """The host branches at pose 10 (copy B), B at pose 20 (copy C, the best). The host and C
    parted at 10, when B left the host's line, not at C's birth: at pose 31 (21 poses on)
    the host is past its maximum age (20) and leaves; B, parted from C at 20, stays."""
    from linesam.backends.smoothers.config import SmootherConfig

    mh = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_prune=20.0, hypothesis_steps=20))
    host, b, c = _Fake(15.0, 0.0), _Fake(12.0, 1.0), _Fake(10.0, 2.0)
    host._mh = mh
    b._lineage = ((10, 1),)
    c._lineage = ((10, 1), (20, 2))
    host.n_poses = 31
    mh.alts = [b, c]
    mh._prune(host)
    assert host.solver.chi2() == 10.0  # C is the smoother's state
    assert [a.solver.chi2() for a in mh.alts] == [12.0]  # B lives, the old host left
    assert H.parted((), ((10, 1), (20, 2))) == 10
    assert H.parted(((10, 1),), ((10, 1), (20, 2))) == 20
    assert H.parted(((10, 1),), ((12, 2),)) == 10  # two copies of the host's line


def test_the_odometry_mode_is_always_a_copy_and_its_heading_is_held():
    """With ``hypothesis_mode_std_deg`` > 0 the candidates at a weak step start with no rotation
    (the odometry's own mode, whatever the rigid score's minima), and a copy's prediction is
    conditioned on its heading with that std: heading variance ``P s / (P + s)``, the position
    block by the same rank-one update; the graph's odometry factor is the step's own."""

    sc = _preset_scenario("nonlinear", LOCKING_SEED, 12)
    a = _run("isam2", _preset_scenario("nonlinear", LOCKING_SEED, 11), hypotheses=3,
             hypothesis_mode_std_deg=10.0)
    mh = a._mh
    step = sc.steps[11]
    assert mh._is_weak(a, step)
    rots, kids = mh._children(a, step)
    assert rots[0] == 0.0 and len(kids) >= 1
    assert len(rots) >= 2  # and the rigid minima besides
    import gtsam

    free, held = a.clone(), a.clone()
    held._mode_var = s = np.deg2rad(10.0) ** 2
    _, P = free._predict(step, free.n_poses, gtsam.NonlinearFactorGraph())
    _, Ph = held._predict(step, held.n_poses, gtsam.NonlinearFactorGraph())
    assert Ph[2, 2] == pytest.approx(P[2, 2] * s / (P[2, 2] + s))
    np.testing.assert_allclose(Ph, P - np.outer(P[:, 2], P[2]) / (P[2, 2] + s), atol=1e-12)
    np.testing.assert_array_equal(held.rec.odometry[-1][2], free.rec.odometry[-1][2])


def test_expected_detection_averages_the_view_over_the_heading():
    """A wall 5 m ahead (known from y = -1 to 1 m) is in a 90 deg view at the predicted heading
    but not at the Gauss-Hermite points sqrt(3) 40 deg = 69 deg to either side: its ``p_D`` is
    4/6 p_detect + 2/6 p_outside; with no heading variance p_detect, with a small one too."""
    from linesam.geometry.footprint import SensorView

    view = SensorView(0.0, np.deg2rad(90.0), 10.0, np.deg2rad(60.0))
    lines = np.array([[5.0, 0.0]])
    ends = np.array([[[5.0, -1.0], [5.0, 1.0]]])
    pred = np.zeros(3)
    args = (view, 0.9, 0.05, 0.5)
    assert H.expected_detection(lines, ends, pred, 0.0, *args)[0] == pytest.approx(0.9)
    assert H.expected_detection(lines, ends, pred, np.deg2rad(5.0) ** 2, *args)[0] \
        == pytest.approx(0.9)
    got = H.expected_detection(lines, ends, pred, np.deg2rad(40.0) ** 2, *args)[0]
    assert got == pytest.approx(4 / 6 * 0.9 + 2 / 6 * 0.05)


def test_the_reported_covariance_is_the_mixtures_while_several_live():
    """Two hypotheses 60 deg apart with scores 0 and 2 log 3 (likelihoods 3 : 1): the reported
    covariance is 3/4 P_best + 1/4 (P_other + d d^T) about the best's pose; alone (or with
    ``hypothesis_mixture_cov`` false) the best's own."""
    from linesam.backends.smoothers.config import SmootherConfig

    mh = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_prune=50.0))
    best, other = _Fake(0.0, 0.0), _Fake(2 * np.log(3.0), np.deg2rad(60.0))
    best.pose_cov = np.diag([0.01, 0.01, 1e-3])
    other.pose_cov = np.diag([0.02, 0.02, 2e-3])
    best._mh = mh
    mh.alts = [other]
    mh._prune(best)
    assert mh.alts == [other] and best.solver.chi2() == 0.0
    d = other.pose - best.pose
    want = 0.75 * best.pose_cov + 0.25 * (other.pose_cov + np.outer(d, d))
    np.testing.assert_allclose(mh.pose_cov(best), want, rtol=1e-12)
    assert mh.pose_cov(best)[2, 2] > 0.25 * np.deg2rad(60.0) ** 2
    off = H.Hypotheses(SmootherConfig(hypotheses=3, hypothesis_mixture_cov=False))
    off.alts, off.scores = [other], mh.scores
    np.testing.assert_array_equal(off.pose_cov(best), best.pose_cov)
    mh.alts = []
    np.testing.assert_array_equal(mh.pose_cov(best), best.pose_cov)


def test_held_terms_move_a_detection_from_dropped_to_paired():
    R = np.diag([0.01, 1e-3])
    t = H.held_terms(9.0, R, 0.9)
    want = np.zeros(len(H.TERMS))
    want[0] = np.linalg.slogdet(2 * np.pi * R)[1]
    want[1], want[5] = -2 * np.log(0.9), -9.0
    np.testing.assert_allclose(t, want, rtol=1e-12)
    assert H.dropped_cost(1e-4, 1e-3) == pytest.approx(-2 * np.log(1.1e-3))


def test_a_held_detection_counts_once_in_the_score():
    """With the tentative stage and held-back factors, a detection dropped at its scan that
    later enters the graph as a factor (its line confirmed) is no longer in the dropped term:
    over a ``slam_clutter`` run scored at every step, the dropped term is the sum, over the
    scans, of the scan's cost per dropped measurement times the measurements of that scan
    that no factor holds at the end."""
    from linesam.backends import create
    from linesam.evaluation.experiment import context_of

    sc = _preset_scenario("slam_clutter", 100003, 25)
    cfg = {"hypotheses": 3, "held_back_factors": True,
           "association": {"method": "clutter", "tentative_rule": "score",
                           "false_confirm_probability": 0.1, "false_drop_probability": 0.01}}
    sm = create("isam2", cfg, context_of(sc))
    per_drop: dict[int, float] = {}
    terms = sm._association_terms

    def traced(a, pred, heading_var, usable, dropped, circle_pairs):
        t = terms(a, pred, heading_var, usable, dropped, circle_pairs)
        if dropped:
            per_drop[sm.n_poses] = t[H.TERMS.index("dropped")] / dropped
        return t

    sm._association_terms = traced
    sm._scored = True  # the score's books at every step, as while several hypotheses live
    for st in sc.steps:
        sm.advance(st)
    assert sm.held_factors > 0
    on_circles = {}
    for k, _, z, _, _ in sm.rec.circle_obs:
        on_circles[k] = on_circles.get(k, 0) + len(z)
    want = 0.0
    for st in sc.steps:
        k = st.index
        left = (len(st.measurements.z_vehicle) - len(sm.rec.measurement_rows.get(k, []))
                - on_circles.get(k, 0))
        want += per_drop.get(k, 0.0) * left
    assert sm.assoc_terms[H.TERMS.index("dropped")] == pytest.approx(want, rel=1e-9)


def test_the_swept_branch_keeps_one_copy_per_basin():
    """``hypothesis_sweep_deg`` 30: at the locking seed's weak step 11 a copy at each of the 11
    rotations of the grid (-150..180 deg) is associated and solved; several solve to one
    heading (four to the map rotated by -120 deg), and only the lowest-scored of each such
    basin is kept: the kept copies' solved headings are pairwise at least half the separation
    apart, the lowest score first, and one of them is on the truth."""
    sc = _preset_scenario("nonlinear", LOCKING_SEED, 12)
    a = _run("isam2", _preset_scenario("nonlinear", LOCKING_SEED, 11), hypotheses=3,
             hypothesis_sweep_deg=30.0)
    mh, step = a._mh, sc.steps[11]
    assert mh._is_weak(a, step)
    a._scored = True
    rots, kids = mh._swept(a, step)
    assert 2 <= len(kids) < 11 and len(rots) == len(kids)
    half = 0.5 * np.deg2rad(mh.cfg.hypothesis_separation_deg)
    for i, t in enumerate(kids):
        for o in kids[:i]:
            assert abs(wrap_angle(t.pose[2] - o.pose[2])) >= half
    s = [H.score(t, mh.cfg) for t in kids]
    assert s == sorted(s)
    assert min(abs(_heading_err_deg(t, step)) for t in kids) < 5.0
    assert len({t._lineage for t in kids}) == len(kids)


def test_a_paired_walls_duplicate_is_not_a_missed_detection():
    """``duplicates_of_paired``: an unpaired line within the gate of a paired one (0.7 m in front of
    the same wall, as the duplicate a branch started at tuning seed 100027 step 11) is the paired
    wall's duplicate; one farther, at another angle, or with no line paired is not."""
    lines = np.array([[7.0, -1.55], [6.3, -1.58], [7.1, -2.6], [8.5, -1.55], [7.0, 3.14]])
    paired = np.array([True, False, False, False, False])
    np.testing.assert_array_equal(H.duplicates_of_paired(lines, paired, 1.0, np.deg2rad(10.0)),
                                  [False, True, False, False, False])
    assert not H.duplicates_of_paired(lines, np.zeros(5, bool), 1.0, np.deg2rad(10.0)).any()
    wrap = np.array([[7.0, np.pi - 0.01], [7.2, -np.pi + 0.01]])
    np.testing.assert_array_equal(H.duplicates_of_paired(wrap, np.array([True, False]), 1.0, 0.1),
                                  [False, True])
    # near the map origin the duplicate may be written in the other normal form (-rho, theta + pi)
    origin = np.array([[0.2, 0.5], [0.3, 0.5 - np.pi], [0.3, 0.5 + 0.5]])
    np.testing.assert_array_equal(
        H.duplicates_of_paired(origin, np.array([True, False, False]), 1.0, np.deg2rad(10.0)),
        [False, True, False])


def test_a_sweep_finer_than_one_degree_is_a_config_error():
    """``hypothesis_sweep_deg`` is 0 (off) or at least 1 deg: 0.01 would make 36,000 iSAM2
    copies per weak step; the error names the key."""
    from linesam.backends.smoothers.config import SmootherConfig
    from linesam.errors import ConfigError

    assert SmootherConfig.from_mapping({"hypothesis_sweep_deg": 0.0}).hypothesis_sweep_deg == 0
    assert SmootherConfig.from_mapping({"hypothesis_sweep_deg": 30.0}).hypothesis_sweep_deg == 30
    with pytest.raises(ConfigError, match="hypothesis_sweep_deg"):
        SmootherConfig.from_mapping({"hypothesis_sweep_deg": 0.01}, "backends.isam2")
