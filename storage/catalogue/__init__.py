"""The catalogue: curator's control plane (shards, models, scoring runs, selections, jobs, API keys).

A small relational database reached through SQLAlchemy 2: SQLite (WAL) by default, PostgreSQL when
several machines write. The score rows themselves (~1e8) are *not* here: they live in immutable
Parquet files (:mod:`storage.scores`); a scoring run only records which file each shard produced.

* Every method runs in one transaction and returns plain dataclasses (``.to_dict()`` gives JSON),
  never live ORM objects. Transient lock / serialisation failures are retried.
* Bad input raises :class:`storage.errors.DataError` subclasses naming the path or id and the problem.
* Shards may live on local disks or in object storage: a shard's ``uri`` is ``file://...`` or
  ``s3://bucket/key``, and data roots may be ``s3://bucket/prefix`` URIs (see :mod:`storage.uri`).

Modules: :mod:`~storage.catalogue.engine` (URL, SQLite pragmas, Alembic upgrade),
:mod:`~storage.catalogue.tables` (the ORM tables), :mod:`~storage.catalogue.records` (what callers
get back), :mod:`~storage.catalogue.roots` (data roots and path checks),
:mod:`~storage.catalogue.catalogue` (the :class:`Catalogue`, with one mixin per resource in
``shards``, ``models``, ``runs``, ``selections``) and :mod:`~storage.catalogue.commands` (CLI functions).
"""

from storage.catalogue.catalogue import Catalogue
from storage.catalogue.commands import catalogue_list_shards, catalogue_register
from storage.catalogue.engine import DEFAULT_URL, make_engine, resolve_url, safe_url
from storage.catalogue.models import demote_production
from storage.catalogue.records import (
    ModelRecord,
    Record,
    RunRecord,
    RunShardRecord,
    SelectionRecord,
    ShardRecord,
    iso_utc,
    pack_json,
    unpack_json,
    utc_now,
)
from storage.catalogue.roots import inside_roots, resolve_corpus_path, resolve_roots, resolve_shard_path
from storage.catalogue.shards import SHARD_FORMAT
from storage.catalogue.tables import (
    JOB_STATUSES,
    MODEL_STAGES,
    RUN_SHARD_STATUSES,
    RUN_STATUSES,
    ApiKeyORM,
    Base,
    IdempotencyORM,
    JobORM,
    ModelEventORM,
    ModelORM,
    PolicyORM,
    PolicyRoundORM,
    RetentionPlanORM,
    RunShardORM,
    ScoringRunORM,
    SelectionORM,
    ShardORM,
)
from storage.errors import ConflictError, StateError  # the catalogue's errors; their home is storage.errors

__all__ = [
    "DEFAULT_URL", "JOB_STATUSES", "MODEL_STAGES", "RUN_SHARD_STATUSES", "RUN_STATUSES", "SHARD_FORMAT",
    "ApiKeyORM", "Base", "Catalogue", "ConflictError", "IdempotencyORM", "JobORM", "ModelEventORM", "ModelORM",
    "ModelRecord", "PolicyORM", "PolicyRoundORM", "Record", "RetentionPlanORM", "RunRecord", "RunShardORM",
    "RunShardRecord", "ScoringRunORM", "SelectionORM", "SelectionRecord", "ShardORM", "ShardRecord", "StateError",
    "catalogue_list_shards", "catalogue_register", "demote_production", "inside_roots", "iso_utc", "make_engine",
    "pack_json", "resolve_corpus_path", "resolve_roots", "resolve_shard_path", "resolve_url", "safe_url",
    "unpack_json", "utc_now",
]

# tags and saved views (issue 20): imported so their tables are part of Base.metadata like the others
from storage.catalogue import tags as _tags, views as _views  # noqa: E402,F401  (after Catalogue: they use it)
