"""Marina benchmarks (run: python benchmarks/bench_marina.py [--nav DIR]).

1. Writing the full-size simulated ``_IS.log`` (46,259 beams x 500 bins).
2. The front-end over the whole mission: beams per second and the real-time factor
   (mission seconds / processing seconds).
3. Every back-end on the full mission: time per step and real-time factor.
4. Peak memory (max RSS of a fresh process) while streaming the full-size log, against the same
   process's baseline after imports, and the file's size.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from linesam.backends import available
from linesam.datasets.marina.logs import load_logs
from linesam.datasets.marina.navigation import MountingConfig
from linesam.datasets.marina.sonar_sim import SonarSimConfig, write_is_log
from linesam.datasets.marina.walls import load_walls
from linesam.evaluation.marina import MarinaRunConfig, evaluate_marina
from linesam.report.marina import write_marina

STREAM = """
import resource, sys
from linesam.datasets.marina.logs import stream_is
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
n = sum(len(c) for c in stream_is(sys.argv[1], 500))
peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(n, base, peak)
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--nav", default=os.environ.get("LINESAM_DATA",
                                                    "../shared/datasets/stpere-marina"))
    a = ap.parse_args()
    logs = load_logs(a.nav)
    with tempfile.TemporaryDirectory() as tmp:
        is_path = Path(tmp) / "_040825_1735_IS.log"
        t0 = time.perf_counter()
        n = write_is_log(logs, load_walls(), is_path, MountingConfig(), SonarSimConfig())
        t_write = time.perf_counter() - t0
        size = is_path.stat().st_size
        print("# marina benchmarks\n")
        print(f"Simulated log: {n} beams, {size / 1e6:.1f} MB written in {t_write:.1f} s.\n")
        r = subprocess.run([sys.executable, "-c", STREAM, str(is_path)], capture_output=True,
                           text=True, check=True)
        beams, base, peak = (int(v) for v in r.stdout.split())
        print(f"Streaming it (fresh process, chunks of 512 beams): {beams} beams, max RSS "
              f"{peak / 1024:.0f} MiB against {base / 1024:.0f} MiB after imports "
              f"(+{(peak - base) / 1024:.0f} MiB for a {size / 2**20:.0f} MiB file).\n")
        # the pipeline reads the log from a folder beside the navigation logs
        for f in Path(a.nav).iterdir():
            if not (Path(tmp) / f.name).exists():
                (Path(tmp) / f.name).symlink_to(f.resolve())
        t0 = time.perf_counter()
        out = Path(tmp) / "out"
        res = write_marina(evaluate_marina(Path(tmp), Path(a.nav), False, list(available()),
                                           out, MarinaRunConfig(), quiet=True), out)
        total = time.perf_counter() - t0
    fe = res["front_end"]
    print(f"Front-end: {fe['beams']} beams in {fe['seconds']:.1f} s = {fe['beams_per_s']:.0f} "
          f"beams/s; real-time factor {fe['real_time_factor']:.0f} (mission "
          f"{res['mission_s']:.0f} s, {res['steps']} steps).\n")
    print("| back-end | ms/step | processing s | real-time factor | ATE raw (m) |")
    print("|---|---|---|---|---|")
    for b, d in res["backends"].items():
        s = d["summary"]
        ate = s.get("online_ate_raw_m")
        print(f"| {b} | {s['mean_time_per_step_ms']:.2f} | {s['processing_s']:.2f} | "
              f"{s['real_time_factor']:.0f} | {'n/a' if ate is None else f'{ate:.2f}'} |")
    print(f"\nWhole pipeline (front-end, {len(available())} back-ends, evaluation, figures): "
          f"{total:.1f} s.")


if __name__ == "__main__":
    main()
