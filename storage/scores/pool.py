"""A scenario pool: the per-scenario scores of one run in a DuckDB temp table, read by the selection
strategies (top-n, top within a byte or scored-agent budget, latent vectors of candidates)."""

from __future__ import annotations

import uuid
from collections.abc import Sequence

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from storage.errors import NotFoundError, SchemaError
from storage.scores.scan import ScoreScanner
from storage.scores.snapshots import Snapshot
from storage.scores.sql import ScanQuery, arrow_table


class ScenarioPool:
    """Per-scenario scores in a temp table; ordering is always (score DESC, scenario_id ASC)."""

    def __init__(self, store: ScoreScanner, cur, name: str, q: ScanQuery, snap: Snapshot, agg: str, field: str,
                 has_bytes: bool, has_latent: bool = False, has_agents: bool = False):
        self._store, self._cur, self._name, self._q = store, cur, name, q
        self.has_latent, self.has_agents = has_latent, has_agents
        self.snapshot, self.agg, self.field, self.has_bytes = snap, agg, field, has_bytes
        row = cur.execute(f"SELECT count(*), {'sum(size_bytes)' if has_bytes else 'NULL'}, "
                          f"count(*) FILTER (WHERE {'size_bytes IS NULL' if has_bytes else 'true'}) "
                          f"FROM {name}").fetchall()[0]
        self.size = int(row[0])
        self.total_bytes = int(row[1]) if row[1] is not None else None
        self.missing_bytes = int(row[2]) if has_bytes else self.size
        self.total_agents = (int(cur.execute(f"SELECT coalesce(sum(scored_agents), 0) FROM {name}").fetchall()[0][0])
                             if has_agents else None)

    def cost_columns(self) -> str:
        """The per-scenario cost columns this pool has (size_bytes, scored_agents), for a SELECT list."""
        return "".join(f", {c}" for c, has in (("size_bytes", self.has_bytes), ("scored_agents", self.has_agents))
                       if has)

    @property
    def columns(self) -> frozenset[str]:
        return self._q.columns

    def _table(self, sql: str, params: dict | None = None) -> pa.Table:
        return arrow_table(self._cur, sql, params)

    def _best(self, cols: str, n: int) -> pa.Table:
        return self._table(f"SELECT {cols} FROM {self._name} ORDER BY score DESC, scenario_id LIMIT {int(n)}")

    def _within(self, cols: str, budget: int, column: str) -> pa.Table:
        """The longest prefix (by score) whose ``column`` (size_bytes, scored_agents) adds up to at most ``budget``."""
        if column not in ("size_bytes", "scored_agents"):
            raise ValueError(f"not a cost column: {column!r}")
        return self._table(
            f"SELECT {cols} FROM (SELECT *, sum({column}) OVER (ORDER BY score DESC, scenario_id ROWS BETWEEN "
            f"UNBOUNDED PRECEDING AND CURRENT ROW) AS cum FROM {self._name}) WHERE cum <= $b "
            f"ORDER BY score DESC, scenario_id", {"b": int(budget)})

    def top(self, n: int) -> pa.Table:
        """The ``n`` best scenarios: scenario_id, score and the cost columns the pool has."""
        return self._best("scenario_id, score" + self.cost_columns(), n)

    def top_within(self, budget: int, column: str = "size_bytes") -> pa.Table:
        """The longest prefix (by score) whose ``column`` adds up to at most ``budget`` (bytes or agents)."""
        return self._within("scenario_id, score" + self.cost_columns(), budget, column)

    def sorted_ids(self) -> pa.Table:
        """Every scenario of the pool sorted by scenario_id (scenario_id and the cost columns)."""
        return self._table(f"SELECT scenario_id{self.cost_columns()} FROM {self._name} ORDER BY scenario_id")

    def candidates(self, n: int | None = None, max_total: int | None = None,
                   column: str = "size_bytes") -> tuple[pa.Table, np.ndarray]:
        """The top ``n`` scenarios (or the top prefix whose ``column`` adds up to at most ``max_total``)
        with their latent vectors: (table scenario_id, score and the cost columns in pool order,
        float32 [rows, D]). Needs a pool opened with ``latent=True``."""
        if (n is None) == (max_total is None):
            raise ValueError("give exactly one of n and max_total")
        self._need_latent()
        cols = "scenario_id, score" + self.cost_columns() + ", latent"
        t = self._best(cols, n) if n is not None else self._within(cols, max_total, column)
        return t.drop_columns(["latent"]), _matrix(t.column("latent"))

    def latent(self, scenario_ids: Sequence[str]) -> np.ndarray:
        """float32 [len(ids), D]: the representative latent vector of each given scenario."""
        self._need_latent()
        ids = pa.table({"scenario_id": pa.array(list(scenario_ids), pa.string()),
                        "pos": pa.array(np.arange(len(scenario_ids), dtype=np.int64))})
        src = f"ids_{uuid.uuid4().hex[:12]}"
        self._cur.register(src, ids)
        try:
            t = self._table(f"SELECT p.latent FROM {src} i JOIN {self._name} p ON p.scenario_id = i.scenario_id "
                            f"ORDER BY i.pos")
        finally:
            self._cur.unregister(src)
        if t.num_rows != len(scenario_ids):
            raise NotFoundError(self._store.root, "some scenarios are not in the pool", "scenario_id")
        return _matrix(t.column("latent"))

    def _need_latent(self) -> None:
        if not self.has_latent:
            raise SchemaError(self._store.root, "this pool has no latent vectors (open it with latent=True; the "
                                                "score files need a latent column)", "latent")


def _matrix(col: pa.ChunkedArray) -> np.ndarray:
    col = col.combine_chunks()
    rows = len(col)
    if pa.types.is_fixed_size_list(col.type):
        dim = col.type.list_size
    else:
        dim = int(pc.list_value_length(col)[0].as_py()) if rows else 0
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(rows, dim)
