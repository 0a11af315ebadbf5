"""Argument helpers shared by the sub-commands."""

from __future__ import annotations

import contextlib
import shlex
import sys
from collections.abc import Iterator
from pathlib import Path

from linesam.errors import LinesamError


def backends_arg(text: str | None, default: list[str]) -> list[str]:
    """``--backends``: comma-separated registered names; absent -> ``default``; empty -> error."""
    from linesam.backends import backend_class

    if text is None:
        return list(default)
    names = [t.strip() for t in text.split(",") if t.strip()]
    if not names:
        raise LinesamError("--backends needs at least one name (see `linesam backends`)")
    for n in names:
        backend_class(n)
    if len(set(names)) != len(names):
        raise LinesamError(f"--backends {text!r} names a back-end twice")
    return names


def positive_int(flag: str, value: int | None) -> int | None:
    if value is not None and value < 1:
        raise LinesamError(f"{flag} must be at least 1, got {value}")
    return value


def default_nav() -> str:
    """Where the marina navigation logs are looked for by default: the dataset cache
    (``linesam data path stpere``), else ``../shared/datasets/stpere-marina`` if it exists."""
    from linesam.datasets.fetch import data_path

    cache = data_path("stpere")
    shared = Path("..") / "shared" / "datasets" / "stpere-marina"
    return str(shared if not (cache / "_040825_1735_DGPS.log").exists() and shared.is_dir()
               else cache)


def require_nav(nav: str, flag: str = "--nav") -> str:
    """``nav`` if it holds the marina navigation logs; else an error that says how to get them
    (``flag``: the option that names the folder)."""
    from linesam.datasets.marina.logs import PREFIX

    if not (Path(nav) / f"{PREFIX}DGPS.log").exists():
        raise LinesamError(f"{nav}: no marina navigation logs there (run `linesam data fetch "
                           f"stpere`, or give {flag} DIR with the logs; offline, `linesam data "
                           "synth stpere DIR` writes a SYNTHETIC mission to give instead)")
    return nav


def real_sonar_folder(nav: str) -> str:
    """``nav`` if it holds the recorded sonar log (format checked once); else a clear error."""
    from linesam.datasets.fetch import check_sonar_log
    from linesam.datasets.marina.logs import PREFIX, read_setup

    folder = Path(nav)
    log = folder / f"{PREFIX}IS.log"
    if not log.exists():
        from linesam.datasets.marina.synthetic import is_synthetic

        hint = ("run `linesam data fetch stpere`" if not (folder / f"{PREFIX}DGPS.log").exists()
                else "a SYNTHETIC mission has none" if is_synthetic(folder)
                else "the download of the sonar log did not succeed")
        raise LinesamError(f"{log}: no recorded sonar log ({hint}); give --data DIR with "
                           "it, or --simulate-sonar to run on a simulated one")
    check_sonar_log(log, read_setup(folder / f"{PREFIX}SETUP.log").n_bins)
    return str(folder)


def add_executor_args(p) -> None:
    """``--executor`` and ``--scheduler`` (runs of --seeds and sweeps)."""
    from linesam.evaluation.executor import EXECUTORS

    p.add_argument("--executor", choices=list(EXECUTORS), help="where runs are computed: "
                   "local processes (default), serial, or a Dask cluster (linesam[dask])")
    p.add_argument("--scheduler", help="Dask scheduler address, e.g. tcp://HOST:8786 "
                   "(--executor dask; default: a local Dask cluster)")


def command_line(command: str) -> str:
    """The command as typed (``linesam run ...``) when it came from the command line, else
    ``linesam COMMAND``."""
    if sys.argv[1:2] == [command]:
        return "linesam " + shlex.join(sys.argv[1:])
    return f"linesam {command}"


@contextlib.contextmanager
def output_folder(out: str, command: str) -> Iterator[Path]:
    """``--out`` held for this command (:func:`linesam.io.output_run`): created if needed,
    locked against another run into it (a one-line error naming that run), and cleaned of
    what this command created if it fails or is interrupted."""
    from linesam.io import output_run

    with output_run(Path(out), command_line(command)):
        yield Path(out)


@contextlib.contextmanager
def output_paths(paths: list[str], command: str) -> Iterator[list[Path]]:
    """The output files of this command (``--out FILE``, ``--figure FILE``) held for it
    (:func:`linesam.io.output_files`): their folders created if needed, each file locked
    against another run writing it, and what this command created removed if it fails or is
    interrupted. A path that is a folder is an error."""
    from linesam.io import output_files

    for p in paths:
        if Path(p).is_dir():
            raise LinesamError(f"{p} is a folder; give the file to write")
    with output_files([Path(p) for p in paths], command_line(command)):
        yield [Path(p) for p in paths]


def add_keep_runs_arg(p) -> None:
    """``--keep-runs``: a failed run keeps its complete seed files (Ctrl-C always does)."""
    p.add_argument("--keep-runs", action="store_true", help="if the command fails with an "
                   "error, keep the complete, verified per-seed result files it wrote, so that "
                   "the same command resumes from them (by default a failed run removes "
                   "everything it created; an interrupted one, Ctrl-C, always keeps them)")

