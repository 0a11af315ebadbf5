"""Diagnostics (uses the truth): how much can pointing the sonar lower the ATE in a scenario?

Two oracle pointers, neither a registered policy (they read the simulator's true path and the
true walls, so they are only ever run here):

* ``oracle``: a receding-horizon D-optimal look-ahead like ``plan`` but with the TRUE future
  poses (the simulator's path over the next ``horizon`` steps), the TRUE walls (which walls a
  noise-free ping at each candidate pan would detect: :func:`linesam.datasets.arena.observe`
  with no noise and ``p_detect = 1``) and the EKF's FULL joint covariance (pose, lines and
  their cross-covariances; a wall not yet in the state is added with a broad prior). The
  objective (:func:`oracle_gains`) is the sum over the horizon of the pose marginal's entropy
  reduction [nats], plus ``map_weight`` times the lines' (the visible walls' in the state and
  the new ones');
* ``clairvoyant``: at each step, every reachable pan (one pan-rate step left, none, right) is
  tried on copies of the simulator and the EKF, and the one whose estimate after the step is
  nearest the true position is taken: it knows the noise of the coming ping, so its ATE is a
  loose lower bound (optimistic) on what any pointing can do one step at a time;
* ``joint_truepose``: the registered ``joint`` policy with the true future motion in its
  look-ahead (from its own estimated pose), to separate what the pose prediction costs;
* ``joint_odometry`` / ``joint_plan``: ``joint`` with ``[attention] motion`` forced to
  "odometry" (the coming odometry repeated) or "plan" (the simulator's commanded motion,
  :meth:`linesam.datasets.arena.ArenaSimulator.planned_motion`, which on the arena is the true
  relative motion, so ``joint_plan`` should match ``joint_truepose``);
* a ``_noprior`` suffix on any joint variant (e.g. ``joint_plan_noprior``): the same with the
  look-ahead's prior NOT predicted through the coming step's motion noise
  (:func:`linesam.attention.joint.predict_prior` replaced by the identity), to measure what that
  prediction changes.

Per policy (the registered ones named in ``--policies`` and the oracles) the script prints the
median ATE and its ratio to the sweep's, walls found, the share of steps with no line measured,
the mean change of the position error [m] over steps with and without a line measured, the
re-observations per wall (steps in which each true wall was measured) and the first detection
step of each wall (the first step it was measured).

    PYTHONPATH=src python scripts/diag_attention_ceiling.py --config docs/attention-narrow.toml \\
        --seeds 100000-100019 --policies sweep,plan --oracles oracle,clairvoyant
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time

import numpy as np
from numpy.typing import NDArray

from linesam.attention import Decision, Policy, create_policy
from linesam.attention.joint import JointPlanningPolicy
from linesam.attention.planning import candidate_targets, pan_sequences, reach_steps
from linesam.backends import Context, create
from linesam.backends.motion import motion
from linesam.config import parse_seeds
from linesam.datasets.arena import ArenaSimulator, SonarConfig, observe
from linesam.evaluation.attention import AttentionExperiment, run_closed_loop, score_run
from linesam.geometry.angles import wrap_angle
from linesam.geometry.transforms import between, compose, h
from linesam.steps import GroundTruth, Scenario

#: the prior of a wall not yet in the state [m^2, rad^2] (the arena's size)
NEW_LINE_PRIOR = np.diag([25.0, 1.0])


def visible_lines(truth: GroundTruth, pose: NDArray, sonar: SonarConfig, pan: float
                  ) -> NDArray[np.float64]:
    """The true map-frame lines (K, 2) a noise-free ping at ``pose`` (map frame) with ``pan``
    [rad] would measure (every piece the simulator's detection rule accepts)."""
    cfg = dataclasses.replace(sonar, noise_std=(0.0, 0.0), p_detect=1.0, clutter_rate=0.0,
                              noise_frame="map")
    m = observe(truth, np.asarray(pose, float), cfg, cfg.view(pan), np.random.default_rng(0))
    return np.asarray(m.z_map, float).reshape(-1, 2)


def _match(lines_state: NDArray, line: NDArray, gate: tuple[float, float] = (1.0, 0.3)
           ) -> int:
    """Index of the state line (signed chart, (K, 2)) nearest the map line ``line``
    (normal form) within ``gate`` (rho [m], theta [rad]), or -1."""
    if len(lines_state) == 0:
        return -1
    r, t = lines_state[:, 0], lines_state[:, 1]
    flip = r < 0
    r, t = np.where(flip, -r, r), wrap_angle(np.where(flip, t + np.pi, t))
    dr, dt = np.abs(r - line[0]), np.abs(wrap_angle(t - line[1]))
    ok = (dr < gate[0]) & (dt < gate[1])
    if not np.any(ok):
        return -1
    return int(np.argmin(np.where(ok, dr / gate[0] + dt / gate[1], np.inf)))


def oracle_gains(P_full: NDArray, lines_state: NDArray, poses: NDArray, Q: NDArray,
                 seqs: NDArray, seen, R: NDArray, map_weight: float = 0.0
                 ) -> NDArray[np.float64]:
    """Expected entropy reduction [nats] of each pan sequence ``seqs`` (T, H).

    ``P_full`` (3 + 2K) the joint covariance (pose first, then the K state lines in the
    signed chart ``lines_state`` (K, 2)); ``poses`` (H, 3) the true poses of the coming
    pings (map frame); ``Q`` the odometry covariance per step (vehicle frame); ``seen(j,
    pan)`` -> the true map lines (M, 2) visible at step ``j`` with ``pan``; ``R`` the line
    noise. Per sequence, the covariance is propagated (motion Jacobians at the true poses)
    and updated with every visible line, as the EKF would (a visible line without a state
    match is added with :data:`NEW_LINE_PRIOR`); the score is the sum over the steps of
    ``0.5 (log det Pn_pose - log det P_pose)`` (``Pn``: the same horizon without a ping)
    plus ``map_weight`` times the same of the updated lines' 2x2 blocks (each against its
    covariance before the sequence)."""
    T, H = seqs.shape
    out = np.zeros(T)
    Pn, ldn = P_full[:3, :3].copy(), []
    for j in range(H):
        if j > 0:
            _, F, G = motion(poses[j - 1], between(poses[j - 1], poses[j]))
            Pn = F @ Pn @ F.T + G @ Q @ G.T
        ldn.append(np.linalg.slogdet(Pn)[1])
    for t in range(T):
        P = P_full.copy()
        L = lines_state.copy()
        ld_lines0: dict[int, float] = {}
        for j in range(H):
            if j > 0:
                _, F, G = motion(poses[j - 1], between(poses[j - 1], poses[j]))
                P[:3, :] = F @ P[:3, :]
                P[:, :3] = P[:, :3] @ F.T
                P[:3, :3] += G @ Q @ G.T
            for line in seen(j, float(seqs[t, j])):
                i = _match(L, line)
                if i < 0:  # a new wall: augment the state (no cross-covariance yet)
                    n = P.shape[0]
                    P2 = np.zeros((n + 2, n + 2))
                    P2[:n, :n] = P
                    P2[n:, n:] = NEW_LINE_PRIOR
                    P, L, i = P2, np.vstack([L, line]), len(L)
                    ld_lines0[i] = float(np.linalg.slogdet(NEW_LINE_PRIOR)[1])
                k = 3 + 2 * i
                ld_lines0.setdefault(i, float(np.linalg.slogdet(P[k:k + 2, k:k + 2])[1]))
                tr = h(poses[j], L[i], signed=True)
                Hm = np.zeros((2, P.shape[0]))
                Hm[:, :3] = tr.J_pose
                Hm[:, k:k + 2] = tr.J_line
                PHt = P @ Hm.T
                S = Hm @ PHt + R
                P = P - PHt @ np.linalg.solve(S, PHt.T)
                P = 0.5 * (P + P.T)
            out[t] += 0.5 * (ldn[j] - np.linalg.slogdet(P[:3, :3])[1])
        if map_weight > 0:
            for i, l0 in ld_lines0.items():
                k = 3 + 2 * i
                out[t] += map_weight * 0.5 * (l0 - np.linalg.slogdet(P[k:k + 2, k:k + 2])[1])
    return out


class OraclePolicy(Policy):
    """Points with the truth (module docstring): needs the simulator and the EKF back-end."""

    name = "oracle"
    attentive = True

    def __init__(self, *a, sim: ArenaSimulator, backend, horizon: int = 0,
                 map_weight: float = 0.0, **kw) -> None:
        super().__init__(*a, **kw)
        self.sim, self.backend = sim, backend
        self.horizon = horizon or reach_steps(self.limits)
        self.map_weight = map_weight

    def _decide(self, pose: NDArray) -> Decision:
        sim = self.sim
        k = sim.k
        H = min(self.horizon, len(sim.poses) - k)
        poses = sim.poses[k:k + H]
        seqs = pan_sequences(self.limits, self.pan, candidate_targets(self.limits), H)
        cache: dict[tuple[int, float], NDArray] = {}

        def seen(j: int, pan: float) -> NDArray:
            key = (j, round(pan, 6))
            if key not in cache:
                cache[key] = visible_lines(sim.truth, poses[j], sim.cfg.sonar, pan)
            return cache[key]

        odo = sim.odometry
        Q = np.zeros((3, 3)) if odo is None else np.asarray(odo.cov, float)
        f = self.backend.filter
        # the EKF's state after the last step, predicted to the coming ping's true pose
        P = f.P.copy()
        if k > 0:
            _, F, G = motion(sim.poses[k - 1], between(sim.poses[k - 1], sim.poses[k]))
            P[:3, :] = F @ P[:3, :]
            P[:, :3] = P[:, :3] @ F.T
            P[:3, :3] += G @ Q @ G.T
        lines = f.x[3:].reshape(-1, 2)
        gains = oracle_gains(P, lines, poses, Q, seqs, seen, self.meas_cov, self.map_weight)
        best = int(np.argmax(gains))
        if gains[best] <= 0:  # nothing visible anywhere within the horizon: keep sweeping
            return Decision(float(wrap_angle(self.pan + min(self.limits.fov,
                                                             self.limits.pan_rate))),
                            "scan", pose)
        return Decision(float(seqs[best, 0]), "oracle", pose)


class ClairvoyantPolicy(Policy):
    """Tries each reachable pan on copies of the simulator and the EKF (module docstring)."""

    name = "clairvoyant"
    attentive = True

    def __init__(self, *a, sim: ArenaSimulator, backend, **kw) -> None:
        super().__init__(*a, **kw)
        self.sim, self.backend = sim, backend

    def _decide(self, pose: NDArray) -> Decision:
        r = self.limits.pan_rate
        best, best_err = self.pan, np.inf
        for d in (-r, 0.0, r):
            pan = float(wrap_angle(self.pan + d))
            sim, be = copy.deepcopy(self.sim), copy.deepcopy(self.backend)
            step = sim.step(pan)
            be.step(step)
            err = float(np.hypot(*(be.filter.x[:2] - step.true_pose[:2])))
            if err < best_err:
                best, best_err = pan, err
        return Decision(best, "clairvoyant", pose)


class JointTruePoses(JointPlanningPolicy):
    """``joint`` with the true future poses in its look-ahead (what the pose prediction
    costs it: the vehicle does not repeat its odometry, e.g. at the end of a leg)."""

    name = "joint_truepose"

    def __init__(self, *a, sim: ArenaSimulator, **kw) -> None:
        super().__init__(*a, **kw)
        self.cfg = a[0].for_policy("joint")  # joint's own defaults
        self.sim = sim

    def horizon_poses(self, pose: NDArray, H: int):
        sim = self.sim
        k = sim.k
        true = sim.poses[k:k + H]
        # the estimate's error at the first ping carried along the true motion
        poses = np.array([compose(pose, between(true[0], t)) for t in true])
        if len(poses) < H:
            poses = np.vstack([poses, np.repeat(poses[-1:], H - len(poses), axis=0)])
        Q = np.zeros((3, 3)) if sim.odometry is None else np.asarray(sim.odometry.cov, float)
        F = np.broadcast_to(np.eye(3), (H, 3, 3)).copy()
        GQG = np.zeros((H, 3, 3))
        for j in range(1, H):
            _, F[j], G = motion(poses[j - 1], between(poses[j - 1], poses[j]))
            GQG[j] = G @ Q @ G.T
        return poses, F, GQG


def run_one(exp: AttentionExperiment, policy: str, seed: int, map_weight: float = 0.0):
    """One closed loop of a registered policy or an oracle on ``seed``: (run, scenario)."""
    if policy.endswith("_noprior"):
        from unittest import mock
        with mock.patch("linesam.attention.joint.predict_prior", lambda P, base, odo: P):
            run, scen = run_one(exp, policy.removesuffix("_noprior"), seed, map_weight)
        return run, Scenario(f"arena/{policy}", scen.steps, scen.truth, scen.metadata)
    arena = exp.arena
    sim = ArenaSimulator(arena, np.random.SeedSequence(seed))
    ctx = Context(clutter_density=float(sim.metadata()["clutter_density"]),
                  initial_pose=np.asarray(sim.poses[0], float).copy())
    est = create(exp.backend, exp.experiment.backends.get(exp.backend, {}), ctx)
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0xA77E]))
    args = (exp.attention, exp.limits(), arena.sonar.noise_cov, ctx.initial_pose, rng)
    if policy == "oracle":
        pol = OraclePolicy(*args, sim=sim, backend=est, map_weight=map_weight)
    elif policy == "joint_truepose":
        pol = JointTruePoses(*args, sim=sim)
    elif policy in ("joint_odometry", "joint_plan"):
        att = dataclasses.replace(exp.attention, motion=policy.split("_")[1])
        pol = create_policy("joint", att, *args[1:])
    elif policy == "clairvoyant":
        pol = ClairvoyantPolicy(*args, sim=sim, backend=est)
    else:
        pol = create_policy(policy, *args)
    run = run_closed_loop(sim, est, pol)
    return run, Scenario(f"arena/{policy}", run.steps, sim.truth, sim.metadata())


def limits_of_run(run, n_walls: int) -> dict:
    """What limits the ATE in one run: no-measurement steps, error growth, re-observations,
    first detections (module docstring)."""
    steps = run.steps
    est = np.array([e.pose[:2] for e in run.estimates])
    true = np.array([s.true_pose[:2] for s in steps])
    err = np.hypot(*(est - true).T)
    measured = np.array([bool(np.any(s.measurements.truth_id >= 0)) for s in steps])
    derr = np.diff(err)
    counts = np.zeros(n_walls, int)
    first = np.full(n_walls, -1)
    for s in steps:
        for w in set(int(i) for i in s.measurements.truth_id if i >= 0):
            counts[w - 1] += 1
            if first[w - 1] < 0:
                first[w - 1] = s.index
    walls_per_step = np.array([len({int(i) for i in s.measurements.truth_id if i >= 0})
                               for s in steps])
    return {"no_meas_share": float(np.mean(~measured)),
            "two_walls_share": float(np.mean(walls_per_step >= 2)),
            "derr_meas": float(np.mean(derr[measured[1:]])) if np.any(measured[1:]) else np.nan,
            "derr_none": float(np.mean(derr[~measured[1:]])) if np.any(~measured[1:])
            else np.nan,
            "reobs": counts.tolist(), "first": first.tolist()}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--config", default="docs/attention-narrow.toml")
    ap.add_argument("--seeds", default="100000-100019")
    ap.add_argument("--policies", default="sweep,plan")
    ap.add_argument("--oracles", default="oracle,clairvoyant")
    ap.add_argument("--map-weight", type=float, default=0.0)
    ap.add_argument("--json", default=None, help="write the per-seed rows here")
    a = ap.parse_args(argv)
    exp = AttentionExperiment.load(a.config)
    seeds = parse_seeds(a.seeds)
    names = [p for p in (a.policies + "," + a.oracles).split(",") if p]
    rows: dict[str, list[dict]] = {p: [] for p in names}
    cpu: dict[str, float] = {p: 0.0 for p in names}
    for seed in seeds:
        for p in names:
            t0 = time.process_time()
            run, scen = run_one(exp, p, seed, a.map_weight)
            sc = score_run(exp, run, scen)
            n_walls = len(scen.truth.landmarks)
            rows[p].append({"seed": seed, "ate_m": sc["ate_m"], "walls": sc["walls_found"],
                            **limits_of_run(run, n_walls)})
            cpu[p] += time.process_time() - t0
    sweep = np.median([r["ate_m"] for r in rows["sweep"]]) if "sweep" in rows else np.nan
    print(f"config {a.config}, seeds {a.seeds} ({len(seeds)}), map_weight {a.map_weight}")
    print(f"{'policy':12s} {'medATE':>7s} {'/sweep':>6s} {'walls':>5s} {'noMeas':>6s} "
          f"{'2walls':>6s} {'dErr+m':>7s} {'dErr-m':>7s}  reobs/wall  first-detection/wall "
          f"(medians)  cpu[s]")
    for p in names:
        r = rows[p]
        med = float(np.median([x["ate_m"] for x in r]))
        reobs = np.median([x["reobs"] for x in r], axis=0)
        first = np.array([x["first"] for x in r], float)
        first[first < 0] = np.nan
        fd = [float(np.nanmedian(c)) if np.any(np.isfinite(c)) else np.nan for c in first.T]
        print(f"{p:12s} {med:7.3f} {med / sweep:6.2f} "
              f"{np.mean([x['walls'] for x in r]):5.2f} "
              f"{np.mean([x['no_meas_share'] for x in r]):6.2f} "
              f"{np.mean([x['two_walls_share'] for x in r]):6.2f} "
              f"{np.nanmean([x['derr_meas'] for x in r]):+7.3f} "
              f"{np.nanmean([x['derr_none'] for x in r]):+7.3f}  "
              f"{reobs.tolist()}  {fd}  {cpu[p]:.0f}")
    if "sweep" in rows:
        from scipy.stats import wilcoxon
        base = np.array([x["ate_m"] for x in rows["sweep"]])
        for p in names:
            if p == "sweep":
                continue
            v = np.array([x["ate_m"] for x in rows[p]])
            if np.any(v != base):
                print(f"  {p} vs sweep: Wilcoxon p = {wilcoxon(v, base).pvalue:.4f}, "
                      f"wins {int(np.sum(v < base))}/{len(v)}")
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(rows, fh)


if __name__ == "__main__":
    main()
