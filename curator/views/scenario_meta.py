"""Per-scenario metadata the score files do not carry (map presence, the shard's source), joined by
scenario id for the ``has_map`` / ``source`` filters."""

from __future__ import annotations

from collections.abc import Iterable

import pyarrow as pa

from storage.catalogue import Catalogue
from storage.scores import ScoreFilters
from storage.shards import ShardReader


def scenario_meta(catalogue: Catalogue, shard_ids: Iterable[int]) -> pa.Table:
    """scenario_id, shard_id, shard_source, has_map for every scenario of the given shards (read from
    each shard's footer index: no track data is decoded). A scenario id found in two shards keeps
    its first (lowest shard id) row, so the table is keyed by scenario id."""
    sids: list[str] = []
    shard: list[int] = []
    source: list[str] = []
    has_map: list[bool] = []
    seen: set[str] = set()
    for sid in sorted({int(i) for i in shard_ids}):
        rec = catalogue.get_shard(sid)
        for m in ShardReader(rec.path).index:
            if m["scenario_id"] in seen:
                continue
            seen.add(m["scenario_id"])
            sids.append(m["scenario_id"])
            shard.append(sid)
            source.append(rec.source)
            has_map.append(bool(m.get("has_map")))
    return pa.table({"scenario_id": pa.array(sids, pa.string()), "shard_id": pa.array(shard, pa.int64()),
                     "shard_source": pa.array(source, pa.string()), "has_map": pa.array(has_map, pa.bool_())})


def meta_for(catalogue: Catalogue | None, shard_ids: Iterable[int], filters: ScoreFilters,
             score_columns: frozenset[str]) -> pa.Table | None:
    """The metadata table ``filters`` needs (None when it needs none): scenario metadata for has_map,
    shard metadata for a source filter on score files without a source column."""
    if catalogue is None:
        return None
    if filters.has_map is not None:
        return scenario_meta(catalogue, shard_ids)
    if filters.source is not None and "source" not in score_columns:
        return catalogue.shard_meta(shard_ids)
    return None
