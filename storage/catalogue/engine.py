"""The catalogue's database connection and schema migrations.

* URL: the ``url`` argument, else ``$CURATOR_CATALOGUE`` (through :mod:`storage.settings`), else
  ``sqlite:///./curator.db``. ``postgresql://`` URLs use the psycopg (3) driver.
* SQLite connections get ``journal_mode=WAL``, ``busy_timeout`` and ``foreign_keys=ON``; write
  transactions start with ``BEGIN IMMEDIATE`` so concurrent writers queue on the busy timeout
  instead of failing on a lock upgrade. A connection with the execution option
  ``curator_readonly=True`` starts a plain (deferred) ``BEGIN``.
* Schema: Alembic migrations in ``storage/migrations``, run programmatically by :func:`upgrade`;
  idempotent and safe when several processes open the same catalogue at once (a PostgreSQL advisory
  lock / the SQLite write lock serialises them).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import sqlalchemy as sa
from sqlalchemy import event, exc
from sqlalchemy.engine import Engine, make_url

from storage.errors import DataError, SchemaError
from storage.settings import DEFAULT_CATALOGUE_URL, env_setting

DEFAULT_URL = DEFAULT_CATALOGUE_URL
MIGRATIONS_DIR = Path(__file__).resolve().parents[1] / "migrations"
SQLITE_BUSY_TIMEOUT_MS = 30_000
PG_MIGRATION_LOCK = 0x63757261746F72  # "curator": pg_advisory_xact_lock key for migrations
PG_PROMOTION_LOCK = PG_MIGRATION_LOCK + 1  # serialises promotions to production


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
        return _sqlite_engine(u)
    return sa.create_engine(u, pool_pre_ping=True, pool_size=5, max_overflow=10)


def _sqlite_engine(u: sa.URL) -> Engine:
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


def is_transient(e: BaseException) -> bool:
    """Lock / serialisation failures worth retrying."""
    orig = getattr(e, "orig", None)
    msg = str(orig or e).lower()
    if "database is locked" in msg or "database is busy" in msg or "database table is locked" in msg:
        return True
    code = getattr(orig, "sqlstate", None) or getattr(orig, "pgcode", None)
    return code in ("40001", "40P01", "55P03")


# --------------------------------------------------------------------------------------------
# migrations
# --------------------------------------------------------------------------------------------
def alembic_config(url: str, connection=None):
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    if connection is not None:
        cfg.attributes["connection"] = connection
    return cfg


def current_revision(engine: Engine) -> str | None:
    """The Alembic revision the database is at (None: not migrated yet)."""
    from alembic.runtime.migration import MigrationContext

    with engine.execution_options(curator_readonly=True).connect() as c:
        return MigrationContext.configure(c).get_current_revision()


def head_revision(url: str) -> str | None:
    """The newest revision this curator's migrations know."""
    from alembic.script import ScriptDirectory

    return ScriptDirectory.from_config(alembic_config(url)).get_current_head()


def upgrade(engine: Engine, url: str) -> str | None:
    """``alembic upgrade head`` on this database; a no-op when already there. Returns the revision."""
    from alembic import command
    from alembic.util import CommandError

    head = head_revision(url)
    try:
        current = _retrying(lambda: current_revision(engine))
    except exc.OperationalError as e:
        raise DataError(safe_url(url), f"cannot open the catalogue ({e.orig})", "url") from None
    if current == head:
        return head

    def migrate() -> None:
        with engine.begin() as conn:  # SQLite: BEGIN IMMEDIATE = the write lock
            if engine.dialect.name == "postgresql":
                conn.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_MIGRATION_LOCK})
            command.upgrade(alembic_config(url, conn), "head")

    try:
        _retrying(migrate)
    except CommandError as e:
        raise SchemaError(safe_url(url), f"catalogue schema revision {current!r} cannot be upgraded "
                                         f"by this curator (written by a newer version?): {e}",
                          "alembic_version") from None
    return _retrying(lambda: current_revision(engine))


def _retrying(fn, attempts: int = 12):
    """``fn()``, again after a transient lock failure (backing off 0.05 s doubling to 2 s, ~12 s in all).
    SQLite can answer "database is locked" at once, without its busy timeout, while another process
    creates the database or switches it to WAL: the first processes opening a new catalogue race."""
    for attempt in range(attempts):
        try:
            return fn()
        except exc.OperationalError as e:
            if not is_transient(e) or attempt == attempts - 1:
                raise
            time.sleep(min(0.05 * 2 ** attempt, 2.0))
