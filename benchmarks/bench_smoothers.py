"""GTSAM smoother benchmarks on the call paths users run.

Run: ``python benchmarks/bench_smoothers.py [--poses 20000] [--batch-poses 1000,5000,20000]``

1. Per-callback cost of a line factor *inside the optimisers*, with 0, 5,000 and 20,000 other
   Pose2 variables in the problem: GTSAM's ``LevenbergMarquardtOptimizer`` against linesam's LM
   on a Python-owned ``Values`` (:mod:`linesam.factors.solve`), and ``ISAM2.update`` without and
   with a held reference to iSAM2's linearisation point (what ``linesam.backends.smoothers``
   does). Measured as the median time between the entries of consecutive callbacks.
2. Step time of the ``isam2`` back-end (full iSAM2, ``estimate()`` included) and of the EKF on
   one arena run of ``--poses`` poses, per band of pose count.
3. Batch solve time (linesam's LM from dead reckoning and from the iSAM2 estimate) of that
   run's graph as it stood after each of ``--batch-poses`` steps.
4. (``--sections N``) CPU time of the ``isam2`` step by section on one arena run of N poses,
   for the back-end's path (one joint marginal Bayes net of the current pose and the lines)
   and the previous one (per-key ``calculateEstimate``, whose first call runs iSAM2's
   back-substitution, then ``jointMarginalCovariance``).
"""

from __future__ import annotations

import argparse
import os
import time

from linesam import bayes_tree_patch

bayes_tree_patch.enable("benchmarks/bench_smoothers.py")  # the path `linesam run` takes

import gtsam
import numpy as np

from linesam.backends import Context, create
from linesam.backends.smoothers import SmootherConfig
from linesam.backends.smoothers import optimize as batch_optimize
from linesam.datasets.arena import ArenaConfig, PathConfig, SonarConfig, make_arena
from linesam.factors.graph import GraphRecord, L, X, build_graph, dead_reckoning_values
from linesam.factors.line_factor import _scan_error
from linesam.factors.solve import LMSettings, levenberg_marquardt

E = lambda i: gtsam.symbol("e", i)  # noqa: E731 - extra variables


def _timed_line_factor(stamps: list[float], z: np.ndarray) -> gtsam.CustomFactor:
    """The scan factor's callback body (one line) that records when it is entered."""
    zz = z.reshape(1, 2)

    def error(this, values, H):
        stamps.append(time.perf_counter())
        p = values.atPose2(X(0))
        ln = values.atVector(L(0)).reshape(1, 2)
        e, Jp, Jl = _scan_error(p.x(), p.y(), p.theta(), ln, zz, 1, H is not None)
        if H is not None:
            H[0], H[1] = Jp, Jl[0]
        return e

    return gtsam.CustomFactor(gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.03]), [X(0), L(0)],
                              error)


def _problem(extra: int, n_factors: int, stamps: list[float]):
    """A pose and a line with priors, ``extra`` other Pose2 variables with priors, then
    ``n_factors`` line factors added last (GTSAM linearises a graph's factors in order, one
    thread: the wheel has no TBB)."""
    unit3 = gtsam.noiseModel.Diagonal.Sigmas([0.1, 0.1, 0.05])
    graph, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    vals.insert(X(0), gtsam.Pose2(0.1, 0.2, 0.3))
    vals.insert(L(0), np.array([5.0, 0.2]))
    graph.add(gtsam.PriorFactorPose2(X(0), gtsam.Pose2(0.0, 0.0, 0.25), unit3))
    graph.add(gtsam.PriorFactorVector(L(0), np.array([5.2, 0.25]),
                                      gtsam.noiseModel.Diagonal.Sigmas([1.0, 1.0])))
    for i in range(extra):
        vals.insert(E(i), gtsam.Pose2(float(i), 0.0, 0.0))
        graph.add(gtsam.PriorFactorPose2(E(i), gtsam.Pose2(float(i) + 0.1, 0.0, 0.0), unit3))
    rng = np.random.default_rng(0)
    factors = [_timed_line_factor(stamps, np.array([4.9, -0.05]) + rng.normal(0, 0.05, 2))
               for _ in range(n_factors)]
    return graph, vals, factors


def _per_callback(stamps: list[float]) -> float:
    """Median time between the entries of consecutive callbacks: the callback itself plus
    whatever GTSAM and pybind11 do between two (e.g. copying the Values)."""
    d = np.diff(np.asarray(stamps))
    return float(np.median(d[d > 0])) if len(d) else float("nan")


def _in_lm(extra: int, n: int, ours: bool) -> tuple[float, int]:
    stamps: list[float] = []
    graph, vals, factors = _problem(extra, n, stamps)
    for f in factors:
        graph.add(f)
    stamps.clear()
    if ours:
        levenberg_marquardt(graph, vals, LMSettings(max_iterations=2))
    else:
        p = gtsam.LevenbergMarquardtParams()
        p.setMaxIterations(2)
        gtsam.LevenbergMarquardtOptimizer(graph, vals, p).optimize()
    return _per_callback(stamps), len(stamps)


def _in_isam2(extra: int, n: int, hold: bool) -> tuple[float, int]:
    """The second ``ISAM2.update`` of a problem: it adds the line factors."""
    stamps: list[float] = []
    graph, vals, factors = _problem(extra, n, stamps)
    isam = gtsam.ISAM2(gtsam.ISAM2Params())
    isam.update(graph, vals)
    held = isam.getLinearizationPoint() if hold else None
    new = gtsam.NonlinearFactorGraph()
    for f in factors:
        new.add(f)
    isam.update(new, gtsam.Values())
    del held
    return _per_callback(stamps), len(stamps)


def callback_costs(sizes=(0, 5000, 20000), n_factors: int = 100) -> None:
    print("\n## Per-callback cost of a line factor inside the optimisers (us per callback)\n")
    print(f"{n_factors} line factors; median time between the entries of consecutive "
          "callbacks (callback + what runs between two), best of 3.\n")
    paths = {
        "gtsam LevenbergMarquardtOptimizer": lambda e: _in_lm(e, n_factors, False),
        "linesam LM (Python-owned Values)": lambda e: _in_lm(e, n_factors, True),
        "ISAM2.update": lambda e: _in_isam2(e, n_factors, False),
        "ISAM2.update, held linearisation point": lambda e: _in_isam2(e, n_factors, True),
    }
    print("| call path | " + " | ".join(f"{s} variables" for s in sizes)
          + f" | ratio {sizes[-1]} / {sizes[0]} |")
    print("|---" * (len(sizes) + 2) + "|")
    for name, fn in paths.items():
        cells = [min(fn(extra)[0] for _ in range(3)) for extra in sizes]
        print(f"| {name} | " + " | ".join(f"{1e6 * c:.1f}" for c in cells)
              + f" | {cells[-1] / cells[0]:.2f} |")


def _arena(poses: int, seed: int = 0, include_arc: bool = True, arc_lines: str = "visible"):
    cfg = ArenaConfig(path=PathConfig(steps=poses, odometry_std=(0.05, 0.05, 2.0)),
                      sonar=SonarConfig(noise_frame="vehicle", arc_lines=arc_lines),
                      include_arc=include_arc)
    return make_arena(cfg, seed)


def _prefix(rec: GraphRecord, m: int) -> GraphRecord:
    """The record of the first ``m`` poses (what the graph held after ``m`` steps): the scans'
    joint covariances, and the circles measured by then with their priors."""
    obs = [o for o in rec.circle_obs if o[0] < m]
    seen = {o[1] for o in obs}
    return GraphRecord(rec.prior, rec.odometry[: m - 1], [h for h in rec.headings if h[0] < m],
                       [sc for sc in rec.scans if sc[0] < m],
                       {j: v for j, v in rec.first_seen.items() if v[0] < m},
                       {k: c for k, c in rec.scan_covs.items() if k < m},
                       circle_priors=[p for p in rec.circle_priors if p[0] in seen],
                       circle_obs=obs)


def _restricted(values, graph):
    """``values`` of the variables of ``graph`` only (a circle found but not yet measured has
    no factor in the prefix)."""
    out = gtsam.Values()
    keys = set(graph.keyVector())
    for key in values.keys():
        if key in keys:
            sym = gtsam.Symbol(key)
            if sym.chr() == ord("x"):
                out.insert(key, values.atPose2(key))
            else:
                out.insert(key, values.atVector(key))
    return out


def arena_scaling(poses: int, batch_marks: set[int]) -> None:
    """One arena run of ``poses`` steps: EKF and full iSAM2 step times (``step`` +
    ``estimate``), then batch solves of the graph as it stood at each mark."""
    sc = _arena(poses)
    ctx = Context(initial_pose=sc.steps[0].true_pose)
    marks = [m for m in (100, 1000, 2000, 5000, 10000, 20000) if m <= poses]
    res, snapshots = {}, {}
    for name in ("ekf", "isam2"):
        est = create(name, {}, ctx)
        times, cpu = np.zeros(poses), np.zeros(poses)
        t_all, c_all = time.perf_counter(), time.process_time()
        for s in sc.steps:
            t0, c0 = time.perf_counter(), time.process_time()
            est.step(s)
            est.estimate()
            times[s.index] = time.perf_counter() - t0
            cpu[s.index] = time.process_time() - c0
            if name == "isam2" and s.index + 1 in batch_marks:
                snapshots[s.index + 1] = est.solver.values()  # outside the step timing
        res[name] = (times, time.perf_counter() - t_all)
        res[f"{name} (CPU)"] = (cpu, time.process_time() - c_all)
    print(f"\n## isam2 (full) vs EKF time per step on one arena run of {poses} poses\n")
    print("Step = `step()` + `estimate()`, mean ms over the 100 steps before each mark; wall "
          "time (`perf_counter`) and this process's CPU time (`process_time`, less sensitive "
          f"to other processes). Load average at the end: {os.getloadavg()[0]:.2f}.\n")
    print("| back-end | " + " | ".join(f"ms/step at {m}" for m in marks) + " | total s |")
    print("|---" * (len(marks) + 2) + "|")
    for name, (times, total) in res.items():
        cells = [f"{1e3 * np.mean(times[max(0, m - 100):m]):.2f}" for m in marks]
        print(f"| {name} | " + " | ".join(cells) + f" | {total:.1f} |")
    for name in ("isam2", "isam2 (CPU)"):
        t = res[name][0]
        if poses >= 1000:
            r = np.mean(t[-100:]) / np.mean(t[900:1000])
            print(f"\n{name}: mean step time at {poses} / at 1000 poses: {r:.2f}x", flush=True)
    print("\n## Batch solve (linesam LM) vs number of poses, same arena run\n")
    print("| poses | factors | from | iterations | stop reason | final error | solve s | "
          "ms per pose |")
    print("|---|---|---|---|---|---|---|---|")
    for m in sorted(snapshots):
        rec = _prefix(est.rec, m)
        graph = build_graph(rec)
        for name, init in (("dead reckoning", dead_reckoning_values(rec, m)),
                           ("iSAM2", _restricted(snapshots[m], graph))):
            _, info = batch_optimize(graph, init, SmootherConfig())
            print(f"| {m} | {graph.size()} | {name} | {info['iterations']} | "
                  f"{info['stop_reason']} | {info['final_error']:.1f} | {info['time_s']:.2f} | "
                  f"{1e3 * info['time_s'] / m:.2f} |", flush=True)


def _per_key_current(solver, timing: dict[str, float]):
    """The previous ``_FullISAM2.current``: per-key estimates (the first one after an update
    runs the back-substitution of the whole Bayes tree) and ``jointMarginalCovariance``."""
    isam = solver.isam

    def current(pose_key, line_keys):
        line_keys = [solver.key(k) for k in line_keys]  # the lines' current copies
        t0 = time.process_time()
        p = isam.calculateEstimatePose2(pose_key)
        t1 = time.process_time()
        P = isam.jointMarginalCovariance(gtsam.KeyVector([pose_key, *line_keys])).fullMatrix()
        lines = (np.stack([isam.calculateEstimateVector(k) for k in line_keys]) if line_keys
                 else np.zeros((0, 2)))
        timing["back-substitution"] += t1 - t0
        timing["joint query"] += time.process_time() - t1
        return np.array([p.x(), p.y(), p.theta()]), lines, P

    return current


def isam2_sections(poses: int, marks: list[int]) -> None:
    """CPU time (``time.process_time``, less sensitive to other processes than wall time) of
    the isam2 step by section, mean over the 100 steps before each mark."""
    sc = _arena(poses)
    ctx = Context(initial_pose=sc.steps[0].true_pose)
    cols = ("step", "update", "update (relinearisation steps)", "back-substitution",
            "joint query", "rest")
    print(f"\n## isam2 step by section (CPU ms), one arena run of {poses} poses\n")
    print("`update` is the mean over the steps without relinearisation check, the next column "
          "over the others (every `relinearize_skip` = 10th update: iSAM2 back-substitutes "
          "the whole tree there to check the deltas).\n")
    print("| path | poses | " + " | ".join(cols) + " |")
    print("|---" * (len(cols) + 2) + "|")
    timing: dict[str, float] = {}
    for path in ("joint Bayes net", "per-key estimates"):
        est = create("isam2", {}, ctx)
        solver = est.solver
        update, current = solver.update, solver.current
        if path != "joint Bayes net":
            current = _per_key_current(solver, timing)

        def timed_update(*a, _u=update):
            t0 = time.process_time()
            _u(*a)
            timing["update"] += time.process_time() - t0

        def timed_current(*a, _c=current, _path=path):
            t0 = time.process_time()
            out = _c(*a)
            if _path == "joint Bayes net":
                timing["joint query"] += time.process_time() - t0
            return out

        solver.update, solver.current = timed_update, timed_current
        rows = np.zeros((poses, 4))
        for s in sc.steps:
            timing.update({"update": 0.0, "back-substitution": 0.0, "joint query": 0.0})
            t0 = time.process_time()
            est.step(s)
            est.estimate()
            rows[s.index] = (time.process_time() - t0, timing["update"],
                             timing["back-substitution"], timing["joint query"])
        relin = (np.arange(poses) + 1) % est.config.relinearize_skip == 0
        for m in marks:
            sl = np.zeros(poses, bool)
            sl[max(0, m - 100):m] = True
            step, upd, back, joint = 1e3 * rows[sl].mean(axis=0)
            cells = (step, 1e3 * rows[sl & ~relin, 1].mean(), 1e3 * rows[sl & relin, 1].mean(),
                     back, joint, step - upd - back - joint)
            print(f"| {path} | {m} | " + " | ".join(f"{c:.2f}" for c in cells) + " |",
                  flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--poses", type=int, default=20000)
    ap.add_argument("--batch-poses", default="1000,5000,20000")
    ap.add_argument("--skip", default="", help="comma-separated: callbacks,arena")
    ap.add_argument("--sections", type=int, default=0,
                    help="poses of the isam2 section profile (0: none)")
    ap.add_argument("--section-marks", default="1000,5000")
    a = ap.parse_args()
    skip = set(a.skip.split(","))
    print("# linesam smoother benchmarks", flush=True)
    print(f"\nBayes-tree destructor: {bayes_tree_patch.status()} (linesam.bayes_tree_patch)",
          flush=True)
    if "callbacks" not in skip:
        callback_costs()
    if "arena" not in skip:
        arena_scaling(a.poses, {int(n) for n in a.batch_poses.split(",")})
    if a.sections:
        isam2_sections(a.sections, [int(m) for m in a.section_marks.split(",")])


if __name__ == "__main__":
    main()
