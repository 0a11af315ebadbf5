"""The ``linesam`` command line. Every user error is one line on stderr and exit status 2.

Each sub-command is one module of this package with ``register(subparsers)``; it calls the
evaluation and report layers only. A new command is one module plus its name in
:data:`COMMANDS`. The command modules import numpy, scipy, gtsam, matplotlib or open3d only
inside their command functions, once the arguments are checked, so ``--help``, ``--version``
and a mistyped argument come back at once (``tests/test_cli_start.py``).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from pathlib import Path

from linesam import __version__, bayes_tree_patch
from linesam.errors import LinesamError

#: sub-command modules, in the order ``linesam --help`` lists them
COMMANDS = (
    "run",
    "sweep",
    "graph",
    "marina",
    "walls",
    "attention",
    "backends",
    "data",
    "import-bag",
    "compare",
    "tune",
)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error (no usage block): ``PROG: error: MESSAGE``, exit 2."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="linesam", description="Underwater SLAM with sonar line "
                "features: run estimators on datasets and score them.")
    p.add_argument("--version", action="version", version=f"linesam {__version__}",
                   help="print the version (linesam X.Y.Z) and exit")
    sub = p.add_subparsers(dest="command", required=True)
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name.replace('-', '_')}").register(sub)
    return p


def _new_folder(args: argparse.Namespace) -> Path | None:
    """``--out`` if this command is about to create it (so a failure may remove it again)."""
    out = getattr(args, "out", None)
    return Path(out) if out and not os.path.lexists(out) else None


def _remove_if_empty(folder: Path | None) -> None:
    """A failed command leaves no output folder it created and did not fill."""
    if folder is not None and folder.is_dir() and not any(folder.iterdir()):
        folder.rmdir()


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    created = _new_folder(args)
    try:
        bayes_tree_patch.enable(f"linesam {args.command}")  # before the command imports gtsam
        if getattr(args, "keep_runs", False):
            from linesam.io import keeping_runs

            with keeping_runs():
                return int(args.func(args))
        return int(args.func(args))
    except LinesamError as exc:  # one line, even when a library's message has several
        _remove_if_empty(created)
        print(f"linesam: error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("linesam: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The ``linesam`` program. After Ctrl-C (status 130) it exits at once, without the
    interpreter's shutdown (which waits for killed worker processes, up to seconds on a busy
    machine): every result file was already written atomically or not at all."""
    code = main()
    if code == 130:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(130)
    sys.exit(code)


if __name__ == "__main__":
    entry()
