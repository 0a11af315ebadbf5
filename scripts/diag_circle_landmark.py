"""Diagnostics (read-only, an oracle experiment): is a *circle* landmark for the arena's curved
wall consistent over a long run where line landmarks are not?

A minimal EKF-SLAM on the arena of ``benchmarks/bench_smoothers.py`` with the association taken
from the simulation's truth ids (one landmark per wall; no gates, extents or curvature test),
so that only the landmark model differs:

* ``circle``: the arc is one landmark, its centre ``(cx, cy)`` in the state and its radius known
  (sqrt(74) m); a measurement's predicted line is the circle's tangent at the bearing, from the
  centre, of the measured segment's midpoint (taken to the map frame with the pose), i.e. the
  tangent point moves with what is seen, as the sonar's tangents do;
* ``line``: the arc is one line landmark (every tangent of it associated with one line);
* ``none``: the arc's measurements are not used (four straight walls).

Measurements beyond a 0.999 chi-square gate of their own landmark are skipped (not a
re-association). The update's Jacobians are analytic (:mod:`linesam.geometry.circles` for the
circle, ``h`` for lines); a new landmark's are forward differences. Prints per
seed: the first step from which the heading stays beyond 5 sd for 20 steps, the median and the
share beyond 9 of (err/sd)^2 (ideal 0.45 and 0.27 %), and its mean per 2,000 steps.

    .venv/bin/python scripts/diag_circle_landmark.py circle --steps 10000 --seeds 0,1,2,3,4
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from bench_smoothers import _arena
from linesam.backends.line_ekf import joseph
from linesam.backends.motion import motion
from linesam.geometry.angles import wrap_angle
from linesam.geometry.circles import observe_circle
from linesam.geometry.lines import line_residual
from linesam.geometry.transforms import g, h, transform_point_to_map

ARC_ID, RADIUS = 5, float(np.sqrt(74.0))
GATE = 13.8  # chi-square 0.999, 2 dof


def _innovation(kind: str, x: NDArray, i: int, z: NDArray, mid_v: NDArray
                ) -> tuple[NDArray, NDArray, NDArray]:
    """Innovation ``z - h`` of a measurement against the landmark at ``x[i:i + 2]`` (a line,
    or a circle's centre with the known radius) and the Jacobians of the prediction in the pose
    and in the landmark, the branch aligned to the measurement."""
    if kind == "circle":
        pred = observe_circle(x[:3], np.r_[x[i:i + 2], RADIUS], mid_v)
        Jp, Jl = pred.J_pose, pred.J_circle[:, :2]
    else:
        pred = h(x[:3], x[i:i + 2], signed=True)
        Jp, Jl = pred.J_pose, pred.J_line
    nu, flip = line_residual(z, pred.line)
    sign = np.array([-1.0 if flip else 1.0, 1.0])[:, None]
    return nu, sign * Jp, sign * Jl


def _initial(kind: str, v: NDArray, mid_v: NDArray) -> NDArray:
    """New landmark from ``v = (pose, z)``: a line through ``g``; a circle's centre one radius
    behind the measured tangent point along the measured normal."""
    if kind == "line":
        return g(v[:3], v[3:5]).line
    th = v[4] + v[2]
    return transform_point_to_map(v[:3], mid_v) - RADIUS * np.array([np.cos(th), np.sin(th)])


def _forward_diff(f, kind: str, v: NDArray, rest: tuple, cols, wrap_theta: bool = False,
                  eps: float = 1e-6) -> NDArray:
    """(2, len(cols)) forward-difference Jacobian in ``v`` of the 2-vector ``f(kind, v, *rest)``
    (its angle difference wrapped with ``wrap_theta``)."""
    f0 = f(kind, v, *rest)
    J = np.zeros((2, len(cols)))
    for k, c in enumerate(cols):
        vp = v.copy()
        vp[c] += eps
        d = f(kind, vp, *rest) - f0
        if wrap_theta:
            d[1] = wrap_angle(d[1])
        J[:, k] = d / eps
    return J


def run(mode: str, steps: int, seed: int) -> NDArray:
    """(steps,) normalised squared heading errors of one run."""
    sc = _arena(steps, seed=seed, include_arc=True)
    x = np.array(sc.steps[0].true_pose, float)
    P = np.eye(3) * 1e-9
    slot: dict[int, int] = {}
    out = []
    for st in sc.steps:
        if st.odometry is not None:
            x[:3], F, G = motion(x[:3], st.odometry.delta)
            P[:3, :] = F @ P[:3, :]
            P[:, :3] = P[:, :3] @ F.T
            P[:3, :3] += G @ st.odometry.cov @ G.T
        m = st.measurements
        for i in range(0 if m is None else len(m.z_vehicle)):
            tid, z, R = int(m.truth_id[i]), m.z_vehicle[i], m.R_vehicle[i]
            if tid < 0 or (tid == ARC_ID and mode == "none"):
                continue
            kind = "circle" if tid == ARC_ID and mode == "circle" else "line"
            mid_v = m.segments_vehicle[i].mean(axis=0)
            if tid not in slot:
                v0 = np.concatenate([x[:3], z])
                l0 = _initial(kind, v0, mid_v)
                J = _forward_diff(_initial, kind, v0, (mid_v,), range(5),
                                  wrap_theta=kind == "line")
                n = len(x)
                Pn = np.zeros((n + 2, n + 2))
                Pn[:n, :n] = P
                Pn[n:, :n] = J[:, :3] @ P[:3, :]
                Pn[:n, n:] = Pn[n:, :n].T
                Pn[n:, n:] = J[:, :3] @ P[:3, :3] @ J[:, :3].T + J[:, 3:] @ R @ J[:, 3:].T
                x, P, slot[tid] = np.concatenate([x, l0]), Pn, n
                continue
            j = slot[tid]
            nu, Jp, Jl = _innovation(kind, x, j, z, mid_v)
            H = np.zeros((2, len(x)))
            H[:, :3], H[:, j:j + 2] = Jp, Jl
            S = H @ P @ H.T + R
            if nu @ np.linalg.solve(S, nu) > GATE:
                continue
            PHt = P @ H.T
            K = PHt @ np.linalg.inv(S)
            x = x + K @ nu
            x[2] = wrap_angle(x[2])
            P = joseph(P, K, H, PHt, R)
        out.append(wrap_angle(x[2] - st.true_pose[2]) ** 2 / P[2, 2])
    return np.array(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("mode", choices=["circle", "line", "none"])
    ap.add_argument("--steps", type=int, default=10000)
    ap.add_argument("--seeds", default="0,1,2,3,4")
    a = ap.parse_args()
    for seed in (int(s) for s in a.seeds.split(",")):
        z2 = run(a.mode, a.steps, seed)
        bad = np.nonzero([(z2[i:i + 20] > 25).all() for i in range(len(z2) - 20)])[0]
        w = " ".join(f"{z2[k:k + 2000].mean():.2f}" for k in range(40, len(z2), 2000))
        print(f"{a.mode}, seed {seed}, {a.steps} steps: fails at "
              f"{int(bad[0]) if bad.size else 'never'}; median (err/sd)^2 "
              f"{np.median(z2[40:]):.2f}, beyond 9 {np.mean(z2[40:] > 9):.4f}; mean per 2,000 "
              f"steps {w}", flush=True)


if __name__ == "__main__":
    main()
