"""``linesam backends``: the registered back-ends."""

from __future__ import annotations

import argparse


def cmd_backends(args: argparse.Namespace) -> int:
    from linesam.backends import description, names

    for name in names():
        print(f"{name:8s} {description(name)}")
    return 0


def register(sub) -> None:
    b = sub.add_parser("backends", help="list the registered back-ends",
                       description="List the registered back-ends.")
    b.set_defaults(func=cmd_backends)
