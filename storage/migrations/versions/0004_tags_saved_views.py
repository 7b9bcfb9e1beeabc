"""Tags (named scenario sets) and saved views (named score filters).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects.postgresql import JSONB

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

BigId = sa.BigInteger().with_variant(sa.Integer(), "sqlite")
Json = sa.JSON().with_variant(JSONB(), "postgresql")
TS = sa.DateTime(timezone=True)


def _id() -> sa.Column:
    return sa.Column("id", BigId, primary_key=True, autoincrement=True)


def upgrade() -> None:
    op.create_table(
        "tags",
        _id(),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("description", sa.Text, nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.UniqueConstraint("name", name="uq_tags_name"),
    )
    op.create_table(
        "tag_scenarios",
        _id(),
        sa.Column("tag_id", sa.BigInteger, sa.ForeignKey("tags.id", name="fk_tag_scenarios_tag"), nullable=False),
        sa.Column("scenario_id", sa.String(255), nullable=False),
        sa.Column("added_at", TS, nullable=False),
        sa.UniqueConstraint("tag_id", "scenario_id", name="uq_tag_scenarios_tag_scenario"),
    )
    op.create_index("ix_tag_scenarios_scenario_id", "tag_scenarios", ["scenario_id"])
    op.create_table(
        "saved_views",
        _id(),
        sa.Column("name", sa.String(64), nullable=False),
        sa.Column("description", sa.Text, nullable=False),
        sa.Column("filters", Json, nullable=False),
        sa.Column("tag", sa.String(64)),
        sa.Column("created_at", TS, nullable=False),
        sa.UniqueConstraint("name", name="uq_saved_views_name"),
    )


def downgrade() -> None:
    op.drop_table("saved_views")
    op.drop_index("ix_tag_scenarios_scenario_id", table_name="tag_scenarios")
    op.drop_table("tag_scenarios")
    op.drop_table("tags")
