"""``Idempotency-Key`` for POST requests (an ASGI middleware over the ``idempotency_keys`` table).

For a POST carrying ``Idempotency-Key`` from an authenticated caller (keys are scoped per API key):

* first use: a row is claimed (``status_code`` NULL = in progress), the request runs, and its response
  (status, body, ``Content-Type`` / ``Location``) is stored before it is sent — unless it was a 5xx or
  crashed, in which case the claim is dropped so that a retry runs again;
* the same key with the same request (method, path, query and JSON body, key order irrelevant):
  the stored response is replayed byte for byte, with ``Idempotent-Replayed: true``;
* the same key with a different request: 422 problem;
* the same key while the first request is still running: 409 problem (retry later). A claim older
  than ``stale_s`` (its server died mid-request; ``CURATOR_IDEMPOTENCY_STALE_S``) is taken over.

Job-creating endpoints additionally pass the key to :meth:`jobs.queue.JobQueue.submit`, so even a
request re-run after such a takeover never queues a second job. ``POST /v1/keys`` is exempt: its
response holds a plaintext secret, which must never be stored.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
from datetime import datetime, timedelta, timezone

import sqlalchemy as sa
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers

from api.problems import PROBLEM_JSON, problem_body
from storage.catalogue import Catalogue, IdempotencyORM
from storage.keys import verify_key

log = logging.getLogger(__name__)
REPLAY_HEADERS = ("content-type", "location")
MAX_KEY = 255


def request_digest(method: str, path: str, query: bytes, body: bytes) -> str:
    try:
        canon = json.dumps(json.loads(body), sort_keys=True, separators=(",", ":")) if body.strip() else ""
    except (ValueError, UnicodeDecodeError):
        canon = "raw:" + hashlib.sha256(body).hexdigest()
    blob = json.dumps([method, path, query.decode("latin-1"), canon], separators=(",", ":"))
    return hashlib.sha256(blob.encode()).hexdigest()


def _utc(ts: datetime) -> datetime:
    return ts if ts.tzinfo else ts.replace(tzinfo=timezone.utc)


def claim(cat: Catalogue, principal: str, key: str, method: str, path: str, digest: str,
          stale_s: float) -> tuple[str, dict | None]:
    """("new", None) | ("replay", stored) | ("mismatch", None) | ("busy", None)."""

    def fn(s) -> tuple[str, dict | None]:
        row = s.scalar(sa.select(IdempotencyORM).where(IdempotencyORM.principal == principal,
                                                       IdempotencyORM.key == key))
        now = datetime.now(timezone.utc)
        if row is None:
            s.add(IdempotencyORM(principal=principal, key=key, method=method, path=path, request_hash=digest,
                                 created_at=now))
            s.flush()
            return "new", None
        if row.request_hash != digest or row.method != method or row.path != path:
            return "mismatch", None
        if row.status_code is None:
            if now - _utc(row.created_at) > timedelta(seconds=stale_s):
                row.created_at = now  # the first attempt's server died mid-request: take over
                return "new", None
            return "busy", None
        return "replay", {"status": row.status_code, "body": row.response_body or b"",
                          "headers": dict(row.response_headers or {})}

    return cat.transaction(fn, retry_integrity=True)


def complete(cat: Catalogue, principal: str, key: str, status: int, body: bytes, headers: dict) -> None:
    def fn(s) -> None:
        s.execute(sa.update(IdempotencyORM).where(IdempotencyORM.principal == principal, IdempotencyORM.key == key)
                  .values(status_code=status, response_body=body, response_headers=headers,
                          completed_at=datetime.now(timezone.utc)))

    cat.transaction(fn)


def release(cat: Catalogue, principal: str, key: str) -> None:
    def fn(s) -> None:
        s.execute(sa.delete(IdempotencyORM).where(IdempotencyORM.principal == principal, IdempotencyORM.key == key,
                                                  IdempotencyORM.status_code.is_(None)))

    cat.transaction(fn)


class IdempotencyMiddleware:
    def __init__(self, app, exempt: tuple[str, ...] = ("/v1/keys",), stale_s: float = 300.0):
        self.app, self.exempt, self.stale_s = app, exempt, stale_s

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST":
            return await self.app(scope, receive, send)
        headers = Headers(scope=scope)
        key = headers.get("idempotency-key")
        path = scope.get("path", "")
        if (key is None or not 0 < len(key) <= MAX_KEY or not key.isascii() or not key.isprintable()
                or any(path == p or path.startswith(p + "/") for p in self.exempt)):
            return await self.app(scope, receive, send)  # (a malformed key is the endpoint's 422)
        state = getattr(scope["app"].state, "curator", None)
        auth = headers.get("authorization", "")
        scheme, _, token = auth.partition(" ")
        if state is None or scheme.lower() != "bearer" or not token:
            return await self.app(scope, receive, send)  # unauthenticated: the endpoint answers 401
        cat: Catalogue = state.catalogue
        rec = await run_in_threadpool(verify_key, cat, token.strip())
        if rec is None:
            return await self.app(scope, receive, send)

        chunks, more = [], True
        while more:
            msg = await receive()
            if msg["type"] == "http.disconnect":
                return
            chunks.append(msg.get("body", b""))
            more = msg.get("more_body", False)
        body = b"".join(chunks)
        principal = str(rec.id)
        digest = request_digest("POST", path, scope.get("query_string", b""), body)
        outcome, stored = await run_in_threadpool(claim, cat, principal, key, "POST", path, digest, self.stale_s)
        if outcome != "new":
            scope["curator.route_label"] = "idempotency"  # answered here, no route ran (for /metrics)
        if outcome == "mismatch":
            return await _send_problem(send, 422, "Idempotency-Key reused with a different request: use a new key "
                                                  "for a new request", "idempotency-key-reused", path)
        if outcome == "busy":
            return await _send_problem(send, 409, "a request with this Idempotency-Key is still in progress; retry "
                                                  "later", "idempotency-in-progress", path,
                                       extra_headers=[(b"retry-after", b"1")])
        if outcome == "replay":
            hdrs = [(k.encode("latin-1"), v.encode("latin-1")) for k, v in stored["headers"].items()]
            hdrs += [(b"idempotent-replayed", b"true"), (b"content-length", str(len(stored["body"])).encode())]
            await send({"type": "http.response.start", "status": stored["status"], "headers": hdrs})
            await send({"type": "http.response.body", "body": stored["body"]})
            return

        sent_body = False

        async def replay_receive():
            nonlocal sent_body
            if not sent_body:
                sent_body = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        # The response is held back until it is stored: a client that retries the moment it has read
        # the first answer must get the replay, not "still in progress" (a race seen under load).
        status, resp_headers, held = 500, {}, []

        async def capture(msg):
            nonlocal status
            if msg["type"] == "http.response.start":
                status = msg["status"]
                for k, v in msg.get("headers", []):
                    name = k.decode("latin-1").lower()
                    if name in REPLAY_HEADERS:
                        resp_headers[name] = v.decode("latin-1")
            held.append(msg)

        try:
            await self.app(scope, replay_receive, capture)
        except BaseException:
            await run_in_threadpool(release, cat, principal, key)
            raise
        if status >= 500:
            await run_in_threadpool(release, cat, principal, key)
        else:
            out = b"".join(m.get("body", b"") for m in held if m["type"] == "http.response.body")
            try:
                await run_in_threadpool(complete, cat, principal, key, status, out, resp_headers)
            except Exception:  # the request did run: answer it; a retry then runs it again, not "busy"
                log.exception("could not store the response for Idempotency-Key %r", key)
                with contextlib.suppress(Exception):
                    await run_in_threadpool(release, cat, principal, key)
        for msg in held:
            await send(msg)


async def _send_problem(send, status: int, detail: str, slug: str, path: str, extra_headers=()) -> None:
    body = json.dumps(problem_body(status, detail, slug=slug, instance=path)).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", PROBLEM_JSON.encode()), (b"content-length", str(len(body)).encode()),
                            *extra_headers]})
    await send({"type": "http.response.body", "body": body})
