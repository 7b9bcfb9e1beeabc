"""Alembic environment for the curator catalogue.

``Catalogue.migrate`` passes an open connection (already inside a transaction holding the migration
lock) in ``config.attributes["connection"]``. Run from the alembic command line instead, the URL is
``sqlalchemy.url`` from the ini file, else ``$CURATOR_CATALOGUE``, else ``sqlite:///./curator.db``.
"""

from __future__ import annotations

import logging.config

from alembic import context

from storage.catalogue import Base, make_engine, resolve_url

config = context.config
target_metadata = Base.metadata  # for `alembic revision --autogenerate`; migrations are hand-checked

if config.config_file_name is not None and config.attributes.get("connection") is None:
    logging.config.fileConfig(config.config_file_name, disable_existing_loggers=False)


def _configure(**kw) -> None:
    context.configure(target_metadata=target_metadata, render_as_batch=True, compare_type=True, **kw)


def run_offline() -> None:
    _configure(url=resolve_url(config.get_main_option("sqlalchemy.url") or None), literal_binds=True,
               dialect_opts={"paramstyle": "named"})
    with context.begin_transaction():
        context.run_migrations()


def run_online() -> None:
    conn = config.attributes.get("connection")
    if conn is not None:
        _configure(connection=conn)
        with context.begin_transaction():
            context.run_migrations()
        return
    engine = make_engine(resolve_url(config.get_main_option("sqlalchemy.url") or None))
    try:
        with engine.begin() as c:
            _configure(connection=c)
            with context.begin_transaction():
                context.run_migrations()
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_offline()
else:
    run_online()
