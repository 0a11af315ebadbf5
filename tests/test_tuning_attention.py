"""``linesam tune --policy``: the attention policies' declared search spaces, the objective
(mean ATE plus the walls-found deficit against ``fixed``), resuming without repeating trials
or ``fixed``'s runs, reproducibility from the sampler seed, the refusals, and ``best.toml`` for
``linesam attention --config``."""

from __future__ import annotations

import json
import math
import tomllib

import optuna
import pytest

from linesam.attention.policies import AttentionConfig
from linesam.cli import main
from linesam.evaluation import tuning as T
from linesam.evaluation.attention import AttentionExperiment
from linesam.evaluation.executor import SerialExecutor

SEEDS = list(range(100_000, 100_004))


def test_each_policy_tunes_the_fields_it_reads():
    keys = {p: {q.key for q in T.policy_parameters(p)} for p in
            ("fixed", "sweep", "random", "salience", "information", "plan")}
    assert keys["fixed"] == keys["sweep"] == keys["random"] == set()
    shared = {"overlap_length", "min_coverage", "max_scan_fraction"}
    assert keys["salience"] == keys["information"] == shared | {"sigma_d"}
    assert keys["plan"] == shared | {"horizon", "map_weight"}


@pytest.mark.parametrize("policy", ["salience", "information", "plan"])
def test_declared_ranges_lie_inside_the_fields_bounds_around_the_defaults(policy):
    for p in T.policy_parameters(policy):
        t = p.tunable
        assert p.bounds is not None and p.bounds.lo <= t.lo < t.hi <= p.bounds.hi, p.key
        assert t.lo <= p.default <= t.hi, p.key
        for end in (t.lo, t.hi):  # the range's ends are valid values
            AttentionConfig.from_mapping({p.key: int(end) if p.integer else end})


def test_unset_fields_read_the_policys_defaults_and_set_ones_win():
    from linesam.attention.policies import POLICY_DEFAULTS, SHARED_DEFAULTS

    for p in ("fixed", "salience", "information", "plan"):
        own = AttentionConfig().for_policy(p)
        for k, v in SHARED_DEFAULTS.items():
            assert getattr(own, k) == POLICY_DEFAULTS.get(p, {}).get(k, v)
        assert AttentionConfig(min_coverage=0.0).for_policy(p).min_coverage == 0.0
    assert AttentionConfig().min_coverage is None  # unset until a policy reads it


def test_policy_value_by_hand():
    fixed = [{"ate_m": 0.3, "walls_found": 5}, {"ate_m": 0.3, "walls_found": 4}]
    pol = [{"ate_m": 0.2, "walls_found": 4}, {"ate_m": 0.4, "walls_found": 4}]
    # mean ATE 0.3; mean walls 4 vs fixed 4.5: deficit 0.5 wall, 2 m per wall
    assert T.policy_value(pol, fixed, 2.0) == pytest.approx(0.3 + 1.0)
    # more walls than fixed earns nothing, only the mean ATE counts
    assert T.policy_value(fixed, pol, 2.0) == pytest.approx(0.3)
    # the first seed only (a pruner's intermediate value)
    assert T.policy_value(pol[:1], fixed, 2.0) == pytest.approx(0.2 + 2.0)
    failed = [{"failed": "diverged"}, pol[1]]  # a failed run: FAILED_RUN_COST, no wall
    assert T.policy_value(failed, fixed, 1.0) == pytest.approx(
        (T.FAILED_RUN_COST + 0.4) / 2 + (4.5 - 2.0))
    with pytest.raises(ValueError):
        T.policy_value(pol, fixed[:1], 1.0)


# --- the study on fake runs (fast), then real CLI runs (few steps) ---------------------------

FIXED_CALLS: list[int] = []


def _fake(cfg_dict, policy, seed):
    """Metrics from the trial's values: ATE grows with |log(overlap_length / 3)| and the seed;
    a min_coverage below 0.5 loses a wall against fixed's 5."""
    if policy == "fixed":
        FIXED_CALLS.append(seed)
        return {"ate_m": 0.3, "walls_found": 5, "scan_steps": 0}
    a = cfg_dict["attention"]
    return {"ate_m": abs(math.log(a["overlap_length"] / 3.0)) + 0.01 * (seed % 7),
            "walls_found": 5 if a["min_coverage"] >= 0.5 else 4, "scan_steps": 20}


def _spec(n_trials, policy="salience", **kw):
    return T.TuneSpec.for_policy(policy, AttentionExperiment.from_mapping({}), SEEDS, n_trials,
                                 **kw)


def _trials(out):
    study = optuna.load_study(study_name=T.STUDY_NAME, storage=f"sqlite:///{out / 'study.db'}")
    return study.get_trials()


def test_policy_study_resumes_without_repeating_trials_or_fixeds_runs(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "policy_seed_metrics", _fake)
    FIXED_CALLS.clear()
    whole = T.tune(_spec(7), tmp_path / "whole", SerialExecutor(), quiet=True)
    assert whole.computed == 7 and FIXED_CALLS == SEEDS
    own = AttentionConfig().for_policy("salience")  # trial 0: the policy's defaults
    assert whole.trials[0].values == {k: getattr(own, k) for k in (
        "overlap_length", "sigma_d", "min_coverage", "max_scan_fraction")}
    part = tmp_path / "part"
    FIXED_CALLS.clear()
    first = T.tune(_spec(7), part, SerialExecutor(), quiet=True, stop_after=3)
    assert first.computed == 3 and len(_trials(part)) == 3
    calls = []

    def interrupting(cfg_dict, policy, seed):  # Ctrl-C in the fifth trial's second seed
        calls.append(seed)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return _fake(cfg_dict, policy, seed)

    monkeypatch.setattr(T, "policy_seed_metrics", interrupting)
    with pytest.raises(KeyboardInterrupt):
        T.tune(_spec(7), part, SerialExecutor(), quiet=True)
    assert [t.state for t in _trials(part)].count(optuna.trial.TrialState.FAIL) == 1
    monkeypatch.setattr(T, "policy_seed_metrics", _fake)
    rest = T.tune(_spec(7), part, SerialExecutor(), quiet=True)
    done = [r for r in rest.trials if r.state != "failed"]
    assert rest.computed == 7 - 4 and len(done) == 7  # the interrupted trial was redone
    assert FIXED_CALLS == SEEDS  # fixed ran once, in the first call
    assert [r.values for r in done] == [r.values for r in whole.trials]
    assert [r.value for r in done] == [r.value for r in whole.trials]
    assert rest.best.values == whole.best.values


def test_policy_study_same_sampler_seed_same_best(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "policy_seed_metrics", _fake)
    a = T.tune(_spec(6, "plan"), tmp_path / "a", SerialExecutor(), quiet=True)
    b = T.tune(_spec(6, "plan"), tmp_path / "b", SerialExecutor(), quiet=True)
    c = T.tune(_spec(6, "plan", sampler_seed=1), tmp_path / "c", SerialExecutor(), quiet=True)
    assert a.best.values == b.best.values and a.best.value == b.best.value
    assert {"horizon", "map_weight"} <= set(a.best.values)
    assert [r.values for r in a.trials[1:]] != [r.values for r in c.trials[1:]]
    # the walls deficit is a penalty: a trial that lost a wall costs 1 m more
    for r in a.trials:
        if r.state == "complete":
            ate = sum(r.costs) / len(r.costs)
            lost = r.values["min_coverage"] < 0.5
            assert r.value == pytest.approx(ate + (1.0 if lost else 0.0))


def test_a_policy_study_folder_of_another_policy_is_refused(tmp_path, monkeypatch):
    monkeypatch.setattr(T, "policy_seed_metrics", _fake)
    T.tune(_spec(1), tmp_path, SerialExecutor(), quiet=True)
    with pytest.raises(T.ConfigError, match="a study of policy 'salience', not 'information'"):
        T.tune(_spec(1, "information"), tmp_path, SerialExecutor(), quiet=True)


@pytest.mark.parametrize(("args", "message"), [
    (["--policy", "salience", "--seeds", "0-9"],
     "--seeds: 0 is not a tuning seed (tuning seeds: 100000 and up)"),
    (["--policy", "salience", "--seeds", "100000,150"], "--seeds: 150 is not a tuning seed"),
    (["--policy", "fixed"], "policy fixed declares no tunable parameters"),
    (["--policy", "nope"], "--policy: unknown policy 'nope'"),
    (["--policy", "plan", "--preset", "slam"], "--preset is for a back-end study"),
    (["--policy", "plan", "--walls-weight", "-1"], "--walls-weight must be non-negative"),
    ([], "tune needs --backend NAME (a back-end) or --policy NAME"),
])
def test_policy_cli_refusals_are_one_line(tmp_path, capsys, args, message):
    assert main(["tune", "--out", str(tmp_path / "o"), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err
    assert not (tmp_path / "o").exists()


def test_bad_attention_config_names_file_and_line(tmp_path, capsys):
    cfg = tmp_path / "a.toml"
    cfg.write_text("[attention]\nmin_coverage = 0.5\nsigma_d = -1\n")
    assert main(["tune", "--policy", "salience", "--config", str(cfg), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{cfg}:3:" in err and "attention.sigma_d" in err


def test_cli_tunes_a_policy_resumes_and_best_toml_runs_in_attention(tmp_path, capsys):
    out = tmp_path / "t"
    base = ["tune", "--policy", "salience", "--seeds", "100000-100001", "--steps", "6",
            "--jobs", "1", "--quiet", "--out", str(out)]
    assert main([*base, "--trials", "2", "--stop-after", "1"]) == 0
    assert len(_trials(out)) == 1
    assert main([*base, "--trials", "2"]) == 0
    assert len(_trials(out)) == 2
    doc = json.loads((out / "trials.json").read_text())
    assert doc["policy"] == "salience" and doc["walls_weight_m"] == 1.0
    assert all(len(t["costs"]) == 2 for t in doc["trials"])
    best = tomllib.loads((out / "best.toml").read_text())
    assert best["attention"] == doc["best_values"]
    report = (out / "report.md").read_text()
    assert "# linesam tune: policy salience" in report and "walls found by `fixed`" in report
    run = tmp_path / "run"
    assert main(["attention", "--config", str(out / "best.toml"), "--policies", "salience",
                 "--seeds", "1000-1001", "--steps", "6", "--jobs", "1", "--quiet", "--out",
                 str(run)]) == 0
    used = json.loads((run / "attention.json").read_text())["config"]["attention"]
    assert {k: used[k] for k in best["attention"]} == best["attention"]


# --- scripts/tuning_attention.py: the re-derivation table from finished studies --------------


def _script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "scripts" / "tuning_attention.py"
    spec = importlib.util.spec_from_file_location("tuning_attention", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _study(policy, values0, best, trials=2):
    keys = [q.key for q in T.policy_parameters(policy)]
    info = [{"ate_m": 0.2, "walls_found": 5, "scan_steps": 20, "fixed_walls_found": 5}]
    rows = [{"number": i, "state": "complete", "value": 0.2 - 0.01 * i, "costs": [0.2],
             "seed_info": info, "values": values0 if i == 0 else best}
            for i in range(trials)]
    return {"command": f"linesam tune --policy {policy}", "seeds": [100_000, 100_001],
            "parameters": [{"key": k} for k in keys], "best_values": best,
            "best_value": rows[-1]["value"], "best_trial": trials - 1, "trials": rows}


def test_script_writes_the_rederivation_table_from_finished_studies(tmp_path, monkeypatch):
    mod = _script()
    monkeypatch.setattr(mod.subprocess, "run", _no_tune_run(mod.subprocess.run))
    studies = tmp_path / "studies"
    for p in ("salience", "plan"):
        own = AttentionConfig().for_policy(p)
        v0 = {q.key: getattr(own, q.key) for q in T.policy_parameters(p)}
        (studies / p).mkdir(parents=True)
        (studies / p / "trials.json").write_text(json.dumps(_study(p, v0, dict(v0))))
    per = {p: {"ate_m": {"median": 0.1 + i / 100}, "walls_found": {"mean": 5.0}}
           for i, p in enumerate(("fixed", "salience", "plan"))}
    ev = tmp_path / "attention.json"
    ev.write_text(json.dumps({"per_policy": per, "seeds": list(range(1000, 1010)),
                              "command": "linesam attention", "config_digest": "abc"}))
    doc = tmp_path / "doc.md"
    assert mod.main(["--policies", "salience,plan", "--trials", "2", "--tune-seeds",
                     "100000-100001", "--out", str(studies), "--old-doc",
                     "17c934d:docs/results-attention.md", "--new-eval", str(ev),
                     "--doc", str(doc)]) == 0
    text = doc.read_text()
    # the old document's numbers (committed at 17c934d) beside the new evaluation's
    assert "| salience | 2 (2 / 0) | 0.2000 / 0.1900 (trial 1) |" in text
    assert "| 0.188 / 0.11 | 4.96 / 5 (4.86 / 5) |" in text
    assert "| plan | `horizon` | 3 | 3 | 3 (kept) |" in text
    # refused: an evaluation on tuning seeds
    ev.write_text(json.dumps({"per_policy": per, "seeds": [100_000, 100_001],
                              "command": "x", "config_digest": "abc"}))
    assert mod.main(["--old-doc", "17c934d:docs/results-attention.md", "--new-eval",
                     str(ev), "--doc", str(doc), "--out", str(studies)]) == 2


def _no_tune_run(real):
    def run(cmd, *a, **kw):  # git may run; a tune must not (the studies are finished)
        assert cmd[0] == "git", cmd
        return real(cmd, *a, **kw)
    return run
