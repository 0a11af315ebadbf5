"""``linesam data fetch|list|path``: datasets downloaded, verified and cached."""

from __future__ import annotations

import argparse

from linesam.cli.common import positive_int
from linesam.errors import LinesamError


def cmd_fetch(args: argparse.Namespace) -> int:
    from linesam.datasets.fetch import data_path, dataset, fetch

    ds = dataset(args.name)
    folder = data_path(args.name, args.data_dir)
    log = (lambda _m: None) if args.quiet else print
    log(f"{ds.title} -> {folder}")
    for flag, v in (("--stall-timeout", args.stall_timeout), ("--timeout", args.timeout)):
        if not v > 0:
            raise LinesamError(f"{flag} must be a positive number of seconds, got {v:g}")
    st = fetch(args.name, args.data_dir, progress=not args.quiet, log=log,
               stall_s=args.stall_timeout, timeout_s=args.timeout)
    ok = sum(v == "ok" for v in st.values())
    log(f"{ok}/{len(st)} files verified in {folder}")
    for f in ds.files:
        if st[f.name] != "ok" and not f.required:
            log(f"  {f.name} is not there: `linesam marina --simulate-sonar` runs on the "
                "navigation logs; the recorded sonar log needs this file")
    log(f"Cite: {ds.cite}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from linesam.datasets.fetch import DATASETS, data_path, status

    for name, ds in DATASETS.items():
        st = status(name, args.data_dir)
        ok = sum(v == "ok" for v in st.values())
        print(f"{name:8s} {ds.title}: {ok}/{len(st)} files in {data_path(name, args.data_dir)}")
        for f, s in st.items():
            print(f"    {s:8s} {f}")
        print(f"    source: {ds.source}\n    cite:   {ds.cite}\n    terms:  {ds.terms}")
    return 0


def cmd_path(args: argparse.Namespace) -> int:
    from linesam.datasets.fetch import data_path

    print(data_path(args.name, args.data_dir))
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    from linesam.datasets.marina.synthetic import LABEL, SyntheticMissionConfig, write_mission

    if args.name != "stpere":
        raise LinesamError(f"no synthetic mission for dataset {args.name!r} (available: stpere)")
    if args.seed < 0:
        raise LinesamError(f"--seed must be at least 0, got {args.seed}")
    positive_int("--steps", args.steps)
    cfg = SyntheticMissionConfig() if args.steps is None else SyntheticMissionConfig(
        steps=args.steps)
    man = write_mission(args.folder, args.seed, cfg)
    if not args.quiet:
        print(f"{LABEL}: {len(man['files'])} logs, {cfg.steps} sonar steps, seed {args.seed} "
              f"-> {args.folder}")
        print(f"  run it: linesam marina --simulate-sonar --nav {args.folder} --out DIR")
    return 0


def register(sub) -> None:
    from linesam.datasets.fetch import STALL_TIMEOUT_S, TOTAL_TIMEOUT_S

    d = sub.add_parser("data", help="download, verify and locate datasets",
                       description="Datasets cached in $LINESAM_DATA or the user data "
                       "directory (--data-dir overrides both). Without network access, serve the "
                       "files yourself and set LINESAM_DATA_URL to that base URL (each file is "
                       "fetched as URL/FILE, the archive as URL/StPereDataset.zip), or copy "
                       "them into `linesam data path stpere`; `linesam data synth stpere DIR` "
                       "writes a SYNTHETIC mission in the same format for offline runs.")
    dsub = d.add_subparsers(dest="data_command", required=True)
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--data-dir", help="cache root (default: $LINESAM_DATA or the user "
                        "data directory)")
    f = dsub.add_parser("fetch", parents=[common], help="download and verify a dataset")
    f.add_argument("name", help="dataset name (see `linesam data list`)")
    f.add_argument("--stall-timeout", type=float, default=STALL_TIMEOUT_S, metavar="S",
                   help="give up a file after S seconds without progress (default "
                   f"{STALL_TIMEOUT_S:g})")
    f.add_argument("--timeout", type=float, default=TOTAL_TIMEOUT_S, metavar="S",
                   help=f"give up the whole fetch after S seconds (default {TOTAL_TIMEOUT_S:g})")
    f.add_argument("--quiet", action="store_true", help="no progress; a failure still says "
                   "why and what to do")
    f.set_defaults(func=cmd_fetch)
    lst = dsub.add_parser("list", parents=[common], help="datasets and what is cached")
    lst.set_defaults(func=cmd_list)
    sy = dsub.add_parser("synth", help="write a SYNTHETIC mission in a dataset's log format",
                         description="Write the navigation logs of a SYNTHETIC St. Pere marina "
                         "mission (made up by linesam, labelled synthetic in the folder, its "
                         "logs and every run on it) into FOLDER: the offline stand-in for "
                         "`linesam data fetch stpere`. Run it with `linesam marina "
                         "--simulate-sonar --nav FOLDER` or `linesam attention --dataset "
                         "marina:FOLDER`.")
    sy.add_argument("name", help="dataset whose format to write (stpere)")
    sy.add_argument("folder", help="folder to write (created; a real mission is not "
                    "overwritten)")
    sy.add_argument("--seed", type=int, default=0, help="noise and route seed (default 0)")
    sy.add_argument("--steps", type=int, help="sonar steps of 25 beams the mission lasts "
                    "(default 300, about 9 minutes)")
    sy.add_argument("--quiet", action="store_true")
    sy.set_defaults(func=cmd_synth)
    p = dsub.add_parser("path", parents=[common], help="print a dataset's folder")
    p.add_argument("name")
    p.set_defaults(func=cmd_path)
