"""Writing score files: ``<root>/run=<run_id>/shard=<shard_id>.parquet``, one per run and shard.

Files are written to a temporary name and hard-linked into place, which fails when the name
exists: a score file is never overwritten (immutability), so a query that lists a run's files sees
a consistent snapshot. Under an ``s3://`` root a file is written locally and uploaded as one object
(visible whole or not at all; immutability is checked before the upload — S3 has no exclusive
create here, so two writers racing on one name is last-wins).

Rows are laid out by scenario, highest uncertainty first (see :func:`_layout`), so top-k and keyset
queries on U skip whole row groups by their statistics.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import tempfile
import uuid
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from storage import uri as _uri
from storage.errors import CorruptFileError, DataError, ValueRangeError
from storage.scores.schema import check_id, validate_score_table

SCORES_SCHEMA_VERSION = 1
SCORES_KEY = b"curator.scores"
ROW_GROUP_ROWS = 65536
SCORE_FILE_NAME = re.compile(r"^shard=(\d+)\.parquet$")
RUN_DIR_NAME = re.compile(r"^run=(\d+)$")


def score_path(root: str | Path, run_id: int, shard_id: int) -> Path | str:
    """``<root>/run=<id>/shard=<id>.parquet``: a Path under a local root, an ``s3://`` URI under a remote one."""
    base = _uri.normalize(root) if _uri.is_remote(root) else Path(root)
    return base / f"run={check_id(run_id, 'run_id')}" / f"shard={check_id(shard_id, 'shard_id')}.parquet"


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
    m = SCORE_FILE_NAME.match(path.name)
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
