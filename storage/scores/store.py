"""The score store: immutable per-run score files (see :mod:`storage.scores.files`) queried with DuckDB.

Pagination (:meth:`ScoreStore.page`) is keyset-based: rows are ordered by
``(score, scenario_id, track_id, shard_id)`` (descending score by default) and the opaque
``next_page_token`` is the URL-safe base64 of a small JSON object holding the last key plus a digest
of the query (run, order, direction, filters), so a token cannot be replayed against another query.
Rows that exist when paging starts are visited exactly once; rows of files added meanwhile appear
if they sort after the cursor.
"""

from __future__ import annotations

import hashlib
import json
import math
import uuid
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import duckdb
import pyarrow as pa

from storage.errors import CorruptFileError, SchemaError, ValueRangeError
from storage.scores.files import score_path, write_score_file
from storage.scores.filters import ScoreFilters
from storage.scores.pool import ScenarioPool
from storage.scores.scan import ScoreScanner
from storage.scores.schema import ERROR_FIELDS, check_id
from storage.scores.snapshots import Snapshot, list_runs
from storage.scores.sql import (
    ScanQuery,
    agent_select,
    as_arrow_table,
    check_agg,
    check_field,
    check_limit,
    require_field,
    decode_page_token,
    encode_page_token,
    used_params,
)


class ScoreStore(ScoreScanner):
    """DuckDB queries over ``<root>/run=<id>/shard=<id>.parquet``. Thread-safe (a cursor per query).
    ``root`` may be an ``s3://`` URI (then :attr:`root` is a :class:`storage.uri.RemotePath`)."""

    def __enter__(self) -> "ScoreStore":
        return self

    # -- files ---------------------------------------------------------------------------------
    def path(self, run_id: int, shard_id: int) -> Path:
        return score_path(self.root, run_id, shard_id)

    def write(self, run_id: int, shard_id: int, table: pa.Table, metadata: Mapping[str, Any] | None = None) -> dict:
        md = {"run_id": int(run_id), "shard_id": int(shard_id), **(metadata or {})}
        return write_score_file(self.path(run_id, shard_id), table, md)

    def runs(self) -> list[int]:
        return list_runs(self.root)

    # -- agent-level queries -------------------------------------------------------------------
    def scenario_agents(self, run: int | Snapshot, scenario_id: str) -> list[dict]:
        """Every scored row of one scenario (all its agents present at the last observed step), in agent
        order; [] when the run has no such scenario."""
        q = self._query(run, {"scored_only": False})
        sql = (f"SELECT {agent_select(q)} FROM {q.from_where(q.where + ['s.scenario_id = $sid'])} "
               f"ORDER BY s.agent_index, s.track_id")
        return self._run_sql(q, sql, {"sid": str(scenario_id)})

    def histogram(self, run: int | Snapshot, field: str = "u_agent", bins: int = 30) -> dict:
        """Equal-width histogram of ``field`` over the run's scored agents: ``{"agents", "missing",
        "min", "max", "edges", "counts"}`` (NULLs counted as missing; one bin when all values are equal)."""
        field = check_field(field)
        bins = check_limit(bins, "bins", 10_000)
        q = self._query(run, {"scored_only": True})
        row = self._run_sql(q, f"SELECT count(s.{field}) AS n, count(*) - count(s.{field}) AS missing, "
                               f"min(s.{field}) AS lo, max(s.{field}) AS hi FROM {q.from_where()}")[0]
        n, missing, lo, hi = int(row["n"]), int(row["missing"]), row["lo"], row["hi"]
        if n == 0 or lo is None or not (math.isfinite(lo) and math.isfinite(hi)):
            return {"agents": 0, "missing": missing, "min": None, "max": None, "edges": [], "counts": []}
        lo, hi = float(lo), float(hi)
        nb = bins if hi > lo else 1
        width = (hi - lo) / bins if hi > lo else 1.0
        edges = [lo + i * width for i in range(nb + 1)]
        rows = self._run_sql(q, f"SELECT least(CAST(floor((s.{field} - $lo) / $w) AS BIGINT), {nb - 1}) AS b, "
                                f"count(*) AS c FROM {q.from_where(q.where + [f's.{field} IS NOT NULL'])} "
                                f"GROUP BY 1", {"lo": lo, "w": width})
        counts = [0] * nb
        for r in rows:
            counts[max(0, min(nb - 1, int(r["b"])))] += int(r["c"])
        return {"agents": n, "missing": missing, "min": lo, "max": hi, "edges": edges, "counts": counts}

    def count(self, run: int | Snapshot, filters=None, meta=None) -> int:
        q = self._query(run, filters, meta)
        return int(self._run_sql(q, f"SELECT count(*) AS n FROM {q.from_where()}")[0]["n"])

    def top_agents(self, run: int | Snapshot, k: int = 100, order: str = "u_agent", filters=None, meta=None,
                   ascending: bool = False) -> list[dict]:
        """The ``k`` agent rows with the highest (``ascending``: lowest) ``order`` score."""
        k = check_limit(k, "k", 1_000_000)
        order = check_field(order)
        q = self._query(run, filters, meta)
        return self._top_rows(q, q.where + [f"s.{order} IS NOT NULL"], order, ascending, k)

    def _top_rows(self, q: ScanQuery, conds: list[str], order: str, ascending: bool, k: int,
                  params: Mapping[str, Any] | None = None) -> list[dict]:
        """The first ``k`` rows by (order, scenario_id, track_id, shard_id) among rows passing ``conds``.

        Two passes: the k-th ``order`` value from that one column (cheap; files are sorted by U, so
        DuckDB's Top-N filter skips row groups), then the full rows at or beyond it (the threshold
        prunes row groups by statistics instead of decoding every column of every row)."""
        d = "ASC" if ascending else "DESC"
        kth = self._run_sql(q, f"SELECT s.{order} AS v FROM {q.from_where(conds)} ORDER BY s.{order} {d} "
                               f"LIMIT 1 OFFSET {k - 1}", params)
        conds2 = list(conds)
        p = dict(params or {})
        if kth:
            p["k_thr"] = kth[0]["v"]
            conds2.append(f"s.{order} {'<=' if ascending else '>='} $k_thr")
        sql = (f"SELECT {agent_select(q)} FROM {q.from_where(conds2)} "
               f"ORDER BY s.{order} {d}, s.scenario_id, s.track_id, s.shard_id LIMIT {k}")
        return self._run_sql(q, sql, p)

    def page(self, run: int, order: str = "u_agent", limit: int = 100, page_token: str | None = None,
             behaviour: str | Sequence[str] | None = None, shard: int | Sequence[int] | None = None,
             ascending: bool = False, filters=None, meta=None) -> dict:
        """One page of agent rows ordered by ``order``; ``{"items", "next_page_token"}`` (None at the end).

        Each call lists the run's files afresh (new files may contribute rows after the cursor)."""
        limit = check_limit(limit, "limit", 10_000)
        order = check_field(order)
        f = ScoreFilters.of(filters)
        extra = {}
        if behaviour is not None:
            extra["behaviour"] = behaviour
        if shard is not None:
            extra["shard"] = shard
        if extra:
            f = ScoreFilters.of({**f.canonical(), **extra})
        run_id = check_id(run, "run_id")
        digest = hashlib.sha256(json.dumps([run_id, order, ascending, f.canonical()], sort_keys=True).encode()
                                ).hexdigest()[:16]
        q = self._query(run_id, f, meta)
        conds = q.where + [f"s.{order} IS NOT NULL"]
        params: dict[str, Any] = {}
        if page_token:
            key = decode_page_token(page_token, digest)
            params.update(k_score=key[0], k_sid=key[1], k_tid=key[2], k_shard=key[3])
            cmp = ">" if ascending else "<"
            conds.append(f"(s.{order} {cmp} $k_score OR (s.{order} = $k_score AND (s.scenario_id > $k_sid OR "
                         f"(s.scenario_id = $k_sid AND (s.track_id > $k_tid OR "
                         f"(s.track_id = $k_tid AND s.shard_id > $k_shard))))))")
        rows = self._top_rows(q, conds, order, ascending, limit + 1, params)
        nxt = None
        if len(rows) > limit:
            rows = rows[:limit]
            last = rows[-1]
            nxt = encode_page_token(digest, [last[order], last["scenario_id"], last["track_id"], last["shard_id"]])
        return {"items": rows, "next_page_token": nxt}

    def behaviour_mix(self, run: int | Snapshot, top_fraction: float = 0.1, order: str = "u_agent",
                      filters=None, meta=None) -> dict:
        """Behaviour counts among the top ``top_fraction`` of agents by ``order`` vs all agents (lift)."""
        if not (isinstance(top_fraction, (int, float)) and 0 < top_fraction <= 1):
            raise ValueRangeError("behaviour_mix", f"top_fraction={top_fraction!r} must be in (0, 1]", "top_fraction")
        order = check_field(order)
        q = self._query(run, filters, meta)
        conds = q.where + [f"s.{order} IS NOT NULL"]
        n = int(self._run_sql(q, f"SELECT count(*) AS n FROM {q.from_where(conds)}")[0]["n"])
        if n == 0:
            return {"agents": 0, "top_agents": 0, "top_fraction": top_fraction, "order": order, "behaviours": []}
        n_top = max(1, math.ceil(top_fraction * n - 1e-9))
        # the key of the n_top-th row, then count rows at or before it (a top-N heap, not a full sort)
        kth = self._run_sql(q, f"SELECT s.{order} AS v, s.scenario_id AS sid, s.track_id AS tid, s.shard_id AS sh "
                               f"FROM {q.from_where(conds)} ORDER BY s.{order} DESC, s.scenario_id, s.track_id, "
                               f"s.shard_id LIMIT 1 OFFSET {n_top - 1}")[0]
        in_top = (f"(s.{order} > $k_v OR (s.{order} = $k_v AND (s.scenario_id < $k_sid OR (s.scenario_id = $k_sid "
                  f"AND (s.track_id < $k_tid OR (s.track_id = $k_tid AND s.shard_id <= $k_sh))))))")
        rows = self._run_sql(q, f"SELECT coalesce(s.behaviour, '') AS behaviour, count(*) AS n_all, "
                                f"count(*) FILTER (WHERE {in_top}) AS n_top FROM {q.from_where(conds)} "
                                f"GROUP BY 1 ORDER BY 1",
                             {"k_v": kth["v"], "k_sid": kth["sid"], "k_tid": kth["tid"], "k_sh": kth["sh"]})
        out = []
        for r in rows:
            share_all, share_top = r["n_all"] / n, r["n_top"] / n_top
            out.append({"behaviour": r["behaviour"], "all": int(r["n_all"]), "top": int(r["n_top"]),
                        "share_all": share_all, "share_top": share_top,
                        "lift": share_top / share_all if share_all else None})
        return {"agents": n, "top_agents": n_top, "top_fraction": top_fraction, "order": order, "behaviours": out}

    def correlation(self, run: int | Snapshot, field: str = "u_agent", errors: Sequence[str] = ("minADE", "minFDE"),
                    level: str = "agent", agg: str = "max", filters=None, meta=None) -> dict:
        """Pearson and Spearman (average ranks for ties) correlation of ``field`` with each error metric,
        over agents (``level="agent"``) or per-scenario aggregates (``level="scenario"``, both sides
        aggregated with ``agg``). Only rows with ground truth count; ``n`` < 2 gives None."""
        field = check_field(field)
        errs = [check_field(e) for e in errors]
        if any(e not in ERROR_FIELDS for e in errs):
            raise ValueRangeError("correlation", f"errors must be among {ERROR_FIELDS}", "errors")
        if level not in ("agent", "scenario"):
            raise ValueRangeError("correlation", f"level={level!r} must be agent or scenario", "level")
        agg = check_agg(agg)
        q = self._query(run, filters, meta)
        res: dict[str, Any] = {"field": field, "level": level, "pearson": {}, "spearman": {}, "n": {}}
        if level == "scenario":
            res["agg"] = agg
        for e in errs:
            conds = q.where + [f"s.{field} IS NOT NULL", f"s.{e} IS NOT NULL"]
            if level == "agent":
                base = f"SELECT s.{field} AS u, s.{e} AS e FROM {q.from_where(conds)}"
            else:
                if agg == "focal":
                    conds.append("s.focal")
                fn = "avg" if agg == "mean" else "max"
                base = (f"SELECT {fn}(s.{field}) AS u, {fn}(s.{e}) AS e FROM {q.from_where(conds)} "
                        f"GROUP BY s.scenario_id")
            sql = (f"WITH d AS ({base}), r AS (SELECT u, e, "
                   f"rank() OVER (ORDER BY u) + (count(*) OVER (PARTITION BY u) - 1) / 2.0 AS ru, "
                   f"rank() OVER (ORDER BY e) + (count(*) OVER (PARTITION BY e) - 1) / 2.0 AS re FROM d) "
                   f"SELECT count(*) AS n, corr(u, e) AS pearson, corr(ru, re) AS spearman FROM r")
            row = self._run_sql(q, sql)[0]
            n = int(row["n"])
            res["n"][e] = n
            for k in ("pearson", "spearman"):
                v = row[k]
                res[k][e] = None if (n < 2 or v is None or not math.isfinite(v)) else float(v)
        return res

    def shard_summary(self, run: int | Snapshot, meta: Any = None, filters=None) -> list[dict]:
        """Per shard: agents, scenarios, mean/max U, labelled agents; joined with ``meta`` (by shard_id)."""
        q = self._query(run, filters, meta)
        mt = as_arrow_table(meta)
        by_shard = mt is not None and "scenario_id" not in mt.column_names
        extra = "".join(f', any_value(m."{c}") AS "{c}"' for c in q.meta_columns) if by_shard else ""
        sql = (f"SELECT s.shard_id AS shard_id, count(*) AS agents, count(DISTINCT s.scenario_id) AS scenarios, "
               f"avg(s.u_agent) AS mean_u, max(s.u_agent) AS max_u, count(s.minADE) AS labelled{extra} "
               f"FROM {q.from_where()} GROUP BY s.shard_id ORDER BY s.shard_id")
        return self._run_sql(q, sql)

    # -- scenario-level ------------------------------------------------------------------------
    def _scenario_sql(self, q: ScanQuery, agg: str, field: str, with_bytes: bool, details: bool = True,
                      latent: bool = False) -> str:
        conds = q.where + [f"s.{field} IS NOT NULL"]
        if agg == "focal":
            conds.append("s.focal")
        # mean over a sorted list: the same bits whatever order DuckDB's threads combine rows in
        score = f"list_avg(list_sort(list(s.{field})))" if agg == "mean" else f"max(s.{field})"
        cols = ["s.scenario_id AS scenario_id", f"{score} AS score"]
        if details:
            cols += ["count(*) AS agents", "min(s.shard_id) AS shard_id"]
        if with_bytes:
            cols.append("max(s.size_bytes) AS size_bytes")
        if details and "source" in q.columns:
            cols.append("min(s.source) AS source")
        if latent:
            # the representative agent's vector: highest score; ties to the larger (track_id, shard_id),
            # a unique key, so the pick does not depend on scan order
            cols.append(f"arg_max(s.latent, {{'u': s.{field}, 't': s.track_id, 'h': s.shard_id}}) AS latent")
        return f"SELECT {', '.join(cols)} FROM {q.from_where(conds)} GROUP BY s.scenario_id"

    def scenario_scores(self, run: int | Snapshot, agg: str = "max", filters=None, meta=None, field: str = "u_agent",
                        limit: int | None = None, ascending: bool = False) -> pa.Table:
        """Per-scenario score (``agg`` over its agents passing ``filters``: max, mean, or the focal agent's)
        as an Arrow table (scenario_id, score, agents, shard_id[, size_bytes][, source]) sorted by score
        (descending unless ``ascending``), then scenario_id."""
        agg, field = check_agg(agg), check_field(field)
        q = self._query(run, filters, meta)
        require_field(q, field, self.root)
        lim = f" LIMIT {check_limit(limit, 'limit', 10**9)}" if limit is not None else ""
        d = "ASC" if ascending else "DESC"
        sql = (f"SELECT * FROM ({self._scenario_sql(q, agg, field, 'size_bytes' in q.columns)}) "
               f"ORDER BY score {d}, scenario_id{lim}")
        return self._run_sql(q, sql, arrow=True)

    @contextmanager
    def scenario_pool(self, run: int | Snapshot, agg: str = "max", field: str = "u_agent", filters=None,
                      meta=None, latent: bool = False, scored_agents: bool = False) -> Iterator["ScenarioPool"]:
        """The per-scenario scores of ``run`` materialised once in a DuckDB temp table (for selection):
        scenario_id, score[, size_bytes][, latent of the representative agent when ``latent``][, the
        scenario's scored agents when ``scored_agents``: every row with ``scored`` in its score files,
        whatever the filters, since labelling a scenario labels all of them]."""
        agg, field = check_agg(agg), check_field(field)
        snap = run if isinstance(run, Snapshot) else self.snapshot(run)
        q = self._query(snap, filters, meta)
        require_field(q, field, self.root)
        has_bytes = "size_bytes" in q.columns
        if latent and "latent" not in q.columns:
            raise SchemaError(self.root, "score files have no latent column (needed by the diversity strategy)",
                              "latent")
        name = f"pool_{uuid.uuid4().hex[:12]}"
        with self._cursor(q.register) as cur:
            sql = self._scenario_sql(q, agg, field, has_bytes, details=False, latent=latent)
            if scored_agents:
                sql = (f"SELECT p.*, coalesce(a.scored_agents, 0) AS scored_agents FROM ({sql}) p LEFT JOIN "
                       f"(SELECT s.scenario_id AS scenario_id, count(*) AS scored_agents FROM "
                       f"{q.sql_from} WHERE s.scored GROUP BY s.scenario_id) a USING (scenario_id)")
            sql = f"CREATE TEMP TABLE {name} AS {sql}"
            try:
                cur.execute(sql, used_params(q.params, sql)).fetchall()
            except (duckdb.IOException, pa.ArrowException, OSError) as e:
                raise CorruptFileError(self.root, f"cannot read score files ({e})") from None
            try:
                yield ScenarioPool(self, cur, name, q, snap, agg, field, has_bytes, latent, scored_agents)
            finally:
                cur.execute(f"DROP TABLE IF EXISTS {name}").fetchall()
