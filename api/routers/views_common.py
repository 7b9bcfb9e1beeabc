"""What the curation-view routers share: resolving a request's filters (a saved view, a tag, the query's
own keys) into :class:`storage.scores.ScoreFilters` plus the metadata table they need, and a digest of
them for response caches."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any

from api.deps import AppState
from curator.views.scenario_meta import meta_for
from storage.catalogue.tags import find_tag, tag_scenarios
from storage.catalogue.views import get_view
from storage.scores import ScoreFilters, Snapshot


def resolve_filters(st: AppState, params: dict[str, Any], snap: Snapshot | None) -> tuple[ScoreFilters, Any]:
    """``params`` (from :func:`api.routers.filter_params.filter_params` or a body) as ScoreFilters and the
    metadata table to join (None when none is needed). A saved view's filters come first and the
    query's own keys replace them; a tag (the query's, else the view's) keeps only its scenarios."""
    f: dict[str, Any] = {}
    tag = params.get("tag")
    if params.get("view") is not None:
        v = get_view(st.catalogue, int(params["view"]))
        f.update(v.filters)
        tag = tag or v.tag
    f.update(params.get("filters") or {})
    sf = ScoreFilters.of(f)
    if tag:
        ids = set(tag_scenarios(st.catalogue, find_tag(st.catalogue, tag).id))
        if sf.scenarios is not None:
            ids &= set(sf.scenarios)
        sf = dataclasses.replace(sf, scenarios=tuple(sorted(ids)))  # empty: matches nothing, honestly
    meta = None
    if snap is not None:
        key = ("filter-meta", snap.digest, sf.has_map is not None, sf.source is not None)
        meta = st.cache.get(key)
        if meta is None:
            meta = meta_for(st.catalogue, snap.shard_ids, sf, st.store.columns(snap))
            if meta is not None:
                st.cache.put(key, meta)
    return sf, meta


def filters_digest(sf: ScoreFilters) -> str:
    return hashlib.sha256(json.dumps(sf.canonical(), sort_keys=True).encode()).hexdigest()[:16]
