"""The results documents name the environment their numbers came from."""

import importlib.util
import re
from importlib.metadata import version
from pathlib import Path

import numpy as np


def _make_results():
    path = Path(__file__).resolve().parents[1] / "scripts" / "make_results.py"
    spec = importlib.util.spec_from_file_location("make_results", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_environment_names_packages_cpu_and_destructor():
    env = _make_results().environment()
    assert f"numpy {np.__version__}" in env
    assert f"gtsam {version('gtsam')}" in env
    assert re.search(r"AVX2 (yes|no), AVX512F (yes|no)", env), env
    assert re.search(r"Bayes-tree destructor (active|inactive: .+)$", env), env
