"""The score-file schema: required and optional columns, and the check every table passes before it
is written (:func:`validate_score_table`).

Each row is one agent of one scenario; optional columns carry a fixed-size ``latent`` feature
vector (used by the diversity strategy), the scenario's ``size_bytes`` and ``source``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from storage.errors import SchemaError, ValueRangeError

SCORE_SCHEMA = pa.schema(
    [
        pa.field("scenario_id", pa.string(), nullable=False),
        pa.field("track_id", pa.string(), nullable=False),
        pa.field("agent_index", pa.int32(), nullable=False),
        pa.field("shard_id", pa.int64(), nullable=False),
        pa.field("scored", pa.bool_(), nullable=False),
        pa.field("focal", pa.bool_(), nullable=False),
        pa.field("behaviour", pa.string()),
        pa.field("u_agent", pa.float64(), nullable=False),
        pa.field("u_agent_prob", pa.float64(), nullable=False),
        pa.field("aleatoric", pa.float64(), nullable=False),
        pa.field("epistemic", pa.float64(), nullable=False),
        pa.field("u_cls", pa.float64(), nullable=False),
        pa.field("mode_probs", pa.list_(pa.float32())),
        pa.field("minADE", pa.float64()),  # null when the agent has no ground-truth future
        pa.field("minFDE", pa.float64()),
        pa.field("wADE", pa.float64()),
        pa.field("wFDE", pa.float64()),
    ]
)
# optional columns: name -> type (latent: fixed_size_list<float32>[D], any D, checked separately)
OPTIONAL_COLUMNS: dict[str, pa.DataType | None] = {
    "latent": None,
    "size_bytes": pa.int64(),
    "source": pa.string(),
    "agent_type": pa.int8(),
    "city": pa.string(),
    "rarity": pa.string(),
    "novelty": pa.float64(),  # -log latent density; present when the scoring model has one
    "u_top": pa.float64(),  # U of the top-probability mode (model.uncertainty); runs scored since it exists
}
UNCERTAINTY_FIELDS = ("u_agent", "u_agent_prob", "aleatoric", "epistemic", "u_cls")
ERROR_FIELDS = ("minADE", "minFDE", "wADE", "wFDE")
SCORE_FIELDS = UNCERTAINTY_FIELDS + ERROR_FIELDS
# score fields only some runs have (the scoring model decides): ranked by, but not in every file
OPTIONAL_SCORE_FIELDS = ("novelty", "u_top")
AGGREGATIONS = ("max", "mean", "focal")
AGENT_COLUMNS = ("scenario_id", "track_id", "agent_index", "shard_id", "scored", "focal", "behaviour") + SCORE_FIELDS


def check_id(v: Any, name: str) -> int:
    """A run or shard id: a non-negative integer."""
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or int(v) < 0:
        raise ValueRangeError(None, f"{name}={v!r} must be a non-negative integer", name)
    return int(v)


def validate_score_table(table: pa.Table, where: str | Path | None = None) -> pa.Table:
    """``table`` cast to the canonical score schema, or a DataError naming the column and the problem.

    Required columns must be present and castable; unknown columns are refused; uncertainty columns
    must be finite; NaN error metrics become nulls; (scenario_id, track_id) must be unique.
    """
    names = table.column_names
    missing = [f.name for f in SCORE_SCHEMA if f.name not in names]
    if missing:
        raise SchemaError(where, f"missing score columns {missing}", missing[0])
    unknown = [n for n in names if n not in SCORE_SCHEMA.names and n not in OPTIONAL_COLUMNS]
    if unknown:
        raise SchemaError(where, f"unknown columns {unknown} (allowed extras: {sorted(OPTIONAL_COLUMNS)})",
                          unknown[0])
    cols: dict[str, pa.ChunkedArray] = {}
    fields: list[pa.Field] = []
    for f in SCORE_SCHEMA:
        cols[f.name] = _cast(table.column(f.name), f.type, f.name, where)
        fields.append(f)
    for name, typ in OPTIONAL_COLUMNS.items():
        if name not in names:
            continue
        col = table.column(name)
        if name == "latent":
            col = _cast_latent(col, where)
            fields.append(pa.field(name, col.type))
        else:
            col = _cast(col, typ, name, where)
            fields.append(pa.field(name, typ))
        cols[name] = col
    for f in SCORE_SCHEMA:
        if not f.nullable and cols[f.name].null_count:
            raise ValueRangeError(where, f"{cols[f.name].null_count} null values in a required column", f.name)
    for name in UNCERTAINTY_FIELDS:
        arr = cols[name]
        if arr.length() and not pc.all(pc.is_finite(arr)).as_py():
            raise ValueRangeError(where, "non-finite (NaN/inf) values", name)
        if arr.length() and pc.any(pc.less(arr, 0)).as_py():
            raise ValueRangeError(where, "negative uncertainty values", name)
    for name in ERROR_FIELDS:
        arr = cols[name]
        if arr.length() and arr.null_count < arr.length():
            bad = pc.invert(pc.is_finite(arr))  # NaN / inf -> null (no ground truth)
            if pc.any(bad).as_py():
                cols[name] = pc.if_else(bad, pa.scalar(None, pa.float64()), arr)
    if "size_bytes" in cols and cols["size_bytes"].length() and pc.any(pc.less(cols["size_bytes"], 0)).as_py():
        raise ValueRangeError(where, "negative size_bytes", "size_bytes")
    out = pa.table(cols, schema=pa.schema(fields))
    if out.num_rows:
        keys = out.group_by(["scenario_id", "track_id"]).aggregate([([], "count_all")])
        if keys.num_rows != out.num_rows:
            dup = keys.filter(pc.greater(keys["count_all"], 1)).slice(0, 1).to_pylist()[0]
            raise ValueRangeError(where, f"agent ({dup['scenario_id']!r}, {dup['track_id']!r}) appears "
                                         f"{dup['count_all']} times", "track_id")
    return out


def _cast(col: pa.ChunkedArray, typ: pa.DataType, name: str, where) -> pa.ChunkedArray:
    if col.type == typ:
        return col
    if pa.types.is_list(typ) and (pa.types.is_fixed_size_list(col.type) or pa.types.is_large_list(col.type)
                                  or pa.types.is_list(col.type)):
        try:
            return pa.chunked_array([_to_list(c, typ) for c in col.chunks], typ)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
            raise SchemaError(where, f"column has type {col.type}, expected {typ} ({e})", name) from None
    if pa.types.is_dictionary(col.type):
        col = col.cast(col.type.value_type)
    try:
        return col.cast(typ, safe=True)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as e:
        raise SchemaError(where, f"column has type {col.type}, expected {typ} ({e})", name) from None


def _to_list(chunk: pa.Array, typ: pa.DataType) -> pa.Array:
    if pa.types.is_fixed_size_list(chunk.type):
        n = chunk.type.list_size
        offsets = pa.array(np.arange(len(chunk) + 1, dtype=np.int32) * n)
        values = chunk.flatten().cast(typ.value_type)
        arr = pa.ListArray.from_arrays(offsets, values, mask=chunk.is_null() if chunk.null_count else None)
        return arr
    return chunk.cast(typ)


def _cast_latent(col: pa.ChunkedArray, where) -> pa.ChunkedArray:
    t = col.type
    if not (pa.types.is_fixed_size_list(t) or pa.types.is_list(t) or pa.types.is_large_list(t)):
        raise SchemaError(where, f"column has type {t}, expected fixed_size_list<float32>", "latent")
    if col.null_count:
        raise ValueRangeError(where, f"{col.null_count} null latent vectors", "latent")
    if pa.types.is_fixed_size_list(t):
        dim = t.list_size
    else:
        lengths = pc.list_value_length(col)
        lo, hi = pc.min(lengths).as_py(), pc.max(lengths).as_py()
        if lo != hi:
            raise ValueRangeError(where, f"latent vectors have lengths {lo}..{hi}; they must share one size",
                                  "latent")
        dim = lo or 0
    if dim <= 0:
        raise ValueRangeError(where, "latent vectors are empty", "latent")
    typ = pa.list_(pa.float32(), dim)
    chunks = []
    for c in col.chunks:
        values = c.flatten()
        try:
            values = values.cast(pa.float32())
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as e:
            raise SchemaError(where, f"latent values are {values.type}, expected float32 ({e})", "latent") from None
        if len(values) and not pc.all(pc.is_finite(values)).as_py():
            raise ValueRangeError(where, "non-finite latent values", "latent")
        chunks.append(pa.FixedSizeListArray.from_arrays(values, dim))
    return pa.chunked_array(chunks, typ)
