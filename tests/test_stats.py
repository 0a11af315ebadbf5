"""Statistics across runs: bootstrap CIs, paired Wilcoxon comparisons, their place in outputs."""

import json

import numpy as np
import pytest

from linesam.evaluation import stats as S
from linesam.evaluation.experiment import ExperimentConfig
from linesam.evaluation.runs import many_runs
from linesam.report.outputs import aggregate_runs


def test_bootstrap_ci_brackets_the_mean_and_shrinks_with_n():
    rng = np.random.default_rng(3)
    small, big = rng.normal(2.0, 1.0, 10), rng.normal(2.0, 1.0, 400)
    lo, hi = S.bootstrap_ci(small)
    assert lo < small.mean() < hi
    blo, bhi = S.bootstrap_ci(big)
    assert blo < 2.0 < bhi and (bhi - blo) < (hi - lo) / 3
    assert S.bootstrap_ci([1.0]) is None and S.bootstrap_ci([5.0, 5.0, np.nan]) == (5.0, 5.0)
    assert S.bootstrap_ci(small) == S.bootstrap_ci(small)  # reproducible


def test_paired_wilcoxon_and_effect_size():
    a = np.arange(10.0)
    r = S.paired(a, a + 0.5)  # a smaller on every seed
    assert r["a_smaller"] == 10 and r["rank_biserial"] == -1.0
    assert r["p_value"] == pytest.approx(2 / 2 ** 10)  # exact two-sided p, n = 10
    r = S.paired([1, 2, 3, 4, 5, 6], [1.5, 1, 3.5, 4.5, 5.2, 7])
    # d = -0.5, 1, -0.5, -0.5, -0.2, -1: ranks of |d| 3, 5.5, 3, 3, 1, 5.5 -> W+ 5.5, W- 15.5
    assert r["rank_biserial"] == pytest.approx((5.5 - 15.5) / 21)
    assert r["wilcoxon_W"] == 5.5 and 0.05 < r["p_value"] < 1
    ties = S.paired([1, 2, 3], [1, 2, 3])
    assert ties["ties"] == 3 and ties["p_value"] is None
    assert S.paired([1.0, np.nan], [2.0, 3.0]) is None


def test_aggregate_carries_cis_and_paired_comparisons(tmp_path):
    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 8}}})
    seeds = list(range(6))
    results = many_runs(cfg, ["kf", "phd"], seeds, tmp_path, jobs=1, quiet=True)
    aggregate_runs(cfg, ["kf", "phd"], seeds, results, tmp_path)
    agg = json.loads((tmp_path / "aggregate.json").read_text())
    st = agg["conditions"]["heavy_noise"]["kf"]["final_spurious"]
    assert st["ci95"][0] <= st["mean"] <= st["ci95"][1]
    pair = agg["paired"]["heavy_noise"]["kf vs phd"]["final_spurious"]
    assert pair["n"] == 6 and pair["b_smaller"] + pair["a_smaller"] + pair["ties"] == 6
    sums = [json.loads((tmp_path / "runs" / f"seed-{s:04d}.json").read_text())["conditions"]
            ["heavy_noise"]["backends"] for s in range(6)]
    d = [x["kf"]["summary"]["final_spurious"] - x["phd"]["summary"]["final_spurious"]
         for x in sums]
    assert pair["median_diff"] == float(np.median(d))
    text = (tmp_path / "report.md").read_text()
    assert "## Confidence intervals and paired comparisons" in text
    assert "| kf vs phd | ghosts (final) |" in text and "final_spurious" not in text
