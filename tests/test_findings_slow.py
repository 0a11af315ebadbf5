"""The thesis's qualitative findings over 20 seeds (slow: run with pytest -m slow)."""

import numpy as np
import pytest

from linesam.evaluation.experiment import ExperimentConfig, run_experiment


@pytest.mark.slow
def test_findings_over_twenty_seeds():
    cfg = ExperimentConfig()
    low, heavy = [], []
    for seed in range(20):
        runs = run_experiment(cfg, ["kf", "phd"], seed)
        low.append({b: r.summary for b, r in runs["low_noise"].backends.items()})
        heavy.append({b: r.summary for b, r in runs["heavy_noise"].backends.items()})
    assert all(s["kf"]["deaths"] == 0 for s in low)  # KF keeps every landmark once seen
    assert sum(s["phd"]["deaths"] > 0 for s in low) >= 15  # PHD landmarks die unseen ...
    assert sum(s["phd"]["rebirths"] > 0 for s in low) >= 10  # ... and are reborn
    assert all(s["kf"]["final_spurious"] >= 20 for s in heavy)  # KF fills with clutter
    assert np.mean([s["phd"]["final_spurious"] for s in heavy]) <= 1.0
    assert np.mean([s["phd"]["final_found"] for s in heavy]) >= 3.5
