"""``linesam tune``'s outputs from a :class:`~linesam.evaluation.tuning.TuneResult`.

``best.toml`` (the configuration ``linesam run --config`` takes: the tune's base configuration
with the best trial's values in ``[backends.NAME]``; of a policy study the configuration
``linesam attention --config`` takes, the best values in ``[attention]``), ``trials.csv`` and
``trials.json`` (every finished trial: state, objective, values, per-seed costs),
``history.png`` (objective per trial and the best so far), ``importances.png`` (parameter
importances) and ``report.md`` / ``report.html``.
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from linesam.evaluation.tuning import TuneResult
from linesam.io import save_figure, write_json, write_text
from linesam.report.html import write_report


def to_toml(data: dict[str, Any], header: str = "") -> str:
    """``data`` (tables of numbers, booleans, strings and lists; finite floats) as TOML text
    (tomli-w) that ``tomllib.loads`` reads back equal; ``header`` lines become comments."""
    import tomli_w

    head = "".join(f"# {ln}\n" for ln in header.splitlines())
    return head + tomli_w.dumps(data)


def _seeds_text(seeds: list[int]) -> str:
    return f"{seeds[0]}-{seeds[-1]}" if len(seeds) > 1 else str(seeds[0])


def best_toml(res: TuneResult) -> str:
    """``best.toml``'s text."""
    spec = res.spec
    if spec.policy:  # an attention configuration: the base file with the best [attention]
        data = {k: v for k, v in spec.base_toml.items() if k != "attention"}
        head = (f"linesam tune --policy {spec.policy}: best of {len(res.trials)} trials (trial "
                f"{res.best.number}, objective {res.best.value:.6g}),\non seeds "
                f"{_seeds_text(spec.seeds)} ({len(spec.seeds)}), back-end {spec.backend}, "
                f"sampler seed {spec.sampler_seed}.\nRun it: linesam attention --config "
                f"best.toml --policies {spec.policy} --seeds 1000-1049 --out DIR")
        return to_toml({**data, "attention": res.section}, head)
    data = {k: v for k, v in spec.base_toml.items() if k != "backends"}
    data["preset"] = spec.cfg.preset
    backends = dict(spec.base_toml.get("backends", {}))
    backends[spec.backend] = res.section
    head = (f"linesam tune --backend {spec.backend}: best of {len(res.trials)} trials (trial "
            f"{res.best.number}, objective {res.best.value:.6g}),\non seeds "
            f"{_seeds_text(spec.seeds)} "
            f"({len(spec.seeds)}), conditions {', '.join(spec.cfg.conditions)}, sampler seed "
            f"{spec.sampler_seed}.\nRun it: linesam run --config best.toml --preset "
            f"{spec.cfg.preset} --backends {spec.backend} --seeds 1000-1049 --out DIR")
    return to_toml({**data, "backends": backends}, head)


def _fmt(v: Any) -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _history_figure(res: TuneResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 3.6))
    for state, style in (("complete", dict(marker="o", color="C0")),
                         ("pruned", dict(marker="x", color="C3"))):
        pts = [(r.number, r.value if r.value is not None else
                (sum(r.costs) / len(r.costs) if r.costs else None))
               for r in res.trials if r.state == state]
        pts = [p for p in pts if p[1] is not None]
        if pts:
            ax.scatter(*zip(*pts, strict=True), label=f"{state} (pruned: mean of its seeds)"
                       if state == "pruned" else state, linestyle="none", **style)
    best, xs, ys = float("inf"), [], []
    for r in sorted(res.trials, key=lambda r: r.number):
        if r.state == "complete" and r.value is not None:
            best = min(best, r.value)
        if best < float("inf"):
            xs.append(r.number)
            ys.append(best)
    ax.step(xs, ys, where="post", color="k", label="best so far")
    from matplotlib.ticker import MaxNLocator

    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("trial")
    ax.set_ylabel("objective (lower is better)")
    ax.set_title(f"{res.spec.policy or res.spec.backend}: optimisation history")
    ax.legend(fontsize=8)
    save_figure(fig, path)


def _importance_figure(res: TuneResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    items = sorted(res.importances.items(), key=lambda kv: kv[1])
    fig, ax = plt.subplots(figsize=(7, 0.5 + 0.4 * len(items)))
    ax.barh([k for k, _ in items], [v for _, v in items], color="C0")
    ax.set_xlabel("importance (share)")
    ax.set_title(f"{res.spec.policy or res.spec.backend}: parameter importances")
    save_figure(fig, path)


def _trials_csv(res: TuneResult) -> str:
    keys = [p.key for p in res.parameters]
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["trial", "state", "objective", "seeds_run", *keys])
    for r in res.trials:
        w.writerow([r.number, r.state, "" if r.value is None else repr(r.value), len(r.costs),
                    *(repr(r.values[k]) if k in r.values else "" for k in keys)])
    return buf.getvalue()


def write_tune(res: TuneResult, out: Path, command: str) -> dict[str, Any]:
    """Every output of a study into ``out``; returns ``trials.json``'s document."""
    from linesam import __version__

    spec = res.spec
    doc = {"linesam_version": __version__, "command": command, "backend": spec.backend,
           "policy": spec.policy, "seeds": spec.seeds, "conditions": list(spec.cfg.conditions),
           "n_trials": spec.n_trials, "sampler_seed": spec.sampler_seed,
           "nees_weight_m": spec.nees_weight, "trajectory": spec.trajectory,
           "walls_weight_m": spec.walls_weight if spec.policy else None,
           "best_trial": res.best.number,
           "best_value": res.best.value, "best_values": res.best.values,
           "importances": res.importances,
           "parameters": [{"key": p.key, "lo": p.tunable.lo, "hi": p.tunable.hi,
                           "scale": p.tunable.scale, "default": p.default}
                          for p in res.parameters],
           "trials": [r.__dict__ for r in res.trials]}
    write_text(out / "best.toml", best_toml(res))
    write_text(out / "trials.csv", _trials_csv(res))
    write_json(out / "trials.json", doc)
    _history_figure(res, out / "history.png")
    if res.importances:
        _importance_figure(res, out / "importances.png")
    default = next((r for r in res.trials if r.number == 0), None)
    n = {s: sum(r.state == s for r in res.trials) for s in ("complete", "pruned", "failed")}
    if spec.policy:
        objective = (f"the policy's mean ATE (position) [m] over the seeds + {spec.walls_weight}"
                     " m per wall x max(0, mean walls found by `fixed` - mean walls found by "
                     f"the policy) on the same seeds (final map), in the closed loop of "
                     f"`linesam attention` with back-end {spec.backend}")
        where = f"back-end {spec.backend}, closed loop with `fixed` as the walls reference"
    else:
        objective = ("per seed and averaged over the conditions: "
                     + (f"ATE [m] + {spec.nees_weight} m x |log(mean NEES / nearest 95 % "
                        f"bound)| outside the bounds, of the {spec.trajectory} trajectory"
                        + (" where the back-end gives one, else the online one"
                           if spec.trajectory == "final" else "")
                        if spec.pose else "ghosts - walls found at the last step")
                     + "; a trial's value is the mean over its seeds")
        where = f"conditions: {', '.join(spec.cfg.conditions)}"
    lines = [f"# linesam tune: {spec.subject}", "",
             f"`{command}` (linesam {__version__}). {len(res.trials)} finished trials "
             f"({n['complete']} complete, {n['pruned']} pruned, {n['failed']} failed or "
             f"interrupted), {res.computed} run by the last call; TPE sampler seeded "
             f"{spec.sampler_seed}, median pruner after {spec.prune_startup} trials and "
             f"{spec.prune_warmup} seed(s). Tuning seeds: {len(spec.seeds)} "
             f"({_seeds_text(spec.seeds)}); {where}.", "",
             f"Objective (lower is better): {objective} (`linesam.evaluation.tuning`). "
             "These are tuning seeds: evaluate `best.toml` on evaluation seeds "
             "(`linesam.evaluation.seed_roles`).", "",
             "| parameter | range | scale | default | best |", "|---|---|---|---|---|"]
    for p in res.parameters:
        lines.append(f"| `{p.key}` | {_fmt(p.tunable.lo)} - {_fmt(p.tunable.hi)} | "
                     f"{p.tunable.scale} | {_fmt(p.default)} | "
                     f"{_fmt(res.best.values.get(p.key))} |")
    lines += ["", f"Best: trial {res.best.number}, objective {res.best.value:.4f}"
              + (f"; the defaults (trial 0): {default.value:.4f}" if default is not None
                 and default.value is not None else "") + ". `best.toml` holds it.", "",
              "![optimisation history](history.png)", ""]
    if res.importances:
        lines += ["Parameter importances (" + res.importance_note + "):", "",
                  "![parameter importances](importances.png)", ""]
    else:
        lines += [f"Parameter importances: {res.importance_note}.", ""]
    lines += ["Trials: `trials.csv`, `trials.json` (per-seed costs, ATE and NEES); the study: "
              "`study.db` (Optuna SQLite; the same command resumes it).", ""]
    write_report(out, "\n".join(lines))
    return doc
