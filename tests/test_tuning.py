"""``linesam tune``: declared search spaces, the objective, resuming without repeating trials,
reproducibility from the sampler seed, pruning, and ``best.toml`` for ``linesam run``."""

from __future__ import annotations

import csv
import json
import math
import tomllib

import optuna
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from linesam.backends import config_class
from linesam.cli import main
from linesam.config import Tunable
from linesam.evaluation import tuning as T
from linesam.evaluation.executor import SerialExecutor
from linesam.evaluation.experiment import ExperimentConfig
from linesam.metrics.trajectory import chi2_bounds
from linesam.report.tuning import to_toml

SLAM = ("ekf", "ukf", "submap", "isam2", "batch")


@pytest.mark.parametrize("backend", [*SLAM, "phd"])
def test_declared_ranges_lie_inside_the_fields_bounds_around_the_defaults(backend):
    params = T.parameters(backend)
    assert len(params) >= 3
    for p in params:
        t = p.tunable
        assert p.bounds is not None and p.bounds.lo <= t.lo < t.hi <= p.bounds.hi, p.key
        assert t.lo <= p.default <= t.hi, p.key
        section = T.set_dotted({}, p.key, int(t.hi) if p.integer else t.hi)
        config_class(backend).from_mapping(section)  # the range's ends are valid values


def test_batch_only_fields_are_not_isam2s():
    isam2 = {p.key for p in T.parameters("isam2")}
    batch = {p.key for p in T.parameters("batch")}
    assert "outlier_probability" in batch - isam2 and "merge_probability" in batch - isam2
    assert "association.gate_probability" in isam2 & batch
    assert {p.key for p in T.parameters("submap")} >= {"max_lines", "join_gate_probability"}


def test_a_bad_declaration_fails_at_import():
    for args in [(1.0, 1.0), (0.0, 1.0, "log"), (0.5, 1.0, "log1m")]:
        with pytest.raises(ValueError):
            Tunable(*args)


@settings(max_examples=60, deadline=None)
@given(st.sampled_from([p for b in (*SLAM, "phd") for p in T.parameters(b)]),
       st.floats(0.0, 1.0))
def test_suggested_values_stay_in_range_and_read_back(p, u):
    t = p.tunable
    if p.integer:
        raw = round(t.lo + u * (t.hi - t.lo))
    elif t.scale == "log1m":
        raw = math.exp(math.log(1 - t.hi) + u * (math.log(1 - t.lo) - math.log(1 - t.hi)))
    elif t.scale == "log":
        raw = math.exp(math.log(t.lo) + u * (math.log(t.hi) - math.log(t.lo)))
    else:
        raw = t.lo + u * (t.hi - t.lo)
    lo, hi = (1 - t.hi, 1 - t.lo) if t.scale == "log1m" else (t.lo, t.hi)
    raw = min(max(raw, lo), hi)  # rounding of the exp/log above
    v = p.suggest(optuna.trial.FixedTrial({p.optuna_name: raw}))
    assert t.lo - 1e-12 <= v <= t.hi + 1e-12
    assert p.value_of({p.optuna_name: raw}) == v


def test_nees_excess_by_hand():
    lo, hi = chi2_bounds(3, 40)
    assert T.nees_excess(3.0, 40) == 0.0 and T.nees_excess(None, 0) == 0.0
    assert T.nees_excess(2 * hi, 40) == pytest.approx(math.log(2))
    assert T.nees_excess(lo / 4, 40) == pytest.approx(math.log(4))


def test_seed_cost_by_hand():
    m = {"conditions": {"a": {"ate_pos_m": 0.5, "mean_nees": 3.0, "n_nees": 40,
                              "final_found": 5, "final_spurious": 1},
                        "b": {"ate_pos_m": 0.3, "mean_nees": 3.0 * math.e * 10, "n_nees": 40,
                              "final_found": 3, "final_spurious": 0}}}
    hi = chi2_bounds(3, 40)[1]
    assert T.seed_cost(m, True, 0.1) == pytest.approx(
        (0.5 + 0.3 + 0.1 * math.log(30 * math.e / hi)) / 2)
    assert T.seed_cost(m, False, 0.1) == pytest.approx(((1 - 5) + (0 - 3)) / 2)
    assert T.seed_cost({"failed": "diverged"}, True, 0.1) == T.FAILED_RUN_COST
    smoothed = {"conditions": {"a": {**m["conditions"]["a"], "ate_final_m": 0.2,
                                     "mean_nees_final": 3.0, "n_poses": 41}}}
    assert T.seed_cost(smoothed, True, 0.1) == pytest.approx(0.2)  # the final trajectory's
    assert T.seed_cost(smoothed, True, 0.1, "online") == pytest.approx(0.5)
    assert T.seed_cost(m, True, 0.1, "final") == T.seed_cost(m, True, 0.1, "online")


_scalar = st.one_of(st.integers(-10**6, 10**6), st.booleans(), st.text(max_size=8),
                    st.floats(allow_nan=False, allow_infinity=False))
_key = st.text("abcxyz_-. \"", min_size=1, max_size=6)


@given(st.dictionaries(_key, st.one_of(_scalar, st.dictionaries(
    _key, st.one_of(_scalar, st.dictionaries(_key, _scalar, max_size=3)), max_size=3)),
    max_size=4))
def test_to_toml_reads_back_equal(data):
    assert tomllib.loads(to_toml(data, "a header\nof two lines")) == data


# --- the study: small budgets on fake runs (fast), then one real CLI run ----------------------


def _fake(cfg_dict, backend, seed):
    """Metrics from the trial's values: cost grows with |extent_tolerance - 2| and the seed."""
    tol = cfg_dict["backends"][backend]["association"]["extent_tolerance"]
    return {"conditions": {"slam": {"ate_pos_m": abs(tol - 2.0) + 0.01 * (seed % 7),
                                    "mean_nees": 3.0, "n_nees": 40, "final_found": 5,
                                    "final_spurious": 0}}}


def _spec(n_trials, **kw):
    cfg = ExperimentConfig.from_mapping({}, "slam")
    return T.TuneSpec("ekf", cfg, list(range(100_000, 100_004)), n_trials, **kw)


def _trials(out):
    study = optuna.load_study(study_name=T.STUDY_NAME, storage=f"sqlite:///{out / 'study.db'}")
    return study.get_trials()


def test_resume_repeats_no_trial_and_matches_an_uninterrupted_study(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "seed_metrics", _fake)
    whole = T.tune(_spec(7), tmp_path / "whole", SerialExecutor(), quiet=True)
    assert whole.computed == 7 and len(whole.trials) == 7
    part = tmp_path / "part"
    first = T.tune(_spec(7), part, SerialExecutor(), quiet=True, stop_after=3)
    assert first.computed == 3 and len(_trials(part)) == 3
    calls = []

    def interrupting(cfg_dict, backend, seed):  # Ctrl-C in the fifth trial's second seed
        calls.append(seed)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return _fake(cfg_dict, backend, seed)

    monkeypatch.setattr(T, "seed_metrics", interrupting)
    with pytest.raises(KeyboardInterrupt):
        T.tune(_spec(7), part, SerialExecutor(), quiet=True)
    states = [t.state for t in _trials(part)]
    assert states.count(optuna.trial.TrialState.FAIL) == 1
    monkeypatch.setattr(T, "seed_metrics", _fake)
    rest = T.tune(_spec(7), part, SerialExecutor(), quiet=True)
    done = [r for r in rest.trials if r.state != "failed"]
    assert rest.computed == 7 - 4 and len(done) == 7  # the interrupted trial was redone
    assert [r.values for r in done] == [r.values for r in whole.trials]
    assert rest.best.values == whole.best.values
    assert whole.trials[0].values["association.extent_tolerance"] == 3.0  # trial 0: defaults


def test_same_sampler_seed_same_best_other_seed_other_trials(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "seed_metrics", _fake)
    a = T.tune(_spec(6), tmp_path / "a", SerialExecutor(), quiet=True)
    b = T.tune(_spec(6), tmp_path / "b", SerialExecutor(), quiet=True)
    c = T.tune(_spec(6, sampler_seed=1), tmp_path / "c", SerialExecutor(), quiet=True)
    assert a.best.values == b.best.values and a.best.value == b.best.value
    assert [r.values for r in a.trials[1:]] != [r.values for r in c.trials[1:]]


def test_hopeless_trials_are_pruned_before_their_last_seed(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "seed_metrics", _fake)
    res = T.tune(_spec(12, prune_startup=2, prune_warmup=0), tmp_path, SerialExecutor(),
                 quiet=True)
    pruned = [r for r in res.trials if r.state == "pruned"]
    assert pruned and all(len(r.costs) < 4 for r in pruned)
    assert all(len(r.costs) == 4 for r in res.trials if r.state == "complete")
    assert res.best.state == "complete"


def test_a_study_folder_of_other_arguments_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "seed_metrics", _fake)
    T.tune(_spec(1), tmp_path, SerialExecutor(), quiet=True)
    with pytest.raises(T.ConfigError, match="a study of sampler_seed 0, not 1"):
        T.tune(_spec(2, sampler_seed=1), tmp_path, SerialExecutor(), quiet=True)


@pytest.mark.parametrize(("args", "message"), [
    (["--seeds", "0-9"], "--seeds: 0 is not a tuning seed (tuning seeds: 100000 and up)"),
    (["--trials", "0"], "--trials must be at least 1"),
    (["--backend", "dr"], "back-end dr declares no tunable parameters"),
    (["--backend", "nope"], "unknown back-end 'nope'"),
    (["--conditions", "nope"], "--conditions: unknown condition 'nope'"),
])
def test_cli_refusals_are_one_line(tmp_path, capsys, args, message):
    argv = ["tune", "--backend", "ekf", "--out", str(tmp_path / "o"), *args]
    if "--backend" in args:
        argv = ["tune", "--out", str(tmp_path / "o"), *args]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "o").exists()


def test_cli_tunes_resumes_and_best_toml_runs(tmp_path, capsys):
    out = tmp_path / "t"
    base = ["tune", "--backend", "ekf", "--seeds", "100000-100001", "--conditions", "slam",
            "--steps", "8", "--jobs", "1", "--quiet", "--out", str(out)]
    assert main([*base, "--trials", "3", "--stop-after", "2"]) == 0
    assert len(_trials(out)) == 2
    assert main([*base, "--trials", "3"]) == 0
    assert len(_trials(out)) == 3
    rows = list(csv.DictReader((out / "trials.csv").open()))
    assert [r["trial"] for r in rows] == ["0", "1", "2"]
    doc = json.loads((out / "trials.json").read_text())
    best = tomllib.loads((out / "best.toml").read_text())
    section = best["backends"]["ekf"]
    assert section == T.set_dotted({}, "association", {
        k.split(".", 1)[1]: v for k, v in doc["best_values"].items()})
    for name in ("report.md", "report.html", "history.png"):
        assert (out / name).stat().st_size > 0
    run = tmp_path / "run"
    assert main(["run", "--config", str(out / "best.toml"), "--backends", "ekf", "--seed",
                 "1000", "--steps", "5", "--conditions", "slam", "--quiet", "--out",
                 str(run)]) == 0
    used = json.loads((run / "results.json").read_text())["config"]["backends"]["ekf"]
    assert used == section


def test_help_and_a_refused_tune_import_neither_optuna_nor_heavy_libraries(tmp_path):
    import subprocess
    import sys

    probe = ("import sys\nfrom linesam.cli import main\ntry:\n    code = main(sys.argv[1:])\n"
             "except SystemExit as exc:\n    code = exc.code\n"
             "print(code, [m for m in ('optuna', 'gtsam', 'matplotlib', 'scipy.stats') "
             "if m in sys.modules], file=sys.stderr)")
    for args, code in ((["--help"], 0), (["tune", "--help"], 0),
                       (["tune", "--backend", "ekf", "--seeds", "0-9", "--out", "o"], 2)):
        r = subprocess.run([sys.executable, "-c", probe, *args], capture_output=True,
                           text=True, cwd=tmp_path, check=False)
        assert r.stderr.splitlines()[-1] == f"{code} []", (args, r.stderr)


@pytest.mark.slow  # worker start-up: ~10 s idle, a minute and more on a busy machine
def test_local_processes_give_the_serial_study(tmp_path):
    from linesam.evaluation.executor import LocalExecutor

    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 6}},
                                         "conditions": {"slam": {}}}, "slam")
    cfg = ExperimentConfig(cfg.seed, cfg.arena, cfg.evaluation, {}, {"slam": cfg.conditions[
        "slam"]}, "slam")
    spec = T.TuneSpec("ekf", cfg, [100_000, 100_001], 2)
    serial = T.tune(spec, tmp_path / "s", SerialExecutor(), quiet=True)
    ex = LocalExecutor(2)
    try:
        local = T.tune(spec, tmp_path / "l", ex, quiet=True)
    finally:
        ex.close()
    assert [(r.values, r.value, r.costs) for r in local.trials] == \
        [(r.values, r.value, r.costs) for r in serial.trials]


def test_a_second_study_into_a_held_out_folder_exits_2_and_keeps_the_study(tmp_path, capsys):
    from linesam.io import output_run

    out = tmp_path / "t"
    base = ["tune", "--backend", "ekf", "--seeds", "100000-100001", "--conditions", "slam",
            "--steps", "6", "--jobs", "1", "--quiet", "--trials", "2", "--out", str(out)]
    assert main(base) == 0
    study = (out / "study.db").read_bytes()
    with output_run(out, "linesam tune (another one)"):  # flock: per open file, so this holds
        code = main([*base[:-4], "--trials", "3", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "is in use by another linesam run" in err, err
    assert (out / "study.db").read_bytes() == study and len(_trials(out)) == 2
