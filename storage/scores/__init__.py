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

import lazy_loader

# Lazily: a command that only reads the catalogue imports ScoreFilters without DuckDB, pandas and
# pyarrow.dataset (~0.5 s of every catalogue command's start before).
__getattr__, __dir__, __all__ = lazy_loader.attach(__name__, submod_attrs={
    "files": ["ROW_GROUP_ROWS", "SCORES_KEY", "SCORES_SCHEMA_VERSION", "score_file_rows", "score_path",
              "write_score_file"],
    "filters": ["ScoreFilters"],
    "pool": ["ScenarioPool"],
    "schema": ["AGENT_COLUMNS", "AGGREGATIONS", "ERROR_FIELDS", "OPTIONAL_COLUMNS", "SCORE_FIELDS", "SCORE_SCHEMA",
               "UNCERTAINTY_FIELDS", "validate_score_table"],
    "snapshots": ["Snapshot"],
    "store": ["ScoreStore"],
})
