from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Response

from api.deps import IdempotencyKey, Reader, State, Writer
from api.problems import Problem
from api.routers.common import READ, WRITE, Limit, PathId, Token, data_roots, keyset_page, problems
from api.schemas import Shard, ShardPage, ShardRegister, ShardsRegistered
from storage import uri as _uri
from storage.catalogue import inside_roots
from storage.shards import TRACKS_SUFFIX

router = APIRouter(prefix="/v1/shards", tags=["shards"])


@router.post("", status_code=201, response_model=ShardsRegistered, responses=WRITE,
             summary="Register a shard file or every shard of a corpus directory")
def register(body: ShardRegister, st: State, who: Writer, response: Response,
             idempotency_key: IdempotencyKey = None) -> ShardsRegistered:
    """Idempotent: a shard already registered (same real path and SHA-256) is returned as is. Only paths
    under the server's data roots (``CURATOR_DATA_ROOTS``) are accepted, after resolving ``..`` and
    symlinks."""
    roots = data_roots(st, refused=": shard registration is disabled")
    if "\x00" in body.path:
        raise Problem(422, "path contains a NUL byte", field="path")
    cat = st.catalogue
    try:
        if _uri.is_remote(body.path):  # s3://: a prefix is a corpus; nothing outside the roots is probed
            p = _uri.normalize(body.path)
            corpus = inside_roots(p, roots) and not p.endswith(TRACKS_SUFFIX) and _uri.is_dir(p)
        else:
            if not Path(body.path).is_absolute():  # a path on the server: no cwd-relative or ~user paths
                raise Problem(422, f"{body.path!r}: give an absolute path on the server", field="path")
            p = Path(body.path)
            # a directory is a corpus; test that only inside the roots (nothing outside is even stat'ed)
            corpus = inside_roots(p.resolve(), roots) and p.resolve().is_dir()
        rows = cat.register_corpus(p, roots) if corpus else [cat.register_shard(p, roots)]
    except OSError as e:  # e.g. a name too long for the file system
        raise Problem(422, f"{body.path!r}: {e.strerror or e}", field="path") from None
    if len(rows) == 1:
        response.headers["Location"] = f"/v1/shards/{rows[0].id}"
    return ShardsRegistered(shards=[Shard(**r.to_dict()) for r in rows],
                            scenarios=sum(r.scenario_count for r in rows), bytes=sum(r.bytes for r in rows))


@router.get("", response_model=ShardPage, responses=READ, summary="List shards (by id, cursor-paginated)")
def list_shards(st: State, who: Reader, limit: Limit = 100, page_token: Token = None) -> ShardPage:
    rows, nxt = keyset_page("shards", page_token, limit, st.catalogue.list_shards)
    return ShardPage(items=[Shard(**r.to_dict()) for r in rows], next_page_token=nxt)


@router.get("/{shard_id}", response_model=Shard, responses=problems(401, 403, 404, 422), summary="One shard")
def get_shard(shard_id: PathId, st: State, who: Reader) -> Shard:
    return Shard(**st.catalogue.get_shard(shard_id).to_dict())
