"""The score store: immutable per-agent score files (Parquet) queried with DuckDB.

Layout (one file per scoring run and shard, written once by the scoring job)::

    <root>/run=<run_id>/shard=<shard_id>.parquet

The root may be a directory or an ``s3://bucket/prefix`` URI (:mod:`storage.uri`).

Modules: :mod:`~storage.scores.schema` (columns and validation), :mod:`~storage.scores.files`
(writing a file, immutably), :mod:`~storage.scores.snapshots` (a run's files at one moment),
:mod:`~storage.scores.filters` (which rows a query considers), :mod:`~storage.scores.sql` and
:mod:`~storage.scores.scan` (the DuckDB side), :mod:`~storage.scores.store` (:class:`ScoreStore`,
the queries) and :mod:`~storage.scores.pool` (per-scenario pools for selection).
"""

from storage.scores.files import (
    ROW_GROUP_ROWS,
    SCORES_KEY,
    SCORES_SCHEMA_VERSION,
    score_file_rows,
    score_path,
    write_score_file,
)
from storage.scores.filters import ScoreFilters
from storage.scores.pool import ScenarioPool
from storage.scores.schema import (
    AGENT_COLUMNS,
    AGGREGATIONS,
    ERROR_FIELDS,
    OPTIONAL_COLUMNS,
    SCORE_FIELDS,
    SCORE_SCHEMA,
    UNCERTAINTY_FIELDS,
    validate_score_table,
)
from storage.scores.snapshots import Snapshot
from storage.scores.store import ScoreStore

__all__ = [
    "AGENT_COLUMNS", "AGGREGATIONS", "ERROR_FIELDS", "OPTIONAL_COLUMNS", "ROW_GROUP_ROWS", "SCORES_KEY",
    "SCORES_SCHEMA_VERSION", "SCORE_FIELDS", "SCORE_SCHEMA", "UNCERTAINTY_FIELDS", "ScenarioPool", "ScoreFilters",
    "ScoreStore", "Snapshot", "score_file_rows", "score_path", "validate_score_table", "write_score_file",
]
