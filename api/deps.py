"""Dependencies shared by the routers: the application state (catalogue, score store, job queue) and
API-key authentication.

Auth: ``Authorization: Bearer <key>`` on every endpoint but ``/healthz``. A missing, malformed, unknown
or revoked key is a 401 with ``WWW-Authenticate: Bearer`` (a key sent without the ``Bearer`` scheme, or
under another scheme, is told so); a key whose scope is below the endpoint's (``read`` < ``write`` <
``admin``: GETs need read, POSTs write, key management admin) is a 403.

:func:`reject_unknown_query` (an app-wide dependency) makes a query parameter that the endpoint does
not declare a 422 naming it, on every documented endpoint, instead of silently ignoring it.
"""

from __future__ import annotations

import re
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, Header, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from pydantic import BaseModel
from starlette.concurrency import run_in_threadpool

from api.problems import Problem
from jobs.queue import JobQueue
from storage.catalogue import Catalogue
from storage.keys import ApiKeyRecord, digest, scope_allows, verify_key
from storage.scores import ScoreStore

MAX_ID = 2**63 - 1


@dataclass
class AppState:
    catalogue: Catalogue
    store: ScoreStore
    queue: JobQueue
    scores_root: Path
    runs_root: Path
    data_roots: list[Path] | None
    archive_dir: Path  # where retention `apply` moves dropped shards (Settings.archive_path)
    worker: Any = None  # jobs.worker.Worker when embedded
    metrics: Any = None  # api.metrics.Metrics
    cache: "LRU" = field(default_factory=lambda: LRU(256))  # score pages, scenarios, snapshots (small)
    id_lists: "LRU" = field(default_factory=lambda: LRU(4))  # selection id lists (can be 1e5+ ids each)
    models: "LRU" = field(default_factory=lambda: LRU(4))  # loaded checkpoints for scene plots
    plot_lock: threading.Lock = field(default_factory=threading.Lock)
    keys: "LRU" = field(default_factory=lambda: LRU(1024))  # key digest -> (record, expiry): see authenticate
    known_runs: set = field(default_factory=set)  # scoring run ids seen to exist (runs are never deleted)
    hidden: list = field(default_factory=list)  # jobs.context.server_locations: redacted from error details

    def loaded_model(self, uri: str):
        """The checkpoint at ``uri``, loaded once and kept in :attr:`models` (scene views and plots)."""
        lm = self.models.get(uri)
        if lm is None:
            from model.checkpoint import load_model

            lm = load_model(Path(uri))
            self.models.put(uri, lm)
        return lm


class LRU:
    """A small thread-safe LRU map (response caches keyed by immutable snapshots)."""

    def __init__(self, size: int):
        self.size = size
        self._d: OrderedDict = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key):
        with self._lock:
            v = self._d.get(key)
            if v is not None:
                self._d.move_to_end(key)
            return v

    def put(self, key, value) -> None:
        with self._lock:
            self._d[key] = value
            self._d.move_to_end(key)
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def clear(self) -> None:
        with self._lock:
            self._d.clear()


async def get_state(request: Request) -> AppState:
    return request.app.state.curator


State = Annotated[AppState, Depends(get_state)]

_bearer = HTTPBearer(auto_error=False, description="An API key: `curator keys create --scope read|write|admin`.")


def _unauthorized(detail: str) -> Problem:
    return Problem(401, detail, headers={"WWW-Authenticate": 'Bearer realm="curator"'})


_SCHEME = re.compile(r"^([A-Za-z][A-Za-z0-9_-]{0,19})\s+\S")


def _no_bearer_detail(request: Request) -> str:
    """Why there are no Bearer credentials: no header, a bare key, or another scheme (the key itself is
    never echoed)."""
    raw = request.headers.get("authorization", "").strip()
    if not raw:
        return "missing API key: send Authorization: Bearer <key>"
    m = _SCHEME.match(raw)
    if m is None or m.group(1).lower() == "bearer":  # one token (a bare key), or "Bearer" with nothing after
        return "the Authorization header needs the Bearer scheme: send Authorization: Bearer <key>"
    return f"unsupported Authorization scheme {m.group(1)!r}: send Authorization: Bearer <key>"


KEY_TTL_S = 5.0  # a key revoked by another process (the CLI) stops working within this; via the API at once


async def authenticate(request: Request, creds: HTTPAuthorizationCredentials | None) -> ApiKeyRecord:
    """The live key record. Verified keys are remembered for KEY_TTL_S (by digest, never the secret), so
    the hot path costs no database round trip and no thread hop."""
    if creds is None:
        raise _unauthorized(_no_bearer_detail(request))
    st: AppState = request.app.state.curator
    token = creds.credentials
    d = digest(token) if len(token) <= 200 else None
    hit = st.keys.get(d) if d else None
    now = time.monotonic()
    if hit is not None and hit[1] > now:
        rec = hit[0]
    else:
        rec = await run_in_threadpool(verify_key, st.catalogue, token)
        if rec is not None and d:
            st.keys.put(d, (rec, now + KEY_TTL_S))
    if rec is None:
        raise _unauthorized("invalid or revoked API key")
    request.state.principal = rec
    return rec


def require(scope: str):
    """A dependency: the caller's key, which must allow ``scope``."""

    async def dep(request: Request,
                  creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> ApiKeyRecord:
        rec = await authenticate(request, creds)
        if not scope_allows(rec.scope, scope):
            raise Problem(403, f"this endpoint needs a {scope} key; yours is {rec.scope}")
        return rec

    dep.__name__ = f"require_{scope}"
    return dep


Reader = Annotated[ApiKeyRecord, Depends(require("read"))]
Writer = Annotated[ApiKeyRecord, Depends(require("write"))]
Admin = Annotated[ApiKeyRecord, Depends(require("admin"))]

def _query_names(dependant) -> set[str]:
    """The query parameter names (aliases) ``dependant`` and its sub-dependencies read, a query model's
    fields included."""
    names: set[str] = set()
    for f in dependant.query_params:
        model = f.field_info.annotation
        if isinstance(model, type) and issubclass(model, BaseModel):
            names.update(fi.alias or n for n, fi in model.model_fields.items())
        else:
            names.add(f.alias)
    for sub in dependant.dependencies:
        names |= _query_names(sub)
    return names


async def reject_unknown_query(request: Request) -> None:
    """A 422 for a query parameter the matched endpoint does not declare (every route of the documented
    API; the dashboard's static files are exempt)."""
    route = request.scope.get("route")
    if not request.query_params or route is None or not getattr(route, "include_in_schema", False):
        return
    allowed = getattr(route, "_curator_query_names", None)  # computed once per route
    if allowed is None:
        allowed = _query_names(route.dependant)
        route._curator_query_names = allowed
    unknown = sorted(set(request.query_params) - allowed)
    if unknown:
        takes = ", ".join(sorted(allowed)) or "none"
        raise Problem(422, f"unknown query parameter {unknown[0]!r} (this endpoint takes: {takes})",
                      title="Request validation failed", slug="validation-error", field=unknown[0],
                      errors=[{"loc": ["query", u], "msg": "unknown query parameter", "type": "extra_forbidden"}
                              for u in unknown])


IdempotencyKey = Annotated[str | None, Header(
    alias="Idempotency-Key", max_length=255, pattern=r"^[\x21-\x7e]{1,255}$",
    description="Retry-safe POST: the same key with the same body replays the first response; with another "
                "body it is a 422.", examples=["3f1c2a9e-run-42"])]


def job_key(principal: ApiKeyRecord, key: str | None) -> str | None:
    """The job queue's idempotency key for this caller's ``Idempotency-Key`` (namespaced per API key)."""
    return None if key is None else f"k{principal.id}:{key}"
