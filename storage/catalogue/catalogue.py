"""The :class:`Catalogue`: one object over every resource of the control plane, plus health checks.

Each resource lives in its own module (shards, models, runs, selections) as a mixin over
:class:`~storage.catalogue.core.CatalogueCore`; jobs, API keys, idempotency keys, the model
registry, policies and retention plans use the same tables through :meth:`Catalogue.transaction`
from :mod:`jobs.queue`, :mod:`storage.keys`, :mod:`api.idempotency` and :mod:`storage.registry`.
"""

from __future__ import annotations

import sqlalchemy as sa
from sqlalchemy.orm import Session

from storage.catalogue.models import ModelsMixin
from storage.catalogue.runs import RunsMixin
from storage.catalogue.selections import SelectionsMixin
from storage.catalogue.shards import ShardsMixin
from storage.catalogue.tables import ALL_TABLES, RunShardORM, ScoringRunORM


class Catalogue(ShardsMixin, ModelsMixin, RunsMixin, SelectionsMixin):
    """The control-plane database. Thread-safe; one instance per process is enough.

    ``Catalogue(url=None, data_roots=None, migrate=True)``: ``url`` defaults to ``$CURATOR_CATALOGUE``,
    ``data_roots`` (where shards may be registered from) to ``$CURATOR_DATA_ROOTS``; the schema is
    upgraded to the newest migration unless ``migrate=False``."""

    def __enter__(self) -> "Catalogue":
        return self

    def counts(self) -> dict[str, int]:
        """Rows per table."""
        def fn(s: Session) -> dict[str, int]:
            return {t.__tablename__: int(s.scalar(sa.select(sa.func.count()).select_from(t))) for t in ALL_TABLES}

        return self.transaction(fn, readonly=True)

    def integrity_check(self) -> list[str]:
        """Problems found (empty list = healthy): SQLite's integrity and foreign-key checks, and on every
        backend the run counters against their per-shard rows."""
        problems: list[str] = []
        with self.engine.execution_options(curator_readonly=True).connect() as c:
            if self.dialect == "sqlite":
                res = [r[0] for r in c.exec_driver_sql("PRAGMA integrity_check")]
                if res != ["ok"]:
                    problems += [f"integrity_check: {r}" for r in res]
                problems += [f"foreign_key_check: {tuple(r)}" for r in c.exec_driver_sql("PRAGMA foreign_key_check")]
            rs = RunShardORM.__table__
            q = sa.select(
                ScoringRunORM.id, ScoringRunORM.shard_count, ScoringRunORM.shards_done, ScoringRunORM.shards_failed,
                ScoringRunORM.rows,
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id).scalar_subquery(),
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "done")
                .scalar_subquery(),
                sa.select(sa.func.count()).where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "failed")
                .scalar_subquery(),
                sa.select(sa.func.coalesce(sa.func.sum(rs.c.rows), 0))
                .where(rs.c.run_id == ScoringRunORM.id, rs.c.status == "done").scalar_subquery(),
            )
            for rid, n, done, failed, rows, n2, done2, failed2, rows2 in c.execute(q):
                if (n, done, failed, rows) != (n2, done2, failed2, rows2):
                    problems.append(f"scoring run {rid}: counters {(n, done, failed, rows)} != "
                                    f"shard rows {(n2, done2, failed2, rows2)}")
        return problems
