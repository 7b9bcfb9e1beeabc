"""Catalogue fixtures: every catalogue test runs against SQLite and a real PostgreSQL.

PostgreSQL comes from ``$CURATOR_TEST_PG_URL`` (``bash .ci/postgres.sh`` installs and starts one and
prints the URL). Without it the PostgreSQL variants skip, unless ``CURATOR_REQUIRE_POSTGRES=1``
(CI), where they fail. Each PostgreSQL test gets its own schema (dropped afterwards), so tests
never see each other's rows and parallel runs can share one database.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator

import pytest
import sqlalchemy as sa
from sqlalchemy.engine import make_url

PG_ENV = "CURATOR_TEST_PG_URL"
REQUIRE_ENV = "CURATOR_REQUIRE_POSTGRES"
BACKENDS = ["sqlite", "postgresql"]


def pg_base_url() -> str:
    url = os.environ.get(PG_ENV)
    if not url:
        msg = f"PostgreSQL not configured: set {PG_ENV} (bash .ci/postgres.sh prints one)"
        if os.environ.get(REQUIRE_ENV) == "1":
            pytest.fail(f"{msg}; {REQUIRE_ENV}=1 requires it")
        pytest.skip(msg)
    return url


def _driver_url(url: str) -> sa.URL:
    u = make_url(url)
    return u.set(drivername="postgresql+psycopg") if u.drivername == "postgresql" else u


def make_backend_url(backend: str, tmp_path) -> Iterator[str]:
    """Yield a fresh, empty catalogue URL for ``backend``; clean up afterwards."""
    if backend == "sqlite":
        yield f"sqlite:///{tmp_path / 'catalogue.db'}"
        return
    base = _driver_url(pg_base_url())
    schema = f"t_{uuid.uuid4().hex[:16]}"
    admin = sa.create_engine(base, poolclass=sa.pool.NullPool)
    try:
        with admin.begin() as c:
            c.execute(sa.text(f'CREATE SCHEMA "{schema}"'))
    except sa.exc.OperationalError as e:
        admin.dispose()
        pytest.fail(f"{PG_ENV} is set but PostgreSQL is not reachable: {e.orig}")
    try:
        yield base.update_query_dict({"options": f"-csearch_path={schema}"}).render_as_string(hide_password=False)
    finally:
        with admin.begin() as c:
            c.execute(sa.text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


@pytest.fixture(params=BACKENDS)
def catalogue_url(request, tmp_path) -> Iterator[str]:
    yield from make_backend_url(request.param, tmp_path)


@pytest.fixture
def catalogue(catalogue_url):
    from storage.catalogue import Catalogue

    cat = Catalogue(catalogue_url)
    try:
        yield cat
    finally:
        cat.close()
