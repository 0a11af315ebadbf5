"""Executors and sweeps: same results on every executor, resumable, Ctrl-C within 2 s."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from linesam.cli import main
from linesam.errors import ConfigError
from linesam.evaluation.executor import EXECUTORS, make_executor
from linesam.evaluation.experiment import ExperimentConfig
from linesam.evaluation.runs import many_runs
from linesam.report.outputs import aggregate_runs


def strip_timing(obj):
    """Drop the top-level "timing" block (wall-clock times, kept apart by results_dict) and
    the seed file's seal (the hash of its content, timing included)."""
    return {k: v for k, v in obj.items() if k not in ("timing", "content_sha256")}


def _no_times(obj):
    """The aggregate's statistics of wall-clock fields (``*time*``) dropped."""
    if isinstance(obj, dict):
        return {k: _no_times(v) for k, v in obj.items() if k != "timing" and "time" not in k}
    if isinstance(obj, list):
        return [_no_times(v) for v in obj]
    return obj


def _canon(path: Path) -> bytes:
    """The file's bytes with the timing block and the seal after it cut out (the last keys)."""
    text = path.read_text()
    cut = text.find('\n "timing": ')
    assert cut > 0 and list(json.loads(text))[-2:] == ["timing", "content_sha256"]
    return (text[:cut].rstrip(",") + "\n}\n").encode()


def _cfg(steps: int) -> ExperimentConfig:
    return ExperimentConfig.from_mapping({"arena": {"path": {"steps": steps}}})


def test_registry_and_errors():
    assert {"serial", "local", "dask"} <= set(EXECUTORS)
    with pytest.raises(ConfigError, match="unknown executor"):
        make_executor("slurm")
    with pytest.raises(ConfigError, match="--scheduler"):
        make_executor("local", 2, "tcp://127.0.0.1:1")


def test_twenty_seeds_identical_under_local_and_dask(tmp_path):
    from distributed import Client, LocalCluster

    cfg, seeds = _cfg(4), list(range(20))
    local = many_runs(cfg, ["kf", "phd"], seeds, tmp_path / "local", jobs=2, quiet=True,
                      executor="local")
    aggregate_runs(cfg, ["kf", "phd"], seeds, local, tmp_path / "local")
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=False,
                      dashboard_address=None) as cluster, Client(cluster) as client:
        dask = many_runs(cfg, ["kf", "phd"], seeds, tmp_path / "dask", quiet=True,
                         executor="dask", scheduler=client)
    aggregate_runs(cfg, ["kf", "phd"], seeds, dask, tmp_path / "dask")
    for s in seeds:
        a, b = (tmp_path / d / "runs" / f"seed-{s:04d}.json" for d in ("local", "dask"))
        assert _canon(a) == _canon(b), s
        assert json.loads(_canon(a)) == strip_timing(json.loads(a.read_text()))
    # different seeds give different numbers (the comparison can fail)
    r0, r1 = (_canon(tmp_path / "local" / "runs" / f"seed-{s:04d}.json") for s in (0, 1))
    assert r0 != r1
    agg = [json.loads((tmp_path / d / "aggregate.json").read_text()) for d in ("local", "dask")]
    assert _no_times(agg[0]) == _no_times(agg[1])


def test_interrupt_within_two_seconds_then_resume(tmp_path):
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "linesam", "run", "--seeds", "0-5", "--steps", "30",
           "--jobs", "2", "--out", str(out), "--quiet"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    # a shell's background job inherits SIGINT ignored; give the child the default disposition
    p = subprocess.Popen(cmd, stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    t0 = time.monotonic()
    while not list((out / "runs").glob("seed-*.json")) and time.monotonic() - t0 < 180:
        time.sleep(0.02)
    assert p.poll() is None, "the run finished before it could be interrupted"
    t = time.monotonic()
    p.send_signal(signal.SIGINT)
    rc = p.wait(timeout=30)
    took = time.monotonic() - t
    _, err = p.communicate()
    assert rc == 130 and took < 2.0, (rc, took, err)
    assert "runs complete; the same command resumes" in err
    files = sorted((out / "runs").iterdir())
    assert not [f for f in files if f.name.startswith(".")]  # no partial files
    assert 1 <= len(files) < 6
    digest = _cfg(30).digest(["kf", "phd"])
    before = {}
    for f in files:
        assert json.loads(f.read_text())["config_digest"] == digest
        before[f.name] = f.stat().st_mtime_ns
    assert main(["run", "--seeds", "0-5", "--steps", "30", "--jobs", "2", "--out", str(out),
                 "--quiet"]) == 0
    after = sorted((out / "runs").iterdir())
    assert len(after) == 6
    for name, mt in before.items():  # nothing complete was recomputed
        assert (out / "runs" / name).stat().st_mtime_ns == mt
    assert json.loads((out / "aggregate.json").read_text())["n_seeds"] == 6


SWEEP_TOML = """
[conditions.heavy_noise]
noise_std = [0.5, 5.0]
clutter_rate = 5.0
[arena.path]
steps = 6
[sweep]
seeds = "0-2"
backends = ["kf", "phd"]
[sweep.grid]
"conditions.heavy_noise.clutter_rate" = [0.0, 10.0]
backends = [["kf", "phd"], ["kf"]]
"""


def test_sweep_grid_resumes_and_reports(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    cfg.write_text(SWEEP_TOML)
    out = tmp_path / "o"
    assert main(["sweep", "--config", str(cfg), "--out", str(out), "--executor", "serial"]) == 0
    assert "4 points x 3 seeds: 12 computed, 0 already complete" in capsys.readouterr().out
    res = json.loads((out / "sweep.json").read_text())
    assert len(res["points"]) == 4 and res["runs_computed"] == 12
    by = {(p["overrides"]["conditions.heavy_noise.clutter_rate"], tuple(p["backends"])): p
          for p in res["points"]}
    assert set(by) == {(0.0, ("kf", "phd")), (10.0, ("kf", "phd")), (0.0, ("kf",)),
                       (10.0, ("kf",))}
    for (rate, backends), p in by.items():
        run = json.loads((out / p["folder"] / "runs" / "seed-0001.json").read_text())
        assert run["config"]["conditions"]["heavy_noise"]["clutter_rate"] == rate
        assert set(run["conditions"]["heavy_noise"]["backends"]) == set(backends)
        assert (out / p["folder"] / "report.md").exists()
    # clutter makes the KF map hold more spurious lines (the grid value reached the run)
    spur = {rate: sum(json.loads(f.read_text())["conditions"]["heavy_noise"]["backends"]["kf"]
                      ["summary"]["final_spurious"]
                      for f in (out / by[(rate, ("kf",))]["folder"] / "runs").iterdir())
            for rate in (0.0, 10.0)}
    assert spur[10.0] > spur[0.0]
    text = (out / "report.md").read_text()
    assert "clutter_rate=10.0" in text and "sweep.csv" in text
    # the config's heavy_noise merges into the preset's conditions, so low_noise runs too:
    # 2 conditions x (2 points x 2 back-ends + 2 points x 1 back-end) rows
    assert len((out / "sweep.csv").read_text().splitlines()) == 1 + 2 * (2 * 2 + 2)
    # [sweep] conditions keeps only the named ones
    only = tmp_path / "only.toml"
    line = 'backends = ["kf", "phd"]\n'
    only.write_text(SWEEP_TOML.replace(line, line + 'conditions = ["heavy_noise"]\n', 1))
    assert main(["sweep", "--config", str(only), "--out", str(tmp_path / "only"),
                 "--executor", "serial"]) == 0
    assert len((tmp_path / "only" / "sweep.csv").read_text().splitlines()) == 1 + 2 * 2 + 2
    bad = tmp_path / "bad.toml"
    bad.write_text(SWEEP_TOML.replace('backends = ["kf", "phd"]\n',
                                      'backends = ["kf", "phd"]\nconditions = ["nope"]\n', 1))
    assert main(["sweep", "--config", str(bad), "--out", str(tmp_path / "bad")]) == 2
    capsys.readouterr()
    # again: nothing computed
    assert main(["sweep", "--config", str(cfg), "--out", str(out), "--executor", "serial"]) == 0
    assert "0 computed, 12 already complete" in capsys.readouterr().out


def test_sweep_errors_are_one_line(tmp_path, capsys):
    cfg = tmp_path / "s.toml"
    for body, msg in (("[sweep]\nseeds = 3.5\n", "seeds must be a string"),
                      ("[sweep.grid]\n\"arena.path.steps\" = []\n", "non-empty list"),
                      ("[sweep]\nbackends = [\"nope\"]\n", "nope"),
                      ("seed = 1\n", "no [sweep] table"),
                      ("[sweep]\nfoo = 1\n", "unknown key")):
        cfg.write_text(body)
        assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert msg in err and err.count("\n") == 1, (body, err)


def test_documented_example_sweep_parses():
    from linesam.config import load_toml, parse_seeds
    from linesam.evaluation.experiment import preset_backends
    from linesam.evaluation.sweep import parse_sweep

    doc = Path(__file__).resolve().parents[1] / "docs" / "sweep-example.toml"
    sw = parse_sweep(load_toml(doc), None, lambda c: preset_backends(c.preset), parse_seeds)
    assert len(sw.points) == 4 and sw.seeds == [0, 1, 2, 3, 4]
    rates = sorted({p.cfg.conditions["heavy_noise"]["clutter_rate"] for p in sw.points})
    assert rates == [2.0, 10.0]


def test_cli_dask_scheduler_address_gives_the_serial_numbers(tmp_path):
    from distributed import LocalCluster

    args = ["run", "--seeds", "0-2", "--steps", "5", "--quiet"]
    assert main([*args, "--executor", "serial", "--out", str(tmp_path / "s")]) == 0
    with LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                      dashboard_address=None) as cluster:
        assert main([*args, "--executor", "dask", "--scheduler", cluster.scheduler_address,
                     "--out", str(tmp_path / "d")]) == 0
    for s in range(3):
        name = f"runs/seed-{s:04d}.json"
        assert _canon(tmp_path / "s" / name) == _canon(tmp_path / "d" / name)


def test_a_grid_too_large_is_refused_before_it_is_built(tmp_path, capsys):
    big = tmp_path / "big.toml"
    axis = "[" + ", ".join(str(float(i)) for i in range(200)) + "]"
    big.write_text(f'[sweep]\nseeds = "0"\n[sweep.grid]\n"arena.sonar.clutter_rate" = {axis}\n'
                   f'"arena.sonar.p_detect" = {axis}\n')
    assert main(["sweep", "--config", str(big), "--out", str(tmp_path / "o")]) == 2
    assert "40000 points; at most 10000" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize(("body", "line", "field"), [
    ('[sweep]\nseeds = "0-1"\nbogus = 1\n', 3, "sweep.bogus"),
    ('[sweep]\nseeds = "0"\n\n[sweep.grid]\n"arena.path.steps" = [4, -3]\n', 5,
     "sweep.grid.arena.path.steps"),
    ('[sweep]\nseeds = "0"\nbackends = "ekf"\n', 3, "sweep.backends"),
])
def test_sweep_config_errors_name_file_and_line(tmp_path, capsys, body, line, field):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(body)
    assert main(["sweep", "--config", str(cfg), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert err.startswith(f"linesam: error: {cfg}:{line}: ") and field in err, err
    assert not (tmp_path / "out").exists()
