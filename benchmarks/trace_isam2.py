"""Per-step CPU trace of the ``isam2`` back-end on one arena run (the arena of
``bench_smoothers.py``): step (``step`` + ``estimate``), ``ISAM2.update`` and joint-query times
[ms] and the number of map lines taking measurements (not those merged into another or taken
over by a circle landmark), printed per 1,000 steps with the number of circles, and saved as an
(N, 5) array.

Run: ``python benchmarks/trace_isam2.py 20000 [out.npy] [--no-arc | --facets] [name=value ...]``
(``--no-arc``: the same arena without its curved wall; ``--facets``: its curved wall measured
as fixed facets, ``sonar.arc_lines = "facets"``, a polygonal wall; ``name=value``: an
``isam2`` setting, e.g. ``line_copy_steps=0``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from linesam import bayes_tree_patch

bayes_tree_patch.enable("benchmarks/trace_isam2.py")  # the path `linesam run` takes

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_smoothers import _arena
from linesam.backends import Context, create


def _value(text: str):
    """A setting's value: a JSON number, boolean or list, else the text itself."""
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main() -> None:
    flags = {"--no-arc", "--facets"}
    args = [a for a in sys.argv[1:] if a not in flags and "=" not in a]
    settings = {k: _value(v) for k, v in (a.split("=", 1) for a in sys.argv[1:] if "=" in a)}
    n = int(args[0])
    out = args[1] if len(args) > 1 else "isam2_trace.npy"
    print(f"Bayes-tree destructor: {bayes_tree_patch.status()}", flush=True)
    sc = _arena(n, include_arc="--no-arc" not in sys.argv,
                arc_lines="facets" if "--facets" in sys.argv else "visible")
    est = create("isam2", settings, Context(initial_pose=sc.steps[0].true_pose))
    solver, last = est.solver, {"update": 0.0, "joint": 0.0}
    current, update = solver.current, solver.update

    def timed_current(pose_key, line_keys):
        t0 = time.process_time()
        res = current(pose_key, line_keys)
        last["joint"] = time.process_time() - t0
        return res

    def timed_update(graph, values, stamps):
        t0 = time.process_time()
        update(graph, values, stamps)
        last["update"] = time.process_time() - t0

    solver.current, solver.update = timed_current, timed_update
    rows = []
    for k, step in enumerate(sc.steps):
        t0 = time.process_time()
        est.step(step)
        est.estimate()
        rows.append((k, 1e3 * (time.process_time() - t0), 1e3 * last["update"],
                     1e3 * last["joint"], int((est.alive & ~est.retired).sum())))
        if (k + 1) % 1000 == 0:
            a = np.array(rows[-1000:])
            print(f"{k + 1} step {a[:, 1].mean():.2f} update {a[:, 2].mean():.2f} joint "
                  f"{a[:, 3].mean():.2f} ms, lines {int(a[-1, 4])}, circles {len(est.circles)}",
                  flush=True)
    np.save(out, np.array(rows))


if __name__ == "__main__":
    main()
