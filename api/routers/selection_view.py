"""Browsing a selection in the dashboard: its scenes with their scores, and its behaviour mix against
the pool it was chosen from.

The pool is the selection's scoring run under the selection's own filters (as recorded in its
manifest inputs), so ``pool_scenarios`` is what the budget was taken from. Behaviour shares count
agents (the labels are per agent), like the run's enrichment table: the selected scenes' agents
against every agent of the pool.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from pydantic import BaseModel, Field

from api import pagination
from api.deps import AppState, Reader, State
from api.routers.common import PathId, Token, problems
from api.routers.scores import _snapshot
from storage.scores.filters import ScoreFilters

router = APIRouter(tags=["dashboard"])


class MixRow(BaseModel):
    behaviour: str = Field(description="the label ('' for agents without one)")
    pool: int = Field(description="agents of the pool with this label")
    selected: int = Field(description="agents of the selected scenes with this label")
    share_pool: float
    share_selected: float
    lift: float | None = Field(description="share_selected / share_pool")


class SelectionSummary(BaseModel):
    model_config = {"json_schema_extra": {"examples": [{
        "selection_id": 4, "run": 3, "strategy": "uncertainty", "score_field": "u_agent", "agg": "max",
        "selected_scenarios": 10, "pool_scenarios": 40, "selected_agents": 61, "pool_agents": 250,
        "behaviours": [{"behaviour": "u_turn", "pool": 5, "selected": 4, "share_pool": 0.02,
                        "share_selected": 0.066, "lift": 3.3}]}]}}
    selection_id: int
    run: int | None = Field(description="the scoring run it was selected from (null: none recorded)")
    strategy: str
    score_field: str | None
    agg: str | None
    selected_scenarios: int
    pool_scenarios: int | None = Field(description="scenarios the budget was taken from (the run under the "
                                                   "selection's filters); null without a run")
    selected_agents: int
    pool_agents: int | None
    behaviours: list[MixRow]


class SelectedScene(BaseModel):
    rank: int = Field(description="1-based position in the selection's order")
    scenario_id: str
    score: float | None = Field(description="the scene's score in the run (agg of score_field); null when gone")
    agents: int | None
    shard_id: int | None
    source: str | None = None


class SelectedScenePage(BaseModel):
    selection_id: int
    count: int
    items: list[SelectedScene]
    next_page_token: str | None = None


def _scope(st: AppState, selection_id: int):
    """(record with ids, snapshot or None, the pool's filters, shard metadata, agg, field)."""
    rec = st.catalogue.get_selection(selection_id, include_ids=True)  # NotFoundError -> 404
    inputs = rec.inputs or {}
    snap = _snapshot(st, rec.scoring_run_id) if rec.scoring_run_id is not None else None
    filters = ScoreFilters.of(dict(inputs.get("filters") or {}))
    meta = st.catalogue.shard_meta(snap.shard_ids) if snap is not None else None
    return rec, snap, filters, meta, inputs.get("agg") or "max", inputs.get("score_field") or "u_agent"


def _with_scenarios(f: ScoreFilters, ids) -> ScoreFilters:
    d = f.canonical()
    d["scenarios"] = list(ids)
    return ScoreFilters.of(d)


@router.get("/v1/selections/{selection_id}/summary", response_model=SelectionSummary,
            responses=problems(401, 403, 404, 422),
            summary="A selection against its pool: pool size and behaviour mix (agents) of selected vs pool")
def selection_summary(selection_id: PathId, st: State, who: Reader) -> SelectionSummary:
    rec, snap, f, meta, agg, field = _scope(st, selection_id)
    ids = rec.scenario_ids or []
    key = ("selection-summary", selection_id, snap.digest if snap is not None else None)
    hit = st.cache.get(key)
    if hit is not None:
        return hit
    rows, pool_n, pool_agents, sel_agents = [], None, None, 0
    if snap is not None:
        pool = st.store.behaviour_mix(snap, top_fraction=1, order=field, filters=f, meta=meta)
        sel = st.store.behaviour_mix(snap, top_fraction=1, order=field, filters=_with_scenarios(f, ids), meta=meta) \
            if ids else {"agents": 0, "behaviours": []}
        pool_agents, sel_agents = pool["agents"], sel["agents"]
        pool_n = st.store.scenario_scores(snap, agg=agg, filters=f, meta=meta, field=field).num_rows
        got = {b["behaviour"]: b["all"] for b in sel["behaviours"]}
        for b in pool["behaviours"]:
            share_p = b["all"] / pool_agents if pool_agents else 0.0
            n_sel = got.get(b["behaviour"], 0)
            share_s = n_sel / sel_agents if sel_agents else 0.0
            rows.append(MixRow(behaviour=b["behaviour"], pool=b["all"], selected=n_sel, share_pool=share_p,
                               share_selected=share_s, lift=share_s / share_p if share_p else None))
    out = SelectionSummary(selection_id=selection_id, run=rec.scoring_run_id, strategy=rec.strategy,
                           score_field=field, agg=agg, selected_scenarios=len(ids), pool_scenarios=pool_n,
                           selected_agents=sel_agents, pool_agents=pool_agents, behaviours=rows)
    st.cache.put(key, out)
    return out


@router.get("/v1/selections/{selection_id}/scenes", response_model=SelectedScenePage,
            responses=problems(401, 403, 404, 422),
            summary="A selection's scenes in its order, with their scores in the run (paginated)")
def selection_scenes(selection_id: PathId, st: State, who: Reader, page_token: Token = None,
                     limit: Annotated[int, Query(ge=1, le=500)] = 50) -> SelectedScenePage:
    rec, snap, f, meta, agg, field = _scope(st, selection_id)
    ids = rec.scenario_ids or []
    start = pagination.decode("selection-scenes", page_token) or 0
    page = ids[start:start + limit]
    scores: dict[str, dict] = {}
    if snap is not None and page:
        t = st.store.scenario_scores(snap, agg=agg, filters=_with_scenarios(f, page), meta=meta, field=field)
        scores = {r["scenario_id"]: r for r in t.to_pylist()}
    items = []
    for i, sid in enumerate(page):
        r = scores.get(sid, {})
        items.append(SelectedScene(rank=start + i + 1, scenario_id=sid, score=r.get("score"), agents=r.get("agents"),
                                   shard_id=r.get("shard_id"), source=r.get("source")))
    nxt = pagination.encode("selection-scenes", start + limit) if start + limit < len(ids) else None
    return SelectedScenePage(selection_id=selection_id, count=len(ids), items=items, next_page_token=nxt)
