from __future__ import annotations

from functools import partial
from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response
from pydantic import BaseModel, Field

from api.deps import Reader, State, Writer
from api.routers.common import READ, Limit, PathId, Token, keyset_page, problems
from curator.score import register_model
from model.checkpoint import resolve_checkpoint
from api.schemas import LineageStep, Model, ModelDetail, ModelPage
from storage.errors import NotFoundError

router = APIRouter(prefix="/v1/models", tags=["models"])


@router.get("", response_model=ModelPage, responses=READ, summary="List models (by id, cursor-paginated)")
def list_models(st: State, who: Reader, limit: Limit = 100, page_token: Token = None,
                stage: Annotated[Literal["candidate", "production", "archived"] | None, Query()] = None) -> ModelPage:
    rows, nxt = keyset_page("models", page_token, limit, partial(st.catalogue.list_models, stage=stage))
    return ModelPage(items=[Model(**r.to_dict()) for r in rows], next_page_token=nxt)


class ReferenceModelCreate(BaseModel):
    name: str = Field(..., pattern=r"^[a-z][a-z0-9-]{0,62}$", examples=["pedestrian"],
                      description="A shipped reference model (`curator reference list`); never a path.")


@router.post("/reference", response_model=Model, status_code=201, responses=problems(401, 403, 404, 422),
             summary="Register a shipped reference model (reference:<name>) in the catalogue")
def register_reference(body: ReferenceModelCreate, st: State, who: Writer, response: Response) -> Model:
    """Idempotent: the same name gives the same model row (200 when it existed, 201 when created).
    Only the package's own checkpoints can be named, so no client path is ever loaded."""
    path = resolve_checkpoint(f"reference:{body.name}")
    existed = st.catalogue.find_model(str(path.resolve())) is not None
    rec = register_model(st.catalogue, path)
    if existed:
        response.status_code = 200
    return Model(**rec.to_dict())


@router.get("/{model_id}", response_model=ModelDetail, responses=problems(401, 403, 404, 422),
            summary="One model: config, metrics and lineage")
def get_model(model_id: PathId, st: State, who: Reader) -> ModelDetail:
    """``lineage`` is the parent chain (warm-start ancestry), nearest first; ``training_selection`` the
    selection the model was trained on, when it was retrained from one."""
    cat = st.catalogue
    m = cat.get_model(model_id)
    lineage, seen, pid = [], {m.id}, m.parent_id
    while pid is not None and pid not in seen and len(lineage) < 1000:
        seen.add(pid)
        try:
            p = cat.get_model(pid)
        except NotFoundError:
            break
        lineage.append(LineageStep(id=p.id, parent_id=p.parent_id, training_selection_id=p.training_selection_id,
                                   head=p.head, stage=p.stage, created_at=p.created_at))
        pid = p.parent_id
    sel = None
    if m.training_selection_id is not None:
        try:
            s = cat.get_selection(m.training_selection_id, include_ids=False).to_dict()
            s.pop("scenario_ids", None)
            s.pop("created", None)
            sel = s | {"ids_url": f"/v1/selections/{s['id']}/ids"}
        except NotFoundError:
            sel = None
    return ModelDetail(**m.to_dict(), lineage=lineage, training_selection=sel)
