"""What every part of the catalogue stands on: the engine, sessions, retried transactions, migrations."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, TypeVar

import sqlalchemy as sa
from sqlalchemy import exc
from sqlalchemy.orm import Session, sessionmaker

from storage import uri as _uri
from storage.catalogue import engine as _engine
from storage.catalogue.checks import check_limit
from storage.errors import NotFoundError

T = TypeVar("T")


class CatalogueCore:
    """The database plumbing of :class:`storage.catalogue.Catalogue`; the per-resource parts build on it."""

    def __init__(self, url: str | None = None, data_roots: Iterable[str | Path] | None = None,
                 migrate: bool = True):
        self.url = _engine.resolve_url(url)
        self.engine = _engine.make_engine(self.url)
        self.dialect = self.engine.dialect.name
        self.data_roots = None if data_roots is None else [_uri.normalize(p) for p in data_roots]
        self._session = sessionmaker(self.engine, expire_on_commit=False)
        self._ro_session = sessionmaker(self.engine.execution_options(curator_readonly=True),
                                        expire_on_commit=False)
        if migrate:
            self.migrate()

    def __repr__(self) -> str:
        return f"{type(self).__name__}({_engine.safe_url(self.url)!r})"

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self):
        return self

    def __exit__(self, *a) -> None:
        self.close()

    # -- sessions and transactions ---------------------------------------------------------------
    def _where(self) -> str:
        return f"catalogue {_engine.safe_url(self.url)}"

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
                if not _engine.is_transient(e) or attempt >= retries:
                    raise
            time.sleep(delay)
            delay = min(delay * 2, 1.0)
        raise AssertionError("unreachable")

    def _require(self, s: Session, table: type, key: Any, what: str, field: str, lock: bool = False):
        """The row of ``table`` with primary key ``key``, or NotFoundError("<what> does not exist").
        ``lock``: SELECT ... FOR UPDATE on PostgreSQL (SQLite's BEGIN IMMEDIATE already serialises)."""
        row = s.get(table, key, with_for_update=lock and self.dialect == "postgresql")
        if row is None:
            raise NotFoundError(self._where(), f"{what} does not exist", field)
        return row

    def _list(self, table: type, to_record: Callable[[Any], T], limit: int, after_id: int | None,
              *conditions: Any) -> list[T]:
        """Rows of ``table`` in id order passing ``conditions`` (None ones are skipped), keyset-paginated:
        at most ``limit`` rows with an id above ``after_id``."""
        limit = check_limit(limit)

        def fn(s: Session) -> list[T]:
            q = sa.select(table).order_by(table.id).limit(limit)
            for cond in conditions:
                if cond is not None:
                    q = q.where(cond)
            if after_id is not None:
                q = q.where(table.id > after_id)
            return [to_record(r) for r in s.scalars(q)]

        return self.transaction(fn, readonly=True)

    # -- schema ----------------------------------------------------------------------------------
    def current_revision(self) -> str | None:
        return _engine.current_revision(self.engine)

    def head_revision(self) -> str | None:
        return _engine.head_revision(self.url)

    def migrate(self) -> str | None:
        """``alembic upgrade head`` on this database; a no-op when already there. Returns the revision."""
        return _engine.upgrade(self.engine, self.url)
