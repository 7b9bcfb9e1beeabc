"""The catalogue: curator's control plane (shards, models, scoring runs, selections, jobs, API keys).

A small relational database reached through SQLAlchemy 2: SQLite (WAL) by default, PostgreSQL when
several machines write. The score rows themselves (~1e8) are *not* here: they live in immutable
Parquet files (:mod:`storage.scores`); a scoring run only records which file each shard produced.

* URL: the ``url`` argument, else ``$CURATOR_CATALOGUE``, else ``sqlite:///./curator.db``.
  ``postgresql://`` URLs use the psycopg (3) driver.
* Schema: Alembic migrations in ``storage/migrations`` (run programmatically by
  :meth:`Catalogue.migrate`, which the constructor calls; idempotent and safe when several
  processes open the same catalogue at once: a PostgreSQL advisory lock / SQLite write lock
  serialises them).
* SQLite connections get ``journal_mode=WAL``, ``busy_timeout`` and ``foreign_keys=ON``; write
  transactions start with ``BEGIN IMMEDIATE`` so concurrent writers queue on the busy timeout
  instead of failing on a lock upgrade. Transient lock / serialisation failures are retried.
* Every method runs in one transaction and returns plain dataclasses (``.to_dict()`` gives JSON),
  never live ORM objects.
* Bad input raises :class:`storage.errors.DataError` subclasses naming the path or id and the problem.
* Shards may live on local disks or in object storage: a shard's ``uri`` is ``file://...`` or
  ``s3://bucket/key``, and data roots may be ``s3://bucket/prefix`` URIs (see :mod:`storage.uri`).
"""

from __future__ import annotations

import json
import threading
import time
import zlib
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from sqlalchemy import event, exc
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.engine import Engine, make_url
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, sessionmaker

from storage import uri as _uri
from storage.errors import DataError, NotFoundError, SchemaError, ValueRangeError
from storage.settings import DEFAULT_CATALOGUE_URL, env_setting
from storage.shards import MAP_SUFFIX, TRACKS_SUFFIX, ShardReader, sha256_file, shard_paths

DEFAULT_URL = DEFAULT_CATALOGUE_URL
SHARD_FORMAT = "curator-shard-v1"
MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 30_000
_PG_MIGRATION_LOCK = 0x63757261746F72  # "curator": pg_advisory_xact_lock key for migrations

MODEL_STAGES = ("candidate", "production", "archived")
RUN_STATUSES = ("queued", "running", "succeeded", "failed")
RUN_SHARD_STATUSES = ("pending", "done", "failed")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")

T = TypeVar("T")


class CatalogueError(DataError):
    """A request the catalogue cannot honour (bad id, bad state, conflict)."""


class ConflictError(CatalogueError):
    """The request contradicts what is already recorded (e.g. a shard whose file changed)."""


class StateError(CatalogueError):
    """An operation not allowed in the record's current state (e.g. marking a finished run)."""


# --------------------------------------------------------------------------------------------
# ORM
# --------------------------------------------------------------------------------------------
BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")  # INTEGER PRIMARY KEY (rowid) on SQLite
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


def _now() -> datetime:
    return datetime.now(timezone.utc)


class Base(DeclarativeBase):
    pass


class ShardORM(Base):
    __tablename__ = "shards"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    uri: Mapped[str] = mapped_column(sa.Text, nullable=False, unique=True)
    name: Mapped[str] = mapped_column(sa.String(255), nullable=False)
    format: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    source: Mapped[str] = mapped_column(sa.String(255), nullable=False, default="")
    scenario_count: Mapped[int] = mapped_column(sa.Integer, nullable=False)
    agent_count: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    scored_agent_count: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    bytes: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    checksum: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    num_observed: Mapped[int | None] = mapped_column(sa.Integer)
    num_future: Mapped[int | None] = mapped_column(sa.Integer)
    sample_rate_hz: Mapped[float | None] = mapped_column(sa.Float)
    registered_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    state: Mapped[str] = mapped_column(sa.String(16), nullable=False, default="active",
                                       server_default="active")  # "archived" while a retention plan holds it


class ModelORM(Base):
    __tablename__ = "models"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    uri: Mapped[str] = mapped_column(sa.Text, nullable=False)
    head: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    config: Mapped[dict] = mapped_column(Json, nullable=False)
    metrics: Mapped[dict] = mapped_column(Json, nullable=False)
    parent_id: Mapped[int | None] = mapped_column(sa.ForeignKey("models.id", name="fk_models_parent"),
                                                  index=True)
    training_selection_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("selections.id", name="fk_models_training_selection", use_alter=True), index=True)
    stage: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.CheckConstraint(f"stage IN {MODEL_STAGES}", name="ck_models_stage"),)


class ScoringRunORM(Base):
    __tablename__ = "scoring_runs"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    model_id: Mapped[int] = mapped_column(sa.ForeignKey("models.id", name="fk_scoring_runs_model"),
                                          nullable=False, index=True)
    status: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    shard_count: Mapped[int] = mapped_column(sa.Integer, nullable=False)
    shards_done: Mapped[int] = mapped_column(sa.Integer, nullable=False, default=0)
    shards_failed: Mapped[int] = mapped_column(sa.Integer, nullable=False, default=0)
    rows: Mapped[int] = mapped_column(sa.BigInteger, nullable=False, default=0)
    error: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    started_at: Mapped[datetime | None] = mapped_column(TS)
    finished_at: Mapped[datetime | None] = mapped_column(TS)
    __table_args__ = (sa.CheckConstraint(f"status IN {RUN_STATUSES}", name="ck_scoring_runs_status"),)


class RunShardORM(Base):
    __tablename__ = "scoring_run_shards"
    run_id: Mapped[int] = mapped_column(
        sa.ForeignKey("scoring_runs.id", name="fk_run_shards_run", ondelete="CASCADE"), primary_key=True)
    shard_id: Mapped[int] = mapped_column(sa.ForeignKey("shards.id", name="fk_run_shards_shard"),
                                          primary_key=True, index=True)
    status: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    rows: Mapped[int | None] = mapped_column(sa.BigInteger)
    error: Mapped[str | None] = mapped_column(sa.Text)
    score_uri: Mapped[str | None] = mapped_column(sa.Text)
    updated_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.CheckConstraint(f"status IN {RUN_SHARD_STATUSES}", name="ck_run_shards_status"),)


class SelectionORM(Base):
    __tablename__ = "selections"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    strategy: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    budget: Mapped[dict] = mapped_column(Json, nullable=False)
    seed: Mapped[int | None] = mapped_column(sa.BigInteger)
    inputs: Mapped[dict] = mapped_column(Json, nullable=False)
    scoring_run_id: Mapped[int | None] = mapped_column(
        sa.ForeignKey("scoring_runs.id", name="fk_selections_run"), index=True)
    model_id: Mapped[int | None] = mapped_column(sa.BigInteger)  # denormalised from the run (no FK: cycle)
    count: Mapped[int] = mapped_column(sa.Integer, nullable=False)
    bytes: Mapped[int | None] = mapped_column(sa.BigInteger)
    ids_blob: Mapped[bytes] = mapped_column(sa.LargeBinary, nullable=False)  # zlib(JSON list of ids)
    content_sha256: Mapped[str] = mapped_column(sa.String(64), nullable=False, unique=True)
    manifest_uri: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)


class JobORM(Base):
    __tablename__ = "jobs"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    kind: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    status: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    progress: Mapped[float] = mapped_column(sa.Float, nullable=False, default=0.0)
    message: Mapped[str | None] = mapped_column(sa.Text)
    payload: Mapped[dict] = mapped_column(Json, nullable=False)
    result: Mapped[dict | None] = mapped_column(Json)
    log_tail: Mapped[str | None] = mapped_column(sa.Text)
    attempts: Mapped[int] = mapped_column(sa.Integer, nullable=False, default=0)
    idempotency_key: Mapped[str | None] = mapped_column(sa.String(255), unique=True)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    started_at: Mapped[datetime | None] = mapped_column(TS)
    finished_at: Mapped[datetime | None] = mapped_column(TS)
    heartbeat_at: Mapped[datetime | None] = mapped_column(TS)
    max_attempts: Mapped[int] = mapped_column(sa.Integer, nullable=False, default=3, server_default="3")
    cancel_requested: Mapped[bool] = mapped_column(sa.Boolean, nullable=False, default=False,
                                                   server_default=sa.false())
    worker_id: Mapped[str | None] = mapped_column(sa.String(255))  # holder of the lease while running
    error: Mapped[str | None] = mapped_column(sa.Text)
    request_hash: Mapped[str | None] = mapped_column(sa.String(64))  # payload digest, for idempotent submit
    checkpoint: Mapped[dict | None] = mapped_column(Json)  # what a re-queued attempt resumes from
    __table_args__ = (sa.CheckConstraint(f"status IN {JOB_STATUSES}", name="ck_jobs_status"),
                      sa.Index("ix_jobs_status", "status"), sa.Index("ix_jobs_status_id", "status", "id"))


class ApiKeyORM(Base):
    __tablename__ = "api_keys"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    key_hash: Mapped[str] = mapped_column(sa.String(128), nullable=False, unique=True)
    name: Mapped[str] = mapped_column(sa.String(255), nullable=False, default="")
    scope: Mapped[str] = mapped_column(sa.String(255), nullable=False)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    revoked_at: Mapped[datetime | None] = mapped_column(TS)
    prefix: Mapped[str] = mapped_column(sa.String(32), nullable=False, default="", server_default="")
    last_used_at: Mapped[datetime | None] = mapped_column(TS)


class ModelEventORM(Base):
    """Every stage change of a model (promotion, rejection, rollback) with its reason."""
    __tablename__ = "model_events"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    model_id: Mapped[int] = mapped_column(sa.BigInteger, sa.ForeignKey("models.id", name="fk_model_events_model"),
                                          nullable=False, index=True)
    from_stage: Mapped[str | None] = mapped_column(sa.String(16))
    to_stage: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    reason: Mapped[str] = mapped_column(sa.Text, nullable=False)
    actor: Mapped[str] = mapped_column(sa.String(255), nullable=False)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)


class PolicyORM(Base):
    __tablename__ = "policies"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(sa.String(255), nullable=False)
    spec: Mapped[dict] = mapped_column(Json, nullable=False)
    enabled: Mapped[bool] = mapped_column(sa.Boolean, nullable=False)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    updated_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.UniqueConstraint("name", name="uq_policies_name"),)


class PolicyRoundORM(Base):
    """One scheduled run of a policy; (policy, scheduled_for) is unique, so a round never runs twice."""
    __tablename__ = "policy_rounds"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    policy_id: Mapped[int] = mapped_column(sa.BigInteger, sa.ForeignKey("policies.id", name="fk_policy_rounds_policy"),
                                           nullable=False)
    scheduled_for: Mapped[datetime] = mapped_column(TS, nullable=False)
    status: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    job_id: Mapped[int | None] = mapped_column(sa.BigInteger)
    report: Mapped[dict | None] = mapped_column(Json)
    error: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    finished_at: Mapped[datetime | None] = mapped_column(TS)
    __table_args__ = (sa.CheckConstraint("status IN ('queued', 'running', 'succeeded', 'failed')",
                                         name="ck_policy_rounds_status"),
                      sa.UniqueConstraint("policy_id", "scheduled_for", name="uq_policy_rounds_policy_time"))


class RetentionPlanORM(Base):
    __tablename__ = "retention_plans"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    spec: Mapped[dict] = mapped_column(Json, nullable=False)
    status: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    budget_bytes: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    kept_bytes: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    dropped_bytes: Mapped[int] = mapped_column(sa.BigInteger, nullable=False)
    keep_count: Mapped[int] = mapped_column(sa.Integer, nullable=False)
    drop_count: Mapped[int] = mapped_column(sa.Integer, nullable=False)
    ids_blob: Mapped[bytes] = mapped_column(sa.LargeBinary, nullable=False)  # zlib(JSON {"keep": [...], "drop": [...]})
    moves: Mapped[list | None] = mapped_column(Json)
    archive_dir: Mapped[str | None] = mapped_column(sa.Text)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    applied_at: Mapped[datetime | None] = mapped_column(TS)
    reverted_at: Mapped[datetime | None] = mapped_column(TS)
    __table_args__ = (sa.CheckConstraint("status IN ('planned', 'applied', 'reverted')",
                                         name="ck_retention_plans_status"),)


class IdempotencyORM(Base):
    """One ``Idempotency-Key`` per principal (API key): the request digest and the stored response.

    ``status_code`` is NULL while the first request is still being handled."""
    __tablename__ = "idempotency_keys"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    principal: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    key: Mapped[str] = mapped_column(sa.String(255), nullable=False)
    method: Mapped[str] = mapped_column(sa.String(16), nullable=False)
    path: Mapped[str] = mapped_column(sa.Text, nullable=False)
    request_hash: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    status_code: Mapped[int | None] = mapped_column(sa.Integer)
    response_body: Mapped[bytes | None] = mapped_column(sa.LargeBinary)
    response_headers: Mapped[dict | None] = mapped_column(Json)
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    completed_at: Mapped[datetime | None] = mapped_column(TS)
    __table_args__ = (sa.UniqueConstraint("principal", "key", name="uq_idempotency_principal_key"),)


# --------------------------------------------------------------------------------------------
# plain records returned to callers
# --------------------------------------------------------------------------------------------
def _iso(ts: datetime | None) -> str | None:
    if ts is None:
        return None
    if ts.tzinfo is None:  # SQLite hands back naive datetimes; they were written as UTC
        ts = ts.replace(tzinfo=timezone.utc)
    return ts.astimezone(timezone.utc).isoformat()


class _Record:
    def to_dict(self) -> dict:
        return asdict(self)  # type: ignore[arg-type]


@dataclass(frozen=True)
class ShardRecord(_Record):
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
        return _uri_to_path(self.uri)

    @property
    def is_remote(self) -> bool:
        return _uri.is_remote(self.uri)

    @staticmethod
    def of(r: ShardORM) -> "ShardRecord":
        return ShardRecord(r.id, r.uri, r.name, r.format, r.source, r.scenario_count, r.agent_count,
                           r.scored_agent_count, r.bytes, r.checksum, r.num_observed, r.num_future,
                           r.sample_rate_hz, _iso(r.registered_at), r.state or "active")


@dataclass(frozen=True)
class ModelRecord(_Record):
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
                           r.training_selection_id, r.stage, _iso(r.created_at))


@dataclass(frozen=True)
class RunShardRecord(_Record):
    shard_id: int
    status: str
    rows: int | None
    error: str | None
    score_uri: str | None
    updated_at: str

    @staticmethod
    def of(r: RunShardORM) -> "RunShardRecord":
        return RunShardRecord(r.shard_id, r.status, r.rows, r.error, r.score_uri, _iso(r.updated_at))


@dataclass(frozen=True)
class RunRecord(_Record):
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
                         r.error, _iso(r.created_at), _iso(r.started_at), _iso(r.finished_at),
                         [RunShardRecord.of(s) for s in shards])


@dataclass(frozen=True)
class SelectionRecord(_Record):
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
        ids = _decode_ids(r.ids_blob) if with_ids else None
        return SelectionRecord(r.id, r.strategy, dict(r.budget), r.seed, dict(r.inputs), r.scoring_run_id,
                               r.model_id, r.count, r.bytes, r.content_sha256, r.manifest_uri,
                               _iso(r.created_at), ids, created)


def _encode_ids(ids: Sequence[str]) -> bytes:
    return zlib.compress(json.dumps(list(ids), separators=(",", ":")).encode(), 6)


def _decode_ids(blob: bytes) -> list[str]:
    return json.loads(zlib.decompress(blob))


def _uri_to_path(uri: str) -> Path | str:
    """A shard URI as a location: ``file://`` -> local Path; ``s3://`` -> the (normalised) URI string, which
    ShardReader / sha256_file / shard_paths accept; anything else -> Path (legacy plain paths)."""
    from urllib.parse import unquote, urlparse

    if _uri.is_remote(uri):
        return _uri.normalize(uri)
    p = urlparse(uri)
    return Path(unquote(p.path)) if p.scheme == "file" else Path(uri)


# --------------------------------------------------------------------------------------------
# engine
# --------------------------------------------------------------------------------------------
def resolve_url(url: str | None = None) -> str:
    return url or env_setting("catalogue_url") or DEFAULT_URL


def safe_url(url: str) -> str:
    """The URL with its password hidden, for messages."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except exc.ArgumentError:
        return "<catalogue>"


def make_engine(url: str) -> Engine:
    """An engine with curator's connection settings (see the module docstring)."""
    try:
        u = make_url(url)
    except exc.ArgumentError as e:
        raise DataError(url, f"not a database URL ({e})", "url") from None
    if u.drivername == "postgresql":
        u = u.set(drivername="postgresql+psycopg")
    if u.get_backend_name() == "sqlite":
        db = u.database or ""
        memory = db in ("", ":memory:") or db.startswith("file::memory:")
        kw: dict[str, Any] = {"connect_args": {"check_same_thread": False, "timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}}
        if memory:
            kw["poolclass"] = sa.pool.StaticPool
        elif db:
            Path(db).expanduser().parent.mkdir(parents=True, exist_ok=True)
        engine = sa.create_engine(u, **kw)

        @event.listens_for(engine, "connect")
        def _on_connect(dbapi_conn, _record):  # pragma: no cover - exercised by every test
            dbapi_conn.isolation_level = None  # we issue BEGIN ourselves (see _on_begin)
            cur = dbapi_conn.cursor()
            if not memory:
                cur.execute("PRAGMA journal_mode=WAL")
            cur.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _on_begin(conn):
            ro = conn.get_execution_options().get("curator_readonly", False)
            conn.exec_driver_sql("BEGIN" if ro else "BEGIN IMMEDIATE")

        return engine
    return sa.create_engine(u, pool_pre_ping=True, pool_size=5, max_overflow=10)


def _transient(e: BaseException) -> bool:
    """Lock / serialisation failures worth retrying."""
    orig = getattr(e, "orig", None)
    msg = str(orig or e).lower()
    if "database is locked" in msg or "database is busy" in msg or "database table is locked" in msg:
        return True
    code = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    return code in ("40001", "40P01", "55P03")


# --------------------------------------------------------------------------------------------
# path checks
# --------------------------------------------------------------------------------------------
def resolve_roots(data_roots: Iterable[str | Path] | None) -> list[Path | str] | None:
    """Data roots, local ones resolved to real Paths, ``s3://`` ones as normalised URI strings."""
    if data_roots is None:
        data_roots = env_setting("data_roots")  # os.pathsep-separated, s3:// URIs kept whole
        if not data_roots:
            return None
    roots: list[Path | str] = []
    for r in data_roots:
        n = _uri.normalize(r)
        roots.append(n if isinstance(n, str) else n.expanduser().resolve())
    return roots



def inside_roots(path: Path | str, roots: list[Path | str] | None) -> bool:
    """``path`` (a real local Path, or a normalised s3:// URI) is at or below one of ``roots`` of its kind."""
    if roots is None:
        return True
    if isinstance(path, str):
        return any(isinstance(r, str) and _uri.is_inside(path, r) for r in roots)
    return any(isinstance(r, Path) and (path == r or path.is_relative_to(r)) for r in roots)


def resolve_shard_path(path: str | Path, data_roots: Iterable[str | Path] | None = None) -> Path | str:
    """The real (symlink-free, absolute) tracks file of shard ``path``, or a DataError.

    Refuses: a path outside the data roots (after resolving symlinks and ``..``; no file outside the
    roots is opened or even tested for existence), a missing path, a directory, a map file, or any
    file that is not named ``*.tracks.parquet``. An ``s3://`` shard is checked the same way against
    the ``s3://`` roots, its key normalised first (``..`` applied); the result is then its URI.
    """
    roots = resolve_roots(data_roots)
    if _uri.is_remote(path):
        return _resolve_remote_shard(str(path), roots)
    raw = Path(_uri.normalize(path)).expanduser()
    if len(str(raw)) > 2000:
        raise ValueRangeError(str(raw)[:80] + "...", "path is too long", "path")
    if "\x00" in str(raw):
        raise ValueRangeError(repr(str(raw)), "path contains a NUL byte", "path")
    real = raw.resolve()
    if not inside_roots(real, roots):
        raise DataError(raw, f"resolves to {real}, outside the data roots "
                             f"({', '.join(map(str, roots or []))})", "path")
    if not real.exists():
        cand = Path(str(real) + TRACKS_SUFFIX)
        if not real.name.endswith(TRACKS_SUFFIX) and cand.exists():
            return resolve_shard_path(Path(str(raw) + TRACKS_SUFFIX), roots)
        raise NotFoundError(raw, "no such shard file")
    if real.is_dir():
        raise SchemaError(raw, "is a directory, not a shard (register a corpus directory with register_corpus)")
    if real.name.endswith(MAP_SUFFIX):
        raise SchemaError(raw, f"is a shard's map file; register its {TRACKS_SUFFIX} file")
    if not real.name.endswith(TRACKS_SUFFIX):
        raise SchemaError(raw, f"not a shard: expected a *{TRACKS_SUFFIX} file")
    return real


def _resolve_remote_shard(path: str, roots: list[Path | str] | None) -> str:
    if len(path) > 2000:
        raise ValueRangeError(path[:80] + "...", "path is too long", "path")
    if "\x00" in path:
        raise ValueRangeError(repr(path), "path contains a NUL byte", "path")
    real = _uri.normalize(path)
    if not inside_roots(real, roots):
        shown = ", ".join(map(str, roots or []))
        raise DataError(path, f"resolves to {real}, outside the data roots ({shown})", "path")
    if not _uri.is_file(real):
        cand = real + TRACKS_SUFFIX
        if not real.endswith(TRACKS_SUFFIX) and _uri.is_file(cand):
            return cand
        if _uri.is_dir(real):
            raise SchemaError(path, "is a prefix (directory), not a shard (register a corpus with register_corpus)")
        raise NotFoundError(path, "no such shard object")
    if real.endswith(MAP_SUFFIX):
        raise SchemaError(path, f"is a shard's map file; register its {TRACKS_SUFFIX} object")
    if not real.endswith(TRACKS_SUFFIX):
        raise SchemaError(path, f"not a shard: expected a *{TRACKS_SUFFIX} object")
    return real


@dataclass
class _ShardFacts:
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


def _read_shard_facts(path: str | Path, data_roots) -> _ShardFacts:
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
    return _ShardFacts(
        path=real, name=reader.name, source=",".join(sources), scenarios=len(idx),
        agents=sum(int(m["num_agents"]) for m in idx), scored=sum(int(m.get("num_scored", 0)) for m in idx),
        bytes=_uri.size(real) + _uri.size(map_real), checksum=sha256_file(real),
        num_observed=None if obs is None else int(obs), num_future=None if fut is None else int(fut),
        sample_rate_hz=None if rate is None else float(rate))


# --------------------------------------------------------------------------------------------
# the catalogue
# --------------------------------------------------------------------------------------------
class Catalogue:
    """The control-plane database. Thread-safe; one instance per process is enough."""

    def __init__(self, url: str | None = None, data_roots: Iterable[str | Path] | None = None,
                 migrate: bool = True):
        self.url = resolve_url(url)
        self.engine = make_engine(self.url)
        self.dialect = self.engine.dialect.name
        self.data_roots = None if data_roots is None else [_uri.normalize(p) for p in data_roots]
        self._session = sessionmaker(self.engine, expire_on_commit=False)
        self._ro_session = sessionmaker(self.engine.execution_options(curator_readonly=True),
                                        expire_on_commit=False)
        self._lock = threading.Lock()
        if migrate:
            self.migrate()

    def __repr__(self) -> str:
        return f"Catalogue({safe_url(self.url)!r})"

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> "Catalogue":
        return self

    def __exit__(self, *a) -> None:
        self.close()

    # -- plumbing ------------------------------------------------------------------------------
    def _where(self) -> str:
        return f"catalogue {safe_url(self.url)}"

    def session(self, readonly: bool = False) -> Session:
        """A new ORM session (use ``with cat.session() as s, s.begin(): ...``)."""
        return (self._ro_session if readonly else self._session)()

    def transaction(self, fn: Callable[[Session], T], readonly: bool = False, retries: int = 8,
            retry_integrity: bool = False) -> T:
        """Run ``fn(session)`` in one transaction; retry transient lock/serialisation failures (and,
        for idempotent inserts, a unique-key race lost to a concurrent writer)."""
        delay = 0.02
        for attempt in range(retries + 1):
            try:
                with self.session(readonly) as s, s.begin():
                    return fn(s)
            except exc.IntegrityError:
                if not retry_integrity or attempt >= retries:
                    raise
            except exc.OperationalError as e:
                if not _transient(e) or attempt >= retries:
                    raise
            time.sleep(delay)
            delay = min(delay * 2, 1.0)
        raise AssertionError("unreachable")

    def _alembic_config(self, connection=None):
        from alembic.config import Config

        cfg = Config()
        cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
        cfg.set_main_option("sqlalchemy.url", self.url.replace("%", "%%"))
        if connection is not None:
            cfg.attributes["connection"] = connection
        return cfg

    def current_revision(self) -> str | None:
        from alembic.runtime.migration import MigrationContext

        with self.engine.execution_options(curator_readonly=True).connect() as c:
            return MigrationContext.configure(c).get_current_revision()

    def head_revision(self) -> str | None:
        from alembic.script import ScriptDirectory

        return ScriptDirectory.from_config(self._alembic_config()).get_current_head()

    def migrate(self) -> str | None:
        """``alembic upgrade head`` on this database; a no-op when already there. Returns the revision."""
        from alembic import command
        from alembic.util import CommandError

        head = self.head_revision()
        try:
            current = self.current_revision()
        except exc.OperationalError as e:
            raise DataError(safe_url(self.url), f"cannot open the catalogue ({e.orig})", "url") from None
        if current == head:
            return head
        for attempt in range(10):
            try:
                with self.engine.begin() as conn:  # SQLite: BEGIN IMMEDIATE = the write lock
                    if self.dialect == "postgresql":
                        conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
                    command.upgrade(self._alembic_config(conn), "head")
                break
            except CommandError as e:
                raise SchemaError(safe_url(self.url), f"catalogue schema revision {current!r} cannot be upgraded "
                                                      f"by this curator (written by a newer version?): {e}",
                                  "alembic_version") from None
            except exc.OperationalError as e:
                if not _transient(e) or attempt == 9:
                    raise
                time.sleep(0.1 * (attempt + 1))
        return self.current_revision()

    # -- shards --------------------------------------------------------------------------------
    def _upsert_shards(self, facts: list[_ShardFacts]) -> list[ShardRecord]:
        def fn(s: Session) -> list[ShardRecord]:
            out: list[ShardRecord] = []
            now = _now()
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
        return self._upsert_shards([_read_shard_facts(path, roots)])[0]

    def register_corpus(self, corpus_dir: str | Path,
                        data_roots: Iterable[str | Path] | None = None) -> list[ShardRecord]:
        """Register every shard of a corpus directory (manifest order) in one transaction."""
        roots = data_roots if data_roots is not None else self.data_roots
        if _uri.is_remote(corpus_dir):
            real = _uri.normalize(corpus_dir)
            if not inside_roots(real, resolve_roots(roots)):
                raise DataError(corpus_dir, f"resolves to {real}, outside the data roots", "path")
            if not _uri.is_dir(real):
                if _uri.is_file(real):
                    raise SchemaError(corpus_dir, "not a prefix (register a single shard with register_shard)")
                raise NotFoundError(corpus_dir, "no such corpus prefix")
            return self._upsert_shards([_read_shard_facts(p, roots) for p in shard_paths(real)])
        d = Path(_uri.normalize(corpus_dir)).expanduser()
        real = d.resolve()
        if not inside_roots(real, resolve_roots(roots)):
            raise DataError(d, f"resolves to {real}, outside the data roots", "path")
        if not real.exists():
            raise NotFoundError(d, "no such corpus directory")
        if not real.is_dir():
            raise SchemaError(d, "not a directory (register a single shard with register_shard)")
        facts = [_read_shard_facts(p, roots) for p in shard_paths(real)]
        return self._upsert_shards(facts)

    def get_shard(self, shard_id: int) -> ShardRecord:
        shard_id = _id_arg(shard_id, 'shard_id')

        def fn(s: Session) -> ShardRecord:
            row = s.get(ShardORM, shard_id)
            if row is None:
                raise NotFoundError(self._where(), f"shard {shard_id} does not exist", "shard_id")
            return ShardRecord.of(row)

        return self.transaction(fn, readonly=True)

    def list_shards(self, limit: int = 100, after_id: int | None = None) -> list[ShardRecord]:
        """Shards in id order, keyset-paginated: pass the last id seen as ``after_id``."""
        limit = _check_limit(limit)

        def fn(s: Session) -> list[ShardRecord]:
            q = sa.select(ShardORM).order_by(ShardORM.id).limit(limit)
            if after_id is not None:
                q = q.where(ShardORM.id > after_id)
            return [ShardRecord.of(r) for r in s.scalars(q)]

        return self.transaction(fn, readonly=True)

    def iter_shards(self, state: str | None = None, page_size: int = 1000) -> Iterator[ShardRecord]:
        """Every shard in id order (``state``: only ``active`` or ``archived`` ones), page by page."""
        after = None
        while True:
            page = self.list_shards(limit=page_size, after_id=after)
            if not page:
                return
            after = page[-1].id
            yield from (s for s in page if state is None or s.state == state)

    def shard_meta(self, shard_ids: Iterable[int] | None = None):
        """Shard metadata as a small Arrow table keyed by ``shard_id`` (for score-store joins/filters)."""
        import pyarrow as pa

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

    # -- models --------------------------------------------------------------------------------
    def add_model(self, uri: str | Path, head: str, config: dict | None = None, metrics: dict | None = None,
                  parent_id: int | None = None, training_selection_id: int | None = None,
                  stage: str = "candidate") -> ModelRecord:
        _check_choice(stage, MODEL_STAGES, "stage")
        if not head:
            raise ValueRangeError(self._where(), "model head must not be empty", "head")
        cfg, mets = _jsonable(config or {}, "config"), _jsonable(metrics or {}, "metrics")

        def fn(s: Session) -> ModelRecord:
            if parent_id is not None and s.get(ModelORM, parent_id) is None:
                raise NotFoundError(self._where(), f"parent model {parent_id} does not exist", "parent_id")
            if training_selection_id is not None and s.get(SelectionORM, training_selection_id) is None:
                raise NotFoundError(self._where(), f"selection {training_selection_id} does not exist",
                                    "training_selection_id")
            if stage == "production":
                _demote_production(s)
            row = ModelORM(uri=str(uri), head=head, config=cfg, metrics=mets, parent_id=parent_id,
                           training_selection_id=training_selection_id, stage=stage, created_at=_now())
            s.add(row)
            s.flush()
            return ModelRecord.of(row)

        return self.transaction(fn)

    def get_model(self, model_id: int) -> ModelRecord:
        model_id = _id_arg(model_id, 'model_id')

        def fn(s: Session) -> ModelRecord:
            row = s.get(ModelORM, model_id)
            if row is None:
                raise NotFoundError(self._where(), f"model {model_id} does not exist", "model_id")
            return ModelRecord.of(row)

        return self.transaction(fn, readonly=True)

    def find_model(self, uri: str | Path) -> ModelRecord | None:
        """The most recently registered model with this checkpoint uri, if any."""
        def fn(s: Session) -> ModelRecord | None:
            row = s.scalars(sa.select(ModelORM).where(ModelORM.uri == str(uri)).order_by(ModelORM.id.desc())
                            .limit(1)).first()
            return ModelRecord.of(row) if row is not None else None

        return self.transaction(fn, readonly=True)

    def list_models(self, stage: str | None = None, limit: int = 100,
                    after_id: int | None = None) -> list[ModelRecord]:
        limit = _check_limit(limit)
        if stage is not None:
            _check_choice(stage, MODEL_STAGES, "stage")

        def fn(s: Session) -> list[ModelRecord]:
            q = sa.select(ModelORM).order_by(ModelORM.id).limit(limit)
            if stage is not None:
                q = q.where(ModelORM.stage == stage)
            if after_id is not None:
                q = q.where(ModelORM.id > after_id)
            return [ModelRecord.of(r) for r in s.scalars(q)]

        return self.transaction(fn, readonly=True)

    def set_model_stage(self, model_id: int, stage: str) -> ModelRecord:
        """Move a model to ``stage``; promoting one to production archives the previous production model."""
        _check_choice(stage, MODEL_STAGES, "stage")

        def fn(s: Session) -> ModelRecord:
            row = s.get(ModelORM, model_id)
            if row is None:
                raise NotFoundError(self._where(), f"model {model_id} does not exist", "model_id")
            if stage == "production" and row.stage != "production":
                _demote_production(s)
            row.stage = stage
            s.flush()
            return ModelRecord.of(row)

        return self.transaction(fn)

    # -- scoring runs --------------------------------------------------------------------------
    def create_scoring_run(self, model_id: int, shard_ids: Sequence[int]) -> RunRecord:
        """A queued run of ``model_id`` over ``shard_ids`` (each pending). Refuses unknown ids, an empty
        or duplicated shard list, and shards whose horizon differs from the model's config
        (``num_observed`` / ``num_future``, when both sides record them)."""
        ids = [int(i) for i in shard_ids]
        if not ids:
            raise ValueRangeError(self._where(), "a scoring run needs at least one shard", "shard_ids")
        if len(set(ids)) != len(ids):
            raise ValueRangeError(self._where(), "shard_ids lists a shard more than once", "shard_ids")

        def fn(s: Session) -> RunRecord:
            model = s.get(ModelORM, model_id)
            if model is None:
                raise NotFoundError(self._where(), f"model {model_id} does not exist", "model_id")
            shards = {r.id: r for r in s.scalars(sa.select(ShardORM).where(ShardORM.id.in_(ids)))}
            missing = [i for i in ids if i not in shards]
            if missing:
                raise NotFoundError(self._where(), f"shards {missing} do not exist", "shard_ids")
            horizon = _model_horizon(model.config or {})
            for i in ids:
                sh = shards[i]
                for key, want in zip(("num_observed", "num_future"), horizon):
                    have = getattr(sh, key)
                    if want is not None and have is not None and int(want) != int(have):
                        raise DataError(_uri_to_path(sh.uri), f"shard {i} has {key}={have}, model {model_id} "
                                                              f"expects {want}", key)
            now = _now()
            run = ScoringRunORM(model_id=model_id, status="queued", shard_count=len(ids), shards_done=0,
                                shards_failed=0, rows=0, created_at=now)
            s.add(run)
            s.flush()
            rows = [RunShardORM(run_id=run.id, shard_id=i, status="pending", updated_at=now) for i in ids]
            s.add_all(rows)
            s.flush()
            return RunRecord.of(run, rows)

        return self.transaction(fn)

    def _run_shard(self, s: Session, run_id: int, shard_id: int) -> tuple[ScoringRunORM, RunShardORM]:
        run = s.get(ScoringRunORM, run_id, with_for_update=self.dialect == "postgresql")
        if run is None:
            raise NotFoundError(self._where(), f"scoring run {run_id} does not exist", "run_id")
        rs = s.get(RunShardORM, (run_id, shard_id))
        if rs is None:
            raise NotFoundError(self._where(), f"shard {shard_id} is not part of scoring run {run_id}",
                                "shard_id")
        return run, rs

    def start_run(self, run_id: int) -> RunRecord:
        def fn(s: Session) -> RunRecord:
            run = s.get(ScoringRunORM, run_id, with_for_update=self.dialect == "postgresql")
            if run is None:
                raise NotFoundError(self._where(), f"scoring run {run_id} does not exist", "run_id")
            if run.status not in ("queued", "running"):
                raise StateError(self._where(), f"scoring run {run_id} is {run.status}", "status")
            if run.status == "queued":
                run.status, run.started_at = "running", _now()
            return self._run_record(s, run)

        return self.transaction(fn)

    def mark_shard_done(self, run_id: int, shard_id: int, rows: int, uri: str | Path) -> RunRecord:
        """Record that ``shard_id`` of ``run_id`` wrote ``rows`` score rows to ``uri``. A repeat with the
        same rows and uri is a no-op; a failed shard may be marked done after a retry."""
        if rows < 0:
            raise ValueRangeError(self._where(), f"rows={rows} must be >= 0", "rows")
        uri = str(uri)

        def fn(s: Session) -> RunRecord:
            run, rs = self._run_shard(s, run_id, shard_id)
            if rs.status == "done":
                if rs.rows == rows and rs.score_uri == uri:
                    return self._run_record(s, run)
                raise ConflictError(self._where(), f"shard {shard_id} of run {run_id} is already done "
                                                   f"({rs.rows} rows at {rs.score_uri})", "shard_id")
            if run.status not in ("queued", "running"):
                raise StateError(self._where(), f"scoring run {run_id} is {run.status}", "status")
            if rs.status == "failed":
                run.shards_failed -= 1
            rs.status, rs.rows, rs.score_uri, rs.error, rs.updated_at = "done", int(rows), uri, None, _now()
            run.shards_done += 1
            run.rows += int(rows)
            if run.status == "queued":
                run.status, run.started_at = "running", _now()
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def mark_shard_failed(self, run_id: int, shard_id: int, error: str) -> RunRecord:
        def fn(s: Session) -> RunRecord:
            run, rs = self._run_shard(s, run_id, shard_id)
            if run.status not in ("queued", "running"):
                raise StateError(self._where(), f"scoring run {run_id} is {run.status}", "status")
            if rs.status == "done":
                raise StateError(self._where(), f"shard {shard_id} of run {run_id} is already done", "shard_id")
            if rs.status == "pending":
                run.shards_failed += 1
            rs.status, rs.error, rs.updated_at = "failed", str(error)[:10_000], _now()
            if run.status == "queued":
                run.status, run.started_at = "running", _now()
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def finish_run(self, run_id: int, error: str | None = None) -> RunRecord:
        """Close a run: ``succeeded`` when every shard is done, ``failed`` when one failed or ``error`` is
        given. Without ``error``, pending shards are a StateError (finish them or pass an error)."""

        def fn(s: Session) -> RunRecord:
            run = s.get(ScoringRunORM, run_id, with_for_update=self.dialect == "postgresql")
            if run is None:
                raise NotFoundError(self._where(), f"scoring run {run_id} does not exist", "run_id")
            if run.status in ("succeeded", "failed"):
                return self._run_record(s, run)  # idempotent
            pending = run.shard_count - run.shards_done - run.shards_failed
            if error is None and pending:
                raise StateError(self._where(), f"scoring run {run_id} still has {pending} pending shards",
                                 "status")
            failed = error is not None or run.shards_failed > 0
            run.status = "failed" if failed else "succeeded"
            run.error = error if error is not None else (
                f"{run.shards_failed} shards failed" if run.shards_failed else None)
            run.finished_at = _now()
            run.started_at = run.started_at or run.finished_at
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def reopen_run(self, run_id: int) -> RunRecord:
        """Resume a finished or interrupted run: failed shards go back to pending and the run to running.
        Done shards stay done, so a resumed run only scores what is missing."""

        def fn(s: Session) -> RunRecord:
            run = s.get(ScoringRunORM, run_id, with_for_update=self.dialect == "postgresql")
            if run is None:
                raise NotFoundError(self._where(), f"scoring run {run_id} does not exist", "run_id")
            if run.status == "succeeded":
                return self._run_record(s, run)
            for rs in s.scalars(sa.select(RunShardORM).where(RunShardORM.run_id == run_id,
                                                             RunShardORM.status == "failed")):
                rs.status, rs.updated_at = "pending", _now()
            run.shards_failed = 0
            run.status, run.error, run.finished_at = "running", None, None
            run.started_at = run.started_at or _now()
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def _run_record(self, s: Session, run: ScoringRunORM) -> RunRecord:
        shards = s.scalars(sa.select(RunShardORM).where(RunShardORM.run_id == run.id)
                           .order_by(RunShardORM.shard_id)).all()
        return RunRecord.of(run, shards)

    def get_run(self, run_id: int) -> RunRecord:
        run_id = _id_arg(run_id, 'run_id')

        def fn(s: Session) -> RunRecord:
            run = s.get(ScoringRunORM, run_id)
            if run is None:
                raise NotFoundError(self._where(), f"scoring run {run_id} does not exist", "run_id")
            return self._run_record(s, run)

        return self.transaction(fn, readonly=True)

    def list_runs(self, model_id: int | None = None, limit: int = 100,
                  after_id: int | None = None) -> list[RunRecord]:
        limit = _check_limit(limit)

        def fn(s: Session) -> list[RunRecord]:
            q = sa.select(ScoringRunORM).order_by(ScoringRunORM.id).limit(limit)
            if model_id is not None:
                q = q.where(ScoringRunORM.model_id == model_id)
            if after_id is not None:
                q = q.where(ScoringRunORM.id > after_id)
            return [RunRecord.of(r) for r in s.scalars(q)]

        return self.transaction(fn, readonly=True)

    # -- selections ----------------------------------------------------------------------------
    def create_selection(self, strategy: str, budget: dict, seed: int | None, inputs: dict,
                         scenario_ids: Sequence[str], content_sha256: str, scoring_run_id: int | None = None,
                         model_id: int | None = None, bytes: int | None = None,
                         manifest_uri: str | None = None) -> SelectionRecord:
        """Store a selection. Idempotent on ``content_sha256``: the same manifest content returns the
        existing row (``created=False``), so repeating a request never duplicates it."""
        if len(content_sha256) != 64 or any(c not in "0123456789abcdef" for c in content_sha256):
            raise ValueRangeError(self._where(), "content_sha256 must be 64 lowercase hex digits",
                                  "content_sha256")
        ids = list(scenario_ids)
        blob = _encode_ids(ids)
        b, inp = _jsonable(budget, "budget"), _jsonable(inputs, "inputs")

        def fn(s: Session) -> SelectionRecord:
            old = s.scalars(sa.select(SelectionORM).where(SelectionORM.content_sha256 == content_sha256)
                            ).one_or_none()
            if old is not None:
                return SelectionRecord.of(old, with_ids=False, created=False)
            if scoring_run_id is not None and s.get(ScoringRunORM, scoring_run_id) is None:
                raise NotFoundError(self._where(), f"scoring run {scoring_run_id} does not exist",
                                    "scoring_run_id")
            row = SelectionORM(strategy=strategy, budget=b, seed=seed, inputs=inp, scoring_run_id=scoring_run_id,
                               model_id=model_id, count=len(ids), bytes=bytes, ids_blob=blob,
                               content_sha256=content_sha256, manifest_uri=manifest_uri, created_at=_now())
            s.add(row)
            s.flush()
            return SelectionRecord.of(row, with_ids=False, created=True)

        return self.transaction(fn, retry_integrity=True)

    def get_selection(self, selection_id: int, include_ids: bool = True) -> SelectionRecord:
        selection_id = _id_arg(selection_id, 'selection_id')

        def fn(s: Session) -> SelectionRecord:
            row = s.get(SelectionORM, selection_id)
            if row is None:
                raise NotFoundError(self._where(), f"selection {selection_id} does not exist", "selection_id")
            return SelectionRecord.of(row, with_ids=include_ids)

        return self.transaction(fn, readonly=True)

    def find_selection(self, content_sha256: str, include_ids: bool = False) -> SelectionRecord | None:
        def fn(s: Session) -> SelectionRecord | None:
            row = s.scalars(sa.select(SelectionORM).where(SelectionORM.content_sha256 == content_sha256)
                            ).one_or_none()
            return None if row is None else SelectionRecord.of(row, with_ids=include_ids)

        return self.transaction(fn, readonly=True)

    def list_selections(self, scoring_run_id: int | None = None, limit: int = 100,
                        after_id: int | None = None) -> list[SelectionRecord]:
        limit = _check_limit(limit)

        def fn(s: Session) -> list[SelectionRecord]:
            q = sa.select(SelectionORM).order_by(SelectionORM.id).limit(limit)
            if scoring_run_id is not None:
                q = q.where(SelectionORM.scoring_run_id == scoring_run_id)
            if after_id is not None:
                q = q.where(SelectionORM.id > after_id)
            return [SelectionRecord.of(r, with_ids=False) for r in s.scalars(q)]

        return self.transaction(fn, readonly=True)

    # -- health --------------------------------------------------------------------------------
    def counts(self) -> dict[str, int]:
        tables = [ShardORM, ModelORM, ScoringRunORM, RunShardORM, SelectionORM, JobORM, ApiKeyORM,
                  IdempotencyORM, ModelEventORM, PolicyORM, PolicyRoundORM, RetentionPlanORM]

        def fn(s: Session) -> dict[str, int]:
            return {t.__tablename__: int(s.scalar(sa.select(sa.func.count()).select_from(t))) for t in tables}

        return self.transaction(fn, readonly=True)

    def integrity_check(self) -> list[str]:
        """Problems found (empty list = healthy): SQLite's integrity and foreign-key checks, and on every
        backend the run counters against their per-shard rows."""
        problems: list[str] = []
        with self.engine.execution_options(curator_readonly=True).connect() as c:
            if self.dialect == "sqlite":
                res = [r[0] for r in c.exec_driver_sql("PRAGMA integrity_check")]
                if res != ["ok"]:
                    problems += [f"integrity_check: {r}" for r in res]
                problems += [f"foreign_key_check: {tuple(r)}" for r in c.exec_driver_sql("PRAGMA foreign_key_check")]
            rs = RunShardORM.__table__
            q = sa.select(
                ScoringRunORM.id, ScoringRunORM.shard_count, ScoringRunORM.shards_done, ScoringRunORM.shards_failed,
                ScoringRunORM.rows,
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id).scalar_subquery(),
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "done")
                .scalar_subquery(),
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "failed")
                .scalar_subquery(),
                sa.select(sa.func.coalesce(sa.func.sum(rs.c.rows), 0))
                .where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "done").scalar_subquery(),
            )
            for rid, n, done, failed, rows, n2, done2, failed2, rows2 in c.execute(q):
                if (n, done, failed, rows) != (n2, done2, failed2, rows2):
                    problems.append(f"scoring run {rid}: counters {(n, done, failed, rows)} != "
                                    f"shard rows {(n2, done2, failed2, rows2)}")
        return problems


def _demote_production(s: Session) -> None:
    if s.get_bind().dialect.name == "postgresql":  # serialise promotions (SQLite: BEGIN IMMEDIATE does)
        s.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK + 1})
    for m in s.scalars(sa.select(ModelORM).where(ModelORM.stage == "production")):
        m.stage = "archived"
    s.flush()


def _model_horizon(config: dict) -> tuple[int | None, int | None]:
    for d in (config, config.get("model") or {}, config.get("model_config") or {}):
        if isinstance(d, dict) and ("num_observed" in d or "num_future" in d):
            return d.get("num_observed"), d.get("num_future")
    return None, None


def _id_arg(value: Any, name: str) -> int:
    """Record ids are positive integers; anything else is refused before it reaches SQL."""
    import numbers

    if isinstance(value, str) and value.isascii() and value.isdigit():
        value = int(value)
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or not 1 <= int(value) <= 2**63 - 1:
        raise ValueRangeError(name, f"{name}={str(value)[:40]!r} is not a record id (a positive integer)", name)
    return int(value)


def _check_choice(value: str, choices: Sequence[str], name: str) -> None:
    if value not in choices:
        raise ValueRangeError("catalogue", f"{name}={value!r} is not one of {', '.join(choices)}", name)


def _check_limit(limit: int) -> int:
    if not isinstance(limit, int) or not 1 <= limit <= 10_000:
        raise ValueRangeError("catalogue", f"limit={limit!r} must be an integer in 1..10000", "limit")
    return limit


def _jsonable(obj: Any, name: str) -> Any:
    try:
        return json.loads(json.dumps(obj, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueRangeError("catalogue", f"{name} is not JSON-serialisable ({e})", name) from None


# --------------------------------------------------------------------------------------------
# plain functions for the command line (JSON-able dicts in, out)
# --------------------------------------------------------------------------------------------
def catalogue_migrate(url: str | None = None) -> dict:
    with Catalogue(url) as cat:
        return {"catalogue": safe_url(cat.url), "revision": cat.current_revision(), "tables": cat.counts()}


def catalogue_register(path: str | Path, url: str | None = None,
                       data_roots: Sequence[str | Path] | None = None) -> dict:
    """Register a shard file or every shard of a corpus directory."""
    with Catalogue(url, data_roots=data_roots) as cat:
        if _uri.is_remote(path):  # a prefix is a corpus; nothing outside the roots is probed
            p = _uri.normalize(path)
            corpus = inside_roots(p, resolve_roots(cat.data_roots)) and not p.endswith(TRACKS_SUFFIX) and _uri.is_dir(p)
        else:
            p = Path(_uri.normalize(path)).expanduser()
            corpus = p.is_dir()
        rows = cat.register_corpus(p) if corpus else [cat.register_shard(p)]
        return {"catalogue": safe_url(cat.url), "shards": [r.to_dict() for r in rows],
                "scenarios": sum(r.scenario_count for r in rows), "bytes": sum(r.bytes for r in rows)}


def catalogue_list_shards(url: str | None = None, limit: int = 100, after_id: int | None = None) -> dict:
    with Catalogue(url) as cat:
        rows = cat.list_shards(limit=limit, after_id=after_id)
        return {"shards": [r.to_dict() for r in rows],
                "next_after_id": rows[-1].id if len(rows) == limit else None}


def catalogue_add_model(uri: str, head: str, url: str | None = None, config: dict | None = None,
                        metrics: dict | None = None, parent_id: int | None = None,
                        training_selection_id: int | None = None, stage: str = "candidate") -> dict:
    with Catalogue(url) as cat:
        return cat.add_model(uri, head, config, metrics, parent_id, training_selection_id, stage).to_dict()


def catalogue_get_run(run_id: int, url: str | None = None) -> dict:
    with Catalogue(url) as cat:
        return cat.get_run(run_id).to_dict()


def catalogue_get_selection(selection_id: int, url: str | None = None, include_ids: bool = False) -> dict:
    with Catalogue(url) as cat:
        return cat.get_selection(selection_id, include_ids=include_ids).to_dict()
