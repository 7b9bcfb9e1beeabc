"""Metrics per row (accuracy, R-AUC, ECE, U quality, new-source detection), the report dict
(metrics.json), its Markdown and CSV tables, and writing the report folder through a staging folder."""

from __future__ import annotations

import csv
import io
import os
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from curator.evaluation.features import FeatureSet, feature_set
from curator.evaluation.inference import clustered_present_signals
from curator.evaluation.request import EvaluationPlan
from curator.evaluation.rows import RowData, RowSet
from curator.signal_report import new_source_auroc, new_source_detection, quality_markdown, quality_warning, row_quality
from model.metrics import agent_metrics, aggregate, r_auc
from storage.shards import atomic_write_bytes, atomic_write_json
from storage.uri import json_safe

TABLE_COLUMNS = (
    "minADE",
    "wADE",
    "minFDE",
    "wFDE",
    "MR",
    "minADE R-AUC",
    "wADE R-AUC",
    "ECE",
    "time/scenario (s)",
    "parameters",
)
CSV_KEYS = (
    "minADE",
    "wADE",
    "minFDE",
    "wFDE",
    "MR",
    "minADE_RAUC",
    "wADE_RAUC",
    "ECE",
    "time_per_scenario_s",
    "parameters",
    "minADE_RAUC_random",
    "minADE_RAUC_oracle",
    "wADE_RAUC_random",
    "wADE_RAUC_oracle",
    "brier_minFDE",
    "agents",
    "method",
    "head",
    "num_modes",
)


def _clustered_new_source(r: RowData, plan: EvaluationPlan) -> dict:
    """The disagreement of an MC Dropout or Deep Ensemble row as a new-source detector, on the same
    agents as the single models' (every agent present at the last observed step); the known side
    was kept by the row's own run, so only the new source is sampled here."""
    req, spec = plan.request, r.spec
    kw = (dict(members=[m.model for m in spec.members]) if r.method == "ensemble"
          else dict(mc_model=spec.first.model, passes=req.mc_passes, seed=req.seed))
    new = feature_set(plan.ood_scenarios, spec.feature_config, req.batch_size).batches
    return new_source_auroc(r.present_signals, clustered_present_signals(new, spec.num_modes, **kw))


def row_metrics(r: RowData, fs: FeatureSet, plan: EvaluationPlan, log: Callable[[str], None]) -> dict:
    """One row of metrics.json: accuracy and calibration, R-AUC of U and its alternatives, U quality,
    and (single models, with ``ood_data``) new-source detection."""
    per = agent_metrics(r.loc, fs.y, fs.y_valid, r.pi)
    agg = aggregate(per, r.u)
    alt = {}
    for k, v in r.alt_u.items():
        alt[k] = {"minADE_RAUC": r_auc(per["minADE"], v), "wADE_RAUC": r_auc(per["wADE"], v)}
    quality = row_quality({r.uncertainty: r.u, **r.alt_u}, per["minADE"], per["minFDE"], fs.scene)
    ranking = "u_top" if "u_top" in quality else r.uncertainty  # what curator's selection ranks by
    signal_extra = {"u_quality": quality, "ranking_signal": ranking, "u_warning": quality_warning(quality, ranking),
                    "spearman_minADE": quality[ranking]["spearman_minADE"],
                    "gap_closure_minADE": quality[ranking]["gap_closure_minADE"]}
    if plan.ood_scenarios is not None and r.method == "model":
        log(f"{r.name}: new-source detection on {plan.request.ood_data}")
        signal_extra["new_source"] = new_source_detection(
            r.spec.first, plan.scenarios, plan.ood_scenarios, plan.request.batch_size
        )
    elif plan.ood_scenarios is not None and r.method in ("ensemble", "mc-dropout"):
        log(f"{r.name}: new-source detection on {plan.request.ood_data}")
        signal_extra["new_source"] = _clustered_new_source(r, plan)
    return {
        "name": r.name,
        "method": r.method,
        "head": r.spec.head,
        "num_modes": int(r.loc.shape[1]),
        "models": [m.path for m in r.spec.members],
        **agg,
        "time_per_scenario_s": r.seconds / max(fs.num_scenes, 1),
        "seconds_total": r.seconds,
        "parameters": int(r.parameters),
        "uncertainty": r.uncertainty,
        "alt_uncertainty": alt,
        **signal_extra,
        **r.extra,
    }


def build_report(plan: EvaluationPlan, rows: RowSet, threads: int, log: Callable[[str], None]) -> dict:
    """The metrics.json content, without ``plots`` and ``seconds`` (added when writing)."""
    req = plan.request
    report_rows = [row_metrics(r, rows.features[r.name], plan, log) for r in rows.rows]
    return {
        "data": str(plan.data),
        "num_scenarios": len(plan.scenarios),
        "num_agents": plan.num_agents,
        "evaluated_agents": "scored/focal agents present at the last observed step with a fully valid "
        "future",
        "threads": threads,
        "batch_size": req.batch_size,
        "seed": req.seed,
        "mc_passes": req.mc_passes,
        "error_target": req.error_target,
        "baselines": plan.names,
        "train_data": str(plan.train_data) if plan.train_data else None,
        "ood_data": str(req.ood_data) if req.ood_data else None,
        "ece_bins": 15,
        "rows": report_rows,
    }


def _fmt_params(n: int) -> str:
    return f"{n / 1e6:.2f}M" if n >= 1e6 else f"{n / 1e3:.1f}K" if n >= 1e3 else str(n)


def _table_rows(rows: list[dict]) -> list[list[str]]:
    out = []
    for r in rows:
        out.append(
            [
                r["name"],
                f"{r['minADE']:.3f}",
                f"{r['wADE']:.3f}",
                f"{r['minFDE']:.3f}",
                f"{r['wFDE']:.3f}",
                f"{r['MR']:.3f}",
                f"{r['minADE_RAUC']:.3f}",
                f"{r['wADE_RAUC']:.3f}",
                f"{r['ECE']:.3f}",
                f"{r['time_per_scenario_s']:.2e}",
                _fmt_params(r["parameters"]),
            ]
        )
    return out


def markdown(report: dict) -> str:
    """table.md: the comparison table, R-AUC references, U quality / new-source sections, figures."""
    rows = report["rows"]
    head = ["method", *TABLE_COLUMNS]
    lines = [
        f"# Evaluation: {report['data']}",
        "",
        (
            f"{report['num_agents']} evaluated agents (scored, full future) in {report['num_scenarios']} "
            f"scenarios; torch threads {report['threads']}, batch {report['batch_size']}, "
            f"seed {report['seed']}."
        ),
        "",
        "| " + " | ".join(head) + " |",
        "|" + "|".join(["---"] + ["---:"] * len(TABLE_COLUMNS)) + "|",
    ]
    lines += ["| " + " | ".join(r) + " |" for r in _table_rows(rows)]
    lines += [
        "",
        "R-AUC references (same errors as the row): random = mean error / 2, oracle = uncertainty = error.",
        "",
        "| method | uncertainty | minADE R-AUC (random / oracle) | wADE R-AUC (random / oracle) |",
        "|---|---|---:|---:|",
    ]
    for r in rows:
        lines.append(
            f"| {r['name']} | {r['uncertainty']} | {r['minADE_RAUC']:.3f} ({r['minADE_RAUC_random']:.3f} / "
            f"{r['minADE_RAUC_oracle']:.3f}) | {r['wADE_RAUC']:.3f} ({r['wADE_RAUC_random']:.3f} / "
            f"{r['wADE_RAUC_oracle']:.3f}) |"
        )
    lines += quality_markdown(rows)
    if report.get("plots"):
        lines += ["", "Figures: " + ", ".join(f"[{p}]({p})" for p in report["plots"])]
    return "\n".join(lines) + "\n"


def csv_table(rows: list[dict]) -> str:
    """table.csv: one line per row with the table's numbers and the R-AUC references."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["name", *CSV_KEYS])
    for r in rows:
        w.writerow([r["name"], *[r[k] for k in CSV_KEYS]])
    return buf.getvalue()


def write_report(
    out: Path, report: dict, figures: Callable[[Path], list[str]] | None, t_start: float
) -> None:
    """Write figures (``figures(staging)`` -> file names; None: none), metrics.json, table.md and
    table.csv into a staging folder inside ``out``, then move them in (no half-written report).
    Sets ``report["plots"]`` and ``report["seconds"]`` (since ``t_start``)."""
    out.mkdir(parents=True, exist_ok=True)
    umask = os.umask(0)
    os.umask(umask)
    staging = out / f".partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    try:
        report["plots"] = figures(staging) if figures is not None else []
        report["seconds"] = round(time.perf_counter() - t_start, 2)
        atomic_write_json(staging / "metrics.json", json_safe(report))
        atomic_write_bytes(staging / "table.md", markdown(report).encode())
        atomic_write_bytes(staging / "table.csv", csv_table(report["rows"]).encode())
        for f in sorted(staging.iterdir()):
            os.chmod(f, 0o666 & ~umask)  # temp-file writers create 0600 files
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
