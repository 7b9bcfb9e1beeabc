"""Scenario lists picked by hand (a lasso in the embeddings view): checked against the run, then
stored as a ``manual`` selection or added to a tag."""

from __future__ import annotations

from collections.abc import Sequence

from curator.selection_manifest import content_hash
from storage.catalogue import Catalogue, SelectionRecord
from storage.catalogue.tags import add_to_tag, create_tag, find_tag
from storage.errors import EmptyInputError, NotFoundError
from storage.scores import ScoreStore, Snapshot

UNKNOWN_SHOWN = 100


def split_known(store: ScoreStore, snap: Snapshot, scenario_ids: Sequence[str]) -> tuple[list[str], list[str]]:
    """(ids the run has scored agents for, in the given order without repeats; the others)."""
    ids = list(dict.fromkeys(scenario_ids))
    t = store.scenario_scores(snap, filters={"scenarios": ids})
    have = set(t.column("scenario_id").to_pylist())
    return [x for x in ids if x in have], [x for x in ids if x not in have]


def manual_selection(store: ScoreStore, cat: Catalogue, snap: Snapshot, scenario_ids: Sequence[str],
                     origin: str = "lasso") -> SelectionRecord:
    """Store the run's scenarios among ``scenario_ids`` as a ``manual`` selection (idempotent on content)."""
    known, unknown = split_known(store, snap, scenario_ids)
    if not known:
        raise EmptyInputError(f"scoring run {snap.run_id}", "none of the scenario ids is in this run",
                              "scenario_ids")
    run = cat.get_run(snap.run_id)
    inputs = {"scoring_run": snap.run_id, "model_id": run.model_id, "strategy": "manual", "origin": origin,
              "requested": len(list(dict.fromkeys(scenario_ids))), "unknown": len(unknown),
              "score_snapshot": {"files": len(snap.files), "digest": snap.digest}}
    return cat.create_selection(strategy="manual", budget={"kind": "count", "value": len(known)}, seed=None,
                                inputs=inputs, scenario_ids=known, content_sha256=content_hash(inputs, known),
                                scoring_run_id=snap.run_id, model_id=run.model_id)


def tag_scenarios_of_run(store: ScoreStore, cat: Catalogue, snap: Snapshot, tag: str,
                         scenario_ids: Sequence[str]) -> dict:
    """Add the run's scenarios among ``scenario_ids`` to the tag ``tag`` (created when missing)."""
    known, unknown = split_known(store, snap, scenario_ids)
    try:
        rec = find_tag(cat, tag)
    except NotFoundError:
        rec = create_tag(cat, tag)
    res = add_to_tag(cat, rec.id, known) if known else {"added": 0, "count": rec.count}
    return {"tag_id": rec.id, "name": rec.name, **res, "unknown": unknown[:UNKNOWN_SHOWN]}
