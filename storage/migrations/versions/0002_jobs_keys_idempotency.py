"""Job leases and cancellation, API key prefixes, and the idempotency-key table.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-13
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("jobs") as b:
        b.add_column(sa.Column("max_attempts", sa.Integer, nullable=False, server_default="3"))
        b.add_column(sa.Column("cancel_requested", sa.Boolean, nullable=False, server_default=sa.false()))
        b.add_column(sa.Column("worker_id", sa.String(255)))
        b.add_column(sa.Column("error", sa.Text))
        b.add_column(sa.Column("request_hash", sa.String(64)))
        b.add_column(sa.Column("checkpoint", Json))
    op.create_index("ix_jobs_status_id", "jobs", ["status", "id"])
    with op.batch_alter_table("api_keys") as b:
        b.add_column(sa.Column("prefix", sa.String(32), nullable=False, server_default=""))
        b.add_column(sa.Column("last_used_at", TS))
    op.create_table(
        "idempotency_keys",
        sa.Column("id", BigId, primary_key=True, autoincrement=True),
        sa.Column("principal", sa.String(64), nullable=False),
        sa.Column("key", sa.String(255), nullable=False),
        sa.Column("method", sa.String(16), nullable=False),
        sa.Column("path", sa.Text, nullable=False),
        sa.Column("request_hash", sa.String(64), nullable=False),
        sa.Column("status_code", sa.Integer),
        sa.Column("response_body", sa.LargeBinary),
        sa.Column("response_headers", Json),
        sa.Column("created_at", TS, nullable=False),
        sa.Column("completed_at", TS),
        sa.UniqueConstraint("principal", "key", name="uq_idempotency_principal_key"),
    )


def downgrade() -> None:
    op.drop_table("idempotency_keys")
    with op.batch_alter_table("api_keys") as b:
        b.drop_column("last_used_at")
        b.drop_column("prefix")
    op.drop_index("ix_jobs_status_id", "jobs")
    with op.batch_alter_table("jobs") as b:
        for c in ("checkpoint", "request_hash", "error", "worker_id", "cancel_requested", "max_attempts"):
            b.drop_column(c)
