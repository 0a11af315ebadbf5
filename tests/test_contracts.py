"""The contract of every registered back-end (``linesam.backends.available()``).

Each back-end consumes the same short arena stream (the ``slam`` condition: vehicle-frame line
noise and drifting odometry, so pose back-ends have work) and must, at every step, return a
well-formed estimate with symmetric PSD covariances, reproduce itself exactly from the same
seed, and refuse a non-finite number with an :class:`InputError` naming the step. A new
back-end is covered by registering it.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import pytest

from linesam.backends import Estimate, available, create
from linesam.backends.dead_reckoning import DeadReckoning
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.errors import InputError, LinesamError
from linesam.evaluation import experiment
from linesam.evaluation.experiment import ExperimentConfig, context_of, run_condition

BACKENDS = sorted(available())
STEPS = 40
SEED = 3


def _scenario():
    cfg = ArenaConfig(path=PathConfig(steps=STEPS, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle", noise_std=(0.15, 2.0),
                                        clutter_rate=0.0))
    return make_arena(cfg, SEED)


@pytest.fixture(scope="module")
def scenario():
    return _scenario()


def _run(name, scenario):
    est = create(name, {}, context_of(scenario))
    out = []
    for st in scenario.steps:
        est.step(st)
        out.append(est.estimate())
    return est, out


@pytest.fixture(scope="module")
def runs(scenario):
    return {name: _run(name, scenario) for name in BACKENDS}


def _assert_cov(C, what, tol=1e-9):
    C = np.asarray(C)
    assert C.dtype == np.float64 and np.all(np.isfinite(C)), what
    scale = max(float(np.abs(C).max()) if C.size else 0.0, 1e-12)
    np.testing.assert_allclose(C, np.swapaxes(C, -1, -2), atol=1e-12 * scale, rtol=0,
                               err_msg=f"{what} not symmetric")
    if C.size:
        lo = np.linalg.eigvalsh(0.5 * (C + np.swapaxes(C, -1, -2))).min()
        assert lo >= -tol * scale, f"{what} not PSD (min eigenvalue {lo:.3g})"


def test_every_registered_backend_is_covered():
    assert {"dr", "ekf", "ukf", "submap", "batch", "isam2", "kf", "phd"} <= set(BACKENDS)


@pytest.mark.parametrize("name", BACKENDS)
def test_estimates_are_well_formed_at_every_step(name, runs, scenario):
    est, estimates = runs[name]
    cls = available()[name]
    assert len(estimates) == STEPS
    n_lines_seen = 0
    for st, e in zip(scenario.steps, estimates, strict=True):
        assert isinstance(e, Estimate) and e.step == st.index
        m = e.map
        k = len(m)
        n_lines_seen = max(n_lines_seen, k)
        for arr, shape, dtype in ((m.lines, (k, 2), np.float64), (m.covs, (k, 2, 2), np.float64),
                                  (m.weights, (k,), np.float64), (m.ids, (k,), np.int64),
                                  (m.extents, (k, 2, 2), np.float64)):
            assert arr.shape == shape and arr.dtype == dtype, (name, st.index, arr.shape)
        assert np.all(np.isfinite(m.lines)) and np.all(np.isfinite(m.weights))
        assert np.all(m.lines[:, 0] >= 0), "normal form: rho >= 0"
        assert np.all((m.lines[:, 1] > -np.pi) & (m.lines[:, 1] <= np.pi)), "theta wrapped"
        assert np.all(m.weights >= 0)
        ids = m.ids[m.ids >= 0]
        assert len(np.unique(ids)) == len(ids), "identities are unique"
        assert np.all(m.ids >= -1)
        known = np.isfinite(m.extents).reshape(k, 4)
        assert np.all(known.all(axis=1) | ~known.any(axis=1)), "an extent is known or NaN"
        _assert_cov(m.covs, f"{name} step {st.index} map covs")
        if cls.uses_true_pose:
            assert e.pose is None and e.pose_cov is None
        else:
            assert e.pose.shape == (3,) and e.pose.dtype == np.float64
            assert np.all(np.isfinite(e.pose)) and -np.pi < e.pose[2] <= np.pi
            assert e.pose_cov.shape == (3, 3)
            _assert_cov(e.pose_cov, f"{name} step {st.index} pose_cov")
            assert np.all(np.diag(e.pose_cov) > 0)
        assert isinstance(e.nis_dof, int) and e.nis_dof >= 0
        if e.nis is not None:
            assert np.isfinite(e.nis) and e.nis >= 0 and e.nis_dof > 0
    if not cls.baseline:
        assert n_lines_seen > 0, "a mapping back-end maps something in 40 steps"
    res = est.result()
    for traj in (res.trajectory, res.smoothed_trajectory):
        if traj is not None:
            assert traj.shape == (STEPS, 3) and np.all(np.isfinite(traj))
    if not cls.uses_true_pose:
        assert res.trajectory is not None


@pytest.mark.parametrize("name", BACKENDS)
def test_extents_are_measured_end_points_on_the_reported_lines(name, runs, scenario):
    """Every back-end reports its lines' observed extents: (K, 2, 2), finite for every line
    (each was measured, and the stream's segments are all finite), both end points on the
    reported line (within 1e-6 m), and, once a line has been measured from several poses, a
    segment of some length."""
    _, estimates = runs[name]
    assert all(np.all(np.isfinite(st.measurements.segments_vehicle))
               for st in scenario.steps)
    assert sum(len(st.measurements) for st in scenario.steps) > 0
    for st, e in zip(scenario.steps, estimates, strict=True):
        m = e.map
        k = len(m)
        assert m.extents.shape == (k, 2, 2), (name, st.index)
        assert np.all(np.isfinite(m.extents)), (name, st.index, "a line without extent")
        n = np.stack([np.cos(m.lines[:, 1]), np.sin(m.lines[:, 1])], axis=-1)  # (K, 2)
        off = np.einsum("kpi,ki->kp", m.extents, n) - m.lines[:, :1]
        assert np.all(np.abs(off) <= 1e-6), (name, st.index, float(np.abs(off).max()))
    final = estimates[-1].map
    if len(final):
        length = np.hypot(*(final.extents[:, 1] - final.extents[:, 0]).T)
        assert np.median(length) > 0.1, (name, np.median(length))


@pytest.mark.parametrize("name", BACKENDS)
def test_same_seed_identical_estimates(name, runs):
    _, first = runs[name]
    _, again = _run(name, _scenario())  # a fresh scenario from the same seed, a fresh estimator
    for a, b in zip(first, again, strict=True):
        for f in dataclasses.fields(a.map):
            np.testing.assert_array_equal(getattr(a.map, f.name), getattr(b.map, f.name))
        for f in ("pose", "pose_cov", "nis", "nis_dof"):
            np.testing.assert_array_equal(np.asarray(getattr(a, f), dtype=float),
                                          np.asarray(getattr(b, f), dtype=float))


def _poisoned(step, field, value):
    """A copy of ``step`` with one number of ``field`` replaced by ``value``."""
    if field == "odometry.delta":
        d = step.odometry.delta.copy()
        d[0] = value
        return dataclasses.replace(step, odometry=dataclasses.replace(step.odometry, delta=d))
    m = step.measurements
    arr = getattr(m, field).copy()
    arr.reshape(-1)[0] = value
    return dataclasses.replace(step, measurements=dataclasses.replace(m, **{field: arr}))


BAD_STEP = 7


@pytest.mark.parametrize("field", ["z_vehicle", "R_vehicle", "z_map", "R_map",
                                   "odometry.delta"])
@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("name", BACKENDS)
def test_non_finite_input_is_an_error_naming_the_step(name, field, value, scenario):
    bad = scenario.steps[BAD_STEP]
    assert len(bad.measurements) > 0 and bad.odometry is not None
    est = create(name, {}, context_of(scenario))
    for st in scenario.steps[:BAD_STEP]:
        est.step(st)
    with pytest.raises(InputError, match=rf"^step {BAD_STEP}: non-finite value in .*"
                                         rf"{field.split('.')[-1]}"):
        est.step(_poisoned(bad, field, value))
    assert issubclass(InputError, LinesamError)


def _bad_cov(step, field):
    """A copy of ``step`` whose ``field`` covariance has a negative variance."""
    if field == "odometry.cov":
        c = step.odometry.cov.copy()
        c[0, 0] = -c[0, 0]
        return dataclasses.replace(step, odometry=dataclasses.replace(step.odometry, cov=c))
    m = step.measurements
    c = getattr(m, field).copy()
    c[0, 0, 0] = -abs(c[0, 0, 0]) - 1e-3
    return dataclasses.replace(step, measurements=dataclasses.replace(m, **{field: c}))


@pytest.mark.parametrize("field", ["odometry.cov", "R_vehicle", "R_map"])
@pytest.mark.parametrize("name", BACKENDS)
def test_a_covariance_that_is_not_psd_is_an_error_naming_the_step(name, field, scenario):
    # (iSAM2 and batch met a negative odometry variance as GTSAM's ValueError before)
    est = create(name, {}, context_of(scenario))
    for st in scenario.steps[:BAD_STEP]:
        est.step(st)
    with pytest.raises(InputError, match=rf"^step {BAD_STEP}: .*{field.split('.')[-1]} is not "
                                         "a symmetric positive semi-definite covariance"):
        est.step(_bad_cov(scenario.steps[BAD_STEP], field))
    asym = scenario.steps[BAD_STEP].odometry.cov.copy()
    asym[0, 1] += 1e-3
    bad = dataclasses.replace(scenario.steps[BAD_STEP], odometry=dataclasses.replace(
        scenario.steps[BAD_STEP].odometry, cov=asym))
    with pytest.raises(InputError, match="odometry.cov is not a symmetric"):
        create(name, {}, context_of(scenario)).step(bad)


def test_a_runner_step_time_includes_estimate(monkeypatch, scenario):
    # the sub-map filter's estimate() joins the maps: real work that a user pays per step
    class SlowEstimate(DeadReckoning):
        def estimate(self):
            time.sleep(0.02)
            return super().estimate()

    monkeypatch.setattr(experiment, "create",
                        lambda name, cfg, ctx: SlowEstimate(SlowEstimate.Config(), ctx))
    short = dataclasses.replace(scenario, steps=scenario.steps[:3])
    run = run_condition(short, ["dr"], ExperimentConfig(preset="slam"))
    times = [r["time_s"] for r in run.backends["dr"].steps]
    assert min(times) >= 0.02
    assert run.backends["dr"].summary["mean_time_per_step_ms"] >= 20.0


def test_config_digest_names_the_code_version(monkeypatch):
    import linesam

    cfg = ExperimentConfig()
    before = cfg.digest(["kf"])
    assert cfg.digest(["kf"]) == before and cfg.digest(["phd"]) != before
    monkeypatch.setattr(linesam, "__version__", linesam.__version__ + ".post1")
    assert cfg.digest(["kf"]) != before


def test_config_digests_name_the_code_itself(monkeypatch, tmp_path):
    """The version number does not change with every commit: the digests of arena and attention
    runs also hold a hash of the package's sources, so a resumed run never reuses seed files
    computed by other code; the hash follows every source file."""
    import shutil
    from pathlib import Path

    import linesam
    import linesam.evaluation.attention as att

    cfg, exp = ExperimentConfig(), att.AttentionExperiment.load(None)
    before, a_before = cfg.digest(["kf"]), exp.digest(["fixed"])
    monkeypatch.setattr(linesam, "source_digest", lambda: "0" * 16)
    monkeypatch.setattr(att, "source_digest", lambda: "0" * 16)
    assert cfg.digest(["kf"]) != before and exp.digest(["fixed"]) != a_before
    monkeypatch.undo()
    root = Path(linesam.__file__).resolve().parent
    copy = tmp_path / "linesam"
    shutil.copytree(root, copy, ignore=shutil.ignore_patterns("__pycache__"))
    assert linesam.sources_digest_of(copy) == linesam.source_digest()
    (copy / "steps.py").write_text((copy / "steps.py").read_text() + "\n# changed\n")
    assert linesam.sources_digest_of(copy) != linesam.source_digest()
