"""Regenerate the ``docs/results-*.md`` documents, each from one fresh run (``make results``).

For every document: run its ``linesam`` command into ``out/results/NAME``, copy the run's
``report.md`` to ``docs/results-NAME.md`` with its figures (into ``docs/figures/``, the image
links rewritten), and head it with the command, the git commit that made it (``+ uncommitted
changes`` when the work tree differs), the configuration digest of the run and the environment
(:func:`environment`: the same code and configuration can give other numbers on another CPU or
with other numerical packages; 6f481bd's marina front-end found 1,292 lines on session 6's
machine and 1,290 on session 7's, from the same simulated log). The marina needs
the navigation logs (``--nav`` or ``$LINESAM_DATA``).

    .venv/bin/python scripts/make_results.py                 # all documents
    .venv/bin/python scripts/make_results.py --only marina   # one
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
#: a document of several runs holds their reports one after the other
DOCS: dict[str, list[tuple[list[str], str]]] = {
    "arena": [(["run", "--seeds", "0-19"], "")],
    "slam": [(["run", "--preset", "slam", "--seeds", "0-49"], "slam_")],
    "marina": [(["marina", "--simulate-sonar"], "")],
    "attention": [
        (["attention", "--seeds", "0-199"], ""),
        (["attention", "--seeds", "0-199", "--policies", "salience,information", "--config",
          "docs/attention-no-rescan.toml"], "norescan_"),
    ],
    "attention-marina": [
        (["attention", "--dataset", "marina", "--seeds", "0-19", "--steps", "150"], "marina_"),
        (["attention", "--dataset", "marina", "--seeds", "0-19", "--steps", "150",
          "--policies", "fixed"], "marina_fixed_"),
    ],
}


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
    for name in ("aggregate.json", "results.json", "attention.json"):
        p = out / name
        if p.exists():
            d = json.loads(p.read_text()).get("config_digest")
            if d:
                return str(d)
    raise SystemExit(f"{out}: no config_digest in aggregate.json, results.json or "
                     "attention.json")


def make(name: str, linesam: str, out_root: Path, extra: list[str]) -> Path:
    commit = git("rev-parse", "--short=12", "HEAD")  # the code that runs, before any copy
    # only the code counts: the documents and figures this script writes are not the code
    dirty = " + uncommitted changes" if git("status", "--porcelain", "--untracked-files=no",
                                            "--", "src", "scripts", "pyproject.toml") else ""
    figs = ROOT / "docs" / "figures"
    figs.mkdir(parents=True, exist_ok=True)
    heads, bodies = [], []
    for i, (args, prefix) in enumerate(DOCS[name]):
        sub = name if len(DOCS[name]) == 1 else f"{name}-{i + 1}"
        out = out_root / sub
        run_extra = extra if "marina" in args or args[0] == "marina" else []
        # a fresh run: seed files left in ``out`` by an earlier run of the same configuration
        # (same digest, possibly older code) would be reused by the resume logic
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
    head = (f"<!-- generated by: scripts/make_results.py --only {name} (report.md of each run "
            f"copied here, figures in docs/figures/) -->\n"
            f"*Generated by `make results` from commit `{commit}`{dirty}: "
            + "; ".join(heads) + f". Environment: {environment()}.*\n\n")
    doc = ROOT / "docs" / f"results-{name}.md"
    tmp = doc.with_suffix(".md.tmp")
    tmp.write_text(head + "\n\n".join(bodies))
    os.replace(tmp, doc)
    print(f"-> {doc.relative_to(ROOT)}", flush=True)
    return doc


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", action="append", choices=sorted(DOCS),
                    help="regenerate only this document (repeatable)")
    ap.add_argument("--out", default="out/results", help="folder for the runs")
    ap.add_argument("--nav", help="marina navigation logs (default: $LINESAM_DATA)")
    args = ap.parse_args()
    linesam = str(Path(sys.executable).with_name("linesam"))
    for name in args.only or list(DOCS):
        extra = ["--nav", args.nav] if args.nav else []
        make(name, linesam, ROOT / args.out, extra)
    return 0


if __name__ == "__main__":
    sys.exit(main())
