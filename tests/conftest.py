import functools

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


REAL_LOGS_REASON = ("the real St. Pere marina logs are not at hand ($LINESAM_TEST_MARINA, the "
                    "dataset cache after `linesam data fetch stpere`, or "
                    "../shared/datasets/stpere-marina); the format tests run on the synthetic "
                    "mission instead")


def real_marina_folder():
    """The folder of the real marina navigation logs, or ``None``: ``$LINESAM_TEST_MARINA`` (a
    folder of logs), the dataset cache (``linesam data path stpere``, after ``linesam data
    fetch stpere``), else ``shared/datasets/stpere-marina`` beside the checkout. A synthetic
    mission (its manifest) is never taken for the real logs."""
    import os
    from pathlib import Path

    from linesam.datasets.fetch import data_path
    from linesam.datasets.marina.synthetic import is_synthetic

    env = os.environ.get("LINESAM_TEST_MARINA")
    candidates = [Path(env)] if env else [
        data_path("stpere"),
        Path(__file__).resolve().parents[1].parent / "shared" / "datasets" / "stpere-marina"]
    for c in candidates:
        if (c / "_040825_1735_DVL.log").exists() and not is_synthetic(c):
            return c
    return None


#: steps of the tests' synthetic mission: enough for every format test (1200 beams after 5 s)
SYNTHETIC_STEPS = 60


@functools.cache
def synthetic_marina_folder():
    """A SYNTHETIC mission (``linesam data synth stpere``, seed 0, :data:`SYNTHETIC_STEPS`
    steps) written once per test session into a temporary folder removed at exit."""
    import atexit
    import shutil
    import tempfile
    from pathlib import Path

    from linesam.datasets.marina.synthetic import SyntheticMissionConfig, write_mission

    folder = Path(tempfile.mkdtemp(prefix="linesam-synthetic-marina-"))
    atexit.register(shutil.rmtree, folder, True)
    write_mission(folder, 0, SyntheticMissionConfig(steps=SYNTHETIC_STEPS))
    return folder


def marina_logs_folder():
    """Marina navigation logs for the tests that need only their format: the real logs
    (:func:`real_marina_folder`) when at hand, else the synthetic mission."""
    return real_marina_folder() or synthetic_marina_folder()


@pytest.fixture
def real_marina():
    """The real logs' folder; the test is skipped (with the reason) without them."""
    folder = real_marina_folder()
    if folder is None:
        pytest.skip(REAL_LOGS_REASON)
    return folder


def gtsam_numeric_jacobian(factor, values, keys, whitened: bool = False, eps: float = 1e-6,
                           per_key: bool = False):
    """Central differences of a GTSAM factor's error (whitened or not) in each variable's
    tangent space: poses (keys of symbol ``x``) by ``retract``, vectors by addition. One
    matrix with the keys' blocks side by side, or (``per_key``) the list of blocks."""
    import gtsam

    err = factor.whitenedError if whitened else factor.unwhitenedError
    out = []
    for key in keys:
        is_pose = gtsam.Symbol(key).chr() == ord("x")
        dim = 3 if is_pose else len(values.atVector(key))
        J = np.zeros((len(err(values)), dim))
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            vp, vm = gtsam.Values(values), gtsam.Values(values)
            if is_pose:
                vp.update(key, values.atPose2(key).retract(d))
                vm.update(key, values.atPose2(key).retract(-d))
            else:
                vp.update(key, values.atVector(key) + d)
                vm.update(key, values.atVector(key) - d)
            J[:, i] = (err(vp) - err(vm)) / (2 * eps)
        out.append(J)
    return out if per_key else np.hstack(out)


def run_backend_on(name, scenario, **cfg):
    """A back-end created with ``cfg`` (and the first true pose as its prior) after every step
    of ``scenario``."""
    from linesam.backends import Context, create

    est = create(name, cfg, Context(initial_pose=scenario.steps[0].true_pose))
    for s in scenario.steps:
        est.step(s)
    return est
