"""The latent vectors of a run's agents with the attributes a view colours them by (one scan of the
score files through DuckDB, returned as Arrow; no pandas)."""

from __future__ import annotations

from typing import Any

import pyarrow as pa

from storage.errors import SchemaError
from storage.scores.scan import ScoreScanner
from storage.scores.snapshots import Snapshot

# attribute columns, written as SQL over the scan (optional ones become typed NULLs when absent)
_OPTIONAL = {"novelty": "DOUBLE", "source": "VARCHAR", "agent_type": "TINYINT"}


def agent_vectors(scanner: ScoreScanner, run: int | Snapshot, filters: Any = None, meta: Any = None) -> pa.Table:
    """scenario_id, track_id, shard_id, behaviour, u_agent, novelty, minADE, source, agent_type, latent of
    every agent row passing ``filters`` (default: scored agents), ordered by (scenario_id, track_id);
    SchemaError when the run's score files have no latent column."""
    q = scanner._query(run, filters, meta)
    if "latent" not in q.columns:
        raise SchemaError(scanner.root, "the score files of this run have no latent column (score with a model "
                                        "of this version to get latent vectors)", "latent")
    cols = ["s.scenario_id AS scenario_id", "s.track_id AS track_id", "s.shard_id AS shard_id",
            "s.behaviour AS behaviour", "s.u_agent AS u_agent", "s.minADE AS minADE"]
    for c, typ in _OPTIONAL.items():
        cols.append(f"s.{c} AS {c}" if c in q.columns else f"CAST(NULL AS {typ}) AS {c}")
    if "source" not in q.columns and "shard_source" in q.meta_columns:
        cols[-2] = "m.shard_source AS source"
    cols.append("s.latent AS latent")
    sql = f"SELECT {', '.join(cols)} FROM {q.from_where()} ORDER BY s.scenario_id, s.track_id, s.shard_id"
    return scanner._run_sql(q, sql, arrow=True)
