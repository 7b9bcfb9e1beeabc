from __future__ import annotations

import io
from functools import partial
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response

from api import pagination
from api.deps import IdempotencyKey, Reader, State, Writer
from api.routers.common import READ, WRITE, Limit, PathId, Token, keyset_page, problems
from api.schemas import Selection, SelectionCreate, SelectionIds, SelectionManifest, SelectionPage
from curator.select import MANIFEST_VERSION, select

router = APIRouter(prefix="/v1/selections", tags=["selections"])

PARQUET = "application/vnd.apache.parquet"


def _out(rec: dict) -> dict:
    d = {k: v for k, v in rec.items() if k not in ("scenario_ids", "created")}
    d["ids_url"] = f"/v1/selections/{d['id']}/ids"
    return d


@router.post("", status_code=201, response_model=SelectionManifest, responses=WRITE,
             summary="Select scenarios from a scoring run under a budget")
def create_selection(body: SelectionCreate, st: State, who: Writer, response: Response,
                     idempotency_key: IdempotencyKey = None) -> SelectionManifest:
    """Runs the strategy (``uncertainty``, ``random``, ``error``, ``uncertainty-diverse``, ``novelty``,
    ``uncertainty-novelty``) over the run's
    per-scenario scores and stores the manifest in the catalogue. The same request over the same score
    files gives the same manifest (same ``content_sha256``): 200 with ``created: false``; else 201."""
    filters = body.filters.model_dump(exclude_none=True) if body.filters else None
    cat = st.catalogue
    man = select(st.store, cat, body.run_id, body.strategy, body.budget, body.seed, filters, body.agg, record=False)
    rec = cat.create_selection(strategy=body.strategy, budget=man.inputs["budget"], seed=body.seed,
                               inputs=man.inputs, scenario_ids=man.scenario_ids, content_sha256=man.content_sha256,
                               scoring_run_id=body.run_id, model_id=man.inputs.get("model_id"),
                               bytes=man.bytes["selected"])
    if not rec.created:
        response.status_code = 200
    response.headers["Location"] = f"/v1/selections/{rec.id}"
    return SelectionManifest(**_out(rec.to_dict()), version=MANIFEST_VERSION, counts=man.counts,
                             bytes_detail=man.bytes, created=rec.created,
                             scenario_ids=man.scenario_ids if body.include_ids else None)


@router.get("", response_model=SelectionPage, responses=READ, summary="List selections (by id)")
def list_selections(st: State, who: Reader, limit: Limit = 100, page_token: Token = None,
                    run_id: Annotated[int | None, Query(ge=1, le=2**63 - 1)] = None) -> SelectionPage:
    rows, nxt = keyset_page("selections", page_token, limit,
                            partial(st.catalogue.list_selections, scoring_run_id=run_id))
    return SelectionPage(items=[Selection(**_out(r.to_dict())) for r in rows], next_page_token=nxt)


@router.get("/{selection_id}", response_model=Selection, responses=problems(401, 403, 404, 422),
            summary="One selection (its request, counts and content hash)")
def get_selection(selection_id: PathId, st: State, who: Reader) -> Selection:
    return Selection(**_out(st.catalogue.get_selection(selection_id, include_ids=False).to_dict()))


@router.get("/{selection_id}/ids", response_model=SelectionIds,
            responses={**problems(401, 403, 404, 422),
                       200: {"content": {PARQUET: {}}, "description": "The ids (JSON page, or a Parquet file)."}},
            summary="The selected scenario ids, in selection order: paginated JSON or a Parquet download")
def selection_ids(selection_id: PathId, st: State, who: Reader, request: Request, limit: Limit = 1000,
                  page_token: Token = None,
                  format: Annotated[Literal["json", "parquet"] | None, Query(
                      description="parquet: one scenario_id column (also: Accept: " + PARQUET + ")")] = None,
                  ) -> Response:
    accept = request.headers.get("accept", "")
    want_parquet = format == "parquet" or (format is None and PARQUET in accept)
    key = ("selection-ids", selection_id)
    ids = st.id_lists.get(key)
    if ids is None:
        rec = st.catalogue.get_selection(selection_id, include_ids=True)
        ids = (rec.content_sha256, rec.scenario_ids or [])
        st.id_lists.put(key, ids)
    sha, id_list = ids
    if want_parquet:
        import pyarrow as pa
        import pyarrow.parquet as pq

        buf = io.BytesIO()
        t = pa.table({"scenario_id": pa.array(id_list, pa.string())}).replace_schema_metadata(
            {b"curator.selection": f'{{"content_sha256":"{sha}","selection_id":{selection_id}}}'.encode()})
        pq.write_table(t, buf, compression="zstd")
        return Response(buf.getvalue(), media_type=PARQUET, headers={
            "Content-Disposition": f'attachment; filename="selection-{selection_id}.parquet"'})
    start = pagination.decode("selection-ids", page_token) or 0
    items = id_list[start:start + limit]
    nxt = pagination.encode("selection-ids", start + limit) if start + limit < len(id_list) else None
    return Response(SelectionIds(selection_id=selection_id, count=len(id_list), items=items,
                                 next_page_token=nxt).model_dump_json(), media_type="application/json")


@router.get("/{selection_id}/export",
            responses={**problems(401, 403, 404, 422),
                       200: {"content": {"text/csv": {}, "application/x-ndjson": {}, PARQUET: {}},
                             "description": "The training manifest as a file download."}},
            summary="The selection as a training manifest (shard URI, scenario id, scores, behaviour): "
                    "CSV, JSON Lines or Parquet")
def export_selection(selection_id: PathId, st: State, who: Reader,
                     format: Annotated[Literal["csv", "jsonl", "parquet"], Query(
                         description="csv (with a header), jsonl (one JSON object a line) or parquet")] = "csv",
                     ) -> Response:
    """One row per selected scenario in selection order: ``rank, scenario_id, shard_id, shard_uri, score,
    score_field, u_agent_max, u_agent_mean, agents, behaviour, behaviours, source, size_bytes,
    minADE_mean`` (``curator selections export`` writes the same file)."""
    from curator.selection_export import MEDIA_TYPES, encode_table, selection_table

    table = selection_table(st.store, st.catalogue, selection_id)
    return Response(encode_table(table, format), media_type=MEDIA_TYPES[format], headers={
        "Content-Disposition": f'attachment; filename="selection-{selection_id}.{format}"'})
