from __future__ import annotations

import tempfile
import time
from pathlib import Path as FsPath
from typing import Annotated, Literal

import orjson
from fastapi import APIRouter, Depends, Path, Query, Response
from starlette.concurrency import run_in_threadpool

from api import pagination
from api.deps import AppState, Reader, State
from api.problems import Problem
from api.routers.common import problems
from api.routers.filter_params import filter_params
from api.routers.views_common import filters_digest, resolve_filters
from api.schemas import ScenarioScores, ScorePage
from api.schemas_views import ScenarioScorePage
from storage.errors import NotFoundError
from storage.scores import SCORE_FIELDS, ScoreStore

router = APIRouter(tags=["scores"])

RunId = Annotated[int, Query(ge=1, le=2**63 - 1, description="Scoring run id.")]
Field = Literal[SCORE_FIELDS]  # type: ignore[valid-type]


def _json(obj) -> bytes:
    return orjson.dumps(obj, default=str)


def _snapshot(st: AppState, run: int):
    """The run's current score files (None while it has none), after checking the run exists."""
    if run not in st.known_runs:
        st.catalogue.get_run(run)  # NotFoundError -> 404
        st.known_runs.add(run)
    try:
        return st.store.snapshot(run)
    except NotFoundError:
        return None


SAFE_AFTER_NS = 50_000_000  # a snapshot taken this long after the directory's last change is reusable


def cached_snapshot(st: AppState, run: int):
    """``store.snapshot(run)``, reused while the run directory is unchanged (one stat instead of a listing
    plus a stat per file). Score files are only ever added (hard-linked into the directory), which bumps
    its mtime; a snapshot taken within SAFE_AFTER_NS of the last change is not reused, so a change in
    the same clock tick cannot be missed."""
    d = st.store.root / f"run={int(run)}"
    try:
        mtime = d.stat().st_mtime_ns
    except OSError:
        return st.store.snapshot(run)  # raises NotFoundError
    hit = st.cache.get(("snapshot", run))
    if hit is not None and hit[0] == mtime:
        return hit[1]
    taken = time.time_ns()
    snap = st.store.snapshot(run)
    if taken - mtime > SAFE_AFTER_NS:
        st.cache.put(("snapshot", run), (mtime, snap))
    return snap


async def _snapshot_async(st: AppState, run: int):
    if run not in st.known_runs:
        await run_in_threadpool(st.catalogue.get_run, run)
        st.known_runs.add(run)
    try:
        return cached_snapshot(st, run)  # one stat: cheap enough for the event loop
    except NotFoundError:
        return None


@router.get("/v1/scores", response_model=ScorePage | ScenarioScorePage, responses=problems(401, 403, 404, 422),
            summary="Agent (or per-scenario) scores of a run, best first (cursor-paginated)")
async def list_scores(
    st: State, who: Reader, run: RunId, fp: Annotated[dict, Depends(filter_params)],
    order: Annotated[Literal["desc", "asc"], Query(description="desc: most uncertain first.")] = "desc",
    field: Annotated[Field, Query(description="The score to order by.")] = "u_agent",
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    page_token: Annotated[str | None, Query(max_length=2000)] = None,
    level: Annotated[Literal["agent", "scenario"], Query(
        description="agent: one row per agent; scenario: one row per scenario, its agents' field "
                    "aggregated with agg.")] = "agent",
    agg: Annotated[Literal["max", "mean", "focal"], Query(
        description="level=scenario: max or mean over the scenario's agents that pass the filters, or the "
                    "focal agent's.")] = "max",
) -> Response:
    """Agent level: keyset pagination over ``(score, scenario_id, track_id, shard_id)``: rows present when
    paging starts are visited exactly once, whatever is written meanwhile. Scenario level: pages of the
    per-scenario ranking (score, then scenario_id) of one score-file snapshot. The first pages of each
    query are cached per snapshot (score files are immutable; a new file changes the snapshot).
    Filters: see the parameters (``range=u_agent:2:``, ``agent_type``, ``has_map``, ``tag``, ``view``...)."""
    snap = await _snapshot_async(st, run)
    if snap is None:
        body = {"run": run, "order": order, "field": field, "items": [], "next_page_token": None}
        if level == "scenario":
            body.update(level="scenario", agg=agg)
        return Response(_json(body), media_type="application/json")
    simple = (not fp["tag"] and fp["view"] is None and set(fp["filters"]) <= {"behaviour", "shard"})
    if level == "agent" and simple:  # the hot path: no catalogue look-ups
        f = fp["filters"]
        beh = tuple(sorted(set(f["behaviour"]))) if f.get("behaviour") else None
        sh = tuple(sorted(set(f["shard"]))) if f.get("shard") else None
        key = ("scores", snap.digest, run, order, field, limit, page_token, beh, sh)
        body = st.cache.get(key)
        if body is None:
            res = await run_in_threadpool(st.store.page, run, order=field, limit=limit,
                                          page_token=page_token or None, behaviour=list(beh) if beh else None,
                                          shard=list(sh) if sh else None, ascending=order == "asc")
            body = _json({"run": run, "order": order, "field": field, "items": res["items"],
                          "next_page_token": res["next_page_token"]})
            st.cache.put(key, body)
        return Response(body, media_type="application/json")
    return await run_in_threadpool(_filtered_scores, st, snap, run, order, field, limit, page_token, level, agg, fp)


def _filtered_scores(st: AppState, snap, run: int, order: str, field: str, limit: int, page_token: str | None,
                     level: str, agg: str, fp: dict) -> Response:
    sf, meta = resolve_filters(st, fp, snap)
    key = ("scores-f", snap.digest, run, order, field, limit, page_token, level, agg, filters_digest(sf))
    body = st.cache.get(key)
    if body is None:
        if level == "agent":
            res = st.store.page(run, order=field, limit=limit, page_token=page_token or None, filters=sf, meta=meta,
                                ascending=order == "asc")
            out = {"run": run, "order": order, "field": field, "items": res["items"],
                   "next_page_token": res["next_page_token"]}
        else:
            start = pagination.decode("scenario-scores", page_token) or 0
            t = st.store.scenario_scores(snap, agg=agg, filters=sf, meta=meta, field=field,
                                         limit=start + limit + 1, ascending=order == "asc")
            items = t.slice(start, limit).to_pylist()
            nxt = pagination.encode("scenario-scores", start + limit) if t.num_rows > start + limit else None
            out = {"run": run, "level": "scenario", "agg": agg, "order": order, "field": field, "items": items,
                   "next_page_token": nxt}
        body = _json(out)
        st.cache.put(key, body)
    return Response(body, media_type="application/json")


def scenario_rows(store: ScoreStore, snap, scenario_id: str) -> list[dict]:
    return store.scenario_agents(snap, scenario_id)


@router.get("/v1/scenarios/{scenario_id}", response_model=ScenarioScores,
            responses={**problems(401, 403, 404, 422),
                       200: {"content": {"image/png": {}},
                             "description": "Per-agent scores (JSON), or with plot=png the scene's trajectory plot."}},
            summary="Per-agent uncertainties of one scenario, or its trajectory plot")
def get_scenario(
    st: State, who: Reader, run: RunId,
    scenario_id: Annotated[str, Path(min_length=1, max_length=255)],
    plot: Annotated[Literal["png"] | None, Query(description="png: the scene plot (runs the model).")] = None,
) -> Response:
    snap = _snapshot(st, run)
    if snap is None:
        raise Problem(404, f"scoring run {run} has no score files yet", field="run")
    key = ("scenario", snap.digest, run, scenario_id)
    body = st.cache.get(key)
    if body is None:
        rows = scenario_rows(st.store, snap, scenario_id)
        if not rows:
            raise Problem(404, f"scenario {scenario_id!r} has no scores in run {run}", field="scenario_id")
        model_id = st.catalogue.get_run(run).model_id
        scored = [r["u_agent"] for r in rows if r["scored"]]
        body = {"scenario_id": scenario_id, "run": run, "model_id": model_id, "shard_id": rows[0]["shard_id"],
                "score_max": max(scored) if scored else None, "agents": rows}
        st.cache.put(key, body)
    if plot == "png":
        return Response(_plot(st, body), media_type="image/png")
    return Response(_json(body), media_type="application/json")


def _plot(st: AppState, info: dict) -> bytes:
    import pyarrow as pa

    from curator.plots import plot_scene
    from curator.predict import predict_tables
    from storage.shards import ShardReader

    shard = st.catalogue.get_shard(int(info["shard_id"]))
    model = st.catalogue.get_model(int(info["model_id"]))
    scn = ShardReader(shard.path).read(info["scenario_id"])
    with st.plot_lock:  # matplotlib's pyplot state is global; one plot at a time
        lm = st.loaded_model(model.uri)
        tables = list(predict_tables(lm, [scn], batch_size=1, include_modes=True))
        pred = pa.concat_tables(tables) if tables else []
        with tempfile.TemporaryDirectory() as d:
            out = plot_scene(scn, pred, FsPath(d) / "scene.png",
                             title=f"scenario {scn.scenario_id} (run {info['run']}, model {model.id})")
            return out.read_bytes()
