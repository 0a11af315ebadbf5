"""Regenerate the ``docs/results-*.md`` documents, each from one fresh run (``make results``).

For every document: run its ``linesam`` command into ``out/results/NAME``, copy the run's
``report.md`` to ``docs/results-NAME.md`` with its figures (into ``docs/figures/``, the image
links rewritten), and head it with the command, the git commit that made it (``+ uncommitted
changes`` when the work tree differs), the configuration digest of the run and the environment
(:func:`environment`: the same code and configuration can give other numbers on another CPU or
with other numerical packages; 6f481bd's marina front-end found 1,292 lines on session 6's
machine and 1,290 on session 7's, from the same simulated log). The marina needs
the navigation logs (``--nav`` or ``$LINESAM_DATA``). Before anything runs, every document's
runs are checked against the seed roles (:mod:`linesam.evaluation.seed_roles`): a run that
evaluates a tuning seed, or a seed on which a default it uses was chosen in-sample, stops the
script with a one-line error (exit 2); each document's head states the seed roles it follows.

    .venv/bin/python scripts/make_results.py                 # all documents
    .venv/bin/python scripts/make_results.py --only marina   # one
    .venv/bin/python scripts/make_results.py --only attention-marina-mission --reuse  # resume
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: document name -> its runs, each (linesam arguments, prefix of its figures in docs/figures/);
#: a document of several runs holds their reports one after the other. Every run evaluates only
#: evaluation seeds on which no default it uses was chosen (:func:`evaluation_of`, checked for
#: every document before anything runs)
DOCS: dict[str, list[tuple[list[str], str]]] = {
    "arena": [(["run", "--seeds", "0-19"], "")],
    "slam": [(["run", "--preset", "slam", "--seeds", "1000-1049"], "slam_")],
    # issue 25: the clutter-aware association (docs/slam-clutter.toml, its track-score thresholds
    # chosen on tuning seeds 100000-100006) on the slam preset's conditions with and without
    # clutter
    "slam-clutter": [(["run", "--preset", "slam", "--config", "docs/slam-clutter.toml",
                       "--seeds", "1000-1049", "--backends", "dr,ekf,ukf,submap,isam2,batch",
                       "--conditions", "slam,slam_no_arc,slam_clutter,slam_heavy"],
                      "slam_clutter_")],
    "marina": [(["marina", "--simulate-sonar", "--config", "docs/marina-evaluation.toml"], "")],
    # the marina out of sample: every in-sample marina default fitted on one half of the
    # mission (tuning sonar seed 100000) and scored on the other (the config's seed, 1000)
    "marina-folds": [(["marina-folds", "--config", "docs/marina-evaluation.toml"], "")],
    "attention": [
        (["attention", "--seeds", "1000-1199"], ""),
        (["attention", "--seeds", "1000-1199", "--policies", "salience,information", "--config",
          "docs/attention-no-rescan.toml"], "norescan_"),
    ],
    # issue 28: the narrow-sector arena (30 deg sonar, 30 deg per step pan), where pointing
    # matters; joint's defaults were chosen on tuning seeds 100000-100019
    "attention-narrow": [
        (["attention", "--config", "docs/attention-narrow.toml", "--policies",
          "fixed,sweep,salience,information,plan,joint", "--seeds", "1000-1199", "--jobs", "1"],
         "narrow_"),
    ],
    # issue 28: the arena with piers (three interior walls that occlude, `[arena] layout =
    # "piers"`, placed by geometry) and the narrow sector; no goal, attentive vs sweep
    "attention-piers": [
        (["attention", "--config", "docs/attention-piers.toml", "--policies",
          "fixed,sweep,salience,information,plan,joint", "--seeds", "1000-1099", "--jobs", "1"],
         "piers_"),
    ],
    "attention-marina": [
        (["attention", "--dataset", "marina", "--seeds", "1000-1019", "--steps", "150"],
         "marina_"),
        (["attention", "--dataset", "marina", "--seeds", "1000-1019", "--steps", "150",
          "--policies", "fixed"], "marina_fixed_"),
    ],
    # issue 28: the whole mission (1,744 steps), the attentive sector policies and the sweep
    # against the continuous scan (the fixed sector is left out: ~40 s CPU per run and seed);
    # evaluation sonar seeds 1000-1019 (the 20)
    "attention-marina-mission": [
        (["attention", "--dataset", "marina", "--seeds", "1000-1019", "--steps", "all",
          "--policies", "sweep,salience,information,plan,joint", "--jobs", "2"],
         "marina_mission_"),
    ],
}


#: a line under a document's head pointing to a companion document
SEE_ALSO = {"marina": "**Out of sample:** the marina defaults chosen in-sample above, fitted on "
                      "one half of the mission and scored on the other (two folds by time): "
                      "[results-marina-folds.md](results-marina-folds.md)."}


def _flag(args: list[str], name: str) -> str | None:
    return args[args.index(name) + 1] if name in args else None


def evaluation_of(args: list[str]) -> tuple[str, list[int], set[str]]:
    """``(dataset, seeds, components)`` a ``linesam`` run evaluates, read from its arguments as
    the command reads them: ``run`` the arena's ``--seeds``/``--seed`` with its back-ends,
    ``attention`` its ``--seeds`` (default 0-19) with "attention" and its back-end, ``marina``
    the simulated sonar's ``[sonar_sim] seed`` of its ``--config`` with every back-end."""
    from linesam.backends import mapping_backends, names
    from linesam.config import load_toml, parse_seeds

    dataset = (_flag(args, "--dataset") or "arena").split(":")[0]
    listed = _flag(args, "--backends")
    if args[0] in ("marina", "marina-folds"):  # the scoring runs' sonar seed
        cfg = _flag(args, "--config")
        seed = load_toml(ROOT / cfg).get("sonar_sim", {}).get("seed", 0) if cfg else 0
        return "marina", [seed], set(listed.split(",") if listed else names())
    if args[0] == "attention":
        return (dataset, parse_seeds(_flag(args, "--seeds") or "0-19"),
                {"attention", _flag(args, "--backend") or "ekf"})
    if args[0] == "run":
        seeds = _flag(args, "--seeds")
        default = names() if _flag(args, "--preset") == "slam" else mapping_backends()
        return (dataset, parse_seeds(seeds) if seeds else [int(_flag(args, "--seed") or 0)],
                set(listed.split(",") if listed else default))
    raise ValueError(f"evaluation_of: no seed roles known for `linesam {args[0]}`")


def check_seed_roles(names: list[str]) -> None:
    """A one-line ConfigError unless every run of the documents ``names`` evaluates only
    evaluation seeds untouched by what it evaluates (:mod:`linesam.evaluation.seed_roles`)."""
    from linesam.evaluation.seed_roles import check_evaluation

    for name in names:
        for args, _ in DOCS[name]:
            check_evaluation(f"docs/results-{name}.md (`linesam {' '.join(args)}`)",
                             *evaluation_of(args))


def environment() -> str:
    """The packages and CPU features the numbers can depend on, and which Bayes-tree destructor
    iSAM2 ran (``linesam.bayes_tree_patch``, enabled as the ``linesam`` runs do; it changes no
    number)."""
    import platform
    from importlib.metadata import version

    from numpy._core._multiarray_umath import __cpu_features__ as cpu

    import linesam.bayes_tree_patch as patch

    info = Path("/proc/cpuinfo")
    lines = info.read_text().splitlines() if info.exists() else []
    model = next((ln.split(":", 1)[1].strip() for ln in lines if ln.startswith("model name")),
                 platform.machine())
    simd = ", ".join(f"{name} {'yes' if cpu.get(name) else 'no'}" for name in ("AVX2", "AVX512F"))
    pkgs = ", ".join(f"{p} {version(p)}" for p in ("numpy", "scipy", "gtsam", "open3d"))
    patch.enable("scripts/make_results.py")
    return (f"CPython {platform.python_version()}, {pkgs}; CPU {model} ({simd}); Bayes-tree "
            f"destructor {patch.status()}")


def git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True,
                          check=True).stdout.strip()


def digest_of(out: Path) -> str:
    """The run's configuration digest (``results.json`` or ``aggregate.json``)."""
    for name in ("aggregate.json", "results.json", "attention.json", "folds.json"):
        p = out / name
        if p.exists():
            d = json.loads(p.read_text()).get("config_digest")
            if d:
                return str(d)
    raise SystemExit(f"{out}: no config_digest in aggregate.json, results.json, "
                     "attention.json or folds.json")


def make(name: str, linesam: str, out_root: Path, extra: list[str], reuse: bool = False
         ) -> Path:
    commit = git("rev-parse", "--short=12", "HEAD")  # the code that runs, before any copy
    # only the code counts: the documents and figures this script writes are not the code
    dirty = " + uncommitted changes" if git("status", "--porcelain", "--untracked-files=no",
                                            "--", "src", "scripts", "pyproject.toml") else ""
    figs = ROOT / "docs" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    from linesam.evaluation.seed_roles import roles_markdown

    heads, bodies, roles = [], [], []
    for i, (args, prefix) in enumerate(DOCS[name]):
        sub = name if len(DOCS[name]) == 1 else f"{name}-{i + 1}"
        out = out_root / sub
        run_extra = extra if "marina" in args or args[0].startswith("marina") else []
        # a fresh run: seed files left in ``out`` by an earlier run of the same configuration
        # (same digest, possibly older code) would be reused by the resume logic; with
        # ``--reuse`` they are (a seed file is reused only when its digest, which includes the
        # package's sources, matches and its content hash verifies)
        if not reuse:
            shutil.rmtree(out, ignore_errors=True)
        # inside the repository the run gets a relative --out (it runs from ROOT), so the
        # reports that print their command show no machine-specific path
        shown = out.relative_to(ROOT) if out.is_relative_to(ROOT) else out
        cmd = [linesam, *args, *run_extra, "--out", str(shown)]
        print("$ " + " ".join(cmd), flush=True)
        subprocess.run(cmd, cwd=ROOT, check=True)
        report = (out / "report.md").read_text()

        def relink(m: re.Match, out=out, prefix=prefix) -> str:
            dst = figs / f"{prefix}{Path(m.group(2)).name}"
            shutil.copyfile(out / m.group(2), dst)
            return f"{m.group(1)}(figures/{dst.name})"

        bodies.append(re.sub(r"(!\[[^\]]*\])\(([^)/]+\.png)\)", relink, report))
        shown = " ".join(["linesam", *args, *run_extra, "--out", f"out/results/{sub}"])
        heads.append(f"`{shown}` (configuration digest `{digest_of(out)}`)")
        roles.append(roles_markdown(*evaluation_of(args)))
    see = f"{SEE_ALSO[name]}\n\n" if name in SEE_ALSO else ""
    head = (f"<!-- generated by: scripts/make_results.py --only {name} (report.md of each run "
            f"copied here, figures in docs/figures/) -->\n"
            f"*Generated by `make results` from commit `{commit}`{dirty}: "
            + "; ".join(heads) + f". Environment: {environment()}.*\n\n"
            + "".join(f"{r}\n\n" for r in dict.fromkeys(roles)) + see)
    doc = ROOT / "docs" / f"results-{name}.md"
    tmp = doc.with_suffix(".md.tmp")
    tmp.write_text(head + "\n\n".join(bodies))
    os.replace(tmp, doc)
    print(f"-> {doc.relative_to(ROOT)}", flush=True)
    return doc


def main(argv: list[str] | None = None) -> int:
    from linesam.errors import ConfigError

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", action="append", choices=sorted(DOCS),
                    help="regenerate only this document (repeatable)")
    ap.add_argument("--out", default="out/results", help="folder for the runs")
    ap.add_argument("--nav", help="marina navigation logs (default: $LINESAM_DATA)")
    ap.add_argument("--reuse", action="store_true", help="keep the seed files already in the "
                    "runs' folders (same digest: same sources and configuration) instead of a "
                    "fresh run, e.g. to finish a long run that was started by hand")
    args = ap.parse_args(argv)
    linesam = str(Path(sys.executable).with_name("linesam"))
    try:
        check_seed_roles(args.only or list(DOCS))
    except ConfigError as exc:
        print(f"make_results.py: error: {exc}", file=sys.stderr)
        return 2
    for name in args.only or list(DOCS):
        extra = ["--nav", args.nav] if args.nav else []
        make(name, linesam, ROOT / args.out, extra, args.reuse)
    return 0


if __name__ == "__main__":
    sys.exit(main())
