"""Seed roles: tuning and evaluation seeds are disjoint, every results document evaluates only
clean evaluation seeds, and ``scripts/make_results.py`` refuses one that does not (one line,
exit 2, before anything runs)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from linesam.errors import ConfigError
from linesam.evaluation import seed_roles as R

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def make_results():
    spec = importlib.util.spec_from_file_location("make_results", ROOT / "scripts" /
                                                  "make_results.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_tuning_and_evaluation_seeds_are_disjoint():
    for lo, hi in R.EVALUATION:
        assert not R.overlap([lo, hi], R.TUNING)
    assert R.in_spans(100_000, R.TUNING) and not R.in_spans(99_999, R.TUNING)
    assert R.in_spans(0, R.EVALUATION) and R.in_spans(199, R.EVALUATION)
    assert not R.in_spans(200, R.EVALUATION) and not R.in_spans(100_000, R.EVALUATION)


def test_every_in_sample_record_names_its_data():
    for r in R.IN_SAMPLE:
        assert r.dataset in ("arena", "marina") and r.affects and r.by and r.what
        assert r.seeds is None or all(lo <= hi for lo, hi in r.seeds)


@given(st.lists(st.integers(0, 2**32 - 1), max_size=30))
def test_check_evaluation_refuses_exactly_the_tainted_seeds(seeds):
    comps = {"ekf", "attention"}
    tainted = [s for s in seeds if not R.in_spans(s, R.EVALUATION) or any(
        r.seeds is not None and R.in_spans(s, r.seeds) for r in R.affecting("arena", comps))]
    if tainted:
        with pytest.raises(ConfigError, match="^doc: evaluates arena seeds"):
            R.check_evaluation("doc", "arena", seeds, comps)
    else:
        R.check_evaluation("doc", "arena", seeds, comps)


def test_records_affect_only_their_components_and_dataset():
    R.check_evaluation("kf doc", "arena", list(range(20)), {"kf", "phd"})  # nothing chosen there
    with pytest.raises(ConfigError, match="attention.min_coverage = 0.8"):
        R.check_evaluation("a", "arena", [59], {"attention"})
    R.check_evaluation("a", "arena", [60], {"attention"})
    with pytest.raises(ConfigError, match="which are tuning seeds"):
        R.check_evaluation("a", "arena", [5, 100_000], {"kf"})
    with pytest.raises(ConfigError, match="held-back"):
        R.check_evaluation("a", "marina", [500], {"ekf"})


def test_roles_markdown_flags_the_recording_itself():
    text = R.roles_markdown("marina", [1000], {"ekf"})
    assert "tuning seeds 100000 and up" in text and "evaluates marina seeds 1000" in text
    assert "**in-sample here**" in text  # the DGPS-fitted mounting
    assert "**in-sample here**" not in R.roles_markdown("arena", [1000], {"kf"})


def test_every_results_document_passes_its_seed_roles(make_results):
    make_results.check_seed_roles(list(make_results.DOCS))
    seen = {make_results.evaluation_of(args)[0] for runs in make_results.DOCS.values()
            for args, _ in runs}
    assert seen == {"arena", "marina"}


@pytest.mark.parametrize(("args", "message"), [
    (["attention", "--seeds", "0-199"], "attention.min_coverage = 0.8"),
    (["run", "--preset", "slam", "--seeds", "0-49"], "curvature_max_heading_std"),
    (["run", "--seeds", "100000-100009"], "which are tuning seeds"),
    (["marina", "--simulate-sonar"], "evaluates marina seeds 0, on which marina "),
])
def test_make_results_refuses_an_in_sample_document(make_results, monkeypatch, capsys, args,
                                                    message):
    def never(*a, **k):
        raise AssertionError("make_results ran a document it should have refused")

    monkeypatch.setitem(make_results.DOCS, "bad", [(args, "")])
    monkeypatch.setattr(make_results, "make", never)
    assert make_results.main(["--only", "arena", "--only", "bad"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("make_results.py: error: docs/results-bad.md")
    assert message in err
