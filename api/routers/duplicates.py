"""Near-duplicate groups of a run's scenarios (latent distance, per source), and selections without them."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Response

from api import pagination
from api.deps import Reader, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, PathId, Token, problems
from api.routers.filter_params import filter_params
from api.routers.scores import _json, _snapshot
from api.routers.views_common import filters_digest, resolve_filters
from api.schemas_views import DedupSelection, DedupSelectionCreate, DuplicateGroupPage
from curator.views.dedup import deduplicate_selection, run_duplicates, select_without_duplicates

router = APIRouter(tags=["curation views"])


@router.get("/v1/scoring-runs/{run_id}/duplicates", response_model=DuplicateGroupPage,
            responses=problems(401, 403, 404, 422), summary="Groups of near-duplicate scenarios (largest first)")
def list_duplicates(
    run_id: PathId, st: State, who: Reader, fp: Annotated[dict, Depends(filter_params)],
    threshold: Annotated[float | None, Query(gt=0, le=1e6, description="Distance in the chosen space; default: "
                                                                        "0.2 x the median distance of random pairs.")] = None,
    per_source: Annotated[bool, Query(description="Group only scenarios of the same source.")] = True,
    space: Annotated[Literal["latent", "whitened"], Query(
        description="whitened (default): after PCA whitening of the run's scenario vectors (Mahalanobis distance; "
                    "far more precise on ETH/UCY, see docs/results/duplicates.md); latent: the stored vectors.")] = "whitened",
    limit: Annotated[int, Query(ge=1, le=1000)] = 100, page_token: Token = None,
) -> Response:
    """A group is every not-yet-grouped scenario (of one source) within ``threshold`` of its
    representative, representatives taken in descending U; deduplication keeps the representatives.
    Filters restrict the scenarios grouped."""
    snap = _snapshot(st, run_id)
    if snap is None:
        raise Problem(404, f"scoring run {run_id} has no score files yet", field="run_id")
    sf, meta = resolve_filters(st, fp, snap)
    key = ("duplicates", snap.digest, run_id, threshold, per_source, space, filters_digest(sf), limit, page_token)
    body = st.cache.get(key)
    if body is None:
        only = None
        if sf.canonical() != {"scored_only": True}:
            only = st.store.scenario_scores(snap, filters=sf, meta=meta).column("scenario_id").to_pylist()
        gkey = ("duplicate-groups", snap.digest, run_id, threshold, per_source, space, filters_digest(sf))
        g = st.cache.get(gkey)  # one grouping serves every page
        if g is None:
            g = run_duplicates(st.store, st.catalogue, run_id, st.scores_root, threshold, per_source, only, space)
            st.cache.put(gkey, g)
        start = pagination.decode("duplicate-groups", page_token) or 0
        nxt = pagination.encode("duplicate-groups", start + limit) if len(g.groups) > start + limit else None
        body = _json({"run": run_id, "per_source": per_source, **g.summary(), "items": g.groups[start:start + limit],
                      "next_page_token": nxt})
        st.cache.put(key, body)
    return Response(body, media_type="application/json")


@router.post("/v1/scoring-runs/{run_id}/duplicates/selections", status_code=201, response_model=DedupSelection,
             responses=WRITE, summary="A selection without near-duplicates (from the pool, or of a selection)")
def dedup_selection(run_id: PathId, body: DedupSelectionCreate, st: State, who: Writer,
                    response: Response) -> DedupSelection:
    """With ``selection_id``: that selection's scenarios less the near-duplicates among them. Else: the
    strategy and budget applied to the run's pool (``filters`` too) less every near-duplicate but each
    group's representative. The manifest's inputs record what was excluded; the same request gives the
    same selection (200, ``created: false``)."""
    if _snapshot(st, run_id) is None:
        raise Problem(404, f"scoring run {run_id} has no score files yet", field="run_id")
    if body.selection_id is not None:
        sel = st.catalogue.get_selection(body.selection_id, include_ids=False)
        if sel.scoring_run_id != run_id:
            raise Problem(422, f"selection {body.selection_id} is of scoring run {sel.scoring_run_id}, not {run_id}",
                          field="selection_id")
        res, rec = deduplicate_selection(st.store, st.catalogue, body.selection_id, st.scores_root, body.threshold,
                                         body.per_source, body.space)
        info = res["inputs"]["deduplicated"]
        out = DedupSelection(selection_id=rec.id, created=rec.created, count=rec.count, dropped=info["dropped"],
                             duplicates=info)
    else:
        if body.strategy is None or body.budget is None:
            raise Problem(422, "give selection_id, or a strategy and a budget to select from the pool",
                          field="strategy" if body.strategy is None else "budget")
        filters = body.filters.model_dump(exclude_none=True) if body.filters else {}
        sf, meta = resolve_filters(st, {"filters": filters}, st.store.snapshot(run_id))
        man, rec = select_without_duplicates(st.store, st.catalogue, run_id, st.scores_root, body.strategy,
                                             body.budget, body.seed, sf, body.agg, meta, body.threshold,
                                             body.per_source, space=body.space)
        info = man.inputs["duplicates"]
        out = DedupSelection(selection_id=rec.id, created=rec.created, count=rec.count, dropped=info["duplicates"],
                             duplicates=info)
    if not out.created:
        response.status_code = 200
    response.headers["Location"] = f"/v1/selections/{out.selection_id}"
    return out
