"""Tags: named sets of scenario ids, edited by hand or from a lasso; ``tag=<name>`` filters any listing."""

from __future__ import annotations

from fastapi import APIRouter, Response

from api import pagination
from api.deps import Reader, State, Writer
from api.routers.common import READ, WRITE, Limit, PathId, Token, keyset_page, problems
from api.schemas_views import Tag, TagCreate, TagEdit, TagEditResult, TagPage, TagScenarios
from storage.catalogue.tags import add_to_tag, create_tag, get_tag, list_tags, remove_from_tag, tag_scenarios

router = APIRouter(prefix="/v1/tags", tags=["curation views"])


@router.post("", status_code=201, response_model=Tag, responses=WRITE, summary="Create an empty tag")
def create(body: TagCreate, st: State, who: Writer, response: Response) -> Tag:
    """409 when the name is taken."""
    rec = create_tag(st.catalogue, body.name, body.description)
    response.headers["Location"] = f"/v1/tags/{rec.id}"
    return Tag(**rec.to_dict())


@router.get("", response_model=TagPage, responses=READ, summary="List tags (by id) with their sizes")
def list_all(st: State, who: Reader, limit: Limit = 100, page_token: Token = None) -> TagPage:
    rows, nxt = keyset_page("tags", page_token, limit,
                            lambda limit, after_id: list_tags(st.catalogue, limit, after_id))
    return TagPage(items=[Tag(**r.to_dict()) for r in rows], next_page_token=nxt)


@router.get("/{tag_id}", response_model=Tag, responses=problems(401, 403, 404, 422), summary="One tag")
def get(tag_id: PathId, st: State, who: Reader) -> Tag:
    return Tag(**get_tag(st.catalogue, tag_id).to_dict())


@router.get("/{tag_id}/scenarios", response_model=TagScenarios, responses=problems(401, 403, 404, 422),
            summary="A tag's scenario ids (sorted, paginated)")
def scenarios(tag_id: PathId, st: State, who: Reader, limit: Limit = 1000, page_token: Token = None) -> TagScenarios:
    ids = tag_scenarios(st.catalogue, tag_id)
    start = pagination.decode("tag-scenarios", page_token) or 0
    nxt = pagination.encode("tag-scenarios", start + limit) if len(ids) > start + limit else None
    return TagScenarios(tag_id=tag_id, count=len(ids), items=ids[start:start + limit], next_page_token=nxt)


@router.post("/{tag_id}/scenarios", response_model=TagEditResult, responses=WRITE,
             summary="Add scenarios to a tag (ones already there are left as they are)")
def add(tag_id: PathId, body: TagEdit, st: State, who: Writer) -> TagEditResult:
    return TagEditResult(tag_id=tag_id, **add_to_tag(st.catalogue, tag_id, body.scenario_ids))


@router.post("/{tag_id}/scenarios/remove", response_model=TagEditResult, responses=WRITE,
             summary="Remove scenarios from a tag (ids not in it are ignored)")
def remove(tag_id: PathId, body: TagEdit, st: State, who: Writer) -> TagEditResult:
    return TagEditResult(tag_id=tag_id, **remove_from_tag(st.catalogue, tag_id, body.scenario_ids))
