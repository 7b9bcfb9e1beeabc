"""Plain records the catalogue returns to callers (never live ORM objects), and their conventions.

Timestamps are written as UTC (:func:`utc_now`) and handed out as ISO-8601 strings with an offset
(:func:`iso_utc`); ``to_dict()`` gives a JSON-able dict. Scenario id lists are stored as one
compressed JSON blob (:func:`pack_json`).
"""

from __future__ import annotations

import json
import zlib
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from storage import uri as _uri
from storage.catalogue.tables import ModelORM, RunShardORM, ScoringRunORM, SelectionORM, ShardORM


def utc_now() -> datetime:
    return datetime.now(timezone.utc)


def iso_utc(ts: datetime | None) -> str | None:
    """``ts`` as an ISO-8601 UTC string (None stays None)."""
    if ts is None:
        return None
    if ts.tzinfo is None:  # SQLite hands back naive datetimes; they were written as UTC
        ts = ts.replace(tzinfo=timezone.utc)
    return ts.astimezone(timezone.utc).isoformat()


def pack_json(obj: Any) -> bytes:
    """zlib-compressed compact JSON: how id lists (selections, retention plans) are stored."""
    return zlib.compress(json.dumps(obj, separators=(",", ":")).encode(), 6)


def unpack_json(blob: bytes) -> Any:
    return json.loads(zlib.decompress(blob))


class Record:
    """Base of the frozen dataclasses handed to callers."""

    def to_dict(self) -> dict:
        return asdict(self)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ShardRecord(Record):
    id: int
    uri: str
    name: str
    format: str
    source: str
    scenario_count: int
    agent_count: int
    scored_agent_count: int
    bytes: int
    checksum: str
    num_observed: int | None
    num_future: int | None
    sample_rate_hz: float | None
    registered_at: str
    state: str = "active"  # "archived": moved out by an applied retention plan

    @property
    def path(self) -> Path | str:
        """The shard's tracks file: a local Path for ``file://`` shards, the ``s3://`` URI string for remote
        ones (every ``storage`` reader takes either)."""
        return _uri.from_uri(self.uri)

    @property
    def is_remote(self) -> bool:
        return _uri.is_remote(self.uri)

    @staticmethod
    def of(r: ShardORM) -> "ShardRecord":
        return ShardRecord(r.id, r.uri, r.name, r.format, r.source, r.scenario_count, r.agent_count,
                           r.scored_agent_count, r.bytes, r.checksum, r.num_observed, r.num_future,
                           r.sample_rate_hz, iso_utc(r.registered_at), r.state or "active")


@dataclass(frozen=True)
class ModelRecord(Record):
    id: int
    uri: str
    head: str
    config: dict
    metrics: dict
    parent_id: int | None
    training_selection_id: int | None
    stage: str
    created_at: str

    @staticmethod
    def of(r: ModelORM) -> "ModelRecord":
        return ModelRecord(r.id, r.uri, r.head, dict(r.config or {}), dict(r.metrics or {}), r.parent_id,
                           r.training_selection_id, r.stage, iso_utc(r.created_at))


@dataclass(frozen=True)
class RunShardRecord(Record):
    shard_id: int
    status: str
    rows: int | None
    error: str | None
    score_uri: str | None
    updated_at: str

    @staticmethod
    def of(r: RunShardORM) -> "RunShardRecord":
        return RunShardRecord(r.shard_id, r.status, r.rows, r.error, r.score_uri, iso_utc(r.updated_at))


@dataclass(frozen=True)
class RunRecord(Record):
    id: int
    model_id: int
    status: str
    shard_count: int
    shards_done: int
    shards_failed: int
    rows: int
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    shards: list[RunShardRecord] = field(default_factory=list)

    @property
    def shards_pending(self) -> int:
        return self.shard_count - self.shards_done - self.shards_failed

    @staticmethod
    def of(r: ScoringRunORM, shards: Iterable[RunShardORM] = ()) -> "RunRecord":
        return RunRecord(r.id, r.model_id, r.status, r.shard_count, r.shards_done, r.shards_failed, r.rows,
                         r.error, iso_utc(r.created_at), iso_utc(r.started_at), iso_utc(r.finished_at),
                         [RunShardRecord.of(s) for s in shards])


@dataclass(frozen=True)
class SelectionRecord(Record):
    id: int
    strategy: str
    budget: dict
    seed: int | None
    inputs: dict
    scoring_run_id: int | None
    model_id: int | None
    count: int
    bytes: int | None
    content_sha256: str
    manifest_uri: str | None
    created_at: str
    scenario_ids: list[str] | None = None  # None when not requested
    created: bool = False  # True when this call inserted the row (False: an identical one existed)

    @staticmethod
    def of(r: SelectionORM, with_ids: bool, created: bool = False) -> "SelectionRecord":
        ids = unpack_json(r.ids_blob) if with_ids else None
        return SelectionRecord(r.id, r.strategy, dict(r.budget), r.seed, dict(r.inputs), r.scoring_run_id,
                               r.model_id, r.count, r.bytes, r.content_sha256, r.manifest_uri,
                               iso_utc(r.created_at), ids, created)

