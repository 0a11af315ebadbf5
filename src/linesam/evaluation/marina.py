"""``linesam marina``: the whole marina pipeline and its evaluation against DGPS.

With ``[marina] motion_correction = "estimate"`` each pose-estimating back-end runs in the loop
of its own front-end pass (beams placed from its estimate) and its in-loop estimates are scored
on the stream it produced; by default every back-end sees the same dead-reckoning-corrected stream.

Trajectory errors are against the DGPS positions at the step times: *raw* (in the map frame,
every back-end starts at the first DGPS fix with the MTi heading) and *aligned* (after the
least-squares SE(2) alignment of the estimate onto DGPS, Umeyama without scale): both are
reported and labelled. Relative error per 10 m: for every step, the error of the displacement
to the first step at least 10 m further along the DGPS track, as a percentage of the true
displacement. Real-time factor: mission seconds / processing seconds (the front-end's, and
each back-end's on top of it).
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from tqdm import tqdm

from linesam import source_digest
from linesam.backends import config_class, create, pose_backends
from linesam.config import ConfigSection, load_toml
from linesam.datasets.marina.logs import PREFIX, load_logs, window_logs
from linesam.datasets.marina.scenario import (
    FrontEndStats,
    MarinaConfig,
    build_scenario,
    marina_scenario,
    marina_steps,
    mission_span,
    mission_window,
)
from linesam.datasets.marina.sonar_sim import SonarSimConfig, write_is_log
from linesam.datasets.marina.synthetic import mission_label
from linesam.datasets.marina.walls import load_walls
from linesam.errors import ConfigError, InputError
from linesam.evaluation.experiment import (
    ConditionRun,
    ExperimentConfig,
    context_of,
    is_timing_key,
    run_condition,
    score_backend,
)
from linesam.evaluation.runner import progress_observer, run_backend
from linesam.io import ensure_writable_dir, note_created
from linesam.metrics import trajectory as T
from linesam.metrics.maps import EvaluationConfig

#: back-end settings for the marina, under any ``[backends.NAME]`` of the run's TOML, chosen
#: in-sample on simulated sonar seeds 0-3 (linesam.evaluation.seed_roles). phd: the
#: walls are static (no survival decay between the sparse looks of a scanning sonar) and the
#: nominal detection probability is the voting front-end's: a wall seen over a whole head turn
#: is extracted in 50-85 % of the turns (measured against the synthetic walls), and the PHD
#: needs p_D below that rate (found: 37 of 48 walls at 0.3, 34 at 0.4, 33 at 0.5, 14 at 0.8).
#: submap: map joining by individual compatibility (GNN), not the arena's JCBB. Simulated sonar
#: seeds 0-3, aligned ATE with JCBB 2.67 / 3.58 / 4.71 / 2.35 m against GNN 2.07 / 2.83 / 2.48 /
#: 2.31 m (dead reckoning 3.06 m). Why is not known. Measured on seed 0, with the other method
#: applied to the same states at each join: JCBB's pose after a join is as close to DGPS as
#: GNN's (mean 3.05 against 3.08 m). Of the pairings whose lines could be labelled with a
#: synthetic wall, 96 of 97 are right with JCBB and 95 of 97 with GNN. Most joins where the two
#: differ choose between two duplicates of one wall. JCBB never hit its evaluation budget.
#: Also without the curvature model error (``curvature_inflation`` -1; the curvature test
#: stays on): with it the sub-map filter's aligned ATE was 3.06 m (raw 5.11 m, 15 walls found),
#: without it 2.07 m (raw 2.65 m), the same as with the curvature test off; the other
#: back-ends gain from it here (aligned ATE ekf 1.60 -> 1.47, isam2 / batch 1.58 -> 1.44 m).
#: Not its keep-apart rule in the joins: with that rule off and the model error on, still
#: 3.06 m; so the model error inside the local maps' EKF updates is what hurts here.
MARINA_BACKEND_DEFAULTS: dict[str, dict] = {
    "phd": {"p_detect": 0.3, "p_survival": 1.0},
    # rbphd's maps are phd's (per particle): phd's survival and p_D (with its defaults, p_D
    # 0.99 and survival 0.97, it found 1 wall on sonar seed 1000, aligned ATE 3.74 m vs dr's
    # 3.06). Half phd's p_D, 0.15, was better on tuning sonar seeds 100000 and 100001
    # (scripts/diag_rbphd_marina_walls.py; walls / ghosts / aligned ATE at 0.3 -> 0.15:
    # 13 / 27 / 3.00 m -> 17 / 30 / 2.09 m and 11 / 29 / 2.54 m -> 24 / 22 / 1.76 m) but worse
    # on evaluation seed 1000 (18 / 20 / 1.95 m, mean NEES 17.4 -> 18 / 32 / 2.35 m, 23.5; the
    # kf with its poses: 33 -> 19 walls), and issue 25 lets no marina default get worse: it is
    # not the default (set ``[backends.rbphd] p_detect = 0.15`` to use it). Per-particle
    # occlusion (rbphd's ``occlusion``) made it worse on seed 100000: 11 walls, 6.33 m.
    "rbphd": {"p_detect": 0.3, "p_survival": 1.0},
    "submap": {"join_method": "gnn", "association": {"curvature_inflation": -1.0}}}
#: the thesis's constant-p_D GM-PHD, run beside ``phd`` for comparison (same settings)
PHD_CONSTANT = "phd_const_pd"


@dataclass(frozen=True)
class MarinaRunConfig(ConfigSection):
    marina: MarinaConfig = field(default_factory=MarinaConfig)
    sonar_sim: SonarSimConfig = field(default_factory=SonarSimConfig)
    evaluation: EvaluationConfig = field(
        default_factory=lambda: EvaluationConfig(local_dh=True))
    backends: dict = field(default_factory=lambda: {k: dict(v) for k, v in
                                                    MARINA_BACKEND_DEFAULTS.items()})

    @classmethod
    def load(cls, path: str | None) -> MarinaRunConfig:
        data = load_toml(path) if path else {}
        backends = data.pop("backends", {})
        if not isinstance(backends, dict):
            raise ConfigError("backends must be a table of back-end tables")
        backends = {**{k: dict(v) for k, v in MARINA_BACKEND_DEFAULTS.items()}, **backends}
        for name, sec in MARINA_BACKEND_DEFAULTS.items():
            if isinstance(backends[name], dict):  # the run's keys over the defaults, per table
                backends[name] = {**sec, **{
                    k: {**sec[k], **v} if isinstance(v, dict) and isinstance(sec.get(k), dict)
                    else v for k, v in backends[name].items()}}
        for name, sec in backends.items():
            config_class(name).from_mapping(sec, f"backends.{name}")
        if isinstance(data.setdefault("evaluation", {}), dict):  # else from_mapping says so
            data["evaluation"].setdefault("local_dh", True)
        base = cls.from_mapping(data, "")
        return dataclasses.replace(base, backends=backends)


def trajectory_scores(est: NDArray, ref: NDArray) -> dict[str, float]:
    """Raw and SE(2)-aligned position ATE of ``est`` (N, 2) against ``ref`` (N, 2) [m]."""
    aligned, rot, _ = T.se2_align(est, ref)
    return {"ate_raw_m": T.position_rmse(est, ref),
            "final_err_raw_m": float(np.hypot(*(est[-1] - ref[-1]))),
            "ate_aligned_m": T.position_rmse(aligned, ref),
            "alignment_rotation_deg": float(np.rad2deg(rot)),
            "error_per_10m_pct": T.error_per_10m(est, ref)}


@dataclass
class MarinaEvaluation:
    """What a marina run produced: the results document, the scored runs (for figures), the
    front-end's statistics and the wall map of a simulated sonar (``None`` for real data)."""

    result: dict[str, Any]
    run: ConditionRun
    front_end: FrontEndStats
    walls: NDArray | None


def is_simulated_log(path: Path) -> bool:
    """Whether the ``_IS.log`` at ``path`` was written by linesam's sonar simulator (its
    header says so in its first lines)."""
    try:
        with path.open("rb") as fh:
            head = fh.read(512)
    except OSError:
        return False
    return b"SYNTHETIC sonar log written by linesam" in head


def evaluate_marina(data: Path | None, nav: Path, simulate: bool, backends: list[str],
                    out: Path, cfg: MarinaRunConfig, quiet: bool = False,
                    max_steps: int | None = None, window: str | None = None,
                    window_label: str = "--window") -> MarinaEvaluation:
    """Run the front-end and ``backends`` on the marina and score them against DGPS; a
    simulated sonar log is written into ``out`` (recorded as created by the run, so
    :func:`linesam.io.output_run` removes it if the run fails; a sonar log there that
    linesam did not simulate is never overwritten: an :class:`InputError`).

    With ``window`` (:func:`~linesam.datasets.marina.scenario.parse_window`: first-half,
    second-half or T0:T1 mission seconds) every log is cut to that time window first
    (:func:`~linesam.datasets.marina.logs.window_logs`, in the whole mission's map frame): the
    sonar is simulated at the window's beam times only, dead reckoning and every back-end start
    at the DGPS position at the start of the span the window's logs cover, and every metric is
    computed over the window's steps; ``window_label`` names the setting in errors."""
    out = ensure_writable_dir(out)
    logs = load_logs(data if data is not None else nav)
    mcfg = cfg.marina if max_steps is None else dataclasses.replace(cfg.marina,
                                                                   max_steps=max_steps)
    cut = None
    if window:  # every log cut to the window: simulation, steps and metrics inside it
        n0 = mission_span(logs)[0]
        t0, t1 = mission_window(logs, window, window_label)
        logs = window_logs(logs, t0, t1)
        cut = {"spec": window, "mission_s": [t0 - n0, t1 - n0], "unix_s": [t0, t1]}
    walls = None
    if simulate:
        walls = load_walls()
        is_path = out / f"{PREFIX}IS.log"
        if is_path.exists() and not is_simulated_log(is_path):
            raise InputError(f"{is_path}: a sonar log that linesam did not simulate is in the "
                             "output folder; --simulate-sonar would overwrite it (give "
                             "another --out)")
        if not is_path.exists():
            note_created(is_path)  # removed again if the run fails
        with tqdm(total=len(logs.is_timestamps), desc="simulating sonar", unit="beam",
                  disable=quiet) as bar:
            write_is_log(logs, walls, is_path, mcfg.reference_mounting(), cfg.sonar_sim,
                         progress=bar)
    else:
        is_path = logs.is_path
        if not is_path.exists():
            raise InputError(f"{is_path}: the sonar log is not in {logs.folder} (use "
                             "--simulate-sonar to run on a simulated one)")
    n_beams = len(logs.is_timestamps) if logs.is_timestamps is not None else None
    with tqdm(total=n_beams, desc="front-end", unit="beam", disable=quiet) as bar:
        scen, fe = build_scenario(logs, is_path, mcfg, walls, keep_scans=(40,), progress=bar)
    if len(scen.steps) < 2:
        raise InputError(f"{is_path}: fewer than two steps overlap the navigation logs")
    exp = ExperimentConfig(evaluation=cfg.evaluation, backends=cfg.backends)
    mission_s = scen.steps[-1].time - scen.steps[0].time
    in_loop = []
    if mcfg.motion_correction == "estimate":  # pose back-ends get their own measurement stream
        in_loop = [b for b in backends if b in pose_backends()]
    runs = len(backends) + ("phd" in backends)  # the constant-p_D GM-PHD beside phd
    with tqdm(total=runs * len(scen.steps), desc="back-ends", unit="step",
              disable=quiet) as bar:
        run = run_condition(scen, [b for b in backends if b not in in_loop], exp, bar)
        for b in in_loop:  # scored on the stream it produced, from its in-loop estimates
            est = create(b, cfg.backends.get(b, {}), context_of(scen))
            trace = run_backend(est, marina_steps(logs, is_path, mcfg, FrontEndStats()),
                                progress_observer(bar))
            scen_b = marina_scenario(logs, mcfg, trace.steps, walls)
            run.backends[b] = score_backend(b, scen_b, trace, exp)
        if "phd" in backends:  # the thesis's constant p_D beside the field-of-view-aware one
            est = create("phd", {**cfg.backends.get("phd", {}), "fov_aware": False},
                         context_of(scen))
            trace = run_backend(est, scen.steps, progress_observer(bar))
            run.backends[PHD_CONSTANT] = score_backend(PHD_CONSTANT, scen, trace, exp)
    ref = np.array([s.true_pose[:2] for s in scen.steps])
    config = {"marina": mcfg.to_dict(), "sonar_sim": cfg.sonar_sim.to_dict(),
              "evaluation": cfg.evaluation.to_dict(), "backends": cfg.backends}
    result: dict[str, Any] = {
        "dataset": "marina", "sonar": "simulated (SYNTHETIC walls)" if simulate else "recorded",
        "navigation": mission_label(logs.folder),  # "recorded", or a SYNTHETIC mission
        "log_lines": {**logs.counts(), "IS": {"data": fe.counts.data,
                                              "comments": fe.counts.comments,
                                              "blank": fe.counts.blank}},
        "steps": len(scen.steps), "mission_s": mission_s, "window": cut,
        "front_end": {"beams": fe.beams, "returns": fe.returns, "lines": fe.lines,
                      "seconds": fe.seconds, "beams_per_s": fe.beams / max(fe.seconds, 1e-9),
                      "real_time_factor": mission_s / max(fe.seconds, 1e-9)},
        "config": config,
        "config_digest": hashlib.sha256(json.dumps(
            {"config": config, "backends": backends, "linesam_sources": source_digest(),
             **({"window": window} if window else {})},
            sort_keys=True,
            default=str).encode()).hexdigest()[:16],
        "backends": {},
    }
    for name, br in run.backends.items():
        s = dict(br.summary)
        proc = sum(r["time_s"] for r in br.steps)
        s["processing_s"] = proc
        s["real_time_factor"] = mission_s / max(proc, 1e-9)
        if br.estimates[-1].pose is not None:
            est = np.array([e.pose[:2] for e in br.estimates])
            s.update({f"online_{k}": v for k, v in trajectory_scores(est, ref).items()})
            if br.result is not None and br.result.smoothed_trajectory is not None:
                s.update({f"final_{k}": v for k, v in
                          trajectory_scores(br.result.smoothed_trajectory[:, :2], ref).items()})
        result["backends"][name] = {"summary": s, "steps": br.steps}
    return MarinaEvaluation(result, run, fe, walls)


#: marina summary keys that hold (or derive from) wall-clock time
_MARINA_TIMING = ("processing_s", "real_time_factor")


def results_document(result: dict[str, Any]) -> dict[str, Any]:
    """The marina ``results.json``: ``result`` with every wall-clock number (front-end seconds
    and rates, back-end step times, processing seconds, real-time factors) moved into one
    top-level ``timing`` block, last, so that two runs of one configuration agree byte for
    byte without it."""
    doc = copy.deepcopy(result)
    fe = doc["front_end"]
    timing: dict[str, Any] = {"front_end": {k: fe.pop(k) for k in
                                            ("seconds", "beams_per_s", "real_time_factor")},
                              "backends": {}}
    for name, d in doc["backends"].items():
        s = d["summary"]
        keys = [k for k in s if is_timing_key(k) or k in _MARINA_TIMING]
        timing["backends"][name] = {
            "summary": {k: s.pop(k) for k in keys},
            "step_time_s": [row.pop("time_s") for row in d["steps"] if "time_s" in row]}
    doc["timing"] = timing
    return doc


def with_marina_timing(doc: dict[str, Any]) -> dict[str, Any]:
    """The inverse of :func:`results_document`: the ``timing`` block merged back."""
    out = copy.deepcopy(doc)
    timing = out.pop("timing", None)
    if timing is None:
        return out
    out["front_end"].update(timing["front_end"])
    for name, t in timing["backends"].items():
        d = out["backends"][name]
        d["summary"].update(t["summary"])
        for row, dt in zip(d["steps"], t["step_time_s"], strict=False):
            row["time_s"] = dt
    return out


def estimate_mounting(data: Path) -> dict[str, Any]:
    """The compass offset and DVL mounting fitted to the navigation logs in ``data``."""
    from linesam.datasets.marina.navigation import estimate_mounting as fit

    return fit(load_logs(data))


def wall_map(nav: Path) -> tuple[NDArray, NDArray, dict[str, Any]]:
    """The synthetic wall map generated from the DGPS track of the logs in ``nav``: the walls
    ``(W, 2, 2)``, the track ``(N, 2)`` and the JSON document to ship; raises
    :class:`InputError` if the generated map fails its own geometry check."""
    from linesam.datasets.marina.navigation import dgps_ground_truth
    from linesam.datasets.marina.walls import (
        WallMapConfig,
        generate_walls,
        wall_geometry_problems,
        walls_document,
    )

    gt = dgps_ground_truth(load_logs(nav))
    cfg = WallMapConfig()
    walls = generate_walls(gt.xy, cfg)
    bad = wall_geometry_problems(walls, gt.xy, min(cfg.clearance_m / 2, cfg.pier_clearance_m))
    if bad:
        raise InputError(f"{nav}: the generated wall map is not plausible: {bad[0]}")
    return walls, gt.xy, walls_document(walls, gt.origin, cfg)
