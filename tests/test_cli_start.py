"""``linesam`` answers ``--help``, ``--version``, ``backends`` and a mistake in its arguments or
its configuration without importing the heavy libraries (gtsam, open3d, matplotlib,
scipy.stats): each command imports them once its arguments are checked. Checked by the modules
loaded when the command returns, in a fresh interpreter (not by wall-clock time)."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

import linesam
from linesam.backends import description, names

HEAVY = ("gtsam", "open3d", "matplotlib", "scipy.stats")

# linesam.cli.main in a fresh interpreter; its status and the heavy modules then loaded, as JSON
# on the last line of stderr
_PROBE = f"""
import json, sys
from linesam.cli import main
try:
    code = main(sys.argv[1:])
except SystemExit as exc:
    code = exc.code
print(json.dumps({{"code": code, "heavy": [m for m in {HEAVY!r} if m in sys.modules]}}),
      file=sys.stderr)
"""


def _probe(args: list[str], cwd) -> tuple[int, list[str], str, str]:
    r = subprocess.run([sys.executable, "-c", _PROBE, *args], capture_output=True, text=True,
                       cwd=cwd, check=False)
    *err, last = r.stderr.splitlines()
    res = json.loads(last)
    return res["code"], res["heavy"], r.stdout, "\n".join(err)


def test_help_version_and_backends_import_no_heavy_library(tmp_path):
    code, heavy, out, _ = _probe(["--help"], tmp_path)
    assert (code, heavy) == (0, []) and out.startswith("usage: linesam")
    assert "--version" in out
    code, heavy, out, _ = _probe(["--version"], tmp_path)
    assert (code, heavy, out) == (0, [], f"linesam {linesam.__version__}\n")
    code, heavy, out, _ = _probe(["backends"], tmp_path)
    assert (code, heavy) == (0, [])
    assert out.splitlines() == [f"{n:8s} {description(n)}" for n in names()]


def test_version_of_the_program():
    r = subprocess.run([sys.executable, "-m", "linesam", "--version"], capture_output=True,
                       text=True, check=False)
    assert r.returncode == 0 and r.stdout == f"linesam {linesam.__version__}\n"
    assert linesam.__version__.count(".") == 2


_TOML = {
    "badkey.toml": "[backends.kf]\nnope = 1\n",
    "badvalue.toml": "[arena.path]\nsteps = \"x\"\n",
    "badbackend.toml": "[backends.nope]\n",
    "badpreset.toml": "preset = \"nope\"\n",
    "badsmoother.toml": "[backends.batch]\nmax_iterations = -3\n",
}


@pytest.mark.parametrize(("args", "message"), [
    (["run", "--backends", "nope"], "unknown back-end 'nope' (available: batch, dr, "),
    (["run", "--preset", "slam", "--backends", "ekf,nope"], "unknown back-end 'nope'"),
    (["run", "--config", "badkey.toml"], "badkey.toml:2: unknown key backends.kf.nope"),
    (["run", "--config", "badvalue.toml"],
     "badvalue.toml:2: arena.path.steps must be an integer, got 'x'"),
    (["run", "--config", "badbackend.toml"], "unknown back-end 'nope'"),
    (["run", "--config", "badsmoother.toml"],
     "badsmoother.toml:2: backends.batch.max_iterations = -3 is out of range [1, 100000]"),
    (["run", "--config", "badpreset.toml"], "unknown preset 'nope' (available: mapping, slam)"),
    (["run", "--preset", "nope"], "argument --preset: invalid choice: 'nope'"),
    (["run", "--seeds", "5-2"], "--seeds '5-2': the range 5-2 ends before it starts"),
    (["run", "--dataset", "nope"], "unknown dataset 'nope'"),
    (["run", "--conditions", "nope"], "unknown condition 'nope'"),
    (["run", "--steps", "0"], "--steps must be at least 1, got 0"),
    (["run", "--dataset", "steps:x.jsonl", "--backends", "nope"], "unknown back-end 'nope'"),
    (["sweep", "--config", "badkey.toml"], "the configuration has no [sweep] table"),
    (["attention", "--seeds", "3"], "--seeds needs at least two seeds"),
    (["attention", "--seeds", "0-1", "--policies", "nope"], "unknown policy 'nope'"),
    (["solve-graph", "nope.txt"], "nope.txt: no such graph file"),
    (["compare", "a", "b"], "a: no results.json or aggregate.json"),
])
def test_argument_and_config_errors_import_no_heavy_library(tmp_path, args, message):
    for name, text in _TOML.items():
        (tmp_path / name).write_text(text)
    code, heavy, out, err = _probe([*args, "--out", "x"], tmp_path)
    assert (code, heavy, out) == (2, [], "")
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "x").exists()
