"""Time of the sonar salience map and of a policy step (python benchmarks/bench_attention.py).

1. The salience map alone (``linesam.attention.salience_map``): ``N`` random segments (1-6 m
   long, anywhere within the range) at grid spacing ``g_s`` inside a 10 m range, the sonar's
   90 deg field of view, 60 deg incidence limit, continuous pan at 90 deg per step; median of
   ``--repeat`` calls after a warm-up (wall-clock and process CPU time: on a shared machine
   the CPU time is the work itself, the wall time adds the waits for a core), for the sizes
   users reach (the issue's target: 50
   segments at g_s = 0.5 m in under 5 ms).
2. What a user runs per step in ``linesam attention``: the policy's ``choose`` (local map,
   salience map, argmax) and the back-end's ``step`` + ``estimate`` on the arena (EKF), per
   policy, over one 50-step closed loop; printed with their ratio.
3. ``--marina NAV``: each policy's decision step on the marina's real path, inside the closed
   loop at the marina's map size: one whole-mission (or ``--marina-steps``) sector-scan closed
   loop (:class:`~linesam.datasets.marina.sector_sim.SectorScanSimulator`, EKF, tuning sonar
   seed 100000) driven by ``--drive`` (default ``plan``); every policy is stepped on the same
   stream (each observes every step and the estimate after it and chooses a pan; only the
   driver's pan is pinged), so all are timed on the same local maps. Per policy: the thread CPU
   time of ``choose`` per step (``time.thread_time``: the work itself, not the waits for a core
   on a shared machine; ``joint_coverage`` is ``joint`` with ``[attention] explore =
   "coverage"``), median and p95 over all steps and over the late mission (the last
   quarter of the steps), the ratio of the medians to ``fixed``'s, and the local map's size.
   ``--profile`` adds a cProfile (thread CPU time) of ``--profile-policy``'s (default
   ``joint``, the slowest) odd-numbered steps in the late mission; those steps are left out of
   its timing (the profiler's overhead).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np

from linesam.attention import LocalMap, SensorLimits, grid_points, salience_map
from linesam.geometry.segments import segment_lines


def random_segments(n: int, rng: np.random.Generator, radius: float = 10.0) -> np.ndarray:
    r = radius * np.sqrt(rng.uniform(0.05, 1.0, n))
    a = rng.uniform(-np.pi, np.pi, n)
    mid = np.stack([r * np.cos(a), r * np.sin(a)], 1)
    ang = rng.uniform(-np.pi, np.pi, n)
    half = rng.uniform(0.5, 3.0, n)[:, None] * np.stack([np.cos(ang), np.sin(ang)], 1)
    return np.stack([mid - half, mid + half], 1)


def time_salience(n: int, gs: float, repeat: int, rng) -> tuple[float, float, int]:
    segs = random_segments(n, rng)
    lm = LocalMap(segs, np.arange(n), np.tile(np.eye(2) * 1e-2, (n, 1, 1)),
                  segment_lines(segs), np.zeros(3))
    pts = grid_points(gs, 10.0)
    lim = SensorLimits(np.pi / 2, 10.0, np.deg2rad(60), np.pi, np.pi / 2)
    salience_map(pts, lm, lim, 0.0)
    t, c = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        salience_map(pts, lm, lim, 0.0)
        t.append(time.perf_counter() - t0)
        c.append(time.process_time() - c0)
    return float(np.median(t)), float(np.median(c)), len(pts)


MARINA_POLICIES = ("fixed", "sweep", "random", "salience", "information", "plan", "joint",
                   "joint_coverage")
#: timed variants: name -> (registered policy, [attention] settings)
VARIANTS = {"joint_coverage": ("joint", {"explore": "coverage"})}


def marina_policy_times(nav: str, drive: str = "plan", steps: int = 0, seed: int = 100000,
                        profile: bool = False, slowest: str = "joint") -> dict:
    """The decision step of every policy of :data:`MARINA_POLICIES` on one marina closed loop
    driven by ``drive`` (see the module docstring): per policy the thread CPU seconds of each
    ``choose`` (list), the local-map size per step, and with ``profile`` the pstats text of
    policy ``slowest``'s late steps."""
    import cProfile
    import io
    import pstats
    from pathlib import Path

    from linesam.attention import SensorLimits, create_policy
    from linesam.attention.policies import strip_truth
    from linesam.backends import Context, create
    from linesam.datasets.marina.logs import load_logs
    from linesam.datasets.marina.scenario import MarinaConfig
    from linesam.datasets.marina.sector_sim import SectorScanSimulator
    from linesam.datasets.marina.sonar_sim import SonarSimConfig
    from linesam.datasets.marina.walls import load_walls
    from linesam.evaluation.attention import MarinaAttention
    from linesam.evaluation.runner import timed_step

    logs = load_logs(Path(nav))
    cfg = MarinaAttention(nav, steps=steps)
    mc = MarinaConfig()
    sim = SectorScanSimulator(logs, load_walls(), mc, SonarSimConfig(seed=seed), seed,
                              np.deg2rad(cfg.sector_deg), steps)
    ctx = Context(initial_pose=np.asarray(sim.initial_pose, float).copy())
    est = create(cfg.backend, {}, ctx)
    lim = SensorLimits(np.deg2rad(cfg.sector_deg), mc.beams.max_range,
                       np.deg2rad(mc.voting.max_incidence_deg), np.pi,
                       mc.step_beams * logs.setup.step)
    R = np.diag([mc.extra_line_std[0] ** 2, np.deg2rad(mc.extra_line_std[1]) ** 2])
    def make(p: str):
        name, over = VARIANTS.get(p, (p, {}))
        return create_policy(name, dataclasses.replace(cfg.attention, **over), lim, R,
                             ctx.initial_pose,
                             np.random.default_rng(np.random.SeedSequence([seed, 0xA77E])))

    pols = {p: make(p) for p in MARINA_POLICIES}
    cpu: dict[str, list[float]] = {p: [] for p in pols}
    lmap_size: list[int] = []
    late = int(0.75 * len(sim))
    prof = cProfile.Profile(time.thread_time) if profile else None  # CPU, not wall
    while not sim.done:
        odo = sim.odometry
        pans = {}
        # profiled: every other late step of the slowest policy, left out of its times
        profiled = prof is not None and sim.k >= late and sim.k % 2 == 1
        for p, pol in pols.items():
            if profiled and p == slowest:
                prof.enable()
                pans[p] = pol.choose(odo)
                prof.disable()
                cpu[p].append(np.nan)
                continue
            c0 = time.thread_time()
            pans[p] = pol.choose(odo)
            cpu[p].append(time.thread_time() - c0)
        last = pols["salience"].last
        lmap_size.append(len(last.local_map) if last is not None and last.local_map is not None
                         else 0)
        step = sim.step(pans[drive])
        e, _ = timed_step(est, step)
        seen = strip_truth(step)
        for pol in pols.values():
            pol.observe(seen, e)
    out = {"cpu_s": cpu, "local_map": lmap_size, "late_from": late, "steps": len(lmap_size),
           "map_lines": len(e.map)}
    if prof is not None:
        buf = io.StringIO()
        pstats.Stats(prof, stream=buf).sort_stats("cumulative").print_stats(25)
        out["profile"] = buf.getvalue()
    return out


def marina_table(res: dict) -> str:
    """The Markdown table of :func:`marina_policy_times`' result [ms]."""
    late = res["late_from"]
    lm = np.array(res["local_map"])
    rows = ["| policy | median CPU [ms/step] | p95 | late-mission median | late p95 | "
            "median / fixed (late) | max |", "|---|---|---|---|---|---|---|"]
    base = float(np.median(res["cpu_s"]["fixed"][late:]))
    for p, t in res["cpu_s"].items():
        t = 1e3 * np.array(t)
        tl = t[late:]
        t, tl = t[np.isfinite(t)], tl[np.isfinite(tl)]  # profiled steps are not timed
        rows.append(f"| {p} | {np.median(t):.3f} | {np.percentile(t, 95):.3f} | "
                    f"{np.median(tl):.3f} | {np.percentile(tl, 95):.3f} | "
                    f"{np.median(tl) / (1e3 * base):.1f}x | {t.max():.2f} |")
    rows.append("")
    rows.append(f"{res['steps']} steps; local map (lines within range of the predicted pose): "
                f"median {np.median(lm):.0f}, late median {np.median(lm[late:]):.0f}, max "
                f"{lm.max()}; map lines at the end {res['map_lines']}.")
    return "\n".join(rows)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeat", type=int, default=200)
    ap.add_argument("--marina", metavar="NAV", help="marina navigation logs: time every "
                    "policy's decision step in a whole-mission closed loop (only that)")
    ap.add_argument("--marina-steps", type=int, default=0, help="steps (0: the whole mission)")
    ap.add_argument("--drive", default="plan", choices=MARINA_POLICIES,
                    help="the policy whose pans are pinged")
    ap.add_argument("--profile", action="store_true",
                    help="cProfile the late steps of --profile-policy")
    ap.add_argument("--profile-policy", default="joint", choices=MARINA_POLICIES)
    a = ap.parse_args()
    if a.marina:
        print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
        c0 = time.process_time()
        res = marina_policy_times(a.marina, a.drive, a.marina_steps, profile=a.profile,
                                  slowest=a.profile_policy)
        print(marina_table(res))
        print(f"\nload average after: {os.getloadavg()[0]:.1f}; process CPU "
              f"{time.process_time() - c0:.0f} s")
        if a.profile:
            print(res["profile"])
        return
    rng = np.random.default_rng(0)
    print(f"load average before: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    print("| segments | g_s [m] | grid points | wall [ms] | CPU [ms] | CPU vs 5 ms target |")
    print("|---|---|---|---|---|---|")
    for n, gs in ((10, 0.5), (50, 0.5), (100, 0.5), (50, 0.25), (50, 1.0)):
        t, c, g = time_salience(n, gs, a.repeat, rng)
        print(f"| {n} | {gs} | {g} | {1e3 * t:.2f} | {1e3 * c:.2f} | {c / 5e-3:.2f}x |")

    from linesam.evaluation.attention import AttentionExperiment, closed_loop

    exp = AttentionExperiment.from_mapping({})
    print()
    print("| policy | policy choose [ms/step] | ekf step+estimate [ms/step] | policy / back-end |")
    print("|---|---|---|---|")
    for p in ("fixed", "sweep", "random", "salience", "information", "plan", "joint"):
        pt, bt = [], []
        for seed in range(5):
            run, _ = closed_loop(exp, p, seed)
            pt += run.policy_times
            bt += run.times
        mp, mb = 1e3 * float(np.mean(pt)), 1e3 * float(np.mean(bt))
        print(f"| {p} | {mp:.3f} | {mb:.3f} | {mp / mb:.2f} |")


if __name__ == "__main__":
    main()
