"""U-quality of a model on labelled data, and new-source detection against another corpus.

``curator evaluate`` calls these for every row; the numbers answer the two questions a data-ops
team asks before ranking by a signal: does it order agents by error (Spearman, R-AUC gap closure,
per agent and per scenario), and does it flag data unlike the training set (AUROC of
"new source" against the evaluation set, with ``--ood-data``)?
"""

from __future__ import annotations

import math
import threading
from collections.abc import Iterable

import numpy as np
import pyarrow as pa
import pyarrow.dataset as pads

from model.checkpoint import LoadedModel
from model.signal_quality import auroc_interval, ranking_quality, ranking_warning
from storage import uri as _uri
from storage.scenario import Scenario
from storage.scores import ScoreStore

# signals that every single model produces per agent (predict_tables columns); novelty when fitted
SIGNALS = ("u_agent", "u_top", "u_agent_prob", "aleatoric", "epistemic", "u_cls", "novelty")
CLUSTERED_SIGNALS = ("cluster variance", "slot_variance")  # MC Dropout / Deep Ensemble rows


def row_quality(signals: dict[str, np.ndarray], min_ade: np.ndarray, min_fde: np.ndarray,
                scenario_ids: np.ndarray) -> dict[str, dict[str, float]]:
    """``{signal: {spearman_minADE, spearman_minFDE, gap_closure_minADE, ..._scenario}}``."""
    return {name: ranking_quality(sig, min_ade, scenario_ids, errors={"minFDE": min_fde})
            for name, sig in signals.items() if sig is not None}


def quality_warning(quality: dict[str, dict[str, float]], signal: str = "u_agent") -> str | None:
    return ranking_warning(quality.get(signal, {}).get("spearman_minADE", float("nan")))


def _finite_or_none(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


_RUN_QUALITY: dict[tuple, dict] = {}  # (root, run, snapshot digest) -> result; score files are immutable
_RUN_QUALITY_LOCK = threading.Lock()


def run_u_quality(store: ScoreStore, run_id: int) -> dict:
    """U quality of a scoring run on its labelled scored agents (those with a minADE): Spearman(U,
    minADE / minFDE) per agent and per scenario, R-AUC gap closure, and ``warning``, a plain sentence
    when U does not rank errors (:func:`model.signal_quality.ranking_warning`). ``signal`` is what the
    uncertainty strategy ranks by (``u_top`` when the run has it, else ``u_agent``). Without labelled
    agents the numbers are None and ``labelled_agents`` is 0. Cached per snapshot of the run's files."""
    from curator.select import uncertainty_field

    snap = store.snapshot(run_id)
    key = (str(store.root), int(run_id), snap.digest)
    with _RUN_QUALITY_LOCK:
        if key in _RUN_QUALITY:
            return dict(_RUN_QUALITY[key])
    signal = uncertainty_field(store, snap)
    have = store.columns(snap)
    cols = ["scenario_id", signal] + [c for c in ("minADE", "minFDE") if c in have]
    t = pa.table({c: pa.array([], pa.float64()) for c in cols}) if "minADE" not in have else _labelled(snap, cols)
    res: dict = {"signal": signal, "labelled_agents": t.num_rows}
    if t.num_rows:
        err = {"minFDE": t["minFDE"].to_numpy()} if "minFDE" in cols else None
        q = ranking_quality(t[signal].to_numpy(), t["minADE"].to_numpy(), t["scenario_id"].to_numpy(zero_copy_only=False),
                            errors=err)
        res.update({k: _finite_or_none(v) for k, v in q.items()})
        res["warning"] = ranking_warning(q["spearman_minADE"])
    else:
        res["warning"] = None  # nothing to say without labels (the report says so in labelled_agents)
    res["ranks_errors"] = None if not t.num_rows else res["warning"] is None
    with _RUN_QUALITY_LOCK:
        if len(_RUN_QUALITY) > 256:
            _RUN_QUALITY.clear()
        _RUN_QUALITY[key] = dict(res)
    return res


def _labelled(snap, cols: list[str]) -> pa.Table:
    """The scored agents with ground truth of one snapshot (only ``cols``)."""
    fs, _ = _uri.filesystem(snap.files[0])
    ds = pads.dataset([_uri.filesystem(f)[1] for f in snap.files], format="parquet", filesystem=fs)
    return ds.to_table(columns=cols, filter=pads.field("scored") & ~pads.field("minADE").is_null())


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
    return new_source_auroc(_signal_columns(lm, known, batch_size), _signal_columns(lm, new, batch_size))


def new_source_auroc(known: dict[str, np.ndarray], new: dict[str, np.ndarray]) -> dict:
    """Agent counts and the AUROC (with its 95 % DeLong interval) of every signal both sides have, for
    telling ``new``'s agents from ``known``'s (high signal = new)."""
    out = {"agents_known": int(len(next(iter(known.values()), []))),
           "agents_new": int(len(next(iter(new.values()), [])))}
    ci = {name: auroc_interval(known[name], new[name]) for name in known if name in new}
    out["auroc"] = {name: c["auroc"] for name, c in ci.items()}
    out["auroc_ci95"] = {name: [c["ci_low"], c["ci_high"]] for name, c in ci.items()}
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
            lines.append(f"| {r['name']} | {name} | {fmt3(q.get('spearman_minADE'))} | {fmt3(q.get('spearman_minFDE'))} | "
                         f"{fmt3(q.get('gap_closure_minADE'))} | {fmt3(q.get('spearman_minADE_scenario'))} | "
                         f"{fmt3(q.get('gap_closure_minADE_scenario'))} |")
    lines += [f"\n**Warning** ({r['name']}): {r['u_warning']}." for r in rows if r.get("u_warning")]
    ood = [r for r in rows if r.get("new_source")]
    if ood:
        extra = [s for s in CLUSTERED_SIGNALS if any(s in r["new_source"]["auroc"] for r in ood)]
        cols = list(SIGNALS) + extra
        lines += ["", "## New-source detection (AUROC, --ood-data agents vs evaluation agents)", "",
                  "| method | " + " | ".join(cols) + " | agents (eval / new) |",
                  "|---|" + "---:|" * len(cols) + "---:|"]
        for r in ood:
            ns = r["new_source"]
            cells = [fmt3(ns["auroc"].get(s)) + _ci(ns.get("auroc_ci95", {}).get(s)) for s in cols]
            lines.append(f"| {r['name']} | " + " | ".join(cells) + f" | {ns['agents_known']} / {ns['agents_new']} |")
        lines += ["", "[95 % DeLong interval; it treats agents as independent, so it is too narrow when the new "
                      "source is a few scenes.]"]
    return lines


def _ci(c) -> str:
    return "" if not c or any(v is None or not np.isfinite(v) for v in c) else f" [{c[0]:.2f}, {c[1]:.2f}]"


def fmt3(v) -> str:
    """A figure at 3 decimals; "n/a" for a missing or non-finite one."""
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3f}"


__all__ = ["CLUSTERED_SIGNALS", "SIGNALS", "fmt3", "new_source_auroc", "new_source_detection", "quality_markdown", "quality_warning", "row_quality", "run_u_quality"]
