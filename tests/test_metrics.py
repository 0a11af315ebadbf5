import numpy as np
import pytest

from linesam.datasets.arena import arena_truth
from linesam.evaluation.experiment import _lifecycle
from linesam.evaluation.metrics import EvaluationConfig, associate, ospa, score_map

TRUTH = arena_truth()
CFG = EvaluationConfig()


def test_ospa_known_values():
    assert ospa(np.zeros((0, 0)), 2.0, 2.0) == 0.0
    assert ospa(np.zeros((0, 3)), 2.0, 2.0) == 2.0
    D = np.array([[0.3, 5.0], [5.0, 0.4]])
    assert np.isclose(ospa(D, 2.0, 2.0), np.sqrt((0.09 + 0.16) / 2))
    # one missing: cut-off paid for the cardinality error
    assert np.isclose(ospa(D[:1], 2.0, 2.0), np.sqrt((0.09 + 4.0) / 2))
    assert np.isclose(ospa(D.T[:1], 2.0, 1.0), (0.3 + 2.0) / 2)


def test_score_map_counts():
    exact = np.stack([lm.line() for lm in TRUTH.landmarks[:4]])
    arc_tangent = TRUTH.landmarks[4].arc.tangent(0.2)
    ghost = np.array([7.0, 0.0])
    dup = exact[0] + [0.05, 0.0]
    lines = np.vstack([exact, arc_tangent, ghost, dup])
    s = score_map(lines, TRUTH, {1, 2, 3, 4, 5}, CFG)
    assert s.found == 5 and s.spurious == 1 and s.duplicates == 1 and s.missed_seen == 0
    assert s.n_lines == 7 and s.represented == (1, 2, 3, 4, 5)
    j, d, _ = associate(lines, TRUTH, CFG.h)
    assert d[4] < 1e-6 and j[4] == 4  # a tangent of the arc is exact
    expected = np.sqrt(np.mean(d**2))
    assert np.isclose(s.rmse_dh, expected)
    s2 = score_map(exact[:2], TRUTH, {1, 2, 3}, CFG)
    assert s2.missed_seen == 1 and s2.found == 2
    empty = score_map(np.zeros((0, 2)), TRUTH, set(), CFG)
    assert np.isnan(empty.rmse_dh) and empty.ospa == 0.0


def test_lifecycle_counts_deaths_and_rebirths():
    rep = [(1,), (1, 2), (2,), (2,), (1, 2), ()]
    assert _lifecycle(rep, 5) == (3, 1)


def test_eval_config_validation():
    from linesam.errors import ConfigError

    with pytest.raises(ConfigError, match="evaluation.h_deg"):
        EvaluationConfig.from_mapping({"h_deg": -1}, "evaluation")
