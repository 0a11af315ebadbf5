"""The dataset registry (linesam.datasets.registry): every registered dataset yields valid
steps a back-end consumes; names are looked up there, unknown ones listed in the error."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from conftest import marina_logs_folder
from linesam.backends import create
from linesam.datasets.arena import make_arena
from linesam.datasets.registry import available_datasets, dataset_info, register_dataset
from linesam.datasets.steps_file import steps_text
from linesam.errors import ConfigError
from linesam.evaluation.experiment import ExperimentConfig, context_of
from linesam.evaluation.runner import run_backend

N_STEPS = 5


def _steps_file(tmp_path) -> str:
    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": 12}}}, "slam")
    path = tmp_path / "run.jsonl"
    path.write_text(steps_text(make_arena(cfg.arena_for("slam"), np.random.SeedSequence(1))))
    return str(path)


def _marina(tmp_path) -> str:
    folder = marina_logs_folder()
    if not (folder / "_040825_1735_DVL.log").exists():
        pytest.skip(f"the marina navigation logs are not at {folder}")
    return str(folder)


def _bag(tmp_path) -> str:
    pytest.importorskip("rosbags", reason="the bag dataset needs linesam[ros] (rosbags)")
    from test_rosbag import write_bag

    path = tmp_path / "run.bag"
    write_bag(path, ros1=True, cloud=False, duration=20.0)
    return str(path)


#: per registered dataset, how the contract test gets a source (None: it takes none); a new
#: dataset without an entry here fails test_every_dataset_has_a_contract_source
SOURCES = {"arena": lambda tmp_path: None, "steps": _steps_file, "marina": _marina,
           "bag": _bag}


def test_every_dataset_has_a_contract_source():
    assert set(SOURCES) == set(available_datasets())


@pytest.mark.parametrize("name", list(available_datasets()))
def test_every_registered_dataset_yields_valid_steps(name, tmp_path):
    info = available_datasets()[name]
    source = SOURCES[name](tmp_path)
    text = name if source is None else f"{name}:{source}"
    found, parsed = dataset_info(text)
    assert found is info and parsed == source
    scen = info.load(parsed, seed=2, max_steps=N_STEPS)
    scen.validate()
    assert len(scen.steps) == N_STEPS
    assert [s.index for s in scen.steps] == list(range(N_STEPS))
    assert np.all(np.diff([s.time for s in scen.steps]) > 0)
    for s in scen.steps[1:]:
        assert s.odometry is not None and s.odometry.cov.shape == (3, 3)
    for s in scen.steps:
        m = s.measurements
        assert m.z_vehicle.shape == (len(m), 2) and m.R_vehicle.shape == (len(m), 2, 2)
    assert sum(len(s.measurements) for s in scen.steps) > 0
    # a back-end consumes it through the one run loop
    trace = run_backend(create("dr", {}, context_of(scen)), scen.steps)
    assert [e.step for e in trace.estimates] == list(range(N_STEPS))
    assert all(e.pose is not None and np.all(np.isfinite(e.pose)) for e in trace.estimates)


def test_unknown_names_and_sources_are_errors_that_list_the_registered():
    with pytest.raises(ConfigError, match=r"unknown dataset 'nope' \(available: arena, "
                                          r"marina\[:DIR\], steps:FILE, bag:PATH\)"):
        dataset_info("nope")
    with pytest.raises(ConfigError, match="needs a source: steps:FILE"):
        dataset_info("steps")
    with pytest.raises(ConfigError, match="takes no source"):
        dataset_info("arena:x.jsonl")
    with pytest.raises(ConfigError, match=r"steerable sonar 'steps' \(available: arena, "
                                          r"marina\[:DIR\]\)"):
        dataset_info("steps:x.jsonl", steerable=True)
    assert dataset_info("marina")[1] is None and dataset_info("marina:/d")[1] == "/d"
    with pytest.raises(ValueError, match="registered twice"):
        register_dataset("arena", "another arena", "elsewhere:load")


def test_the_cli_looks_datasets_up_in_the_registry(tmp_path, capsys):
    from linesam.cli import main

    for cmd in (["run"], ["attention", "--seeds", "0-1"]):
        code = main([*cmd, "--dataset", "nope", "--out", str(tmp_path / "o"), "--quiet"])
        err = capsys.readouterr().err
        assert code == 2 and "unknown dataset 'nope'" in err and "arena" in err
    assert not (tmp_path / "o").exists()


def test_importing_the_registry_imports_no_heavy_library():
    code = ("import sys, linesam.datasets.registry as r; r.available_datasets(); "
            "print(sorted(m for m in ('gtsam', 'open3d', 'matplotlib', 'scipy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True).stdout
    assert out.strip() == "[]"
