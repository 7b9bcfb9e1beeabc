"""Initial catalogue: shards, models, scoring runs (+ per-shard status), selections, jobs, API keys.

Revision ID: 0001
Revises:
Create Date: 2026-12-13
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


def _id() -> sa.Column:
    return sa.Column("id", BigId, primary_key=True, autoincrement=True)


def upgrade() -> None:
    op.create_table(
        "shards",
        _id(),
        sa.Column("uri", sa.Text, nullable=False),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("format", sa.String(64), nullable=False),
        sa.Column("source", sa.String(255), nullable=False),
        sa.Column("scenario_count", sa.Integer, nullable=False),
        sa.Column("agent_count", sa.BigInteger, nullable=False),
        sa.Column("scored_agent_count", sa.BigInteger, nullable=False),
        sa.Column("bytes", sa.BigInteger, nullable=False),
        sa.Column("checksum", sa.String(64), nullable=False),
        sa.Column("num_observed", sa.Integer),
        sa.Column("num_future", sa.Integer),
        sa.Column("sample_rate_hz", sa.Float),
        sa.Column("registered_at", TS, nullable=False),
        sa.UniqueConstraint("uri", name="uq_shards_uri"),
    )
    op.create_table(
        "models",
        _id(),
        sa.Column("uri", sa.Text, nullable=False),
        sa.Column("head", sa.String(64), nullable=False),
        sa.Column("config", Json, nullable=False),
        sa.Column("metrics", Json, nullable=False),
        sa.Column("parent_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  sa.ForeignKey("models.id", name="fk_models_parent")),
        sa.Column("training_selection_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite")),
        sa.Column("stage", sa.String(16), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.CheckConstraint("stage IN ('candidate', 'production', 'archived')", name="ck_models_stage"),
    )
    op.create_index("ix_models_parent_id", "models", ["parent_id"])
    op.create_index("ix_models_training_selection_id", "models", ["training_selection_id"])
    op.create_table(
        "scoring_runs",
        _id(),
        sa.Column("model_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  sa.ForeignKey("models.id", name="fk_scoring_runs_model"), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("shard_count", sa.Integer, nullable=False),
        sa.Column("shards_done", sa.Integer, nullable=False),
        sa.Column("shards_failed", sa.Integer, nullable=False),
        sa.Column("rows", sa.BigInteger, nullable=False),
        sa.Column("error", sa.Text),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("started_at", TS),
        sa.Column("finished_at", TS),
        sa.CheckConstraint("status IN ('queued', 'running', 'succeeded', 'failed')",
                           name="ck_scoring_runs_status"),
    )
    op.create_index("ix_scoring_runs_model_id", "scoring_runs", ["model_id"])
    op.create_table(
        "scoring_run_shards",
        sa.Column("run_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  sa.ForeignKey("scoring_runs.id", name="fk_run_shards_run", ondelete="CASCADE"),
                  primary_key=True),
        sa.Column("shard_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  sa.ForeignKey("shards.id", name="fk_run_shards_shard"), primary_key=True),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("rows", sa.BigInteger),
        sa.Column("error", sa.Text),
        sa.Column("score_uri", sa.Text),
        sa.Column("updated_at", TS, nullable=False),
        sa.CheckConstraint("status IN ('pending', 'done', 'failed')", name="ck_run_shards_status"),
    )
    op.create_index("ix_scoring_run_shards_shard_id", "scoring_run_shards", ["shard_id"])
    op.create_table(
        "selections",
        _id(),
        sa.Column("strategy", sa.String(64), nullable=False),
        sa.Column("budget", Json, nullable=False),
        sa.Column("seed", sa.BigInteger),
        sa.Column("inputs", Json, nullable=False),
        sa.Column("scoring_run_id", sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
                  sa.ForeignKey("scoring_runs.id", name="fk_selections_run")),
        sa.Column("model_id", sa.BigInteger),
        sa.Column("count", sa.Integer, nullable=False),
        sa.Column("bytes", sa.BigInteger),
        sa.Column("ids_blob", sa.LargeBinary, nullable=False),
        sa.Column("content_sha256", sa.String(64), nullable=False),
        sa.Column("manifest_uri", sa.Text),
        sa.Column("created_at", TS, nullable=False),
        sa.UniqueConstraint("content_sha256", name="uq_selections_content_sha256"),
    )
    op.create_index("ix_selections_scoring_run_id", "selections", ["scoring_run_id"])
    # models <-> selections reference each other: add this key once both tables exist (batch mode
    # rebuilds the table on SQLite, which cannot ALTER TABLE ... ADD CONSTRAINT).
    with op.batch_alter_table("models") as b:
        b.create_foreign_key("fk_models_training_selection", "selections", ["training_selection_id"], ["id"])
    op.create_table(
        "jobs",
        _id(),
        sa.Column("kind", sa.String(64), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("progress", sa.Float, nullable=False),
        sa.Column("message", sa.Text),
        sa.Column("payload", Json, nullable=False),
        sa.Column("result", Json),
        sa.Column("log_tail", sa.Text),
        sa.Column("attempts", sa.Integer, nullable=False),
        sa.Column("idempotency_key", sa.String(255)),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("started_at", TS),
        sa.Column("finished_at", TS),
        sa.Column("heartbeat_at", TS),
        sa.CheckConstraint("status IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')",
                           name="ck_jobs_status"),
        sa.UniqueConstraint("idempotency_key", name="uq_jobs_idempotency_key"),
    )
    op.create_index("ix_jobs_status", "jobs", ["status"])
    op.create_table(
        "api_keys",
        _id(),
        sa.Column("key_hash", sa.String(128), nullable=False),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("scope", sa.String(255), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("revoked_at", TS),
        sa.UniqueConstraint("key_hash", name="uq_api_keys_key_hash"),
    )


def downgrade() -> None:
    op.drop_table("api_keys")
    op.drop_table("jobs")
    with op.batch_alter_table("models") as b:
        b.drop_constraint("fk_models_training_selection", type_="foreignkey")
    op.drop_index("ix_selections_scoring_run_id", "selections")
    op.drop_table("selections")
    op.drop_index("ix_scoring_run_shards_shard_id", "scoring_run_shards")
    op.drop_table("scoring_run_shards")
    op.drop_index("ix_scoring_runs_model_id", "scoring_runs")
    op.drop_table("scoring_runs")
    op.drop_index("ix_models_training_selection_id", "models")
    op.drop_index("ix_models_parent_id", "models")
    op.drop_table("models")
    op.drop_table("shards")
