"""``linesam marina-walls``: regenerate the synthetic marina wall map from the DGPS track."""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path

from linesam.cli.common import default_nav, output_paths, require_nav
from linesam.data import WALLS_FILE
from linesam.errors import LinesamError


def cmd_walls(args: argparse.Namespace) -> int:
    from linesam.report.marina import make_wall_map

    require_nav(args.nav)  # missing logs: how to get them
    from linesam.datasets.marina.synthetic import is_synthetic

    if is_synthetic(args.nav) and Path(args.out).resolve() == Path(_shipped()).resolve():
        raise LinesamError(f"{args.nav} is a SYNTHETIC mission: its track does not regenerate "
                           "the shipped wall map (give --out FILE)")
    files = [args.out] + ([args.figure] if args.figure else [])
    if args.figure and Path(args.figure).absolute() == Path(args.out).absolute():
        raise LinesamError(f"--figure {args.figure} is the --out file")
    with output_paths(files, "marina-walls"):  # locked, cleaned of what it wrote if it fails
        res = make_wall_map(Path(args.nav), Path(args.out),
                            Path(args.figure) if args.figure else None)
    print(f"{res['walls']} walls -> {res['json']}"
          + (f", figure {res['figure']}" if res["figure"] else ""))
    return 0


def _shipped() -> str:
    return str(resources.files("linesam.data").joinpath(WALLS_FILE))


def register(sub) -> None:
    shipped = _shipped()
    p = sub.add_parser("marina-walls", help="regenerate the synthetic marina wall map",
                       description="Build the SYNTHETIC marina wall map from the recorded DGPS "
                       "track (the outline of the free water the track sweeps, simplified into "
                       "straight walls, plus a few piers), check that no wall crosses the track "
                       "or another wall, and write it as JSON.")
    p.add_argument("--nav", default=default_nav(), help="folder of the navigation logs")
    p.add_argument("--out", default=shipped,
                   help=f"JSON file to write (default: the shipped map, {WALLS_FILE})")
    p.add_argument("--figure", help="also draw the walls over the track into this PNG")
    p.set_defaults(func=cmd_walls)
