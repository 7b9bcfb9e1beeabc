"""Model stage history, curation policies and their rounds, retention plans, shard state.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-13
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


def _id() -> sa.Column:
    return sa.Column("id", BigId, primary_key=True, autoincrement=True)


def upgrade() -> None:
    with op.batch_alter_table("shards") as b:
        b.add_column(sa.Column("state", sa.String(16), nullable=False, server_default="active"))
    op.create_table(
        "model_events",
        _id(),
        sa.Column("model_id", sa.BigInteger, sa.ForeignKey("models.id", name="fk_model_events_model"), nullable=False),
        sa.Column("from_stage", sa.String(16)),
        sa.Column("to_stage", sa.String(16), nullable=False),
        sa.Column("reason", sa.Text, nullable=False),
        sa.Column("actor", sa.String(255), nullable=False),
        sa.Column("created_at", TS, nullable=False),
    )
    op.create_index("ix_model_events_model_id", "model_events", ["model_id"])
    op.create_table(
        "policies",
        _id(),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("spec", Json, nullable=False),
        sa.Column("enabled", sa.Boolean, nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("updated_at", TS, nullable=False),
        sa.UniqueConstraint("name", name="uq_policies_name"),
    )
    op.create_table(
        "policy_rounds",
        _id(),
        sa.Column("policy_id", sa.BigInteger, sa.ForeignKey("policies.id", name="fk_policy_rounds_policy"),
                  nullable=False),
        sa.Column("scheduled_for", TS, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("job_id", sa.BigInteger),
        sa.Column("report", Json),
        sa.Column("error", sa.Text),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("finished_at", TS),
        sa.CheckConstraint("status IN ('queued', 'running', 'succeeded', 'failed')", name="ck_policy_rounds_status"),
        sa.UniqueConstraint("policy_id", "scheduled_for", name="uq_policy_rounds_policy_time"),
    )
    op.create_table(
        "retention_plans",
        _id(),
        sa.Column("spec", Json, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("budget_bytes", sa.BigInteger, nullable=False),
        sa.Column("kept_bytes", sa.BigInteger, nullable=False),
        sa.Column("dropped_bytes", sa.BigInteger, nullable=False),
        sa.Column("keep_count", sa.Integer, nullable=False),
        sa.Column("drop_count", sa.Integer, nullable=False),
        sa.Column("ids_blob", sa.LargeBinary, nullable=False),
        sa.Column("moves", Json),
        sa.Column("archive_dir", sa.Text),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("applied_at", TS),
        sa.Column("reverted_at", TS),
        sa.CheckConstraint("status IN ('planned', 'applied', 'reverted')", name="ck_retention_plans_status"),
    )


def downgrade() -> None:
    op.drop_table("retention_plans")
    op.drop_table("policy_rounds")
    op.drop_table("policies")
    op.drop_index("ix_model_events_model_id", "model_events")
    op.drop_table("model_events")
    with op.batch_alter_table("shards") as b:
        b.drop_column("state")
