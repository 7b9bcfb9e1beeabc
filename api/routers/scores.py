from __future__ import annotations

import tempfile
import time
from pathlib import Path as FsPath
from typing import Annotated, Literal

import orjson
from fastapi import APIRouter, Path, Query, Response
from starlette.concurrency import run_in_threadpool

from api.deps import AppState, Reader, State
from api.problems import Problem
from api.routers.common import problems
from api.schemas import ScenarioScores, ScorePage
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


@router.get("/v1/scores", response_model=ScorePage, responses=problems(401, 403, 404, 422),
            summary="Agent scores of a run, best first (cursor-paginated)")
async def list_scores(
    st: State, who: Reader, run: RunId,
    order: Annotated[Literal["desc", "asc"], Query(description="desc: most uncertain first.")] = "desc",
    field: Annotated[Field, Query(description="The score to order by.")] = "u_agent",
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    page_token: Annotated[str | None, Query(max_length=2000)] = None,
    behaviour: Annotated[list[Annotated[str, Query(max_length=255)]] | None,
                         Query(description="Only agents with these behaviour labels (repeatable).")] = None,
    shard: Annotated[list[Annotated[int, Query(ge=0, le=2**63 - 1)]] | None,
                     Query(description="Only these shard ids (repeatable).")] = None,
) -> Response:
    """Keyset pagination over ``(score, scenario_id, track_id, shard_id)``: rows present when paging
    starts are visited exactly once, whatever is written meanwhile. The first pages of each query are
    cached per score-file snapshot (score files are immutable; a new file changes the snapshot): a cache
    hit runs on the event loop without a database round trip."""
    snap = await _snapshot_async(st, run)
    if snap is None:
        return Response(_json({"run": run, "order": order, "field": field, "items": [], "next_page_token": None}),
                        media_type="application/json")
    beh = tuple(sorted(set(behaviour))) if behaviour else None
    sh = tuple(sorted(set(shard))) if shard else None
    key = ("scores", snap.digest, run, order, field, limit, page_token, beh, sh)
    body = st.cache.get(key)
    if body is None:
        res = await run_in_threadpool(st.store.page, run, order=field, limit=limit, page_token=page_token or None,
                                      behaviour=list(beh) if beh else None, shard=list(sh) if sh else None,
                                      ascending=order == "asc")
        body = _json({"run": run, "order": order, "field": field, "items": res["items"],
                      "next_page_token": res["next_page_token"]})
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
    from model.checkpoint import load_model
    from storage.shards import ShardReader

    shard = st.catalogue.get_shard(int(info["shard_id"]))
    model = st.catalogue.get_model(int(info["model_id"]))
    scn = ShardReader(shard.path).read(info["scenario_id"])
    with st.plot_lock:  # matplotlib's pyplot state is global; one plot at a time
        lm = st.models.get(model.uri)
        if lm is None:
            lm = load_model(FsPath(model.uri))
            st.models.put(model.uri, lm)
        tables = list(predict_tables(lm, [scn], batch_size=1, include_modes=True))
        pred = pa.concat_tables(tables) if tables else []
        with tempfile.TemporaryDirectory() as d:
            out = plot_scene(scn, pred, FsPath(d) / "scene.png",
                             title=f"scenario {scn.scenario_id} (run {info['run']}, model {model.id})")
            return out.read_bytes()
