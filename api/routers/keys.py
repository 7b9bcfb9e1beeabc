from __future__ import annotations

from fastapi import APIRouter

from api.deps import Admin, State
from api.routers.common import PathId, problems
from api.schemas import ApiKey, ApiKeyCreated, ApiKeyList, KeyCreate
from storage.keys import create_key, list_keys, revoke_key

router = APIRouter(prefix="/v1/keys", tags=["keys"])


@router.get("", response_model=ApiKeyList, responses=problems(401, 403, 422), summary="List API keys (admin)")
def list_api_keys(st: State, who: Admin, include_revoked: bool = False) -> ApiKeyList:
    return ApiKeyList(items=[ApiKey(**k.to_dict()) for k in list_keys(st.catalogue, include_revoked)])


@router.post("", status_code=201, response_model=ApiKeyCreated, responses=problems(401, 403, 422),
             summary="Create an API key (admin); the secret is in this response only")
def create_api_key(body: KeyCreate, st: State, who: Admin) -> ApiKeyCreated:
    """``Idempotency-Key`` is not honoured here: a replay would have to store the secret."""
    rec, key = create_key(st.catalogue, body.scope, body.name)
    return ApiKeyCreated(**rec.to_dict(), key=key)


@router.post("/{key_id}/revoke", response_model=ApiKey, responses=problems(401, 403, 404, 422),
             summary="Revoke an API key (admin)")
def revoke_api_key(key_id: PathId, st: State, who: Admin) -> ApiKey:
    rec = revoke_key(st.catalogue, key_id)
    st.keys.clear()  # this process stops accepting it now (others: within KEY_TTL_S)
    return ApiKey(**rec.to_dict())
