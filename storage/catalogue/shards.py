"""Registered shards: what the catalogue reads from a shard file, and the queries over them.

A shard is registered once per real location; its SHA-256 makes registration idempotent and a file
that changed under the same name a :class:`~storage.errors.ConflictError` (shards are immutable).
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import sqlalchemy as sa
from sqlalchemy.orm import Session

from storage import uri as _uri
from storage.catalogue.checks import record_id
from storage.catalogue.core import CatalogueCore
from storage.catalogue.records import ShardRecord, utc_now
from storage.catalogue.roots import inside_roots, resolve_corpus_path, resolve_roots, resolve_shard_path
from storage.catalogue.tables import ShardORM
from storage.errors import ConflictError, DataError, SchemaError
from storage.shards import ShardReader, sha256_file, shard_paths

SHARD_FORMAT = "curator-shard-v1"


@dataclass
class ShardFacts:
    """What registration records about one shard file."""

    path: Path | str  # a real local Path, or an s3:// URI
    name: str
    source: str
    scenarios: int
    agents: int
    scored: int
    bytes: int
    checksum: str
    num_observed: int | None
    num_future: int | None
    sample_rate_hz: float | None


def read_shard_facts(path: str | Path, data_roots) -> ShardFacts:
    """Open the shard at ``path`` (checked against the data roots, its map file too) and summarise it."""
    real = resolve_shard_path(path, data_roots)
    try:
        reader = ShardReader(real)  # validates the footer index, schema and the map file
    except DataError:
        raise
    except (KeyError, IndexError, ValueError, TypeError) as e:  # e.g. a Parquet file without shard columns
        raise SchemaError(path, f"not a curator shard ({type(e).__name__}: {e})") from None
    map_real = _uri.normalize(reader.map_path) if isinstance(real, str) else reader.map_path.resolve()
    if not inside_roots(map_real, resolve_roots(data_roots)):
        raise DataError(reader.map_path, f"map file resolves to {map_real}, outside the data roots", "path")
    idx = reader.index

    def common(key: str):
        vals = {m.get(key) for m in idx}
        return vals.pop() if len(vals) == 1 else None

    obs = common("num_observed")
    steps = {m["num_steps"] for m in idx}
    fut = (steps.pop() - obs) if (obs is not None and len(steps) == 1) else None
    rate = common("sample_rate_hz")
    sources = sorted({str(m.get("source", "")) for m in idx} - {""})
    return ShardFacts(
        path=real, name=reader.name, source=",".join(sources), scenarios=len(idx),
        agents=sum(int(m["num_agents"]) for m in idx), scored=sum(int(m.get("num_scored", 0)) for m in idx),
        bytes=_uri.size(real) + _uri.size(map_real), checksum=sha256_file(real),
        num_observed=None if obs is None else int(obs), num_future=None if fut is None else int(fut),
        sample_rate_hz=None if rate is None else float(rate))


class ShardsMixin(CatalogueCore):
    """Registering, reading and listing shards."""

    def _upsert_shards(self, facts: list[ShardFacts]) -> list[ShardRecord]:
        def fn(s: Session) -> list[ShardRecord]:
            out: list[ShardRecord] = []
            now = utc_now()
            for f in facts:
                uri = _uri.to_uri(f.path)
                row = s.scalars(sa.select(ShardORM).where(ShardORM.uri == uri)).one_or_none()
                if row is not None:
                    if row.checksum != f.checksum:
                        raise ConflictError(f.path, f"already registered as shard {row.id} with sha256 "
                                                    f"{row.checksum[:12]}..., the file now has "
                                                    f"{f.checksum[:12]}... (shards are immutable: write a "
                                                    f"new shard instead)", "checksum")
                    out.append(ShardRecord.of(row))
                    continue
                row = ShardORM(uri=uri, name=f.name, format=SHARD_FORMAT, source=f.source,
                               scenario_count=f.scenarios, agent_count=f.agents, scored_agent_count=f.scored,
                               bytes=f.bytes, checksum=f.checksum, num_observed=f.num_observed,
                               num_future=f.num_future, sample_rate_hz=f.sample_rate_hz, registered_at=now)
                s.add(row)
                s.flush()
                out.append(ShardRecord.of(row))
            return out

        return self.transaction(fn, retry_integrity=True)

    def register_shard(self, path: str | Path, data_roots: Iterable[str | Path] | None = None) -> ShardRecord:
        """Register one shard (its ``*.tracks.parquet``, or the shard prefix). Idempotent: the same file
        (same real path and SHA-256) returns the existing row; a changed file is a ConflictError."""
        roots = data_roots if data_roots is not None else self.data_roots
        return self._upsert_shards([read_shard_facts(path, roots)])[0]

    def register_corpus(self, corpus_dir: str | Path,
                        data_roots: Iterable[str | Path] | None = None) -> list[ShardRecord]:
        """Register every shard of a corpus directory (manifest order) in one transaction."""
        roots = data_roots if data_roots is not None else self.data_roots
        real = resolve_corpus_path(corpus_dir, roots)
        return self._upsert_shards([read_shard_facts(p, roots) for p in shard_paths(real)])

    def get_shard(self, shard_id: int) -> ShardRecord:
        shard_id = record_id(shard_id, 'shard_id')

        def fn(s: Session) -> ShardRecord:
            return ShardRecord.of(self._require(s, ShardORM, shard_id, f"shard {shard_id}", "shard_id"))

        return self.transaction(fn, readonly=True)

    def list_shards(self, limit: int = 100, after_id: int | None = None) -> list[ShardRecord]:
        """Shards in id order, keyset-paginated: pass the last id seen as ``after_id``."""
        return self._list(ShardORM, ShardRecord.of, limit, after_id)

    def iter_shards(self, state: str | None = None, page_size: int = 1000) -> Iterator[ShardRecord]:
        """Every shard in id order (``state``: only ``active`` or ``archived`` ones), page by page."""
        after = None
        while True:
            page = self.list_shards(limit=page_size, after_id=after)
            if not page:
                return
            after = page[-1].id
            yield from (s for s in page if state is None or s.state == state)

    def shard_meta(self, shard_ids: Iterable[int] | None = None) -> pa.Table:
        """Shard metadata as a small Arrow table keyed by ``shard_id`` (for score-store joins/filters)."""
        ids = None if shard_ids is None else sorted({int(i) for i in shard_ids})

        def fn(s: Session) -> list[ShardORM]:
            q = sa.select(ShardORM).order_by(ShardORM.id)
            if ids is not None:
                q = q.where(ShardORM.id.in_(ids))
            return list(s.scalars(q))

        rows = self.transaction(fn, readonly=True)
        return pa.table({
            "shard_id": pa.array([r.id for r in rows], pa.int64()),
            "shard_name": pa.array([r.name for r in rows], pa.string()),
            "shard_uri": pa.array([r.uri for r in rows], pa.string()),
            "shard_source": pa.array([r.source for r in rows], pa.string()),
            "num_observed": pa.array([r.num_observed for r in rows], pa.int32()),
            "num_future": pa.array([r.num_future for r in rows], pa.int32()),
            "sample_rate_hz": pa.array([r.sample_rate_hz for r in rows], pa.float64()),
        })
