"""Tags: named sets of scenario ids, added and removed by hand or from a lasso in the embeddings view.

A tag holds scenario ids (not (run, scenario) pairs): scenario ids are stable across scoring runs, so a
tag made while looking at one run filters every run. Functions over a :class:`Catalogue` (like
:mod:`storage.registry`), each one transaction."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime

import sqlalchemy as sa
from sqlalchemy.orm import Mapped, Session, mapped_column

from storage.catalogue.catalogue import Catalogue
from storage.catalogue.checks import check_limit, record_id
from storage.catalogue.records import Record, iso_utc, utc_now
from storage.catalogue.tables import TS, Base, BigId
from storage.errors import ConflictError, NotFoundError, ValueRangeError

TAG_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.:\-]{0,63}$")
MAX_IDS_PER_CALL = 100_000


class TagORM(Base):
    __tablename__ = "tags"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(sa.String(64), nullable=False)
    description: Mapped[str] = mapped_column(sa.Text, nullable=False, default="")
    created_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.UniqueConstraint("name", name="uq_tags_name"),)


class TagScenarioORM(Base):
    __tablename__ = "tag_scenarios"
    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    tag_id: Mapped[int] = mapped_column(sa.BigInteger, sa.ForeignKey("tags.id", name="fk_tag_scenarios_tag"),
                                        nullable=False)
    scenario_id: Mapped[str] = mapped_column(sa.String(255), nullable=False, index=True)
    added_at: Mapped[datetime] = mapped_column(TS, nullable=False)
    __table_args__ = (sa.UniqueConstraint("tag_id", "scenario_id", name="uq_tag_scenarios_tag_scenario"),)


@dataclass(frozen=True)
class TagRecord(Record):
    id: int
    name: str
    description: str
    count: int
    created_at: str


def _count(s: Session, tag_id: int) -> int:
    return int(s.scalar(sa.select(sa.func.count()).select_from(TagScenarioORM).where(TagScenarioORM.tag_id == tag_id)))


def _record(s: Session, row: TagORM) -> TagRecord:
    return TagRecord(row.id, row.name, row.description, _count(s, row.id), iso_utc(row.created_at))


def _tag(s: Session, tag_id: int) -> TagORM:
    row = s.get(TagORM, record_id(tag_id, "tag_id"))
    if row is None:
        raise NotFoundError(f"tag {tag_id}", "no such tag", "tag_id")
    return row


def check_tag_name(name: str) -> str:
    if not isinstance(name, str) or not TAG_NAME.match(name):
        raise ValueRangeError("tag", f"tag name {str(name)[:80]!r} must be 1-64 letters, digits or _.:- "
                                     "(starting with a letter or digit)", "name")
    return name


def _check_ids(scenario_ids: Sequence[str]) -> list[str]:
    if isinstance(scenario_ids, str):
        raise ValueRangeError("tag", "scenario_ids must be a list of ids", "scenario_ids")
    ids = list(dict.fromkeys(scenario_ids))
    if len(ids) > MAX_IDS_PER_CALL:
        raise ValueRangeError("tag", f"{len(ids)} scenario ids in one call (at most {MAX_IDS_PER_CALL})",
                              "scenario_ids")
    if any(not isinstance(x, str) or not 1 <= len(x) <= 255 for x in ids):
        raise ValueRangeError("tag", "scenario ids must be strings of 1-255 characters", "scenario_ids")
    return ids


def create_tag(cat: Catalogue, name: str, description: str = "") -> TagRecord:
    """A new, empty tag; ConflictError when the name is taken."""
    name = check_tag_name(name)

    def fn(s: Session) -> TagRecord:
        if s.scalars(sa.select(TagORM.id).where(TagORM.name == name)).first() is not None:
            raise ConflictError(f"tag {name!r}", "a tag with this name exists", "name")
        row = TagORM(name=name, description=description or "", created_at=utc_now())
        s.add(row)
        s.flush()
        return _record(s, row)

    return cat.transaction(fn)


def get_tag(cat: Catalogue, tag_id: int) -> TagRecord:
    return cat.transaction(lambda s: _record(s, _tag(s, tag_id)), readonly=True)


def find_tag(cat: Catalogue, name: str) -> TagRecord:
    """The tag called ``name``; NotFoundError naming the field ``tag`` when there is none."""
    def fn(s: Session) -> TagRecord:
        row = s.scalars(sa.select(TagORM).where(TagORM.name == name)).first()
        if row is None:
            raise NotFoundError(f"tag {name!r}", "no such tag", "tag")
        return _record(s, row)

    return cat.transaction(fn, readonly=True)


def list_tags(cat: Catalogue, limit: int = 100, after_id: int | None = None) -> list[TagRecord]:
    limit = check_limit(limit)

    def fn(s: Session) -> list[TagRecord]:
        q = sa.select(TagORM).order_by(TagORM.id).limit(limit)
        if after_id is not None:
            q = q.where(TagORM.id > after_id)
        return [_record(s, r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def add_to_tag(cat: Catalogue, tag_id: int, scenario_ids: Sequence[str]) -> dict:
    """Add scenarios (already tagged ones are left as they are): ``{"added", "count"}``."""
    ids = _check_ids(scenario_ids)

    def fn(s: Session) -> dict:
        tag = _tag(s, tag_id)
        have = set()
        for i in range(0, len(ids), 500):
            chunk = ids[i:i + 500]
            have |= set(s.scalars(sa.select(TagScenarioORM.scenario_id).where(
                TagScenarioORM.tag_id == tag.id, TagScenarioORM.scenario_id.in_(chunk))))
        now = utc_now()
        new = [x for x in ids if x not in have]
        s.add_all([TagScenarioORM(tag_id=tag.id, scenario_id=x, added_at=now) for x in new])
        s.flush()
        return {"added": len(new), "count": _count(s, tag.id)}

    return cat.transaction(fn, retry_integrity=True)


def remove_from_tag(cat: Catalogue, tag_id: int, scenario_ids: Sequence[str]) -> dict:
    """Remove scenarios (ids not in the tag are ignored): ``{"removed", "count"}``."""
    ids = _check_ids(scenario_ids)

    def fn(s: Session) -> dict:
        tag = _tag(s, tag_id)
        removed = 0
        for i in range(0, len(ids), 500):
            res = s.execute(sa.delete(TagScenarioORM).where(TagScenarioORM.tag_id == tag.id,
                                                            TagScenarioORM.scenario_id.in_(ids[i:i + 500])))
            removed += int(res.rowcount or 0)
        return {"removed": removed, "count": _count(s, tag.id)}

    return cat.transaction(fn)


def tag_scenarios(cat: Catalogue, tag_id: int) -> list[str]:
    """Every scenario id of the tag, sorted."""
    def fn(s: Session) -> list[str]:
        tag = _tag(s, tag_id)
        return list(s.scalars(sa.select(TagScenarioORM.scenario_id).where(TagScenarioORM.tag_id == tag.id)
                              .order_by(TagScenarioORM.scenario_id)))

    return cat.transaction(fn, readonly=True)
