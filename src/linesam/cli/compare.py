"""``linesam compare DIR1 DIR2 ...``: finished runs side by side."""

from __future__ import annotations

import argparse
from pathlib import Path

from linesam.cli.common import output_folder
from linesam.errors import LinesamError


def cmd_compare(args: argparse.Namespace) -> int:
    if len(args.dirs) < 2:  # these checks before the report's libraries load (~1-2 s)
        raise LinesamError("compare needs at least two run folders")
    for d in args.dirs:
        if not any((Path(d) / f).is_file() for f in ("results.json", "aggregate.json")):
            raise LinesamError(f"{d}: no results.json or aggregate.json (not a linesam run "
                               "folder)")
    same = [d for d in args.dirs if Path(d).resolve() == Path(args.out).resolve()]
    if same:  # its report.md and report.html are the run's, not compare's to replace
        raise LinesamError(f"--out {args.out} is one of the compared folders; give another")
    labels = [s.strip() for s in args.labels.split(",")] if args.labels else None
    with output_folder(args.out, "compare") as out:  # locked, cleaned if it fails
        from linesam.report.compare import compare

        res = compare([Path(d) for d in args.dirs], out, labels)
    if not args.quiet:
        print(f"{len(res['runs'])} runs, {len(res['rows'])} rows, {len(res['paired'])} paired "
              f"tests -> {Path(args.out) / 'report.html'}")
    return 0


def register(sub) -> None:
    c = sub.add_parser("compare", help="put finished runs side by side",
                       description="Read the results of linesam run / marina folders (nothing "
                       "is recomputed) and write compare.json, compare.csv, report.md and a "
                       "self-contained report.html into --out.")
    c.add_argument("dirs", nargs="+", help="run output folders (two or more)")
    c.add_argument("--labels", help="comma-separated names of the runs (default: folder names)")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--quiet", action="store_true")
    c.set_defaults(func=cmd_compare)
