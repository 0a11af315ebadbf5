"""``linesam compare``: finished runs side by side (two configurations, two versions, ...).

Each input folder holds the output of ``linesam run`` (``results.json``, one seed, or
``aggregate.json``, many seeds), ``linesam marina`` or ``linesam run --dataset steps:FILE``.
The comparison reads only those files (nothing is recomputed) and writes, into ``--out``,
``compare.json``, ``compare.csv`` and ``report.md``/``report.html``: per condition and back-end
one row per metric with every run's value (many seeds: mean and 95 % bootstrap CI). When two
multi-seed runs share seeds, the same back-end is compared between them on those seeds
(Wilcoxon signed-rank, rank-biserial effect size; :mod:`linesam.evaluation.stats`).
"""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path
from typing import Any

from linesam.errors import InputError
from linesam.evaluation import stats as S
from linesam.evaluation.experiment import with_timing
from linesam.evaluation.marina import with_marina_timing
from linesam.io import ensure_writable_dir, write_json, write_text
from linesam.report.html import write_report
from linesam.report.tables import ALL_COLUMNS, LABELS

METRICS = [k for k, _, _ in ALL_COLUMNS] + ["online_ate_raw_m", "online_ate_aligned_m",
                                             "ate_per_10m_m", "real_time_factor"]
#: the report's human label (with its unit) of every metric; the CSV and JSON keep the keys
METRIC_LABELS = {**LABELS, "online_ate_raw_m": "online ATE raw (m)",
                 "online_ate_aligned_m": "online ATE SE(2)-aligned (m)",
                 "ate_per_10m_m": "ATE per 10 m (m)", "real_time_factor": "real-time factor"}


def load_run(folder: Path) -> dict[str, Any]:
    """One run folder as ``{"kind", "label", "values": {(cond, backend, metric): (v, ci)},
    "per_seed": {(cond, backend, metric): {seed: v}}}``."""
    agg, res = folder / "aggregate.json", folder / "results.json"
    values: dict[tuple[str, str, str], tuple[float | None, list | None]] = {}
    per_seed: dict[tuple[str, str, str], dict[int, Any]] = {}
    try:
        if agg.exists():
            data = json.loads(agg.read_text())
            kind = f"{data['n_seeds']} seeds"
            for c, per_b in data["conditions"].items():
                for b, st in per_b.items():
                    for m in METRICS:
                        if isinstance(st.get(m), dict):
                            values[(c, b, m)] = (st[m]["mean"], st[m].get("ci95"))
            from linesam.evaluation.sweep import check_run

            # only the seed files the aggregate was made of: intact, of its digest and seeds
            for sd in data.get("seeds", []):
                f = folder / "runs" / f"seed-{int(sd):04d}.json"
                doc, why = check_run(f, data.get("config_digest", ""), int(sd))
                if doc is None:
                    raise InputError(f"{f}: {why or 'is missing'} (the aggregate of {folder} "
                                     "was made of other seed files; rerun that folder)")
                r = with_timing(doc)
                for c, cd in r["conditions"].items():
                    for b, bd in cd["backends"].items():
                        for m in METRICS:
                            if bd["summary"].get(m) is not None:
                                per_seed.setdefault((c, b, m), {})[r["seed"]] = bd["summary"][m]
        elif res.exists():
            data = json.loads(res.read_text())
            if "conditions" in data:
                data = with_timing(data)
                kind = f"seed {data['seed']}" if "seed" in data else data.get("dataset", "run")
                conds = {c: cd["backends"] for c, cd in data["conditions"].items()}
            else:
                data = with_marina_timing(data)
                kind = data.get("dataset", "run")
                conds = {data.get("dataset", "run"): data["backends"]}
            for c, per_b in conds.items():
                for b, bd in per_b.items():
                    for m in METRICS:
                        v = bd["summary"].get(m)
                        if isinstance(v, int | float) and not isinstance(v, bool):
                            values[(c, b, m)] = (v, None)
        else:
            raise InputError(f"{folder}: no results.json or aggregate.json (not a linesam "
                             "run folder)")
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(f"{folder}: unreadable run results ({type(exc).__name__}: {exc})"
                         ) from None
    return {"kind": kind, "values": values, "per_seed": per_seed,
            "version": data.get("linesam_version"), "digest": data.get("config_digest")}


def _cell(v: float | None, ci: list | None) -> str:
    if v is None:
        return "n/a"
    txt = f"{v:.4g}"
    return txt + (f" [{ci[0]:.4g}, {ci[1]:.4g}]" if ci else "")


def compare(folders: list[Path], out: Path, labels: list[str] | None = None) -> dict[str, Any]:
    """Write the side-by-side comparison of ``folders`` into ``out``; returns compare.json."""
    if len(folders) < 2:
        raise InputError("compare needs at least two run folders")
    labels = labels or [f.name or str(f) for f in folders]
    if len(labels) != len(folders) or len(set(labels)) != len(labels):
        labels = [f"{i + 1}:{lab}" for i, lab in enumerate(labels)]
    runs = [load_run(f) for f in folders]
    ensure_writable_dir(out)
    keys = sorted({k for r in runs for k in r["values"]},
                  key=lambda k: (k[0], k[1], METRICS.index(k[2])))
    rows = []
    for k in keys:
        rows.append([*k, *(r["values"].get(k, (None, None)) for r in runs)])
    pairs = []
    for i in range(len(runs)):
        for j in range(i + 1, len(runs)):
            for k in keys:
                a, b = runs[i]["per_seed"].get(k, {}), runs[j]["per_seed"].get(k, {})
                common = sorted(set(a) & set(b))
                if len(common) < 2:
                    continue
                res = S.paired([a[s] for s in common], [b[s] for s in common])
                if res is not None and res["n_nonzero"] > 0:
                    pairs.append({"a": labels[i], "b": labels[j], "condition": k[0],
                                  "backend": k[1], "metric": k[2], **res})
    result = {"runs": [{"label": lab, "folder": str(f), "kind": r["kind"],
                        "linesam_version": r["version"], "config_digest": r["digest"]}
                       for lab, f, r in zip(labels, folders, runs, strict=True)],
              "rows": [{"condition": c, "backend": b, "metric": m,
                        **{lab: v[0] for lab, v in zip(labels, vals, strict=True)}}
                       for c, b, m, *vals in rows],
              "paired": pairs}
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["condition", "backend", "metric", *labels])
    w.writerows([[c, b, m, *("" if v[0] is None else v[0] for v in vals)]
                 for c, b, m, *vals in rows])
    write_text(out / "compare.csv", buf.getvalue())
    lines = [f"# linesam comparison of {len(folders)} runs", "",
             "| run | folder | kind | linesam | config digest |", "|---|---|---|---|---|"]
    lines += [f"| {r['label']} | `{r['folder']}` | {r['kind']} | {r['linesam_version']} | "
              f"`{r['config_digest']}` |" for r in result["runs"]]
    lines += ["", "Values per condition and back-end (many seeds: mean [95 % bootstrap CI]); "
              "n/a where a run lacks the back-end or metric. Click a column header to sort "
              "(report.html).", ""]
    for cond in dict.fromkeys(r[0] for r in rows):
        lines += [f"## `{cond}`", "", "| back-end | metric | " + " | ".join(labels) + " |",
                  "|---" * (len(labels) + 2) + "|"]
        lines += [f"| {b} | {METRIC_LABELS.get(m, m)} | " + " | ".join(_cell(*v) for v in vals)
                  + " |"
                  for c, b, m, *vals in rows if c == cond]
        lines.append("")
    if pairs:
        lines += ["## Paired comparisons on shared seeds", "",
                  "Same back-end, same seeds, two runs: Wilcoxon signed-rank test of the "
                  "per-seed differences a - b, rank-biserial r (negative: a smaller).", "",
                  "| a | b | condition | back-end | metric | n | median a - b | p | r |",
                  "|---|---|---|---|---|---|---|---|---|"]
        lines += [f"| {p['a']} | {p['b']} | {p['condition']} | {p['backend']} | "
                  f"{METRIC_LABELS.get(p['metric'], p['metric'])} "
                  f"| {p['n']} | {p['median_diff']:+.4g} | "
                  f"{'n/a' if p['p_value'] is None else format(p['p_value'], '.3g')} | "
                  f"{p['rank_biserial']:+.2f} |" for p in pairs]
        lines.append("")
    write_report(out, "\n".join(lines))
    write_json(out / "compare.json", result)
    return result
