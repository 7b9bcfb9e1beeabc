"""A selection as a training manifest: one row per selected scenario, in selection order.

Columns: ``rank`` (1 = picked first), ``scenario_id``, ``shard_id``, ``shard_uri`` (where the
scenario's shard lives, from the catalogue), ``score`` (the selection's per-scenario score:
``agg`` of ``score_field`` over the agents its filters admit), ``score_field``, ``u_agent_max``,
``u_agent_mean`` and ``agents`` (over the scenario's scored agents), ``behaviour`` (the label of
its highest-U agent), ``behaviours`` (every distinct label, ``;``-joined), ``source``,
``size_bytes`` and ``minADE_mean`` (null without ground truth).

Written as Parquet, JSON Lines or CSV (:data:`EXPORT_FORMATS`), chosen by ``--format`` or the
file's extension. ``curator select --ids-out``, ``curator selections export`` and
``GET /v1/selections/{id}/export`` all call :func:`selection_table` and :func:`encode_table`.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.csv as pacsv
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.catalogue import Catalogue
from storage.errors import DataError, ValueRangeError
from storage.scores import ScoreStore
from storage.uri import atomic_write_bytes

EXPORT_FORMATS = ("parquet", "jsonl", "csv")
MEDIA_TYPES = {"parquet": "application/vnd.apache.parquet", "jsonl": "application/x-ndjson", "csv": "text/csv"}
_EXTENSIONS = {".parquet": "parquet", ".pq": "parquet", ".jsonl": "jsonl", ".ndjson": "jsonl", ".csv": "csv"}


def export_format(path: str | Path | None, fmt: str | None = None) -> str:
    """``fmt`` when given, else the format of ``path``'s extension (``.parquet``, ``.jsonl``,
    ``.csv``); a ``.txt`` or unknown extension without ``fmt`` is a ValueRangeError."""
    if fmt is not None:
        f = fmt.lower().lstrip(".")
        f = {"ndjson": "jsonl", "pq": "parquet"}.get(f, f)
        if f not in EXPORT_FORMATS:
            raise ValueRangeError(None, f"unknown export format {fmt!r}; choose one of {', '.join(EXPORT_FORMATS)}",
                                  "format")
        return f
    suffix = Path(str(path)).suffix.lower() if path is not None else ""
    if suffix not in _EXTENSIONS:
        raise ValueRangeError(path, f"cannot tell the export format from the extension {suffix or '(none)'!r}: "
                                    f"use .parquet, .jsonl or .csv, or pass --format", "format")
    return _EXTENSIONS[suffix]


def _agent_rows(store: ScoreStore, run_id: int, ids: Sequence[str], scored_only: bool) -> pa.Table:
    """The score rows of the selected scenarios (only the columns the manifest needs)."""
    snap = store.snapshot(run_id)
    have = store.columns(snap)
    cols = [c for c in ("scenario_id", "shard_id", "scored", "u_agent", "behaviour", "minADE", "source",
                        "size_bytes") if c in have]
    fs, _ = _uri.filesystem(snap.files[0])
    ds = pads.dataset([_uri.filesystem(f)[1] for f in snap.files], format="parquet", filesystem=fs)
    cond = pc.field("scenario_id").isin(pa.array(list(ids), pa.string()))
    if scored_only:
        cond = cond & pc.field("scored")
    return ds.to_table(columns=cols, filter=cond)


def _details(rows: pa.Table) -> dict[str, dict]:
    """Per scenario: U max/mean, agents, the top-U agent's behaviour, all behaviours, minADE mean."""
    df = rows.to_pandas()
    out: dict[str, dict] = {}
    if df.empty:
        return out
    df = df.sort_values(["scenario_id", "u_agent"], ascending=[True, False], kind="stable")
    for sid, g in df.groupby("scenario_id", sort=False):
        labels = sorted({b for b in g["behaviour"] if isinstance(b, str) and b}) if "behaviour" in g else []
        top = g["behaviour"].iloc[0] if "behaviour" in g else None
        ade = g["minADE"].dropna() if "minADE" in g else []
        out[sid] = {"u_agent_max": float(g["u_agent"].max()), "u_agent_mean": float(g["u_agent"].mean()),
                    "agents": int(len(g)), "behaviour": top or None, "behaviours": ";".join(labels),
                    "minADE_mean": float(ade.mean()) if len(ade) else None,
                    "source": g["source"].iloc[0] if "source" in g else None,
                    "size_bytes": int(g["size_bytes"].max()) if "size_bytes" in g else None}
    return out


def manifest_table(store: ScoreStore, catalogue: Catalogue | None, run_id: int, scenario_ids: Sequence[str],
                   agg: str = "max", score_field: str = "u_agent", filters=None) -> pa.Table:
    """The training manifest of ``scenario_ids`` (in that order) picked from scoring run ``run_id``."""
    ids = [str(i) for i in scenario_ids]
    meta = catalogue.shard_meta(store.snapshot(run_id).shard_ids) if catalogue is not None else None
    pool = store.scenario_scores(run_id, agg=agg, filters=filters, meta=meta, field=score_field)
    pool = pool.filter(pc.is_in(pool["scenario_id"], pa.array(ids, pa.string())))
    score = dict(zip(pool["scenario_id"].to_pylist(), pool["score"].to_pylist()))
    shard_of = dict(zip(pool["scenario_id"].to_pylist(), pool["shard_id"].to_pylist()))
    scored_only = True if filters is None else bool(dict(filters).get("scored_only", True))
    det = _details(_agent_rows(store, run_id, ids, scored_only))
    uris = {}
    if meta is not None:
        uris = dict(zip(meta["shard_id"].to_pylist(), meta["shard_uri"].to_pylist()))
    missing = [i for i in ids if i not in score]
    if missing:
        raise DataError(None, f"{len(missing)} selected scenario(s) are not in scoring run {run_id} "
                              f"(first: {missing[0]!r})", "scenario_ids")
    d = [det.get(i, {}) for i in ids]
    return pa.table({
        "rank": pa.array(np.arange(1, len(ids) + 1), pa.int32()),
        "scenario_id": pa.array(ids, pa.string()),
        "shard_id": pa.array([shard_of[i] for i in ids], pa.int64()),
        "shard_uri": pa.array([uris.get(shard_of[i]) for i in ids], pa.string()),
        "score": pa.array([score[i] for i in ids], pa.float64()),
        "score_field": pa.array([score_field] * len(ids), pa.string()),
        **{k: pa.array([x.get(k) for x in d], t) for k, t in (
            ("u_agent_max", pa.float64()), ("u_agent_mean", pa.float64()), ("agents", pa.int32()),
            ("behaviour", pa.string()), ("behaviours", pa.string()), ("source", pa.string()),
            ("size_bytes", pa.int64()), ("minADE_mean", pa.float64()))},
    })


def selection_table(store: ScoreStore, catalogue: Catalogue, selection_id: int) -> pa.Table:
    """The training manifest of a stored selection (its run, order, aggregation, field and filters)."""
    rec = catalogue.get_selection(selection_id, include_ids=True)
    inputs = rec.inputs or {}
    run_id = rec.scoring_run_id or inputs.get("scoring_run")
    if run_id is None:
        raise DataError(None, f"selection {selection_id} has no scoring run to export scores from", "selection_id")
    return manifest_table(store, catalogue, int(run_id), rec.scenario_ids or [], inputs.get("agg", "max"),
                          inputs.get("score_field", "u_agent"), inputs.get("filters"))


def _json_value(v):
    return None if isinstance(v, float) and not math.isfinite(v) else v


def encode_table(table: pa.Table, fmt: str) -> bytes:
    """The manifest as bytes of one format (Parquet zstd, JSON Lines, or CSV with a header)."""
    fmt = export_format(None, fmt)
    buf = io.BytesIO()
    if fmt == "parquet":
        pq.write_table(table, buf, compression="zstd")
    elif fmt == "csv":
        pacsv.write_csv(table, buf)
    else:
        for row in table.to_pylist():
            buf.write((json.dumps({k: _json_value(v) for k, v in row.items()}, allow_nan=False) + "\n").encode())
    return buf.getvalue()


def write_export(table: pa.Table, path: str | Path, fmt: str | None = None) -> dict:
    """Write the manifest to ``path`` atomically in ``fmt`` (default: by extension)."""
    fmt = export_format(path, fmt)
    atomic_write_bytes(path, encode_table(table, fmt))
    return {"path": str(path), "format": fmt, "rows": table.num_rows}


__all__ = ["EXPORT_FORMATS", "MEDIA_TYPES", "encode_table", "export_format", "manifest_table", "selection_table",
           "write_export"]
