"""``joint``'s scoring step (``joint_gains``) of this tree against a baseline revision, on the
inputs of a real marina closed loop (issue 28: the policy step at the marina's map size).

    PYTHONPATH=src .venv/bin/python benchmarks/bench_joint_ab.py --baseline 1345189 \\
        --nav /work/shared/datasets/stpere-marina --steps 0 --repeat 3

One whole-mission (``--steps 0``) marina sector-scan closed loop (EKF, ``joint`` pinging, the
marina's attention settings, sonar seed ``--seed``, a tuning seed by default) records the
arguments of every ``joint_gains`` call; each call is then timed with this tree's function
and with the baseline revision's (``git show REV:src/linesam/attention/joint.py``, loaded
beside it), interleaved ``--repeat`` times (alternating which goes first), the fastest
repeat kept per call, in thread CPU time. The table gives both, their ratio, and whether the
two return bit-identical gains on every call (a faster step must choose the same pans).
"""

from __future__ import annotations

import argparse
import copy
import importlib.util
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def baseline_module(rev: str):
    """The baseline revision's ``linesam.attention.joint`` as a separate module (its policy
    class is not registered again)."""
    import linesam.attention.policies as pol

    src = subprocess.run(["git", "show", f"{rev}:src/linesam/attention/joint.py"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    path = Path(tempfile.mkdtemp()) / "joint_baseline.py"
    path.write_text(src)
    spec = importlib.util.spec_from_file_location("joint_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up while it executes
    keep = pol.register_policy
    pol.register_policy = lambda cls: cls  # the baseline's class stays out of the registry
    try:
        spec.loader.exec_module(mod)
    finally:
        pol.register_policy = keep
    return mod


def record_calls(nav: str, steps: int, seed: int) -> list[tuple[tuple, dict]]:
    """The arguments of every ``joint_gains`` call of one marina closed loop, the policy's
    staleness read from a copy of the policy as it was at the call."""
    import linesam.attention.joint as J
    from linesam.evaluation.attention import MarinaAttention, marina_seed

    calls: list[tuple[tuple, dict]] = []
    real = J.joint_gains

    def spy(*a, **kw):
        snap = copy.copy(a[9].__self__)  # the policy whose bound staleness this is, frozen
        snap._seen_at = snap._seen_at.copy()  # as it is now (its step k is copied already)
        calls.append(((*a[:9], snap.staleness, *a[10:]), kw))
        return real(*a, **kw)

    J.joint_gains = spy
    try:
        marina_seed(MarinaAttention(nav, steps=steps), ["joint"], seed)
    finally:
        J.joint_gains = real
    return calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--baseline", required=True, help="git revision to compare against")
    ap.add_argument("--nav", required=True, help="marina navigation logs")
    ap.add_argument("--steps", type=int, default=0, help="steps (0: the whole mission)")
    ap.add_argument("--seed", type=int, default=100000, help="sonar seed (default: tuning)")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    import linesam.attention.joint as J

    old = baseline_module(a.baseline)
    calls = record_calls(a.nav, a.steps, a.seed)
    t_old, t_new, same = [], [], 0
    for args, kw in calls:
        best = {"old": np.inf, "new": np.inf}
        out = {}
        for r in range(a.repeat):
            order = (("old", old.joint_gains), ("new", J.joint_gains))
            for name, f in order if r % 2 == 0 else order[::-1]:
                c0 = time.thread_time()
                out[name] = f(*args, **kw)
                best[name] = min(best[name], time.thread_time() - c0)
        t_old.append(best["old"])
        t_new.append(best["new"])
        same += bool(np.array_equal(out["old"], out["new"]))
    to, tn = 1e3 * np.array(t_old), 1e3 * np.array(t_new)
    head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                          capture_output=True, text=True).stdout.strip()
    print(f"{len(calls)} joint_gains calls (marina, seed {a.seed}, steps {a.steps or 'all'}); "
          f"baseline {a.baseline}, this tree at {head}; thread CPU [ms], best of {a.repeat}")
    print("| | median | p95 | max |\n|---|---|---|---|")
    for name, t in (("baseline", to), ("this tree", tn)):
        print(f"| {name} | {np.median(t):.3f} | {np.percentile(t, 95):.3f} | {t.max():.2f} |")
    print(f"| ratio | {np.median(tn) / np.median(to):.2f}x | "
          f"{np.percentile(tn, 95) / np.percentile(to, 95):.2f}x | |")
    print(f"bit-identical gains on {same} of {len(calls)} calls")
    sys.exit(0 if same == len(calls) else 1)


if __name__ == "__main__":
    main()
