import numpy as np
import pytest

from linesam.backends import Context, Estimator, available, create
from linesam.backends.gmphd_map import Mixture, phd_update, prune_merge_cap
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.errors import ConfigError, InputError
from linesam.geometry import d_h, normalise, twin
from linesam.steps import LineMeasurements, SensorView, Step

VIEW = SensorView(0.0, np.deg2rad(90), 10.0, np.deg2rad(60))


def _static_step(k, z_map, R, pose=(0.0, 0.0, 0.0), seg=None):
    z_map = np.atleast_2d(z_map)
    R = np.broadcast_to(R, (len(z_map), 2, 2)).copy()
    seg = np.full((len(z_map), 2, 2), np.nan) if seg is None else seg
    m = LineMeasurements(z_map.copy(), R, seg, z_map.copy(), R, -np.ones(len(z_map), int))
    return Step(k, float(k), None, m, VIEW, np.array(pose, dtype=float))


def test_registry_and_unknown_name():
    assert {"kf", "phd"} <= set(available())
    assert all(issubclass(c, Estimator) for c in available().values())
    with pytest.raises(ConfigError, match="unknown back-end 'nope'"):
        create("nope", {}, Context())
    with pytest.raises(ConfigError, match="backends.phd.p_survival"):
        create("phd", {"p_survival": 2.0}, Context())


def test_kf_converges_on_a_static_wall(rng):
    truth = np.array([5.0, 0.3])
    R = np.diag([0.15**2, np.deg2rad(2) ** 2])
    kf = create("kf", {}, Context())
    for k in range(200):
        z = normalise(truth + rng.multivariate_normal(np.zeros(2), R))
        kf.step(_static_step(k, z, R))
    est = kf.estimate().map
    assert len(est) == 1
    err = est.lines[0] - truth
    sd = np.sqrt(np.diag(est.covs[0]))
    np.testing.assert_allclose(sd, np.sqrt(np.diag(R) / 200), rtol=0.02)
    assert np.all(np.abs(err) < 4 * sd)


def test_kf_line_through_origin_does_not_flip_or_split(rng):
    R = np.diag([0.05**2, np.deg2rad(1) ** 2])
    kf = create("kf", {}, Context())
    for k in range(200):
        # noisy measurements of the line through the origin, in normal form: they flip
        z = normalise(np.array([0.0, 0.8]) + rng.multivariate_normal(np.zeros(2), R))
        kf.step(_static_step(k, z, R))
    est = kf.estimate().map
    assert len(est) == 1
    assert d_h(est.lines[0], [0.0, 0.8]) < 0.02
    P = est.covs[0]
    assert np.allclose(P, P.T) and np.all(np.linalg.eigvalsh(P) > 0)


def _reference_update(mix, z, R, p_d, kappa):
    """Plain loops over measurements and components (the textbook GM-PHD update)."""
    out_w, out_m = list((1 - p_d) * mix.w), list(mix.m)
    for zi, Ri in zip(z, R, strict=True):
        terms = []
        for j in range(len(mix)):
            zj = zi.copy()
            Rj = Ri.copy()
            if abs(np.angle(np.exp(1j * (zj[1] - mix.m[j, 1])))) > np.pi / 2:
                zj = np.array([-zj[0], zj[1] + np.pi])
                Rj[0, 1] = Rj[1, 0] = -Rj[0, 1]
            nu = zj - mix.m[j]
            nu[1] = np.angle(np.exp(1j * nu[1]))
            S = mix.P[j] + Rj
            q = np.exp(-0.5 * nu @ np.linalg.solve(S, nu)) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
            K = mix.P[j] @ np.linalg.inv(S)
            terms.append((p_d[j] * mix.w[j] * q, mix.m[j] + K @ nu))
        total = kappa + sum(t[0] for t in terms)
        for wq, m in terms:
            out_w.append(wq / total)
            out_m.append(m)
    return np.array(out_w), np.array(out_m)


def test_phd_update_matches_reference_loop(rng):
    J, M = 12, 7
    m = np.c_[rng.uniform(-0.3, 6, J), rng.uniform(-3, 3, J)]
    P = np.array([np.diag(rng.uniform(0.01, 0.3, 2)) for _ in range(J)])
    mix = Mixture(rng.uniform(0.1, 1, J), m, P, np.arange(J), np.full((J, 2, 2), np.nan))
    z = normalise(m[rng.integers(0, J, M)] + rng.normal(0, 0.2, (M, 2)))
    R = np.broadcast_to(np.diag([0.04, 0.003]), (M, 2, 2)).copy()
    p_d = rng.uniform(0.5, 0.99, J)
    upd, _ = phd_update(mix, z, R, np.full((M, 2, 2), np.nan), p_d, 0.01, np.inf)
    ref_w, ref_m = _reference_update(mix, z, R, p_d, 0.01)
    np.testing.assert_allclose(upd.w, ref_w, rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(upd.m, ref_m, rtol=1e-9, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(upd.P) > 0)


def test_merge_on_the_manifold_joins_twins_near_origin():
    P = np.broadcast_to(np.diag([0.01, 0.001]), (3, 2, 2)).copy()
    m = np.array([[0.02, 0.4], twin([0.01, 0.4]), [3.0, 0.4]])
    mix = Mixture(np.array([0.6, 0.5, 0.9]), m, P, np.arange(3), np.full((3, 2, 2), np.nan))
    merged = prune_merge_cap(mix, 1e-5, 4.0, 100)
    assert len(merged) == 2
    big = merged.take([np.argmax(merged.w)])
    assert np.isclose(big.w[0], 1.1)
    assert d_h(big.m[0], [0.0155, 0.4], 1.0) < 1e-3  # weighted mean, not a pi-flipped ghost
    capped = prune_merge_cap(mix, 0.55, 0.0, 1)
    assert len(capped) == 1 and np.isclose(capped.w[0], 0.9)


def _arena(steps=50, seed=0, **sonar):
    cfg = ArenaConfig(path=PathConfig(steps=steps), sonar=SonarConfig(**sonar))
    return make_arena(cfg, seed)


def _run(name, scenario, **cfg):
    est = create(name, cfg, Context(clutter_density=scenario.metadata["clutter_density"]))
    for s in scenario.steps:
        est.step(s)
    return est


def _found(lines, truth, tol=1.0):
    D = truth.distance_matrix(lines, np.deg2rad(10))
    return {truth.landmarks[j].index for j in range(D.shape[1]) if np.any(D[:, j] <= tol)}


def _last_measured(scenario):
    """1-based landmark number -> last step at which it was measured."""
    return {int(i): st.index for st in scenario.steps for i in st.measurements.truth_id
            if i > 0}


def test_phd_finds_all_five_walls_at_low_noise():
    sc = _arena(steps=120, seed=1)
    phd = create("phd", {}, Context())
    seen = set()
    for s in sc.steps:
        phd.step(s)
        seen |= _found(phd.estimate().map.lines, sc.truth)
    # over the run every wall is extracted at some step, and at the end every wall measured in
    # the last 10 steps is in the map
    assert seen == {1, 2, 3, 4, 5}
    recent = {n for n, k in _last_measured(sc).items() if k >= len(sc.steps) - 10}
    assert recent and recent <= _found(phd.estimate().map.lines, sc.truth)


def test_phd_rejects_pure_clutter(rng):
    R = np.diag([0.5**2, np.deg2rad(5) ** 2])
    density = 5 / (15 * 2 * np.pi)
    phd = create("phd", {}, Context(clutter_density=density))
    extracted = 0
    for k in range(100):
        n = rng.poisson(5)
        z = np.c_[rng.uniform(0, 15, n), rng.uniform(-np.pi, np.pi, n)]
        phd.step(_static_step(k, z.reshape(-1, 2), R))
        extracted += len(phd.estimate().map)
    assert extracted <= 2  # a clutter line must be confirmed by chance to be extracted


def test_kf_keeps_landmarks_phd_forgets_unseen():
    # p_survival 0.97 and no detection out of view: an unseen component's weight falls below
    # the 0.5 extraction threshold after ~23 steps (0.97^23 = 0.50)
    sc = _arena(steps=50, seed=2)
    kf, phd = _run("kf", sc), _run("phd", sc)
    last = _last_measured(sc)
    unseen = {n for n, k in last.items() if k < len(sc.steps) - 30}
    recent = {n for n, k in last.items() if k >= len(sc.steps) - 5}
    assert unseen and recent  # seed 2: wall 2 last measured at step 10, walls 3, 4 at 49
    kf_found, phd_found = (_found(e.estimate().map.lines, sc.truth) for e in (kf, phd))
    assert kf_found == {1, 2, 3, 4, 5}  # the KF keeps every landmark it has seen
    assert not unseen & phd_found  # the PHD has forgotten those unseen for 30+ steps
    assert recent <= phd_found  # and keeps those it sees now


def test_heavy_clutter_fills_kf_map_but_not_phd():
    sc = _arena(steps=50, seed=0, noise_std=(0.5, 5.0), clutter_rate=5.0)
    kf, phd = _run("kf", sc), _run("phd", sc)
    kf_sp = len(kf.estimate().map) - len(_found(kf.estimate().map.lines, sc.truth))
    D = sc.truth.distance_matrix(phd.estimate().map.lines, np.deg2rad(10))
    phd_sp = int((D.min(axis=1) > 1.0).sum()) if len(D) else 0
    assert kf_sp > 20 and phd_sp <= 2
    assert len(_found(phd.estimate().map.lines, sc.truth)) >= 3


def test_covariances_stay_symmetric_psd():
    sc = _arena(steps=200, seed=3, noise_std=(0.5, 5.0), clutter_rate=2.0)
    for name in ("kf", "phd"):
        est = create(name, {}, Context(clutter_density=sc.metadata["clutter_density"]))
        for s in sc.steps:
            est.step(s)
            P = est.estimate().map.covs
            if len(P):
                assert np.allclose(P, np.swapaxes(P, 1, 2))
                assert np.all(np.linalg.eigvalsh(P) > 0)


def test_mapping_backends_need_true_pose():
    m = LineMeasurements.empty(with_map=False)
    step = Step(0, 0.0, None, m, VIEW, None)
    with pytest.raises(InputError, match="step 0"):
        create("kf", {}, Context()).step(step)


def test_non_finite_step_is_rejected():
    bad = _static_step(3, np.array([[np.nan, 0.1]]), np.eye(2))
    with pytest.raises(InputError, match="step 3: non-finite value in measurements.z_vehicle"):
        bad.validate()
