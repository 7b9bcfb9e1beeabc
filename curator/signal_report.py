"""U-quality of a model on labelled data, and new-source detection against another corpus.

``curator evaluate`` calls these for every row; the numbers answer the two questions a data-ops
team asks before ranking by a signal: does it order agents by error (Spearman, R-AUC gap closure,
per agent and per scenario), and does it flag data unlike the training set (AUROC of
"new source" against the evaluation set, with ``--ood-data``)?
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
import pyarrow as pa

from model.checkpoint import LoadedModel
from model.signal_quality import auroc, ranking_quality, ranking_warning
from storage.scenario import Scenario

# signals that every single model produces per agent (predict_tables columns); novelty when fitted
SIGNALS = ("u_agent", "u_top", "u_agent_prob", "aleatoric", "epistemic", "u_cls", "novelty")


def row_quality(signals: dict[str, np.ndarray], min_ade: np.ndarray, min_fde: np.ndarray,
                scenario_ids: np.ndarray) -> dict[str, dict[str, float]]:
    """``{signal: {spearman_minADE, spearman_minFDE, gap_closure_minADE, ..._scenario}}``."""
    return {name: ranking_quality(sig, min_ade, scenario_ids, errors={"minFDE": min_fde})
            for name, sig in signals.items() if sig is not None}


def quality_warning(quality: dict[str, dict[str, float]], signal: str = "u_agent") -> str | None:
    return ranking_warning(quality.get(signal, {}).get("spearman_minADE", float("nan")))


def _signal_columns(lm: LoadedModel, scenarios: Iterable[Scenario], batch_size: int) -> dict[str, np.ndarray]:
    """Every agent present at the last observed step: its signals, as arrays."""
    from curator.predict import predict_tables

    tables = list(predict_tables(lm, scenarios, batch_size=batch_size, include_modes=False))
    if not tables:
        return {}
    t = pa.concat_tables(tables)
    return {c: t.column(c).to_numpy().astype(np.float64) for c in SIGNALS if c in t.column_names}


def new_source_detection(lm: LoadedModel, known: list[Scenario], new: list[Scenario],
                         batch_size: int = 32) -> dict:
    """AUROC of each signal for telling ``new``'s agents from ``known``'s (all present agents)."""
    a = _signal_columns(lm, known, batch_size)
    b = _signal_columns(lm, new, batch_size)
    out = {"agents_known": int(len(next(iter(a.values()), []))), "agents_new": int(len(next(iter(b.values()), [])))}
    out["auroc"] = {name: auroc(a[name], b[name]) for name in SIGNALS if name in a and name in b}
    return out


def quality_markdown(rows: list[dict]) -> list[str]:
    """The U-quality section of the evaluation report (one line per row and signal)."""
    lines = ["", "## U quality (does the signal rank errors?)", "",
             "Spearman per agent (minADE, minFDE) and per scenario (max signal vs mean minADE); R-AUC gap "
             "closure = (random - signal) / (random - oracle), 0 = random, 1 = the error itself.", "",
             "| method | signal | Spearman minADE | Spearman minFDE | gap closure | Spearman (scenario) | "
             "gap closure (scenario) |", "|---|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        for name, q in (r.get("u_quality") or {}).items():
            lines.append(f"| {r['name']} | {name} | {_f(q.get('spearman_minADE'))} | {_f(q.get('spearman_minFDE'))} | "
                         f"{_f(q.get('gap_closure_minADE'))} | {_f(q.get('spearman_minADE_scenario'))} | "
                         f"{_f(q.get('gap_closure_minADE_scenario'))} |")
    lines += [f"\n**Warning** ({r['name']}): {r['u_warning']}." for r in rows if r.get("u_warning")]
    ood = [r for r in rows if r.get("new_source")]
    if ood:
        lines += ["", "## New-source detection (AUROC, --ood-data agents vs evaluation agents)", "",
                  "| method | " + " | ".join(SIGNALS) + " | agents (eval / new) |",
                  "|---|" + "---:|" * len(SIGNALS) + "---:|"]
        for r in ood:
            ns = r["new_source"]
            cells = [_f(ns["auroc"].get(s)) for s in SIGNALS]
            lines.append(f"| {r['name']} | " + " | ".join(cells) + f" | {ns['agents_known']} / {ns['agents_new']} |")
    return lines


def _f(v) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3f}"


__all__ = ["SIGNALS", "new_source_detection", "quality_markdown", "quality_warning", "row_quality"]
