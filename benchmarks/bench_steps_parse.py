"""Step-stream parse benchmark (run: python benchmarks/bench_steps_parse.py [--steps N]).

Writes step-stream files of ``N / 100``, ``N / 10`` and ``N`` steps (default N = 1,000,000;
each step: odometry, a true pose, a compass heading, a view and three lines with covariance,
segment and landmark number, about 600 bytes) and reads each in a fresh process through
``linesam.datasets.steps_file.read_steps``, the path ``linesam run --dataset steps:FILE``
takes: the time to the first step, the time of a whole pass over ``Scenario.steps`` (each step
validated, none kept; wall-clock and CPU time, the CPU time being what a shared machine's load
does not inflate) and the peak RSS (``VmHWM`` of ``/proc/self/status``) against the same
process's peak after its imports. Prints absolute figures, per-step times and the ratios to
the smallest file.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

CHILD = """
import sys, time
import numpy as np
from linesam.datasets.steps_file import read_steps

def hwm():  # peak RSS of this process [kB] (ru_maxrss would include the parent's before exec)
    for line in open("/proc/self/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1])

base = hwm()
t0 = time.perf_counter()
scen = read_steps(sys.argv[1])
first = next(iter(scen.steps))
t_first = time.perf_counter() - t0
t0, c0 = time.perf_counter(), time.process_time()
n = 0
for st in scen.steps:
    n += 1
t_pass, c_pass = time.perf_counter() - t0, time.process_time() - c0
peak = hwm()
print(n, t_first, t_pass, c_pass, base, peak)
"""

WALLS = [[[0, 0], [40, 0]], [[40, 0], [40, 30]], [[40, 30], [0, 30]], [[0, 30], [0, 0]],
         [[10, 10], [20, 10]]]


def write_file(path: Path, n: int, seed: int = 0) -> int:
    """A step-stream file of ``n`` steps of a vehicle circling in a 40 m x 30 m basin; its
    size [bytes]. Numbers are random but valid (positive-definite covariances)."""
    rng = np.random.default_rng(seed)
    head = {"format": "linesam-steps", "version": 1, "name": "bench",
            "landmarks": [{"name": f"W{i + 1}", "segment": s} for i, s in enumerate(WALLS)]}
    cov = "[[0.0001, 0.0, 0.0], [0.0, 0.0001, 0.0], [0.0, 0.0, 3e-05]]"
    with path.open("w", encoding="utf-8") as fh:
        fh.write(json.dumps(head) + "\n")
        block = 10_000
        for b0 in range(0, n, block):
            k = np.arange(b0, min(n, b0 + block))
            u = rng.normal(0.0, 1.0, (len(k), 16))
            rows = []
            for i, ki in enumerate(k):
                psi = 0.002 * ki
                x, y = 20 + 8 * np.cos(psi), 15 + 8 * np.sin(psi)
                lines = ", ".join(
                    f'{{"z": [{3 + j + 0.1 * abs(u[i, j]):.6f}, '
                    f'{-2.5 + 2 * j + 0.05 * u[i, 3 + j]:.6f}], '
                    f'"R": [[0.01, 0.0001], [0.0001, 0.0012]], "segment": [[-1.0, {3 + j:.1f}], '
                    f'[2.0, {3 + j:.1f}]], "truth_id": {j + 1}}}' for j in range(3))
                odom = "" if ki == 0 else (
                    f'"odom": {{"delta": [0.016, {0.001 * u[i, 6]:.6f}, 0.002], "cov": {cov}}}, ')
                rows.append(
                    f'{{"t": {0.5 * ki:.3f}, {odom}"lines": [{lines}], '
                    f'"heading": [{psi % 6.283 - 3.1:.6f}, 0.02], '
                    f'"truth": [{x:.6f}, {y:.6f}, {psi % 6.283 - 3.1:.6f}], '
                    f'"view": {{"pan": 0.0, "fov": 3.14, "max_range": 20, '
                    f'"max_incidence": 1.05}}}}')
            fh.write("\n".join(rows) + "\n")
    return path.stat().st_size


def measure(path: Path) -> dict[str, float]:
    env = dict(os.environ)
    src = str(Path(__file__).resolve().parents[1] / "src")
    env["PYTHONPATH"] = src + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", CHILD, str(path)], capture_output=True,
                         text=True, env=env, check=True).stdout.split()
    n, t_first, t_pass, c_pass, base, peak = out
    return {"steps": int(n), "first_s": float(t_first), "pass_s": float(t_pass),
            "cpu_s": float(c_pass), "base_mb": int(base) / 1024, "peak_mb": int(peak) / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1_000_000, help="largest file [steps]")
    args = ap.parse_args()
    sizes = [max(args.steps // 100, 2), max(args.steps // 10, 2), args.steps]
    root = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
                            capture_output=True, text=True).stdout.strip() or "unknown"
    dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--", "src"],
                           capture_output=True, text=True).stdout.strip()
    print(f"commit {commit}{' (src modified)' if dirty else ''}")
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    rows = []
    with tempfile.TemporaryDirectory(prefix="bench-steps-") as tmp:
        for n in sizes:
            p = Path(tmp) / f"steps-{n}.jsonl"
            size = write_file(p, n)
            r = measure(p)
            assert r["steps"] == n, r
            r["file_mb"] = size / 2**20
            rows.append(r)
            p.unlink()
    print(f"load average after: {os.getloadavg()[0]:.1f}")
    first = rows[0]
    g0 = first["peak_mb"] - first["base_mb"]
    print("| steps | file [MB] | first step [s] | pass, wall [s] | pass, CPU [s] | CPU per step "
          "[us] | peak RSS after imports [MB] | peak RSS [MB] | growth [MB] | CPU / smallest's "
          "| growth / smallest's |")
    print("|" + "---|" * 11)
    for r in rows:
        grow = r["peak_mb"] - r["base_mb"]
        print(f"| {r['steps']:,} | {r['file_mb']:.0f} | {r['first_s']:.3f} | {r['pass_s']:.1f} | "
              f"{r['cpu_s']:.1f} | {1e6 * r['cpu_s'] / r['steps']:.1f} | {r['base_mb']:.0f} | "
              f"{r['peak_mb']:.0f} | {grow:.0f} | {r['cpu_s'] / first['cpu_s']:.1f} | "
              f"{grow / g0 if g0 > 0 else float('nan'):.2f} |")


if __name__ == "__main__":
    main()
