"""The score store: immutable per-agent score files (Parquet) queried with DuckDB.

Layout (one file per scoring run and shard, written once by the scoring job)::

    <root>/run=<run_id>/shard=<shard_id>.parquet

Each row is one agent of one scenario (see :data:`SCORE_SCHEMA`); optional columns carry a
fixed-size ``latent`` feature vector (used by the diversity strategy), the scenario's ``size_bytes``
and ``source``. Files are written to a temporary name and hard-linked into place, which fails when
the name exists: a score file is never overwritten (immutability), so a query that lists a run's
files sees a consistent snapshot, and a pagination cursor stays valid while new files arrive.

Queries never materialise a run in pandas: DuckDB scans the Parquet files (a file list bound as a
parameter), aggregates and sorts out of core, and only results (top-k rows, a page, per-scenario
scores) come back as Arrow or Python rows. Every value from a caller is a bound parameter; column
names used for ordering / aggregation / metadata filters are checked against whitelists.

Pagination (:meth:`ScoreStore.page`) is keyset-based: rows are ordered by
``(score, scenario_id, track_id, shard_id)`` (descending score by default) and the opaque
``next_page_token`` is the URL-safe base64 of a small JSON object holding the last key plus a digest
of the query (run, order, direction, filters), so a token cannot be replayed against another query.
Rows that exist when paging starts are visited exactly once; rows of files added meanwhile appear
if they sort after the cursor.

The root may be an ``s3://bucket/prefix`` URI (:mod:`storage.uri`). A score file is then written
locally and uploaded as one object (visible whole or not at all; immutability is checked before
the upload — S3 has no exclusive create here, so two writers racing on one name is last-wins), and
queries scan the objects through a ``pyarrow.dataset`` registered with DuckDB (no httpfs extension
needed); column projection and row-group statistics pruning still apply. Local roots are unchanged.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import os
import re
import tempfile
import threading
import uuid
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import duckdb
import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import CorruptFileError, DataError, NotFoundError, SchemaError, ValueRangeError

SCORES_SCHEMA_VERSION = 1
SCORES_KEY = b"curator.scores"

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
}
UNCERTAINTY_FIELDS = ("u_agent", "u_agent_prob", "aleatoric", "epistemic", "u_cls")
ERROR_FIELDS = ("minADE", "minFDE", "wADE", "wFDE")
SCORE_FIELDS = UNCERTAINTY_FIELDS + ERROR_FIELDS
AGGREGATIONS = ("max", "mean", "focal")
ROW_GROUP_ROWS = 65536
_IDENT = re.compile(r"^[A-Za-z_][A-Za-z0-9_]{0,62}$")
_FILE_RE = re.compile(r"^shard=(\d+)\.parquet$")
_RUN_RE = re.compile(r"^run=(\d+)$")
AGENT_COLUMNS = ("scenario_id", "track_id", "agent_index", "shard_id", "scored", "focal", "behaviour") + SCORE_FIELDS


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def score_path(root: str | Path, run_id: int, shard_id: int) -> Path | str:
    """``<root>/run=<id>/shard=<id>.parquet``: a Path under a local root, an ``s3://`` URI under a remote one."""
    base = _uri.normalize(root) if _uri.is_remote(root) else Path(root)
    return base / f"run={_check_id(run_id, 'run_id')}" / f"shard={_check_id(shard_id, 'shard_id')}.parquet"


def score_file_rows(path: str | Path) -> int | None:
    """Row count of an existing score file (local or ``s3://``), None when there is none."""
    if not _uri.exists(path):
        return None
    try:
        if _uri.is_remote(path):
            return pq.ParquetFile(_uri.open_input(path)).metadata.num_rows
        return pq.ParquetFile(path).metadata.num_rows
    except (pa.ArrowException, OSError) as e:
        raise CorruptFileError(path, f"not a readable score file ({e})") from None


def _check_id(v: Any, name: str) -> int:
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


def write_score_file(path: str | Path, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> dict:
    """Validate ``table`` and write it to ``path`` atomically, never replacing an existing file.

    When ``path`` is named ``shard=<id>.parquet`` every row's shard_id must equal ``<id>``.
    Returns ``{"path", "rows", "bytes", "sha256"}``. ``path`` may be an ``s3://`` URI.
    """
    remote = _uri.is_remote(path)
    path = _uri.normalize(path) if remote else Path(path)
    if _uri.exists(path):
        raise DataError(path, "score file already exists; score files are immutable (write a new run)")
    table = validate_score_table(table, path)
    m = _FILE_RE.match(path.name)
    if m and table.num_rows:
        ids = pc.unique(table["shard_id"]).to_pylist()
        if ids != [int(m.group(1))]:
            raise ValueRangeError(path, f"file is for shard {m.group(1)} but rows have shard_id {sorted(ids)[:5]}",
                                  "shard_id")
    table = _layout(table)
    md = {"schema_version": SCORES_SCHEMA_VERSION, "rows": table.num_rows, "sorted_by": _LAYOUT,
          **(metadata or {})}
    table = table.replace_schema_metadata({SCORES_KEY: json.dumps(md, sort_keys=True, default=str).encode()})
    if remote:
        return _write_remote(path, table)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        _write_parquet(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        try:
            os.link(tmp, path)  # atomic and exclusive: fails when `path` exists
        except FileExistsError:
            raise DataError(path, "score file already exists; score files are immutable") from None
        except OSError:  # file system without hard links: best-effort exclusive rename
            if path.exists():
                raise DataError(path, "score file already exists; score files are immutable") from None
            os.rename(tmp, path)
        _fsync_dir(path.parent)
    finally:
        tmp.unlink(missing_ok=True)
    digest = hashlib.sha256(path.read_bytes()).hexdigest()
    return {"path": str(path), "rows": table.num_rows, "bytes": path.stat().st_size, "sha256": digest}


def _write_parquet(table: pa.Table, where) -> None:
    pq.write_table(table, where, compression="zstd", row_group_size=ROW_GROUP_ROWS,
                   use_dictionary=["scenario_id", "behaviour", "source", "city", "rarity"])


def _write_remote(path: str, table: pa.Table) -> dict:
    """Write the file locally, then upload it as one object (see :func:`storage.uri.put_file`)."""
    fd, tmp = tempfile.mkstemp(prefix=".curator-score-", suffix=".parquet")
    os.close(fd)
    try:
        _write_parquet(table, tmp)
        if _uri.exists(path):  # re-check right before the upload (no exclusive create on S3)
            raise DataError(path, "score file already exists; score files are immutable")
        _uri.put_file(tmp, path)
        data = Path(tmp).read_bytes()
    finally:
        Path(tmp).unlink(missing_ok=True)
    return {"path": str(path), "rows": table.num_rows, "bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}


_LAYOUT = "scenario max u_agent desc, scenario_id, u_agent desc, track_id"


def _layout(table: pa.Table) -> pa.Table:
    """Rows grouped by scenario (agents of one scenario contiguous: cheap per-scenario aggregation),
    scenarios in descending order of their highest U (row-group max statistics then fall along the
    file, so top-k / keyset queries on U skip whole row groups); inside a scenario, agents by
    descending U. (scenario_id, track_id) is unique, so this is a total, deterministic order."""
    if table.num_rows == 0:
        return table
    enc = pc.dictionary_encode(table["scenario_id"].combine_chunks())
    codes = enc.indices.to_numpy(zero_copy_only=False)
    smax = np.full(len(enc.dictionary), -np.inf)
    np.maximum.at(smax, codes, table["u_agent"].to_numpy())
    keys = pa.table({"m": pa.array(smax[codes]), "s": table["scenario_id"], "u": table["u_agent"],
                     "t": table["track_id"]})
    order = pc.sort_indices(keys, sort_keys=[("m", "descending"), ("s", "ascending"), ("u", "descending"),
                                             ("t", "ascending")])
    return table.take(order)


def _fsync_dir(d: Path) -> None:
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------------------------
# filters
# --------------------------------------------------------------------------------------------
def _tuple(v: Any, conv=str) -> tuple | None:
    if v is None:
        return None
    if isinstance(v, (str, int, float, bool)) and not isinstance(v, (list, tuple)):
        v = [v]
    return tuple(sorted({conv(x) for x in v}))


@dataclass(frozen=True)
class ScoreFilters:
    """Which agent rows a query considers. ``metadata`` filters columns of the metadata table passed
    with the query (shard metadata from the catalogue, or any table keyed by shard_id/scenario_id)."""

    source: tuple[str, ...] | None = None
    shard: tuple[int, ...] | None = None
    behaviour: tuple[str, ...] | None = None
    metadata: tuple[tuple[str, tuple], ...] = ()
    scored_only: bool = True
    focal_only: bool = False

    KEYS = ("source", "shard", "behaviour", "metadata", "scored_only", "focal_only")

    @staticmethod
    def of(f: "ScoreFilters | Mapping[str, Any] | None") -> "ScoreFilters":
        if f is None:
            return ScoreFilters()
        if isinstance(f, ScoreFilters):
            return f
        if not isinstance(f, Mapping):
            raise ValueRangeError("filters", f"filters must be a mapping, not {type(f).__name__}", "filters")
        unknown = sorted(set(f) - set(ScoreFilters.KEYS))
        if unknown:
            raise ValueRangeError("filters", f"unknown filter keys {unknown} (allowed: {', '.join(ScoreFilters.KEYS)})",
                                  unknown[0])
        meta = f.get("metadata") or {}
        if not isinstance(meta, Mapping):
            raise ValueRangeError("filters", "metadata filter must be a mapping of column -> value(s)", "metadata")
        for k in meta:
            if not isinstance(k, str) or not _IDENT.match(k):
                raise ValueRangeError("filters", f"metadata column {k!r} is not a plain identifier", "metadata")

        def shard_id(x: Any) -> int:
            try:
                return _check_id(int(x), "shard")
            except (TypeError, ValueError):
                raise ValueRangeError("filters", f"shard {x!r} is not a shard id", "shard") from None

        empties = [k for k in ("source", "shard", "behaviour") if f.get(k) is not None and _tuple(f.get(k)) == ()]
        if empties:
            raise ValueRangeError("filters", f"filter {empties[0]} is an empty list (matches nothing)", empties[0])
        return ScoreFilters(
            source=_tuple(f.get("source")),
            shard=_tuple(f.get("shard"), shard_id),
            behaviour=_tuple(f.get("behaviour")),
            metadata=tuple(sorted((k, tuple(sorted(_tuple(v, lambda x: x) or (), key=repr))) for k, v in meta.items())),
            scored_only=bool(f.get("scored_only", True)),
            focal_only=bool(f.get("focal_only", False)),
        )

    def canonical(self) -> dict:
        """A JSON-able, order-independent form (for manifests, hashes and cursor digests)."""
        d: dict[str, Any] = {"scored_only": self.scored_only}
        if self.focal_only:
            d["focal_only"] = True
        for k in ("source", "shard", "behaviour"):
            v = getattr(self, k)
            if v is not None:
                d[k] = list(v)
        if self.metadata:
            d["metadata"] = {k: list(v) for k, v in self.metadata}
        return d


# --------------------------------------------------------------------------------------------
# the query layer
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Snapshot:
    """The score files of one run at one moment (files are immutable, so this pins the data)."""

    run_id: int
    files: tuple[str, ...]
    shard_ids: tuple[int, ...]
    digest: str  # sha256 over "name size" lines: changes when a file is added

    def to_dict(self) -> dict:
        return {"run_id": self.run_id, "files": len(self.files), "digest": self.digest}


@dataclass
class _Query:
    sql_from: str
    where: list[str]
    params: dict[str, Any]
    columns: frozenset[str]
    meta_columns: tuple[str, ...]
    register: dict[str, Any] = field(default_factory=dict)  # Arrow tables / datasets DuckDB scans by name


def _as_arrow(meta: Any) -> pa.Table | None:
    if meta is None:
        return None
    if isinstance(meta, pa.Table):
        return meta
    if isinstance(meta, Sequence):
        return pa.Table.from_pylist(list(meta))
    raise ValueRangeError("meta", f"metadata must be an Arrow table or a list of dicts, not {type(meta).__name__}",
                          "meta")


class ScoreStore:
    """DuckDB queries over ``<root>/run=<id>/shard=<id>.parquet``. Thread-safe (a cursor per query).
    ``root`` may be an ``s3://`` URI (then :attr:`root` is a :class:`storage.uri.RemotePath`)."""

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

    def __enter__(self) -> "ScoreStore":
        return self

    def __exit__(self, *a) -> None:
        self.close()

    # -- files ---------------------------------------------------------------------------------
    def path(self, run_id: int, shard_id: int) -> Path:
        return score_path(self.root, run_id, shard_id)

    def write(self, run_id: int, shard_id: int, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> dict:
        md = {"run_id": int(run_id), "shard_id": int(shard_id), **(metadata or {})}
        return write_score_file(self.path(run_id, shard_id), table, md)

    def runs(self) -> list[int]:
        if self.remote:
            return sorted(int(m.group(1)) for name, _, is_file in _uri.list_dir(self.root)
                          if not is_file and (m := _RUN_RE.match(name)))
        if not self.root.is_dir():
            return []
        return sorted(int(m.group(1)) for p in self.root.iterdir() if (m := _RUN_RE.match(p.name)) and p.is_dir())

    def _remote_snapshot(self, run_id: int) -> Snapshot:
        d = self.root / f"run={run_id}"
        found = sorted((int(m.group(1)), name, size) for name, size, is_file in _uri.list_dir(d)
                       if is_file and (m := _FILE_RE.match(name)))
        if not found:
            raise NotFoundError(d, f"scoring run {run_id} has no score files under {self.root}")
        h = hashlib.sha256()
        for _, name, size in found:
            h.update(f"{name} {size}\n".encode())
        return Snapshot(run_id, tuple(str(d / name) for _, name, _ in found), tuple(i for i, _, _ in found),
                        h.hexdigest())

    def snapshot(self, run_id: int) -> Snapshot:
        run_id = _check_id(run_id, "run_id")
        if self.remote:
            return self._remote_snapshot(run_id)
        d = self.root / f"run={run_id}"
        if not d.is_dir():
            raise NotFoundError(d, f"scoring run {run_id} has no score files under {self.root}")
        found = []
        for p in d.iterdir():
            m = _FILE_RE.match(p.name)
            if m and p.is_file():
                found.append((int(m.group(1)), p))
        if not found:
            raise NotFoundError(d, f"scoring run {run_id} has no score files")
        found.sort()
        h = hashlib.sha256()
        for _, p in found:
            h.update(f"{p.name} {p.stat().st_size}\n".encode())
        return Snapshot(run_id, tuple(str(p) for _, p in found), tuple(i for i, _ in found), h.hexdigest())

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

    def _run_sql(self, q: _Query, sql: str, params: Mapping[str, Any] | None = None, arrow: bool = False):
        used = _used({**q.params, **(params or {})}, sql)
        with self._cursor(q.register) as cur:
            try:
                if arrow:
                    return _arrow(cur, sql, used)
                res = cur.execute(sql, used)
                names = [d[0] for d in res.description]
                return [dict(zip(names, row)) for row in res.fetchall()]
            except duckdb.IOException as e:
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None
            except duckdb.InvalidInputException as e:
                raise CorruptFileError(self.root, f"score files are not valid Parquet ({e})") from None
            except (pa.ArrowException, OSError) as e:  # remote scans surface Arrow / network errors
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None

    def _query(self, run: int | Snapshot, filters: ScoreFilters | Mapping | None = None, meta: Any = None) -> _Query:
        """The FROM clause + WHERE conditions for the agent rows of ``run`` that pass ``filters``."""
        snap = run if isinstance(run, Snapshot) else self.snapshot(run)
        f = ScoreFilters.of(filters)
        files = list(snap.files)
        if f.shard is not None:  # prune files by partition before DuckDB sees them
            keep = set(f.shard)
            files = [p for p, sid in zip(snap.files, snap.shard_ids) if sid in keep]
        params: dict[str, Any] = {}
        where: list[str] = []
        register: dict[str, pa.Table] = {}
        columns = self._columns(files) if files else frozenset(SCORE_SCHEMA.names)
        if not files:
            # keep the query valid: an empty relation with the score columns
            sql_from = "(SELECT * FROM (SELECT NULL::VARCHAR AS scenario_id, NULL::VARCHAR AS track_id, " \
                       "NULL::INTEGER AS agent_index, NULL::BIGINT AS shard_id, NULL::BOOLEAN AS scored, " \
                       "NULL::BOOLEAN AS focal, NULL::VARCHAR AS behaviour, " + \
                       ", ".join(f"NULL::DOUBLE AS {c}" for c in SCORE_FIELDS) + ") WHERE false) s"
        elif self.remote:  # no httpfs: DuckDB scans an Arrow dataset that reads through pyarrow's S3 client
            name = f"scores_{uuid.uuid4().hex[:12]}"
            register[name] = self._dataset(files)
            sql_from = f"{name} s"
        else:
            params["files"] = files
            sql_from = "read_parquet($files, union_by_name = true) s"
        mt = _as_arrow(meta)
        meta_cols: tuple[str, ...] = ()
        if mt is not None:
            key = "scenario_id" if "scenario_id" in mt.column_names else "shard_id"
            if key not in mt.column_names:
                raise SchemaError("meta", "metadata table needs a shard_id or scenario_id column", "shard_id")
            bad = [c for c in mt.column_names if not _IDENT.match(c)]
            if bad:
                raise SchemaError("meta", f"metadata column {bad[0]!r} is not a plain identifier", bad[0])
            if mt.num_rows and mt.group_by([key]).aggregate([([], "count_all")]).num_rows != mt.num_rows:
                raise ValueRangeError("meta", f"metadata table has repeated {key} values", key)
            meta_cols = tuple(c for c in mt.column_names if c != key and c not in columns)
            name = f"meta_{uuid.uuid4().hex[:12]}"
            register[name] = mt
            sql_from += f' LEFT JOIN {name} m ON m."{key}" = s."{key}"'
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
        return _Query(sql_from, where, params, columns, meta_cols, register)

    # -- agent-level queries -------------------------------------------------------------------
    def scenario_agents(self, run: int | Snapshot, scenario_id: str) -> list[dict]:
        """Every scored row of one scenario (all its agents present at the last observed step), in agent
        order; [] when the run has no such scenario."""
        q = self._query(run, {"scored_only": False})
        sql = (f"SELECT {_agent_select(q)} FROM {q.sql_from}{_where(q.where + ['s.scenario_id = $sid'])} "
               f"ORDER BY s.agent_index, s.track_id")
        return self._run_sql(q, sql, {"sid": str(scenario_id)})

    def histogram(self, run: int | Snapshot, field: str = "u_agent", bins: int = 30) -> dict:
        """Equal-width histogram of ``field`` over the run's scored agents: ``{"agents", "missing",
        "min", "max", "edges", "counts"}`` (NULLs counted as missing; one bin when all values are equal)."""
        field = _check_field(field)
        bins = _check_limit(bins, "bins", 10_000)
        q = self._query(run, {"scored_only": True})
        row = self._run_sql(q, f"SELECT count(s.{field}) AS n, count(*) - count(s.{field}) AS missing, "
                               f"min(s.{field}) AS lo, max(s.{field}) AS hi FROM {q.sql_from}{_where(q.where)}")[0]
        n, missing, lo, hi = int(row["n"]), int(row["missing"]), row["lo"], row["hi"]
        if n == 0 or lo is None or not (math.isfinite(lo) and math.isfinite(hi)):
            return {"agents": 0, "missing": missing, "min": None, "max": None, "edges": [], "counts": []}
        lo, hi = float(lo), float(hi)
        nb = bins if hi > lo else 1
        width = (hi - lo) / bins if hi > lo else 1.0
        edges = [lo + i * width for i in range(nb + 1)]
        rows = self._run_sql(q, f"SELECT least(CAST(floor((s.{field} - $lo) / $w) AS BIGINT), {nb - 1}) AS b, "
                                f"count(*) AS c FROM {q.sql_from}{_where(q.where + [f's.{field} IS NOT NULL'])} "
                                f"GROUP BY 1", {"lo": lo, "w": width})
        counts = [0] * nb
        for r in rows:
            counts[max(0, min(nb - 1, int(r["b"])))] += int(r["c"])
        return {"agents": n, "missing": missing, "min": lo, "max": hi, "edges": edges, "counts": counts}

    def count(self, run: int | Snapshot, filters=None, meta=None) -> int:
        q = self._query(run, filters, meta)
        return int(self._run_sql(q, f"SELECT count(*) AS n FROM {q.sql_from}{_where(q.where)}")[0]["n"])

    def top_agents(self, run: int | Snapshot, k: int = 100, order: str = "u_agent", filters=None, meta=None,
                   ascending: bool = False) -> list[dict]:
        """The ``k`` agent rows with the highest (``ascending``: lowest) ``order`` score."""
        k = _check_limit(k, "k", 1_000_000)
        order = _check_field(order)
        q = self._query(run, filters, meta)
        return self._top_rows(q, q.where + [f"s.{order} IS NOT NULL"], order, ascending, k)

    def _top_rows(self, q: _Query, conds: list[str], order: str, ascending: bool, k: int,
                  params: Mapping[str, Any] | None = None) -> list[dict]:
        """The first ``k`` rows by (order, scenario_id, track_id, shard_id) among rows passing ``conds``.

        Two passes: the k-th ``order`` value from that one column (cheap; files are sorted by U, so
        DuckDB's Top-N filter skips row groups), then the full rows at or beyond it (the threshold
        prunes row groups by statistics instead of decoding every column of every row)."""
        d = "ASC" if ascending else "DESC"
        kth = self._run_sql(q, f"SELECT s.{order} AS v FROM {q.sql_from}{_where(conds)} ORDER BY s.{order} {d} "
                               f"LIMIT 1 OFFSET {k - 1}", params)
        conds2 = list(conds)
        p = dict(params or {})
        if kth:
            p["k_thr"] = kth[0]["v"]
            conds2.append(f"s.{order} {'<=' if ascending else '>='} $k_thr")
        sql = (f"SELECT {_agent_select(q)} FROM {q.sql_from}{_where(conds2)} "
               f"ORDER BY s.{order} {d}, s.scenario_id, s.track_id, s.shard_id LIMIT {k}")
        return self._run_sql(q, sql, p)

    def page(self, run: int, order: str = "u_agent", limit: int = 100, page_token: str | None = None,
             behaviour: str | Sequence[str] | None = None, shard: int | Sequence[int] | None = None,
             ascending: bool = False, filters=None, meta=None) -> dict:
        """One page of agent rows ordered by ``order``; ``{"items", "next_page_token"}`` (None at the end).

        Each call lists the run's files afresh (new files may contribute rows after the cursor)."""
        limit = _check_limit(limit, "limit", 10_000)
        order = _check_field(order)
        f = ScoreFilters.of(filters)
        extra = {}
        if behaviour is not None:
            extra["behaviour"] = behaviour
        if shard is not None:
            extra["shard"] = shard
        if extra:
            f = ScoreFilters.of({**_filters_dict(f), **extra})
        run_id = _check_id(run, "run_id")
        digest = hashlib.sha256(json.dumps([run_id, order, ascending, f.canonical()], sort_keys=True).encode()
                                ).hexdigest()[:16]
        q = self._query(run_id, f, meta)
        conds = q.where + [f"s.{order} IS NOT NULL"]
        params: dict[str, Any] = {}
        if page_token:
            key = _decode_token(page_token, digest)
            params.update(k_score=key[0], k_sid=key[1], k_tid=key[2], k_shard=key[3])
            cmp = ">" if ascending else "<"
            conds.append(f"(s.{order} {cmp} $k_score OR (s.{order} = $k_score AND (s.scenario_id > $k_sid OR "
                         f"(s.scenario_id = $k_sid AND (s.track_id > $k_tid OR "
                         f"(s.track_id = $k_tid AND s.shard_id > $k_shard))))))")
        rows = self._top_rows(q, conds, order, ascending, limit + 1, params)
        nxt = None
        if len(rows) > limit:
            rows = rows[:limit]
            last = rows[-1]
            nxt = _encode_token(digest, [last[order], last["scenario_id"], last["track_id"], last["shard_id"]])
        return {"items": rows, "next_page_token": nxt}

    def behaviour_mix(self, run: int | Snapshot, top_fraction: float = 0.1, order: str = "u_agent",
                      filters=None, meta=None) -> dict:
        """Behaviour counts among the top ``top_fraction`` of agents by ``order`` vs all agents (lift)."""
        if not (isinstance(top_fraction, (int, float)) and 0 < top_fraction <= 1):
            raise ValueRangeError("behaviour_mix", f"top_fraction={top_fraction!r} must be in (0, 1]", "top_fraction")
        order = _check_field(order)
        q = self._query(run, filters, meta)
        conds = q.where + [f"s.{order} IS NOT NULL"]
        n = int(self._run_sql(q, f"SELECT count(*) AS n FROM {q.sql_from}{_where(conds)}")[0]["n"])
        if n == 0:
            return {"agents": 0, "top_agents": 0, "top_fraction": top_fraction, "order": order, "behaviours": []}
        n_top = max(1, math.ceil(top_fraction * n - 1e-9))
        # the key of the n_top-th row, then count rows at or before it (a top-N heap, not a full sort)
        kth = self._run_sql(q, f"SELECT s.{order} AS v, s.scenario_id AS sid, s.track_id AS tid, s.shard_id AS sh "
                               f"FROM {q.sql_from}{_where(conds)} ORDER BY s.{order} DESC, s.scenario_id, s.track_id, "
                               f"s.shard_id LIMIT 1 OFFSET {n_top - 1}")[0]
        in_top = (f"(s.{order} > $k_v OR (s.{order} = $k_v AND (s.scenario_id < $k_sid OR (s.scenario_id = $k_sid "
                  f"AND (s.track_id < $k_tid OR (s.track_id = $k_tid AND s.shard_id <= $k_sh))))))")
        rows = self._run_sql(q, f"SELECT coalesce(s.behaviour, '') AS behaviour, count(*) AS n_all, "
                                f"count(*) FILTER (WHERE {in_top}) AS n_top FROM {q.sql_from}{_where(conds)} "
                                f"GROUP BY 1 ORDER BY 1",
                             {"k_v": kth["v"], "k_sid": kth["sid"], "k_tid": kth["tid"], "k_sh": kth["sh"]})
        out = []
        for r in rows:
            share_all, share_top = r["n_all"] / n, r["n_top"] / n_top
            out.append({"behaviour": r["behaviour"], "all": int(r["n_all"]), "top": int(r["n_top"]),
                        "share_all": share_all, "share_top": share_top,
                        "lift": share_top / share_all if share_all else None})
        return {"agents": n, "top_agents": n_top, "top_fraction": top_fraction, "order": order, "behaviours": out}

    def correlation(self, run: int | Snapshot, field: str = "u_agent", errors: Sequence[str] = ("minADE", "minFDE"),
                    level: str = "agent", agg: str = "max", filters=None, meta=None) -> dict:
        """Pearson and Spearman (average ranks for ties) correlation of ``field`` with each error metric,
        over agents (``level="agent"``) or per-scenario aggregates (``level="scenario"``, both sides
        aggregated with ``agg``). Only rows with ground truth count; ``n`` < 2 gives None."""
        field = _check_field(field)
        errs = [_check_field(e) for e in errors]
        if any(e not in ERROR_FIELDS for e in errs):
            raise ValueRangeError("correlation", f"errors must be among {ERROR_FIELDS}", "errors")
        if level not in ("agent", "scenario"):
            raise ValueRangeError("correlation", f"level={level!r} must be agent or scenario", "level")
        agg = _check_agg(agg)
        q = self._query(run, filters, meta)
        res: dict[str, Any] = {"field": field, "level": level, "pearson": {}, "spearman": {}, "n": {}}
        if level == "scenario":
            res["agg"] = agg
        for e in errs:
            conds = q.where + [f"s.{field} IS NOT NULL", f"s.{e} IS NOT NULL"]
            if level == "agent":
                base = f"SELECT s.{field} AS u, s.{e} AS e FROM {q.sql_from}{_where(conds)}"
            else:
                if agg == "focal":
                    conds.append("s.focal")
                fn = "avg" if agg == "mean" else "max"
                base = (f"SELECT {fn}(s.{field}) AS u, {fn}(s.{e}) AS e FROM {q.sql_from}{_where(conds)} "
                        f"GROUP BY s.scenario_id")
            sql = (f"WITH d AS ({base}), r AS (SELECT u, e, "
                   f"rank() OVER (ORDER BY u) + (count(*) OVER (PARTITION BY u) - 1) / 2.0 AS ru, "
                   f"rank() OVER (ORDER BY e) + (count(*) OVER (PARTITION BY e) - 1) / 2.0 AS re FROM d) "
                   f"SELECT count(*) AS n, corr(u, e) AS pearson, corr(ru, re) AS spearman FROM r")
            row = self._run_sql(q, sql)[0]
            n = int(row["n"])
            res["n"][e] = n
            for k in ("pearson", "spearman"):
                v = row[k]
                res[k][e] = None if (n < 2 or v is None or not math.isfinite(v)) else float(v)
        return res

    def shard_summary(self, run: int | Snapshot, meta: Any = None, filters=None) -> list[dict]:
        """Per shard: agents, scenarios, mean/max U, labelled agents; joined with ``meta`` (by shard_id)."""
        q = self._query(run, filters, meta)
        mt = _as_arrow(meta)
        by_shard = mt is not None and "scenario_id" not in mt.column_names
        extra = "".join(f', any_value(m."{c}") AS "{c}"' for c in q.meta_columns) if by_shard else ""
        sql = (f"SELECT s.shard_id AS shard_id, count(*) AS agents, count(DISTINCT s.scenario_id) AS scenarios, "
               f"avg(s.u_agent) AS mean_u, max(s.u_agent) AS max_u, count(s.minADE) AS labelled{extra} "
               f"FROM {q.sql_from}{_where(q.where)} GROUP BY s.shard_id ORDER BY s.shard_id")
        return self._run_sql(q, sql)

    # -- scenario-level ------------------------------------------------------------------------
    def _scenario_sql(self, q: _Query, agg: str, field: str, with_bytes: bool, details: bool = True,
                      latent: bool = False) -> str:
        conds = q.where + [f"s.{field} IS NOT NULL"]
        if agg == "focal":
            conds.append("s.focal")
        # mean over a sorted list: the same bits whatever order DuckDB's threads combine rows in
        score = f"list_avg(list_sort(list(s.{field})))" if agg == "mean" else f"max(s.{field})"
        cols = ["s.scenario_id AS scenario_id", f"{score} AS score"]
        if details:
            cols += ["count(*) AS agents", "min(s.shard_id) AS shard_id"]
        if with_bytes:
            cols.append("max(s.size_bytes) AS size_bytes")
        if details and "source" in q.columns:
            cols.append("min(s.source) AS source")
        if latent:
            # the representative agent's vector: highest score; ties to the larger (track_id, shard_id),
            # a unique key, so the pick does not depend on scan order
            cols.append(f"arg_max(s.latent, {{'u': s.{field}, 't': s.track_id, 'h': s.shard_id}}) AS latent")
        return f"SELECT {', '.join(cols)} FROM {q.sql_from}{_where(conds)} GROUP BY s.scenario_id"

    def scenario_scores(self, run: int | Snapshot, agg: str = "max", filters=None, meta=None, field: str = "u_agent",
                        limit: int | None = None, ascending: bool = False) -> pa.Table:
        """Per-scenario score (``agg`` over its agents passing ``filters``: max, mean, or the focal agent's)
        as an Arrow table (scenario_id, score, agents, shard_id[, size_bytes][, source]) sorted by score
        (descending unless ``ascending``), then scenario_id."""
        agg, field = _check_agg(agg), _check_field(field)
        q = self._query(run, filters, meta)
        lim = f" LIMIT {_check_limit(limit, 'limit', 10**9)}" if limit is not None else ""
        d = "ASC" if ascending else "DESC"
        sql = (f"SELECT * FROM ({self._scenario_sql(q, agg, field, 'size_bytes' in q.columns)}) "
               f"ORDER BY score {d}, scenario_id{lim}")
        return self._run_sql(q, sql, arrow=True)

    @contextmanager
    def scenario_pool(self, run: int | Snapshot, agg: str = "max", field: str = "u_agent", filters=None,
                      meta=None, latent: bool = False) -> Iterator["ScenarioPool"]:
        """The per-scenario scores of ``run`` materialised once in a DuckDB temp table (for selection):
        scenario_id, score[, size_bytes][, latent of the representative agent when ``latent``]."""
        agg, field = _check_agg(agg), _check_field(field)
        snap = run if isinstance(run, Snapshot) else self.snapshot(run)
        q = self._query(snap, filters, meta)
        has_bytes = "size_bytes" in q.columns
        if latent and "latent" not in q.columns:
            raise SchemaError(self.root, "score files have no latent column (needed by the diversity strategy)",
                              "latent")
        name = f"pool_{uuid.uuid4().hex[:12]}"
        with self._cursor(q.register) as cur:
            sql = (f"CREATE TEMP TABLE {name} AS "
                   f"{self._scenario_sql(q, agg, field, has_bytes, details=False, latent=latent)}")
            try:
                cur.execute(sql, _used(q.params, sql)).fetchall()
            except (duckdb.IOException, pa.ArrowException, OSError) as e:
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None
            try:
                yield ScenarioPool(self, cur, name, q, snap, agg, field, has_bytes, latent)
            finally:
                cur.execute(f"DROP TABLE IF EXISTS {name}").fetchall()


class ScenarioPool:
    """Per-scenario scores in a temp table; ordering is always (score DESC, scenario_id ASC)."""

    def __init__(self, store: ScoreStore, cur, name: str, q: _Query, snap: Snapshot, agg: str, field: str,
                 has_bytes: bool, has_latent: bool = False):
        self._store, self._cur, self._name, self._q = store, cur, name, q
        self.has_latent = has_latent
        self.snapshot, self.agg, self.field, self.has_bytes = snap, agg, field, has_bytes
        row = cur.execute(f"SELECT count(*), {'sum(size_bytes)' if has_bytes else 'NULL'}, "
                          f"count(*) FILTER (WHERE {'size_bytes IS NULL' if has_bytes else 'true'}) "
                          f"FROM {name}").fetchall()[0]
        self.size = int(row[0])
        self.total_bytes = int(row[1]) if row[1] is not None else None
        self.missing_bytes = int(row[2]) if has_bytes else self.size

    @property
    def columns(self) -> frozenset[str]:
        return self._q.columns

    def top(self, n: int) -> pa.Table:
        """The ``n`` best scenarios: scenario_id, score, size_bytes (if known)."""
        cols = "scenario_id, score" + (", size_bytes" if self.has_bytes else "")
        return _arrow(self._cur, f"SELECT {cols} FROM {self._name} ORDER BY score DESC, scenario_id LIMIT {int(n)}")

    def top_bytes(self, budget: int) -> pa.Table:
        """The longest prefix (by score) whose sizes add up to at most ``budget`` bytes."""
        return _arrow(self._cur,
            f"SELECT scenario_id, score, size_bytes FROM (SELECT scenario_id, score, size_bytes, "
            f"sum(size_bytes) OVER (ORDER BY score DESC, scenario_id ROWS BETWEEN UNBOUNDED PRECEDING AND "
            f"CURRENT ROW) AS cum FROM {self._name}) WHERE cum <= $b ORDER BY score DESC, scenario_id",
            {"b": int(budget)})

    def sorted_ids(self) -> pa.Table:
        """Every scenario of the pool sorted by scenario_id (scenario_id[, size_bytes])."""
        cols = "scenario_id" + (", size_bytes" if self.has_bytes else "")
        return _arrow(self._cur, f"SELECT {cols} FROM {self._name} ORDER BY scenario_id")

    def candidates(self, n: int | None = None, max_bytes: int | None = None) -> tuple[pa.Table, np.ndarray]:
        """The top ``n`` scenarios (or the top prefix within ``max_bytes``) with their latent vectors:
        (table scenario_id, score[, size_bytes] in pool order, float32 [rows, D]). Needs a pool
        opened with ``latent=True``."""
        if (n is None) == (max_bytes is None):
            raise ValueError("give exactly one of n and max_bytes")
        self._need_latent()
        cols = "scenario_id, score" + (", size_bytes" if self.has_bytes else "")
        if n is not None:
            t = _arrow(self._cur, f"SELECT {cols}, latent FROM {self._name} ORDER BY score DESC, scenario_id "
                                  f"LIMIT {int(n)}")
        else:
            t = _arrow(self._cur, f"SELECT {cols}, latent FROM (SELECT *, sum(size_bytes) OVER (ORDER BY score DESC, "
                                  f"scenario_id ROWS BETWEEN UNBOUNDED PRECEDING AND CURRENT ROW) AS cum FROM "
                                  f"{self._name}) WHERE cum <= $b ORDER BY score DESC, scenario_id",
                       {"b": int(max_bytes)})
        return t.drop_columns(["latent"]), _matrix(t.column("latent"))

    def latent(self, scenario_ids: Sequence[str]) -> np.ndarray:
        """float32 [len(ids), D]: the representative latent vector of each given scenario."""
        self._need_latent()
        ids = pa.table({"scenario_id": pa.array(list(scenario_ids), pa.string()),
                        "pos": pa.array(np.arange(len(scenario_ids), dtype=np.int64))})
        src = f"ids_{uuid.uuid4().hex[:12]}"
        self._cur.register(src, ids)
        try:
            t = _arrow(self._cur, f"SELECT p.latent FROM {src} i JOIN {self._name} p ON p.scenario_id = i.scenario_id "
                                  f"ORDER BY i.pos")
        finally:
            self._cur.unregister(src)
        if t.num_rows != len(scenario_ids):
            raise NotFoundError(self._store.root, "some scenarios are not in the pool", "scenario_id")
        return _matrix(t.column("latent"))

    def _need_latent(self) -> None:
        if not self.has_latent:
            raise SchemaError(self._store.root, "this pool has no latent vectors (open it with latent=True; the "
                                                "score files need a latent column)", "latent")


def _matrix(col: pa.ChunkedArray) -> np.ndarray:
    col = col.combine_chunks()
    rows = len(col)
    if pa.types.is_fixed_size_list(col.type):
        dim = col.type.list_size
    else:
        dim = int(pc.list_value_length(col)[0].as_py()) if rows else 0
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(rows, dim)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------
def _arrow(cur, sql: str, params: Mapping[str, Any] | None = None) -> pa.Table:
    """Run ``sql`` and return its result as an Arrow table (no pandas, no extra row copy)."""
    params = dict(params or {})
    rel = cur.sql(sql, params=params) if params else cur.sql(sql)
    for name in ("to_arrow_table", "fetch_arrow_table", "arrow"):  # DuckDB 2.x, 1.x, older
        fn = getattr(rel, name, None)
        if fn is not None:
            t = fn()
            return t.read_all() if isinstance(t, pa.RecordBatchReader) else t
    raise RuntimeError("this DuckDB cannot return Arrow tables")


def _used(params: Mapping[str, Any], sql: str) -> dict[str, Any]:
    """The named parameters that ``sql`` references (DuckDB refuses unused ones)."""
    return {k: v for k, v in params.items() if re.search(rf"\${re.escape(k)}\b", sql)}


def _where(conds: Sequence[str]) -> str:
    return (" WHERE " + " AND ".join(f"({c})" for c in conds)) if conds else ""


def _agent_select(q: _Query) -> str:
    cols = [f"s.{c} AS {c}" for c in AGENT_COLUMNS]
    for c in ("source", "size_bytes"):
        if c in q.columns:
            cols.append(f"s.{c} AS {c}")
    cols += [f'm."{c}" AS "{c}"' for c in q.meta_columns]
    return ", ".join(cols)


def _filters_dict(f: ScoreFilters) -> dict:
    d = f.canonical()
    return d


def _check_field(name: str) -> str:
    if name not in SCORE_FIELDS:
        raise ValueRangeError("order", f"unknown score field {name!r} (one of {', '.join(SCORE_FIELDS)})", "order")
    return name


def _check_agg(agg: str) -> str:
    if agg not in AGGREGATIONS:
        raise ValueRangeError("agg", f"unknown aggregation {agg!r} (one of {', '.join(AGGREGATIONS)})", "agg")
    return agg


def _check_limit(v: Any, name: str, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= int(v) <= hi:
        raise ValueRangeError(name, f"{name}={v!r} must be an integer in 1..{hi}", name)
    return int(v)


def _encode_token(digest: str, key: list) -> str:
    raw = json.dumps({"v": 1, "q": digest, "k": key}, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def _decode_token(token: str, digest: str) -> list:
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


# --------------------------------------------------------------------------------------------
# synthetic score tables (tests, benchmarks, demos without a model)
# --------------------------------------------------------------------------------------------
def synthetic_score_table(shard_id: int, scenarios: int, agents_per_scenario: int = 4, seed: int = 0,
                          latent_dim: int = 0, ground_truth: bool = True, id_prefix: str | None = None,
                          num_modes: int = 6, behaviours: Sequence[str] = ("lane_keeping", "turn", "u_turn"),
                          source: str | None = "synthetic", size_bytes: bool = True) -> pa.Table:
    """A valid score table for one shard: ``scenarios`` x ``agents_per_scenario`` rows, the first agent
    of each scenario focal, every other agent scored with probability 0.7. Vectorised (1e7 rows in
    seconds). Scenario ids are ``<prefix><shard>-<i>`` unless ``id_prefix`` is given."""
    rng = np.random.default_rng([seed, shard_id])
    n = scenarios * agents_per_scenario
    scn = np.repeat(np.arange(scenarios), agents_per_scenario)
    agent = np.tile(np.arange(agents_per_scenario, dtype=np.int32), scenarios)
    prefix = f"s{shard_id:05d}-" if id_prefix is None else id_prefix
    sids = pa.array(np.char.add(prefix, np.char.zfill(scn.astype(str), 7)).astype(object), pa.string())
    tids = pa.array(np.char.add("t", agent.astype(str)).astype(object), pa.string())
    focal = agent == 0
    scored = focal | (rng.random(n) < 0.7)
    ale = rng.gamma(2.0, 0.5, n)
    epi = rng.gamma(1.5, 0.3, n)
    u_cls = rng.uniform(0.05, 1.0, n)
    u = u_cls * (ale + epi)
    probs = rng.dirichlet(np.ones(num_modes), n).astype(np.float32)
    beh = np.asarray(list(behaviours), dtype=object)[rng.integers(0, len(behaviours), n)]
    cols: dict[str, Any] = {
        "scenario_id": sids, "track_id": tids, "agent_index": pa.array(agent),
        "shard_id": pa.array(np.full(n, shard_id, np.int64)), "scored": pa.array(scored), "focal": pa.array(focal),
        "behaviour": pa.array(beh, pa.string()), "u_agent": pa.array(u), "u_agent_prob": pa.array(u * 0.9),
        "aleatoric": pa.array(ale), "epistemic": pa.array(epi), "u_cls": pa.array(u_cls),
        "mode_probs": pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * num_modes),
                                               pa.array(probs.ravel())),
    }
    for name, scale in (("minADE", 1.0), ("minFDE", 2.2), ("wADE", 1.4), ("wFDE", 3.0)):
        if ground_truth:
            err = scale * (0.5 * np.sqrt(u) + rng.gamma(2.0, 0.4, n))
            cols[name] = pa.array(err, mask=~scored)
        else:
            cols[name] = pa.nulls(n, pa.float64())
    if latent_dim:
        lat = rng.normal(size=(n, latent_dim)).astype(np.float32)
        cols["latent"] = pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel()), latent_dim)
    if size_bytes:
        cols["size_bytes"] = pa.array(np.repeat(rng.integers(20_000, 200_000, scenarios), agents_per_scenario))
    if source is not None:
        cols["source"] = pa.array(np.full(n, source, dtype=object), pa.string())
    return pa.table(cols)
