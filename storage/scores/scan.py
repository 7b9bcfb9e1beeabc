"""The DuckDB side of the score store: one in-memory connection, a cursor per query, and the scan of a
run's files (with filters and an optional metadata join) that every query starts from.

Queries never materialise a run in pandas: DuckDB scans the Parquet files (a file list bound as a
parameter), aggregates and sorts out of core, and only results come back. Under an ``s3://`` root
the files are scanned through a ``pyarrow.dataset`` registered with DuckDB (no httpfs extension
needed); column projection and row-group statistics pruning still apply.
"""

from __future__ import annotations

import re
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import CorruptFileError, SchemaError, ValueRangeError
from storage.scores.filters import ScoreFilters, extra_conditions
from storage.scores.schema import SCORE_FIELDS, SCORE_SCHEMA
from storage.scores.snapshots import Snapshot, take_snapshot
from storage.scores.sql import IDENTIFIER, ScanQuery, arrow_table, as_arrow_table, used_params

# keeps a query valid when no file is left after pruning: an empty relation with the score columns
_EMPTY_SOURCE = ("(SELECT * FROM (SELECT NULL::VARCHAR AS scenario_id, NULL::VARCHAR AS track_id, "
                 "NULL::INTEGER AS agent_index, NULL::BIGINT AS shard_id, NULL::BOOLEAN AS scored, "
                 "NULL::BOOLEAN AS focal, NULL::VARCHAR AS behaviour, "
                 + ", ".join(f"NULL::DOUBLE AS {c}" for c in SCORE_FIELDS) + ") WHERE false) s")


class ScoreScanner:
    """A DuckDB connection over the score files under ``root`` (a directory or an ``s3://`` URI)."""

    def __init__(self, root: str | Path, threads: int | None = None, memory_limit: str | None = None):
        self.remote = _uri.is_remote(root)
        self.root = _uri.normalize(root) if self.remote else Path(root)
        self._con = duckdb.connect(":memory:")
        self._con.execute("SET preserve_insertion_order = false")
        if threads:
            self._con.execute(f"SET threads = {int(threads)}")
        if memory_limit:
            if not re.match(r"^\d+(\.\d+)?\s*[KMGT]i?B$", memory_limit):
                raise ValueRangeError("memory_limit", f"{memory_limit!r} is not a size like '4GB'", "memory_limit")
            self._con.execute(f"SET memory_limit = '{memory_limit}'")
        self._schema_cache: dict[str, frozenset[str]] = {}
        self._arrow_schemas: dict[str, pa.Schema] = {}  # remote files: full schemas for the dataset
        self._lock = threading.Lock()

    def close(self) -> None:
        self._con.close()

    def __enter__(self):
        return self

    def __exit__(self, *a) -> None:
        self.close()

    def snapshot(self, run_id: int) -> Snapshot:
        return take_snapshot(self.root, run_id)

    def columns(self, snap: Snapshot) -> frozenset[str]:
        """The columns present in any score file of the snapshot."""
        return self._columns(snap.files)

    # -- files -----------------------------------------------------------------------------------
    def _columns(self, files: Iterable[str]) -> frozenset[str]:
        cols: set[str] = set()
        for f in files:
            c = self._schema_cache.get(f)
            if c is None:
                try:
                    if self.remote:
                        fs, p = _uri.filesystem(f)
                        schema = pq.read_schema(p, filesystem=fs)
                        c = frozenset(schema.names)
                        with self._lock:
                            self._arrow_schemas[f] = schema
                    else:
                        c = frozenset(pq.read_schema(f).names)
                except (pa.ArrowException, OSError) as e:
                    raise CorruptFileError(f, f"not a readable score file ({e})") from None
                with self._lock:
                    self._schema_cache[f] = c
            cols |= c
        return frozenset(cols)

    def _dataset(self, files: Sequence[str]) -> pads.Dataset:
        """The remote score files as one Arrow dataset (columns unified by name, like union_by_name)."""
        self._columns(files)
        try:
            schema = pa.unify_schemas([self._arrow_schemas[f].remove_metadata() for f in files])
        except (pa.ArrowException, KeyError) as e:
            raise SchemaError(self.root, f"score files of this run have incompatible schemas ({e})") from None
        fs = _uri.filesystem(files[0])[0]
        return pads.FileSystemDataset.from_paths([_uri.filesystem(f)[1] for f in files], schema=schema,
                                                 format=pads.ParquetFileFormat(), filesystem=fs)

    # -- running SQL -----------------------------------------------------------------------------
    @contextmanager
    def _cursor(self, register: Mapping[str, pa.Table] | None = None) -> Iterator[duckdb.DuckDBPyConnection]:
        with self._lock:  # one DuckDB cursor (connection) per query; the parent is not thread-safe
            cur = self._con.cursor()
        try:
            for name, t in (register or {}).items():
                cur.register(name, t)
            yield cur
        finally:
            cur.close()

    def _run_sql(self, q: ScanQuery, sql: str, params: Mapping[str, Any] | None = None, arrow: bool = False):
        used = used_params({**q.params, **(params or {})}, sql)
        with self._cursor(q.register) as cur:
            try:
                if arrow:
                    return arrow_table(cur, sql, used)
                res = cur.execute(sql, used)
                names = [d[0] for d in res.description]
                return [dict(zip(names, row)) for row in res.fetchall()]
            except duckdb.IOException as e:
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None
            except duckdb.InvalidInputException as e:
                raise CorruptFileError(self.root, f"score files are not valid Parquet ({e})") from None
            except (pa.ArrowException, OSError) as e:  # remote scans surface Arrow / network errors
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None

    # -- the scan every query starts from --------------------------------------------------------
    def _query(self, run: int | Snapshot, filters: ScoreFilters | Mapping | None = None,
               meta: Any = None) -> ScanQuery:
        """The FROM clause + WHERE conditions for the agent rows of ``run`` that pass ``filters``."""
        snap = run if isinstance(run, Snapshot) else self.snapshot(run)
        f = ScoreFilters.of(filters)
        files = list(snap.files)
        if f.shard is not None:  # prune files by partition before DuckDB sees them
            keep = set(f.shard)
            files = [p for p, sid in zip(snap.files, snap.shard_ids) if sid in keep]
        params: dict[str, Any] = {}
        register: dict[str, Any] = {}
        columns = self._columns(files) if files else frozenset(SCORE_SCHEMA.names)
        if not files:
            sql_from = _EMPTY_SOURCE
        elif self.remote:  # no httpfs: DuckDB scans an Arrow dataset that reads through pyarrow's S3 client
            name = f"scores_{uuid.uuid4().hex[:12]}"
            register[name] = self._dataset(files)
            sql_from = f"{name} s"
        else:
            params["files"] = files
            sql_from = "read_parquet($files, union_by_name = true) s"
        mt = as_arrow_table(meta)
        meta_cols: tuple[str, ...] = ()
        if mt is not None:
            join, meta_cols = _meta_join(mt, columns, register)
            sql_from += join
        where = self._conditions(f, columns, mt, params)
        where += extra_conditions(f, columns, mt, params, register, self.root)
        return ScanQuery(sql_from, where, params, columns, meta_cols, register)

    def _conditions(self, f: ScoreFilters, columns: frozenset[str], mt: pa.Table | None,
                    params: dict[str, Any]) -> list[str]:
        """WHERE conditions for ``f`` (their values added to ``params``)."""
        where: list[str] = []
        if f.scored_only:
            where.append("s.scored")
        if f.focal_only:
            where.append("s.focal")
        if f.behaviour is not None:
            params["f_behaviour"] = list(f.behaviour)
            where.append("list_contains($f_behaviour, s.behaviour)")
        if f.source is not None:
            params["f_source"] = list(f.source)
            if "source" in columns:
                where.append("list_contains($f_source, s.source)")
            elif mt is not None and "shard_source" in mt.column_names:
                where.append("list_contains($f_source, m.shard_source)")
            elif mt is not None and "source" in mt.column_names:
                where.append("list_contains($f_source, m.source)")
            else:
                raise SchemaError(self.root, "the source filter needs a source column in the score files or "
                                             "shard metadata (a catalogue)", "source")
        for i, (col, values) in enumerate(f.metadata):
            if mt is None:
                raise ValueRangeError("filters", f"metadata filter on {col!r} needs a metadata table "
                                                 "(pass a catalogue or meta=)", "metadata")
            if col not in mt.column_names:
                raise ValueRangeError("filters", f"metadata filter on unknown column {col!r} (metadata has "
                                                 f"{', '.join(mt.column_names)})", "metadata")
            params[f"f_meta{i}"] = list(values)
            where.append(f'list_contains($f_meta{i}, m."{col}")')
        return where


def _meta_join(mt: pa.Table, columns: frozenset[str], register: dict[str, Any]) -> tuple[str, tuple[str, ...]]:
    """``LEFT JOIN`` of the metadata table ``mt`` (keyed by scenario_id, else shard_id), registered in
    ``register``; returns the join clause and the metadata columns the score files do not have."""
    key = "scenario_id" if "scenario_id" in mt.column_names else "shard_id"
    if key not in mt.column_names:
        raise SchemaError("meta", "metadata table needs a shard_id or scenario_id column", "shard_id")
    bad = [c for c in mt.column_names if not IDENTIFIER.match(c)]
    if bad:
        raise SchemaError("meta", f"metadata column {bad[0]!r} is not a plain identifier", bad[0])
    if mt.num_rows and mt.group_by([key]).aggregate([([], "count_all")]).num_rows != mt.num_rows:
        raise ValueRangeError("meta", f"metadata table has repeated {key} values", key)
    meta_cols = tuple(c for c in mt.column_names if c != key and c not in columns)
    name = f"meta_{uuid.uuid4().hex[:12]}"
    register[name] = mt
    return f' LEFT JOIN {name} m ON m."{key}" = s."{key}"', meta_cols
