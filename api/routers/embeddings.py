"""The embeddings view: 2-D projections of a run's latent vectors (computed by an ``embedding`` job,
cached beside the score files), read back as coloured points, and lasso selections to a tag or a
``manual`` selection."""

from __future__ import annotations

from typing import Annotated, Literal

import pyarrow as pa
import pyarrow.compute as pc
from fastapi import APIRouter, Depends, Query, Response

from api import pagination
from api.deps import IdempotencyKey, Reader, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, PathId, Token, accepted, job_out, problems, submit
from api.routers.filter_params import filter_params
from api.routers.scores import _json, _snapshot
from api.routers.views_common import filters_digest, resolve_filters
from api.schemas import JobAccepted
from api.schemas_views import Embedding, EmbeddingCreate, Lasso, LassoResult
from curator.views.embeddings import METHODS, available_methods, find_embedding
from curator.views.manual import manual_selection, split_known, tag_scenarios_of_run
from jobs.payloads import EmbeddingPayload

router = APIRouter(tags=["curation views"])
MAX_POINTS = 500_000


@router.get("/v1/embedding-methods", responses=problems(401, 403), summary="Projection methods this server has")
def methods(who: Reader) -> dict:
    return {"methods": list(METHODS), "available": available_methods()}


@router.post("/v1/scoring-runs/{run_id}/embeddings", status_code=202, response_model=JobAccepted, responses=WRITE,
             summary="Compute a 2-D projection of the run's latent vectors (an embedding job)")
def create_embedding(run_id: PathId, body: EmbeddingCreate, st: State, who: Writer, response: Response,
                     idempotency_key: IdempotencyKey = None) -> JobAccepted:
    """Queues an ``embedding`` job (202, ``Location: /v1/jobs/{id}``); when it succeeds the points are at
    ``GET /v1/scoring-runs/{run_id}/embeddings`` with the same method, level, seed and max_points.
    A method whose package is not installed is a 422 naming ``method``."""
    st.catalogue.get_run(run_id)
    if body.method not in available_methods():
        raise Problem(422, f"method {body.method!r} is not installed on this server (available: "
                           f"{', '.join(available_methods())})", field="method")
    if _snapshot(st, run_id) is None:
        raise Problem(409, f"scoring run {run_id} has no score files yet", field="run_id")
    rec = submit(st, who, "embedding", EmbeddingPayload(run_id=run_id, **body.model_dump()), idempotency_key)
    accepted(response, rec)
    return JobAccepted(job=job_out(rec))


@router.get("/v1/scoring-runs/{run_id}/embeddings", response_model=Embedding, responses=problems(401, 403, 404, 422),
            summary="The points of a computed projection, with what the UI colours them by")
def get_embedding(
    run_id: PathId, st: State, who: Reader, fp: Annotated[dict, Depends(filter_params)],
    method: Annotated[Literal["pca", "tsne", "umap"], Query()] = "pca",
    level: Annotated[Literal["scenario", "agent"], Query()] = "scenario",
    seed: Annotated[int, Query(ge=0, le=2**32 - 1)] = 0,
    max_points: Annotated[int, Query(ge=10, le=MAX_POINTS)] = 50_000,
    limit: Annotated[int, Query(ge=1, le=MAX_POINTS, description="Points per page.")] = 100_000,
    page_token: Token = None,
) -> Response:
    """Each point: x, y, scenario_id, track_id (agent level), shard_id, source, behaviour, u, novelty,
    error (minADE; null without ground truth). Filters (``range``, ``behaviour``, ``tag``, ``view``...)
    keep the points whose agent (agent level) or scenario (scenario level: any of its agents) passes.
    404 until the projection has been computed (``POST`` the same parameters first)."""
    snap = _snapshot(st, run_id)
    if snap is None:
        raise Problem(404, f"scoring run {run_id} has no score files yet", field="run_id")
    found = find_embedding(st.scores_root, snap, method, level, seed, max_points)
    if found is None:
        raise Problem(404, f"no {method} projection of run {run_id} at level {level} (seed {seed}, max_points "
                           f"{max_points}) for its current score files: POST /v1/scoring-runs/{run_id}/embeddings "
                           f"first", field="method")
    table, meta = found
    sf, mt = resolve_filters(st, fp, snap)
    key = ("embedding", snap.digest, run_id, method, level, seed, max_points, filters_digest(sf), limit, page_token)
    body = st.cache.get(key)
    if body is None:
        if sf.canonical() != {"scored_only": True}:
            table = _keep_passing(st, snap, table, level, sf, mt)
        start = pagination.decode("embedding-points", page_token) or 0
        page = table.slice(start, limit)
        nxt = pagination.encode("embedding-points", start + limit) if table.num_rows > start + limit else None
        cols = ["x", "y", "scenario_id", "track_id", "shard_id", "source", "behaviour", "u", "novelty", "error"]
        points = page.select(cols).to_pylist()
        body = _json({"run": run_id, "method": method, "level": level, "seed": seed, "count": table.num_rows,
                      "total": meta.get("total", table.num_rows), "snapshot": meta.get("snapshot", snap.digest),
                      "explained_variance": meta.get("explained_variance"), "points": points,
                      "next_page_token": nxt})
        st.cache.put(key, body)
    return Response(body, media_type="application/json")


def _keep_passing(st, snap, table: pa.Table, level: str, sf, mt) -> pa.Table:
    if level == "scenario":
        ok = st.store.scenario_scores(snap, filters=sf, meta=mt).column("scenario_id")
        return table.filter(pc.is_in(table.column("scenario_id"), value_set=ok.combine_chunks()))
    rows = st.store.top_agents(snap, k=1_000_000, filters=sf, meta=mt)
    keys = pa.array([f"{r['scenario_id']}\x1f{r['track_id']}" for r in rows], pa.string())
    mine = pc.binary_join_element_wise(table.column("scenario_id"), table.column("track_id"), "\x1f")
    return table.filter(pc.is_in(mine, value_set=keys))


@router.post("/v1/scoring-runs/{run_id}/embeddings/lasso", response_model=LassoResult, responses=WRITE,
             summary="Scenarios picked in the embeddings view: add them to a tag and/or store a selection")
def lasso(run_id: PathId, body: Lasso, st: State, who: Writer) -> LassoResult:
    """Ids the run does not have are ignored (listed in ``unknown``). With ``tag`` they are added to that
    tag (created when missing); with ``selection: true`` they become a ``manual`` selection of the run
    (idempotent: the same ids give the same selection)."""
    snap = _snapshot(st, run_id)
    if snap is None:
        raise Problem(404, f"scoring run {run_id} has no score files yet", field="run_id")
    if body.tag is None and not body.selection:
        raise Problem(422, "say what to do with the scenarios: a tag, selection: true, or both", field="tag")
    known, unknown = split_known(st.store, snap, body.scenario_ids)
    out = LassoResult(run=run_id, count=len(known), unknown=unknown[:100])
    if body.tag is not None:
        out.tag = tag_scenarios_of_run(st.store, st.catalogue, snap, body.tag, known)
    if body.selection:
        out.selection_id = manual_selection(st.store, st.catalogue, snap, known).id
    return out
