"""The catalogue as plain functions for the command line: arguments in, JSON-able dicts out."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from storage.catalogue.catalogue import Catalogue
from storage.catalogue.engine import safe_url
from storage.catalogue.roots import registration_target


def catalogue_register(path: str | Path, url: str | None = None,
                       data_roots: Sequence[str | Path] | None = None) -> dict:
    """Register a shard file or every shard of a corpus directory (or ``s3://`` prefix)."""
    with Catalogue(url, data_roots=data_roots) as cat:
        location, is_corpus = registration_target(path, cat.data_roots)
        rows = cat.register_corpus(location) if is_corpus else [cat.register_shard(location)]
        return {"catalogue": safe_url(cat.url), "shards": [r.to_dict() for r in rows],
                "scenarios": sum(r.scenario_count for r in rows), "bytes": sum(r.bytes for r in rows)}


def catalogue_list_shards(url: str | None = None, limit: int = 100, after_id: int | None = None) -> dict:
    """One page of registered shards; ``next_after_id`` continues it (None on the last page)."""
    with Catalogue(url) as cat:
        rows = cat.list_shards(limit=limit, after_id=after_id)
        return {"shards": [r.to_dict() for r in rows],
                "next_after_id": rows[-1].id if len(rows) == limit else None}
