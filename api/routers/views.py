"""Saved views: named score filters (optionally narrowed to a tag) that listings (``view=<id>``) and
selections start from."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api.deps import Reader, State, Writer
from api.routers.common import READ, WRITE, Limit, PathId, Token, keyset_page, problems
from api.routers.views_common import resolve_filters
from api.schemas import SelectionManifest
from api.schemas_views import View, ViewCreate, ViewPage, ViewSelectionCreate
from curator.select import MANIFEST_VERSION
from curator.views.dedup import select_recorded, select_without_duplicates
from storage.catalogue.views import create_view, delete_view, get_view, list_views

router = APIRouter(prefix="/v1/views", tags=["curation views"])


@router.post("", status_code=201, response_model=View, responses=WRITE, summary="Save a named filter")
def create(body: ViewCreate, st: State, who: Writer, response: Response) -> View:
    """The filters are checked and stored in canonical form; 409 when the name is taken."""
    filters = body.filters.model_dump(exclude_none=True) if body.filters else {}
    filters = {k: v for k, v in filters.items() if not (k == "scored_only" and v is True)
               and not (k == "focal_only" and v is False)}
    rec = create_view(st.catalogue, body.name, filters, body.tag, body.description)
    response.headers["Location"] = f"/v1/views/{rec.id}"
    return View(**rec.to_dict())


@router.get("", response_model=ViewPage, responses=READ, summary="List saved views (by id)")
def list_all(st: State, who: Reader, limit: Limit = 100, page_token: Token = None) -> ViewPage:
    rows, nxt = keyset_page("views", page_token, limit,
                            lambda limit, after_id: list_views(st.catalogue, limit, after_id))
    return ViewPage(items=[View(**r.to_dict()) for r in rows], next_page_token=nxt)


@router.get("/{view_id}", response_model=View, responses=problems(401, 403, 404, 422), summary="One saved view")
def get(view_id: PathId, st: State, who: Reader) -> View:
    return View(**get_view(st.catalogue, view_id).to_dict())


@router.delete("/{view_id}", status_code=204, responses=WRITE, summary="Delete a saved view")
def delete(view_id: PathId, st: State, who: Writer) -> Response:
    delete_view(st.catalogue, view_id)
    return Response(status_code=204)


@router.post("/{view_id}/selections", status_code=201, response_model=SelectionManifest, responses=WRITE,
             summary="Select from a run's scenarios that pass the view (optionally without near-duplicates)")
def select_from_view(view_id: PathId, body: ViewSelectionCreate, st: State, who: Writer,
                     response: Response) -> SelectionManifest:
    """The view's filters (and tag) define the pool; the strategy and budget pick from it as
    ``POST /v1/selections`` does. The manifest's inputs name the view; the same request over the same
    score files gives the same selection (200, ``created: false``)."""
    view = get_view(st.catalogue, view_id)
    st.catalogue.get_run(body.run_id)
    snap = st.store.snapshot(body.run_id)
    sf, meta = resolve_filters(st, {"view": view_id}, snap)
    extra = {"view": {"id": view.id, "name": view.name}}
    if body.exclude_duplicates:
        man, rec = select_without_duplicates(st.store, st.catalogue, body.run_id, st.scores_root, body.strategy,
                                             body.budget, body.seed, sf, body.agg, meta, body.duplicate_threshold,
                                             extra_inputs=extra, space=body.duplicate_space)
    else:
        man, rec = select_recorded(st.store, st.catalogue, body.run_id, body.strategy, body.budget, body.seed, sf,
                                   body.agg, meta, extra_inputs=extra)
    if not rec.created:
        response.status_code = 200
    response.headers["Location"] = f"/v1/selections/{rec.id}"
    d = {k: v for k, v in rec.to_dict().items() if k not in ("scenario_ids", "created")}
    return SelectionManifest(**d, ids_url=f"/v1/selections/{rec.id}/ids", version=MANIFEST_VERSION,
                             counts=man.counts, bytes_detail=man.bytes, created=rec.created)
