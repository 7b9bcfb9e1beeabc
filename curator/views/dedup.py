"""Excluding near-duplicates (:mod:`curator.views.duplicates`) from a pool before a selection, or from
an existing selection. Either way the new selection's manifest records it: the pool case as the
``exclude_scenarios`` filter plus ``inputs["duplicates"]`` (threshold, groups, how many were dropped),
the selection case as ``inputs["deduplicated"]`` naming the source selection."""

from __future__ import annotations

from dataclasses import replace
from typing import Any

from curator.select import select
from curator.selection_manifest import Manifest, content_hash
from curator.views.duplicates import DuplicateGroups, find_duplicates
from curator.views.similarity import scene_index
from storage.catalogue import Catalogue, SelectionRecord
from storage.errors import EmptyInputError
from storage.scores import ScoreFilters, ScoreStore


def run_duplicates(store: ScoreStore, cat: Catalogue, run_id: int, scores_root, threshold: float | None = None,
                   per_source: bool = True, only=None, space: str = "whitened") -> DuplicateGroups:
    """The run's near-duplicate groups in ``space`` (its scenario vectors come from the similarity
    index's cache)."""
    snap = store.snapshot(run_id)
    idx = scene_index(store, snap, scores_root, lambda: {s.id: s.source for s in cat.iter_shards()}, space)
    groups = find_duplicates(idx.vectors, threshold, per_source, only, ann=idx.ann)
    groups.space = space
    return groups


def _record(cat: Catalogue, man: Manifest, run_id: int) -> SelectionRecord:
    return cat.create_selection(strategy=man.inputs["strategy"], budget=man.inputs["budget"],
                                seed=man.inputs.get("seed"), inputs=man.inputs, scenario_ids=man.scenario_ids,
                                content_sha256=man.content_sha256, scoring_run_id=run_id,
                                model_id=man.inputs.get("model_id"), bytes=(man.bytes or {}).get("selected"))


def select_recorded(store: ScoreStore, cat: Catalogue, run_id: int, strategy: str, budget: Any, seed: int = 0,
                    filters: ScoreFilters | None = None, agg: str = "max", meta: Any = None,
                    extra_inputs: dict | None = None, duplicates: DuplicateGroups | None = None,
                    per_source: bool = True) -> tuple[Manifest, SelectionRecord]:
    """``select`` with ``extra_inputs`` (e.g. the saved view it started from) in the manifest's inputs,
    less ``duplicates`` (all but each group's representative) when given; stored in the catalogue."""
    f = filters or ScoreFilters()
    if duplicates is not None:
        drop = sorted(set(duplicates.duplicates) | set(f.exclude_scenarios or ()))
        f = replace(f, exclude_scenarios=tuple(drop) or None)
    man = select(store, cat, run_id, strategy, budget, seed, f, agg, meta=meta, record=False)
    if duplicates is not None:
        man.inputs["duplicates"] = {**duplicates.summary(), "per_source": per_source,
                                    "method": "greedy balls around the highest-U scenario; scenario vectors = "
                                              "mean of the scored agents' latent vectors, in the given space"}
    man.inputs.update(extra_inputs or {})
    man.content_sha256 = content_hash(man.inputs, man.scenario_ids)
    rec = _record(cat, man, run_id)
    man.selection_id = rec.id
    return man, rec


def select_without_duplicates(store: ScoreStore, cat: Catalogue, run_id: int, scores_root, strategy: str,
                              budget: Any, seed: int = 0, filters: ScoreFilters | None = None, agg: str = "max",
                              meta: Any = None, threshold: float | None = None, per_source: bool = True,
                              extra_inputs: dict | None = None,
                              space: str = "whitened") -> tuple[Manifest, SelectionRecord]:
    """``select`` over the pool less every near-duplicate but each group's representative; stored."""
    groups = run_duplicates(store, cat, run_id, scores_root, threshold, per_source, space=space)
    return select_recorded(store, cat, run_id, strategy, budget, seed, filters, agg, meta, extra_inputs, groups,
                           per_source)


def deduplicate_selection(store: ScoreStore, cat: Catalogue, selection_id: int, scores_root,
                          threshold: float | None = None, per_source: bool = True,
                          space: str = "whitened") -> tuple[dict, SelectionRecord]:
    """A new selection: ``selection_id``'s scenarios in their order, less the near-duplicates among them
    (groups made among the selection's own scenarios)."""
    src = cat.get_selection(selection_id, include_ids=True)
    if src.scoring_run_id is None:
        raise EmptyInputError(f"selection {selection_id}", "has no scoring run to take latent vectors from",
                              "selection_id")
    ids = list(src.scenario_ids or [])
    groups = run_duplicates(store, cat, src.scoring_run_id, scores_root, threshold, per_source, only=ids,
                            space=space)
    drop = set(groups.duplicates)
    kept = [s for s in ids if s not in drop]
    inputs = {**src.inputs, "deduplicated": {"from_selection": selection_id, "per_source": per_source,
                                             **groups.summary(), "dropped": len(ids) - len(kept)}}
    digest = content_hash(inputs, kept)
    rec = cat.create_selection(strategy=src.strategy, budget=src.budget, seed=src.seed, inputs=inputs,
                               scenario_ids=kept, content_sha256=digest, scoring_run_id=src.scoring_run_id,
                               model_id=src.model_id, bytes=None)
    return {"inputs": inputs, "counts": {"selected": len(kept), "before": len(ids)}, "groups": groups}, rec
