"""Hyper-parameter search of one back-end, or of one attention policy, on the arena
(``linesam tune``), with Optuna.

**Search space**: the back-end's tunable fields (:func:`parameters`): every numeric field of its
configuration section, nested tables included (``association.gate_probability``), whose
annotation carries a :class:`~linesam.config.Tunable` (range and scale, declared beside the
field's :class:`~linesam.config.Range`). A "log1m" field is searched as ``1 - value`` on a log
scale (Optuna parameter ``KEY:1-p``); the others by their own name. A **policy study**
(``policy`` set, ``linesam tune --policy``) searches instead the fields of ``[attention]``
(:class:`~linesam.attention.AttentionConfig`) whose Tunable names that policy
(:func:`policy_parameters`), in the closed loop of ``linesam attention`` with its back-end.

**Objective** (lower is better), per seed averaged over the conditions: for a pose-estimating
back-end the ATE [m] plus ``nees_weight`` [m] times how far the run's mean NEES lies outside its
two-sided 95 % chi-square bounds, as ``|log(NEES / nearest bound)|`` (0 inside; bounds for the
mean of the run's tested steps, :func:`linesam.metrics.trajectory.chi2_bounds`), both of the
final (smoothed) trajectory where the back-end gives one and ``trajectory`` is "final" (the
default: the batch smoother's own settings act on nothing else), else of the online estimates;
for a mapping back-end ghosts minus walls found at the last step. A run that raises
:class:`~linesam.errors.EstimationError` costs :data:`FAILED_RUN_COST`. A trial's value is the
mean over its seeds. A policy study's objective (:func:`policy_value`) is the policy's mean
ATE [m] over the seeds plus ``walls_weight`` [m per wall] times how far its mean walls found
(final map) lies below the ``fixed`` policy's on the same seeds (0 when not below): the
attention goal's two criteria, the walls one as a penalty. ``fixed``'s runs do not depend on
the searched fields; they run once per study (stored in the study) and every trial reads them.

**Seeds** are tuning seeds (:mod:`linesam.evaluation.seed_roles`) unless ``allow_eval_seeds``.
A trial's seeds run through an executor (:mod:`linesam.evaluation.executor`: serial, local
processes or Dask); their costs are reported to Optuna in seed order as the running mean
(intermediate step ``i``: the first ``i + 1`` seeds), and after each the median pruner may stop
the trial: the same decisions whatever the executor and the order runs finish in.

**Resumable and reproducible**: the study lives in ``OUT/study.db`` (Optuna's SQLite storage).
Complete and pruned trials count towards ``n_trials``; a trial left running by an interrupted
command is marked failed and run again. The TPE sampler is seeded with ``sampler_seed`` plus the
number of trials counted so far before each trial, so a resumed study asks what an
uninterrupted one would, and the same seed gives the same trials and best parameters. A study
folder made for another back-end, other seeds or another configuration is refused.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import sys
import types
import typing
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from linesam.attention.policies import AttentionConfig
from linesam.backends import config_class, pose_backends
from linesam.config import ConfigSection, Range, Tunable
from linesam.errors import ConfigError, EstimationError
from linesam.evaluation import seed_roles
from linesam.evaluation.executor import Executor
from linesam.evaluation.experiment import ExperimentConfig
from linesam.io import ensure_writable_dir

#: cost of one seed's run that raised EstimationError (a diverged filter): in metres of ATE for
#: a pose back-end, walls for a mapping one; larger than any run that finishes in the arena
FAILED_RUN_COST = 100.0
#: Optuna study name inside ``study.db``
STUDY_NAME = "linesam-tune"


@dataclass(frozen=True)
class Parameter:
    """One searched field: dotted ``key`` inside ``[backends.NAME]``, its :class:`Tunable`,
    whether it is an integer, its default and its :class:`Range`."""

    key: str
    tunable: Tunable
    integer: bool
    default: float
    bounds: Range | None

    @property
    def optuna_name(self) -> str:
        return f"{self.key}:1-p" if self.tunable.scale == "log1m" else self.key

    def suggest(self, trial) -> float | int:
        """The value a trial asks for (in the field's own units)."""
        t = self.tunable
        if self.integer:
            return trial.suggest_int(self.key, int(t.lo), int(t.hi), log=t.scale == "log")
        if t.scale == "log1m":
            return 1.0 - trial.suggest_float(self.optuna_name, 1.0 - t.hi, 1.0 - t.lo, log=True)
        return trial.suggest_float(self.key, t.lo, t.hi, log=t.scale == "log")

    def value_of(self, params: dict[str, float]) -> float | int:
        """The field's value from a trial's Optuna ``params``."""
        v = params[self.optuna_name]
        return int(v) if self.integer else (1.0 - v if self.tunable.scale == "log1m" else v)


def _fields(cls: type[ConfigSection], prefix: str, backend: str,
            policy: str | None = None) -> list[Parameter]:
    """The tunable fields of ``cls`` for ``backend`` (a back-end section), or for ``policy``
    (``[attention]``: only the fields whose Tunable names the policy)."""
    out: list[Parameter] = []
    defaults = cls() if policy is None else AttentionConfig().for_policy(policy)
    for name, tp in cls.hints().items():
        value = getattr(defaults, name)
        if isinstance(value, ConfigSection):
            out += _fields(type(value), f"{prefix}{name}.", backend, policy)
            continue
        if typing.get_origin(tp) in (typing.Union, types.UnionType):  # X | None: X's marks
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if typing.get_origin(tp) is not typing.Annotated:
            continue
        base, *meta = typing.get_args(tp)
        tun = next((m for m in meta if isinstance(m, Tunable)), None)
        if tun is None or (policy is None and tun.backends and backend not in tun.backends) \
                or (policy is not None and policy not in tun.policies):
            continue
        out.append(Parameter(f"{prefix}{name}", tun, base is int, value,
                             next((m for m in meta if isinstance(m, Range)), None)))
    return out


def parameters(backend: str) -> list[Parameter]:
    """The tunable fields of back-end ``backend``'s configuration section, in declaration
    order (nested tables where they are declared)."""
    return _fields(config_class(backend), "", backend)


def policy_parameters(policy: str) -> list[Parameter]:
    """The tunable fields of ``[attention]`` that policy ``policy`` reads (its Tunable's
    ``policies``), in declaration order."""
    return _fields(AttentionConfig, "", "", policy)


def set_dotted(section: dict[str, Any], key: str, value: Any) -> dict[str, Any]:
    """A copy of ``section`` with dotted ``key`` set (tables created as needed)."""
    out = copy.deepcopy(section)
    node = out
    *parents, last = key.split(".")
    for p in parents:
        node = node.setdefault(p, {})
    node[last] = value
    return out


def check_tuning_seeds(seeds: list[int], allow_eval_seeds: bool = False) -> None:
    """ConfigError unless ``seeds`` names a seed and every one is a tuning seed (or
    ``allow_eval_seeds``)."""
    if not seeds:
        raise ConfigError("--seeds names no seed")
    bad = [s for s in seeds if not seed_roles.in_spans(s, seed_roles.TUNING)]
    if bad and not allow_eval_seeds:
        raise ConfigError(f"--seeds: {bad[0]} is not a tuning seed (tuning seeds: "
                          f"{seed_roles.spans_text(seed_roles.TUNING)}); tuning on "
                          "evaluation seeds makes their results in-sample (pass "
                          "--allow-eval-seeds to do it anyway)")


@dataclass(frozen=True)
class TuneSpec:
    """What a study searches: ``backend`` on ``cfg``'s conditions (its ``[backends.NAME]``
    table is the base the trials change) over ``seeds``; ``n_trials`` complete or pruned
    trials; ``sampler_seed``; ``nees_weight`` [m]; the median pruner's ``prune_startup``
    trials and ``prune_warmup`` seeds before it prunes; ``base_toml``: the configuration file's
    mapping (written back into ``best.toml``); ``trajectory``: which one the objective scores
    (module docstring). A policy study sets ``policy`` and ``attention`` (the
    :class:`~linesam.evaluation.attention.AttentionExperiment` whose ``[attention]`` table the
    trials change; ``backend`` is its back-end, ``cfg`` its experiment) and ``walls_weight``
    [m per wall]."""

    backend: str
    cfg: ExperimentConfig
    seeds: list[int]
    n_trials: int
    sampler_seed: int = 0
    nees_weight: float = 0.1
    prune_startup: int = 5
    prune_warmup: int = 1
    allow_eval_seeds: bool = False
    base_toml: dict[str, Any] = field(default_factory=dict)
    trajectory: typing.Literal["final", "online"] = "final"
    policy: str | None = None
    attention: Any = None
    walls_weight: float = 1.0

    @staticmethod
    def for_policy(policy: str, exp: Any, seeds: list[int], n_trials: int, **kw: Any
                   ) -> TuneSpec:
        """A policy study of ``policy`` in the closed loop of attention experiment ``exp``."""
        return TuneSpec(exp.backend, exp.experiment, seeds, n_trials, policy=policy,
                        attention=exp, **kw)

    @property
    def subject(self) -> str:
        """What is tuned: "policy NAME" or "back-end NAME"."""
        return f"policy {self.policy}" if self.policy else f"back-end {self.backend}"

    def params(self) -> list[Parameter]:
        return policy_parameters(self.policy) if self.policy else parameters(self.backend)

    def check(self) -> None:
        """ConfigError unless the back-end (policy) has tunable fields, the budget is positive
        and the seeds are tuning seeds (or evaluation seeds are allowed explicitly)."""
        if not self.params():
            where = "[attention] (Tunable(..., policies=...) in AttentionConfig)" \
                if self.policy else "its config section"
            raise ConfigError(f"{self.subject} declares no tunable parameters (Tunable in "
                              f"{where})")
        if self.n_trials < 1:
            raise ConfigError(f"--trials must be at least 1, got {self.n_trials}")
        check_tuning_seeds(self.seeds, self.allow_eval_seeds)

    @property
    def pose(self) -> bool:
        return self.backend in pose_backends()

    def identity(self) -> dict[str, Any]:
        """What a resumed study must agree on (stored in the study's attributes)."""
        seeds = seed_roles.spans_text(seed_roles.as_spans(self.seeds))
        if self.policy:
            return {"policy": self.policy, "backend": self.backend, "seeds": seeds,
                    "config_digest": self.attention.digest(["fixed", self.policy]),
                    "sampler_seed": self.sampler_seed, "walls_weight": self.walls_weight}
        return {"backend": self.backend, "seeds": seeds,
                "config_digest": self.cfg.digest([self.backend]),
                "sampler_seed": self.sampler_seed, "nees_weight": self.nees_weight,
                "trajectory": self.trajectory}

    def base_section(self) -> dict[str, Any]:
        """The table the trials change: ``[attention]`` or ``[backends.NAME]``."""
        if self.policy:
            return {k: v for k, v in self.base_toml.get("attention", {}).items()}
        return dict(self.cfg.backends.get(self.backend, {}))

    def defaults(self) -> ConfigSection:
        """The base table's values (trial 0 of a new study)."""
        if self.policy:
            return self.attention.attention.for_policy(self.policy)
        return config_class(self.backend).from_mapping(self.cfg.backends.get(self.backend, {}))

    def trial_config(self, values: dict[str, Any]) -> ExperimentConfig:
        """``cfg`` with the back-end's section changed by ``values`` (dotted key -> value),
        validated."""
        section = dict(self.cfg.backends.get(self.backend, {}))
        for k, v in values.items():
            section = set_dotted(section, k, v)
        config_class(self.backend).from_mapping(section, f"backends.{self.backend}")
        return dataclasses.replace(self.cfg, backends={**self.cfg.backends,
                                                       self.backend: section})

    def trial_tasks(self, values: dict[str, Any]) -> tuple[Any, list[tuple[int, tuple]]]:
        """The function and the per-seed tasks (index, arguments) of a trial of ``values``."""
        if self.policy:
            att = AttentionConfig.from_mapping({**self.attention.attention.to_dict(),
                                                **values}, "attention")
            cfg = dataclasses.replace(self.attention, attention=att).to_dict()
            return policy_seed_metrics, [(i, (cfg, self.policy, s))
                                         for i, s in enumerate(self.seeds)]
        cfg = self.trial_config(values).to_dict()
        return seed_metrics, [(i, (cfg, self.backend, s)) for i, s in enumerate(self.seeds)]


def seed_metrics(cfg_dict: dict[str, Any], backend: str, seed: int) -> dict[str, Any]:
    """One seed of a trial, in a worker: per condition the scores the objective reads (ATE
    [m], mean NEES and its number of tested steps, walls found, ghosts), or ``{"failed":
    message}`` when the back-end raised EstimationError."""
    from linesam.evaluation.sweep import run_seed

    try:
        res = run_seed(cfg_dict, [backend], seed)
    except EstimationError as exc:
        return {"failed": " ".join(str(exc).split())}
    return metrics_of(res, backend)


def metrics_of(res: dict[str, Any], backend: str) -> dict[str, Any]:
    """:func:`seed_metrics`'s scores of ``backend`` from one seed's ``results.json`` dict."""
    out = {}
    for c, data in res["conditions"].items():
        d = data["backends"][backend]
        s = d["summary"]
        out[c] = {"ate_pos_m": s.get("ate_pos_m"), "mean_nees": s.get("mean_nees"),
                  "n_nees": sum(1 for r in d["steps"] if r.get("nees") not in (None, 0.0)),
                  "ate_final_m": s.get("ate_final_trajectory_m"),
                  "mean_nees_final": s.get("mean_nees_final_trajectory"),
                  "n_poses": len(d["steps"]),
                  "final_found": s["final_found"], "final_spurious": s["final_spurious"]}
    return {"conditions": out}


def policy_seed_metrics(cfg_dict: dict[str, Any], policy: str, seed: int) -> dict[str, Any]:
    """One seed of a policy study, in a worker: ``policy``'s closed loop in the attention
    experiment ``cfg_dict`` (``AttentionExperiment.to_dict()``): its ATE [m], walls found
    (final map) and full-scan steps, or ``{"failed": message}`` when the back-end raised
    EstimationError."""
    from linesam.evaluation.attention import AttentionExperiment, closed_loop, score_run

    exp = AttentionExperiment.from_mapping(cfg_dict)
    try:
        run, scen = closed_loop(exp, policy, seed)
        sc = score_run(exp, run, scen)
    except EstimationError as exc:
        return {"failed": " ".join(str(exc).split())}
    return {"ate_m": sc["ate_m"], "walls_found": sc["walls_found"],
            "scan_steps": sc["scan_steps"]}


def _policy_ate(m: dict[str, Any]) -> float:
    ate = None if "failed" in m else m["ate_m"]
    return FAILED_RUN_COST if ate is None or not math.isfinite(ate) else float(ate)


def policy_value(metrics: list[dict[str, Any]], fixed: list[dict[str, Any]],
                 walls_weight: float) -> float:
    """A policy study's objective over the first ``len(metrics)`` seeds: the mean ATE [m]
    (:data:`FAILED_RUN_COST` for a failed run) plus ``walls_weight`` [m per wall] times
    ``max(0, mean walls found by fixed - mean walls found by the policy)`` on those seeds
    (``fixed[i]`` is seed ``i``'s fixed run; a failed run found no wall)."""
    n = len(metrics)
    if n == 0 or len(fixed) < n:
        raise ValueError("policy_value: needs fixed's metrics of every seed")

    def walls(m: dict[str, Any]) -> float:
        return 0.0 if "failed" in m else float(m["walls_found"])

    ate = sum(_policy_ate(m) for m in metrics) / n
    deficit = sum(walls(f) - walls(m) for f, m in zip(fixed[:n], metrics, strict=True)) / n
    return ate + walls_weight * max(0.0, deficit)


def nees_excess(mean_nees: float | None, n_tested: int, dof: int = 3) -> float:
    """``|log(mean NEES / nearest bound)|`` outside the two-sided 95 % bounds of the mean of
    ``n_tested`` chi-square(dof) values, 0 inside (or with nothing tested)."""
    from linesam.metrics.trajectory import chi2_bounds

    if mean_nees is None or n_tested == 0:
        return 0.0
    lo, hi = chi2_bounds(dof, n_tested)
    if mean_nees > hi:
        return math.log(mean_nees / hi)
    if mean_nees < lo:
        return math.log(lo / max(mean_nees, 1e-300))
    return 0.0


def seed_cost(metrics: dict[str, Any], pose: bool, nees_weight: float,
              trajectory: str = "final") -> float:
    """The objective of one seed's :func:`seed_metrics` (module docstring)."""
    if "failed" in metrics:
        return FAILED_RUN_COST
    costs = []
    for m in metrics["conditions"].values():
        if pose:
            if trajectory == "final" and m.get("ate_final_m") is not None:
                ate, nees, n = m["ate_final_m"], m["mean_nees_final"], m["n_poses"]
            else:
                ate, nees, n = m["ate_pos_m"], m["mean_nees"], m["n_nees"]
            costs.append(FAILED_RUN_COST if ate is None or not math.isfinite(ate) else
                         ate + nees_weight * nees_excess(nees, n))
        else:
            costs.append(float(m["final_spurious"] - m["final_found"]))
    return sum(costs) / len(costs)


@dataclass
class TrialRecord:
    """One finished trial: ``number``, ``state`` ("complete", "pruned", "failed"), ``value``
    (mean cost of its seeds; None if failed), ``values`` (field key -> value), per-seed
    ``costs`` in seed order, and the per-seed mean ATE / NEES (pose back-ends)."""

    number: int
    state: str
    value: float | None
    values: dict[str, float]
    costs: list[float]
    seed_info: list[dict[str, Any]]


@dataclass
class TuneResult:
    """A study's outcome: ``spec``, every ``trials`` record (trial 0 is always the defaults),
    the ``best`` complete one, the best ``section`` (the back-end's whole table),
    ``importances`` (Optuna parameter -> share; empty when too few trials), ``computed`` trials
    this call ran, and ``parameters``."""

    spec: TuneSpec
    trials: list[TrialRecord]
    best: TrialRecord
    section: dict[str, Any]
    importances: dict[str, float]
    computed: int
    parameters: list[Parameter]
    importance_note: str = ""


def _run_trial(spec: TuneSpec, trial, params: list[Parameter], executor: Executor,
               fixed: list[dict[str, Any]] | None = None) -> tuple[str, float]:
    """Ask the trial's values, run its seeds, report and maybe prune: ``(state, value)``.
    ``fixed``: a policy study's fixed runs, per seed."""
    values = {p.key: p.suggest(trial) for p in params}
    trial.set_user_attr("values", values)
    fn, tasks = spec.trial_tasks(values)
    got: dict[int, dict[str, Any]] = {}
    done: list[dict[str, Any]] = []
    value = math.nan
    pruned = False
    try:
        for i, metrics in executor.map_unordered(fn, tasks):
            got[i] = metrics
            while len(done) in got:  # report in seed order
                k = len(done)
                done.append(got[k])
                value = _value(spec, done, fixed)
                trial.report(value, k)
                if trial.should_prune():
                    pruned = True
                    break
            if pruned:
                executor.abort()
                break
    except BaseException:
        executor.abort()
        raise
    trial.set_user_attr("costs", [_policy_ate(m) if spec.policy else
                                  seed_cost(m, spec.pose, spec.nees_weight, spec.trajectory)
                                  for m in done])
    trial.set_user_attr("seed_info", [_info(m, f) for m, f in
                                      zip(done, fixed or [None] * len(done), strict=False)])
    return ("pruned" if pruned else "complete"), value


def _value(spec: TuneSpec, done: list[dict[str, Any]],
           fixed: list[dict[str, Any]] | None) -> float:
    """The objective of the seeds run so far (in seed order)."""
    if spec.policy:
        assert fixed is not None
        return policy_value(done, fixed, spec.walls_weight)
    costs = [seed_cost(m, spec.pose, spec.nees_weight, spec.trajectory) for m in done]
    return sum(costs) / len(costs)


def _info(metrics: dict[str, Any], fixed: dict[str, Any] | None = None) -> dict[str, Any]:
    if "failed" in metrics:
        return {"failed": metrics["failed"]}
    if "conditions" not in metrics:  # a policy study's seed
        return {**metrics, "fixed_walls_found": None if fixed is None or "failed" in fixed
                else fixed["walls_found"]}
    conds = list(metrics["conditions"].values())

    def mean(key):
        vals = [c[key] for c in conds if c[key] is not None]
        return sum(vals) / len(vals) if vals else None

    return {"ate_pos_m": mean("ate_pos_m"), "mean_nees": mean("mean_nees"),
            "final_found": mean("final_found"), "final_spurious": mean("final_spurious")}


def _fixed_runs(spec: TuneSpec, study, executor: Executor, quiet: bool) -> list[dict[str, Any]]:
    """A policy study's ``fixed`` runs per seed: stored in the study, else run now (they do
    not depend on the searched fields)."""
    stored = study.user_attrs.get("fixed")
    if stored is not None and len(stored) == len(spec.seeds):
        return stored
    cfg = spec.attention.to_dict()
    got = dict(executor.map_unordered(policy_seed_metrics, [
        (i, (cfg, "fixed", s)) for i, s in enumerate(spec.seeds)]))
    out = [got[i] for i in range(len(spec.seeds))]
    study.set_user_attr("fixed", out)
    if not quiet:
        print(f"fixed: {len(out)} seed(s), mean walls found "
              f"{sum(m.get('walls_found', 0) for m in out) / len(out):.3f}",
              file=sys.stderr, flush=True)
    return out


def _records(study, params: list[Parameter], optuna) -> list[TrialRecord]:
    """Every finished trial of ``study`` (running and waiting ones left out)."""
    TS = optuna.trial.TrialState
    names = {TS.COMPLETE: "complete", TS.PRUNED: "pruned", TS.FAIL: "failed"}
    out = []
    for t in study.get_trials(deepcopy=False):
        if t.state not in names:
            continue
        values = t.user_attrs.get("values") or {p.key: p.value_of(t.params) for p in params
                                                if p.optuna_name in t.params}
        out.append(TrialRecord(t.number, names[t.state], t.value if t.state != TS.FAIL else
                               None, values, list(t.user_attrs.get("costs", [])),
                               list(t.user_attrs.get("seed_info", []))))
    return out


def _importances(study, optuna) -> tuple[dict[str, float], str]:
    """PED-ANOVA importances (Optuna's; fANOVA needs scikit-learn), or why there are none."""
    complete = study.get_trials(states=(optuna.trial.TrialState.COMPLETE,), deepcopy=False)
    if len(complete) < 3:
        return {}, f"{len(complete)} complete trial(s): too few for parameter importances"
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ev = optuna.importance.PedAnovaImportanceEvaluator()
            return dict(optuna.importance.get_param_importances(study, evaluator=ev)), \
                "PED-ANOVA (optuna.importance.PedAnovaImportanceEvaluator)"
    except (ValueError, RuntimeError, ZeroDivisionError) as exc:
        return {}, f"no parameter importances ({' '.join(str(exc).split())})"


def tune(spec: TuneSpec, out: Path, executor: Executor, quiet: bool = False,
         stop_after: int | None = None) -> TuneResult:
    """Run (or resume) the study of ``spec`` in ``out/study.db`` until ``n_trials`` trials are
    complete or pruned; ``stop_after``: run at most that many trials in this call (then the
    same call resumes). Trial 0 of a new study is the defaults: the back-end's base section,
    or of a policy study the ``[attention]`` values the policy reads
    (:meth:`~linesam.attention.AttentionConfig.for_policy`)."""
    import optuna

    spec.check()
    ensure_writable_dir(out)
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    params = spec.params()
    TS = optuna.trial.TrialState
    storage = f"sqlite:///{(out / 'study.db').resolve()}"
    pruner = optuna.pruners.MedianPruner(n_startup_trials=spec.prune_startup,
                                         n_warmup_steps=spec.prune_warmup)
    study = optuna.create_study(storage=storage, study_name=STUDY_NAME, direction="minimize",
                                load_if_exists=True, pruner=pruner)
    ident = spec.identity()
    stored = study.user_attrs.get("identity")
    if stored is None:
        study.set_user_attr("identity", ident)
    elif stored != ident:
        key = next(k for k in ident if stored.get(k) != ident[k])
        why = " (the configuration or linesam's code changed)" if key == "config_digest" else ""
        raise ConfigError(f"{out / 'study.db'}: a study of {key} {stored.get(key)!r}, not "
                          f"{ident[key]!r}{why} (use another --out, or the same arguments to "
                          "resume it)")
    for t in study.get_trials(states=(TS.RUNNING,), deepcopy=False):
        study.tell(t.number, state=TS.FAIL)  # left by an interrupted run: redone
    counted = len(study.get_trials(states=(TS.COMPLETE, TS.PRUNED), deepcopy=False))
    defaults = spec.defaults()
    fixed = _fixed_runs(spec, study, executor, quiet) if spec.policy else None
    computed = 0
    while counted < spec.n_trials and (stop_after is None or computed < stop_after):
        if counted == 0 and not study.get_trials(states=(TS.WAITING,), deepcopy=False):
            study.enqueue_trial({p.optuna_name: _optuna_value(p, defaults) for p in params})
        study.sampler = optuna.samplers.TPESampler(seed=spec.sampler_seed + counted)
        trial = study.ask()
        try:
            state, value = _run_trial(spec, trial, params, executor, fixed)
        except BaseException:
            study.tell(trial, state=TS.FAIL)
            raise
        study.tell(trial, value if state == "complete" else None,
                   state=TS.COMPLETE if state == "complete" else TS.PRUNED)
        counted += 1
        computed += 1
        if not quiet:
            print(f"trial {trial.number}: {state}, {value:.4f} after "
                  f"{len(trial.user_attrs.get('costs', [])) or len(spec.seeds)} seed(s)",
                  file=sys.stderr, flush=True)
    records = _records(study, params, optuna)
    done = [r for r in records if r.state == "complete"]
    if not done:
        raise ConfigError(f"{out / 'study.db'}: no complete trial yet (all pruned or failed)")
    best = min(done, key=lambda r: (r.value, r.number))
    section = spec.base_section()
    for k, v in best.values.items():
        section = set_dotted(section, k, v)
    imp, note = _importances(study, optuna)
    return TuneResult(spec, records, best, section, imp, computed, params, note)


def _optuna_value(p: Parameter, defaults: ConfigSection) -> float:
    """The Optuna parameter value that gives the field's value in ``defaults``, clipped into
    its search range."""
    obj: Any = defaults
    for part in p.key.split("."):
        obj = getattr(obj, part)
    v = min(max(float(obj), p.tunable.lo), p.tunable.hi)
    return int(v) if p.integer else (1.0 - v if p.tunable.scale == "log1m" else v)


__all__ = ["FAILED_RUN_COST", "Parameter", "TuneResult", "TuneSpec", "metrics_of", "nees_excess",
           "parameters", "policy_parameters", "policy_seed_metrics", "policy_value", "seed_cost",
           "seed_metrics", "tune"]
