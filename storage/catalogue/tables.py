"""The catalogue's tables: one SQLAlchemy ORM class per table.

These classes describe exactly the schema that the Alembic migrations in ``storage/migrations``
build (a test compares the two), so a change here needs a new migration. Status and stage names
are the CHECK constraints' value lists.
"""

from __future__ import annotations

from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.dialects.postgresql import JSONB
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

MODEL_STAGES = ("candidate", "production", "archived")
RUN_STATUSES = ("queued", "running", "succeeded", "failed")
RUN_SHARD_STATUSES = ("pending", "done", "failed")
JOB_STATUSES = ("queued", "running", "succeeded", "failed", "cancelled")

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")  # INTEGER PRIMARY KEY (rowid) on SQLite
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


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


ALL_TABLES = (ShardORM, ModelORM, ScoringRunORM, RunShardORM, SelectionORM, JobORM, ApiKeyORM, IdempotencyORM,
              ModelEventORM, PolicyORM, PolicyRoundORM, RetentionPlanORM)
