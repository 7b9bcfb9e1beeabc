"""SQL building blocks of the score store's DuckDB queries, and the opaque page tokens.

Every value from a caller is a bound parameter; column names used for ordering, aggregation and
metadata filters are checked against whitelists (:func:`check_field`, :func:`check_agg`,
:data:`IDENTIFIER`) before they are written into SQL.
"""

from __future__ import annotations

import base64
import json
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from storage.errors import SchemaError, ValueRangeError
from storage.scores.schema import AGENT_COLUMNS, AGGREGATIONS, OPTIONAL_SCORE_FIELDS, SCORE_FIELDS

IDENTIFIER = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,62}$")


@dataclass
class ScanQuery:
    """The FROM clause and WHERE conditions that select a run's agent rows (see ``ScoreScanner.query``)."""

    sql_from: str
    where: list[str]
    params: dict[str, Any]
    columns: frozenset[str]
    meta_columns: tuple[str, ...]
    register: dict[str, Any] = field(default_factory=dict)  # Arrow tables / datasets DuckDB scans by name

    def from_where(self, conds: Sequence[str] | None = None) -> str:
        """``<source> WHERE <conds>`` (default: this query's own conditions), for ``SELECT ... FROM``."""
        return f"{self.sql_from}{where_clause(self.where if conds is None else conds)}"


def as_arrow_table(meta: Any) -> pa.Table | None:
    """A metadata argument (Arrow table or list of dicts) as an Arrow table."""
    if meta is None:
        return None
    if isinstance(meta, pa.Table):
        return meta
    if isinstance(meta, Sequence):
        return pa.Table.from_pylist(list(meta))
    raise ValueRangeError("meta", f"metadata must be an Arrow table or a list of dicts, not {type(meta).__name__}",
                          "meta")


def arrow_table(cur, sql: str, params: Mapping[str, Any] | None = None) -> pa.Table:
    """Run ``sql`` and return its result as an Arrow table (no pandas, no extra row copy)."""
    params = dict(params or {})
    rel = cur.sql(sql, params=params) if params else cur.sql(sql)
    for name in ("to_arrow_table", "fetch_arrow_table", "arrow"):  # DuckDB 2.x, 1.x, older
        fn = getattr(rel, name, None)
        if fn is not None:
            t = fn()
            return t.read_all() if isinstance(t, pa.RecordBatchReader) else t
    raise RuntimeError("this DuckDB cannot return Arrow tables")


def used_params(params: Mapping[str, Any], sql: str) -> dict[str, Any]:
    """The named parameters that ``sql`` references (DuckDB refuses unused ones)."""
    return {k: v for k, v in params.items() if re.search(rf"\${re.escape(k)}\b", sql)}


def where_clause(conds: Sequence[str]) -> str:
    return (" WHERE " + " AND ".join(f"({c})" for c in conds)) if conds else ""


def agent_select(q: ScanQuery) -> str:
    cols = [f"s.{c} AS {c}" for c in AGENT_COLUMNS]
    for c in ("source", "size_bytes"):
        if c in q.columns:
            cols.append(f"s.{c} AS {c}")
    cols += [f'm."{c}" AS "{c}"' for c in q.meta_columns]
    return ", ".join(cols)


def check_field(name: str) -> str:
    known = SCORE_FIELDS + OPTIONAL_SCORE_FIELDS
    if name not in known:
        raise ValueRangeError("order", f"unknown score field {name!r} (one of {', '.join(known)})", "order")
    return name


def require_field(q: "ScanQuery", name: str, root) -> None:
    """An optional score field (novelty) must be in the run's files to rank by it."""
    if name in OPTIONAL_SCORE_FIELDS and name not in q.columns:
        raise SchemaError(root, f"the score files of this run have no {name} column: score with a model that has "
                                f"a latent density (models trained by this version, or reference:<name>)", name)


def check_agg(agg: str) -> str:
    if agg not in AGGREGATIONS:
        raise ValueRangeError("agg", f"unknown aggregation {agg!r} (one of {', '.join(AGGREGATIONS)})", "agg")
    return agg


def check_limit(v: Any, name: str, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= int(v) <= hi:
        raise ValueRangeError(name, f"{name}={v!r} must be an integer in 1..{hi}", name)
    return int(v)


def encode_page_token(digest: str, key: list) -> str:
    raw = json.dumps({"v": 1, "q": digest, "k": key}, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode_page_token(token: str, digest: str) -> list:
    try:
        raw = base64.urlsafe_b64decode(token + "=" * (-len(token) % 4))
        d = json.loads(raw)
        key = d["k"]
        ok = (d.get("v") == 1 and isinstance(key, list) and len(key) == 4 and isinstance(key[0], (int, float))
              and isinstance(key[1], str) and isinstance(key[2], str) and isinstance(key[3], int))
    except (ValueError, KeyError, TypeError):
        ok = False
    if not ok:
        raise ValueRangeError("page_token", "not a valid page token", "page_token")
    if d["q"] != digest:
        raise ValueRangeError("page_token", "page token belongs to a different query (run, order or filters "
                                            "changed)", "page_token")
    return key
