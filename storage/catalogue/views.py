"""Saved views: a named score filter (a :class:`storage.scores.ScoreFilters` mapping, optionally
narrowed to a tag's scenarios) that listings, embeddings and selections can start from."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Any

import sqlalchemy as sa
from sqlalchemy.orm import Mapped, Session, mapped_column

from storage.catalogue.catalogue import Catalogue
from storage.catalogue.checks import check_limit, json_value, record_id
from storage.catalogue.records import Record, iso_utc, utc_now
from storage.catalogue.tables import TS, Base, BigId, Json
from storage.catalogue.tags import TAG_NAME
from storage.errors import ConflictError, NotFoundError, ValueRangeError
from storage.scores.filters import ScoreFilters


class SavedViewORM(Base):
    __tablename__ = "saved_views"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    description: Mapped[str] = mapped_column(sa.Text, nullable=False, default="")
    filters: Mapped[dict] = mapped_column(Json, nullable=False)  # ScoreFilters.canonical()
    tag: Mapped[str | None] = mapped_column(sa.String(64))  # narrowed to this tag's scenarios when set
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.UniqueConstraint("name", name="uq_saved_views_name"),)


@dataclass(frozen=True)
class ViewRecord(Record):
    id: int
    name: str
    description: str
    filters: dict
    tag: str | None
    created_at: str

    def score_filters(self) -> ScoreFilters:
        return ScoreFilters.of(self.filters)


def _record(row: SavedViewORM) -> ViewRecord:
    return ViewRecord(row.id, row.name, row.description, dict(row.filters), row.tag, iso_utc(row.created_at))


def create_view(cat: Catalogue, name: str, filters: dict[str, Any] | None = None, tag: str | None = None,
                description: str = "") -> ViewRecord:
    """Store a named filter (checked by :meth:`ScoreFilters.of`; stored in its canonical form)."""
    if not isinstance(name, str) or not TAG_NAME.match(name):
        raise ValueRangeError("view", f"view name {str(name)[:80]!r} must be 1-64 letters, digits or _.:-", "name")
    if tag is not None and (not isinstance(tag, str) or not TAG_NAME.match(tag)):
        raise ValueRangeError("view", f"tag {str(tag)[:80]!r} is not a tag name", "tag")
    canonical = json_value(ScoreFilters.of(filters or {}).canonical(), "filters")

    def fn(s: Session) -> ViewRecord:
        if s.scalars(sa.select(SavedViewORM.id).where(SavedViewORM.name == name)).first() is not None:
            raise ConflictError(f"view {name!r}", "a view with this name exists", "name")
        row = SavedViewORM(name=name, description=description or "", filters=canonical, tag=tag,
                           created_at=utc_now())
        s.add(row)
        s.flush()
        return _record(row)

    return cat.transaction(fn)


def get_view(cat: Catalogue, view_id: int) -> ViewRecord:
    view_id = record_id(view_id, "view_id")

    def fn(s: Session) -> ViewRecord:
        row = s.get(SavedViewORM, view_id)
        if row is None:
            raise NotFoundError(f"view {view_id}", "no such saved view", "view_id")
        return _record(row)

    return cat.transaction(fn, readonly=True)


def list_views(cat: Catalogue, limit: int = 100, after_id: int | None = None) -> list[ViewRecord]:
    limit = check_limit(limit)

    def fn(s: Session) -> list[ViewRecord]:
        q = sa.select(SavedViewORM).order_by(SavedViewORM.id).limit(limit)
        if after_id is not None:
            q = q.where(SavedViewORM.id > after_id)
        return [_record(r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def delete_view(cat: Catalogue, view_id: int) -> None:
    view_id = record_id(view_id, "view_id")

    def fn(s: Session) -> None:
        row = s.get(SavedViewORM, view_id)
        if row is None:
            raise NotFoundError(f"view {view_id}", "no such saved view", "view_id")
        s.delete(row)

    cat.transaction(fn)
