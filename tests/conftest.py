import numpy as np
import pytest
from hypothesis import settings

from linesam import bayes_tree_patch

# the suite runs as `linesam` does: the patch on (after its self-test) before a test imports gtsam
bayes_tree_patch.enable("the test suite")

settings.register_profile("default", max_examples=200, deadline=None)
settings.load_profile("default")


def numerical_jacobian(f, x, eps=1e-6):
    """Central differences of f: R^n -> R^m at x (angle outputs are not wrapped here: callers
    keep the evaluation away from the wrap)."""
    x = np.asarray(x, dtype=float)
    f0 = np.asarray(f(x))
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        d = np.zeros_like(x)
        d[i] = eps
        J[:, i] = (np.asarray(f(x + d)) - np.asarray(f(x - d))).ravel() / (2 * eps)
    return J


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def marina_logs_folder():
    """Where the tests find the marina navigation logs: ``$LINESAM_TEST_MARINA`` (a folder of
    logs), the dataset cache (``linesam data path stpere``, after ``linesam data fetch
    stpere``), else ``shared/datasets/stpere-marina`` beside the checkout."""
    import os
    from pathlib import Path

    from linesam.datasets.fetch import data_path

    if os.environ.get("LINESAM_TEST_MARINA"):
        return Path(os.environ["LINESAM_TEST_MARINA"])
    cache = data_path("stpere")
    if (cache / "_040825_1735_DVL.log").exists():
        return cache
    return Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "stpere-marina"
