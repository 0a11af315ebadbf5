"""Speed of the arena back-ends and of the GM-PHD update (run: python benchmarks/bench_arena.py).

Prints absolute figures (ms) and ratios. Results are recorded in benchmarks/RESULTS.md.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np

from linesam.backends import Context, create
from linesam.backends.gmphd_map import Mixture, phd_update, prune_merge_cap
from linesam.datasets.arena import make_arena
from linesam.evaluation.experiment import ExperimentConfig


def time_backends(steps: int, repeats: int) -> None:
    cfg = ExperimentConfig.from_mapping({"arena": {"path": {"steps": steps}}})
    print(f"\n## Time per step on the arena ({steps} steps, best of {repeats} runs)")
    print("| condition | back-end | ms/step | map lines at end |")
    print("|---|---|---|---|")
    for cond in cfg.conditions:
        sc = make_arena(cfg.arena_for(cond), 0)
        for name in ("kf", "phd"):
            best = np.inf
            for _ in range(repeats):
                est = create(name, {}, Context(clutter_density=sc.metadata["clutter_density"]))
                t0 = time.perf_counter()
                for s in sc.steps:
                    est.step(s)
                best = min(best, time.perf_counter() - t0)
            print(f"| {cond} | {name} | {1e3 * best / steps:.3f} | {len(est.estimate().map)} |")


def _loop_update(mix, z, R, p_d, kappa):
    """Baseline: the same update with Python loops over measurement-component pairs."""
    out = []
    for zi, Ri in zip(z, R, strict=True):
        terms = []
        for j in range(len(mix)):
            zj = zi.copy()
            if abs(np.angle(np.exp(1j * (zj[1] - mix.m[j, 1])))) > np.pi / 2:
                zj = np.array([-zj[0], zj[1] + np.pi])
            nu = zj - mix.m[j]
            nu[1] = np.angle(np.exp(1j * nu[1]))
            S = mix.P[j] + Ri
            Si = np.linalg.inv(S)
            q = np.exp(-0.5 * nu @ Si @ nu) / (2 * np.pi * np.sqrt(np.linalg.det(S)))
            K = mix.P[j] @ Si
            terms.append((p_d[j] * mix.w[j] * q, mix.m[j] + K @ nu, (np.eye(2) - K) @ mix.P[j]))
        total = kappa + sum(t[0] for t in terms)
        out += [(w / total, m, P) for w, m, P in terms]
    return out


def _mixture(rng, J):
    m = np.c_[rng.uniform(0, 15, J), rng.uniform(-np.pi, np.pi, J)]
    P = np.broadcast_to(np.diag([0.05, 0.003]), (J, 2, 2)).copy()
    return Mixture(rng.uniform(0.01, 1, J), m, P, np.arange(J), np.full((J, 2, 2), np.nan))


def _best(fn, repeats):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def time_phd_update(repeats: int, M: int = 10) -> None:
    rng = np.random.default_rng(0)
    print(f"\n## GM-PHD update vs number of components J ({M} measurements, best of {repeats})")
    print("| J | update ms | us per component | ratio to J=10 | loop baseline ms | "
          "speed-up | prune+merge+cap ms |")
    print("|---|---|---|---|---|---|---|")
    base = None
    for J in (10, 30, 100, 300, 1000, 3000):
        mix = _mixture(rng, J)
        z = np.c_[rng.uniform(0, 15, M), rng.uniform(-np.pi, np.pi, M)]
        R = np.broadcast_to(np.diag([0.02, 0.001]), (M, 2, 2)).copy()
        seg = np.full((M, 2, 2), np.nan)
        p_d = np.full(J, 0.99)
        t = _best(lambda mix=mix, z=z, R=R, seg=seg, p_d=p_d:
                  phd_update(mix, z, R, seg, p_d, 0.05, np.inf), repeats)
        upd, _ = phd_update(mix, z, R, seg, p_d, 0.05, np.inf)
        tm = _best(lambda upd=upd: prune_merge_cap(upd, 1e-5, 4.0, 100), max(1, repeats // 3))
        base = base or t
        if J <= 300:
            tl = _best(lambda mix=mix, z=z, R=R, p_d=p_d: _loop_update(mix, z, R, p_d, 0.05), 1)
            loop = f"{1e3 * tl:.2f} | {tl / t:.0f}x"
        else:
            loop = "- | -"
        print(f"| {J} | {1e3 * t:.3f} | {1e6 * t / J:.2f} | {t / base:.1f} | {loop} | "
              f"{1e3 * tm:.2f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    print(f"# linesam arena benchmarks\n\nPython {platform.python_version()}, numpy "
          f"{np.__version__}, {platform.machine()}, {platform.processor() or 'cpu'}")
    time_backends(a.steps, a.repeats)
    time_phd_update(a.repeats)


if __name__ == "__main__":
    main()
