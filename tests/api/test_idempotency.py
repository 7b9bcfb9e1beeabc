"""The Idempotency-Key middleware at the ASGI level, over a real SQLite catalogue: when the stored
response is written relative to what the client sees (a race the loaded test box exposed: a retry sent
the moment the first answer arrived got 409 "still in progress" instead of the replay)."""
import asyncio
from types import SimpleNamespace

import pytest
import sqlalchemy as sa

import api.idempotency as idem
from storage.catalogue import Catalogue
from storage.keys import create_key, verify_key

BODY = b'{"run_id": 1, "strategy": "random", "budget": 3}'


async def _endpoint(scope, receive, send):
    await receive()
    await send({"type": "http.response.start", "status": 201,
                "headers": [(b"content-type", b"application/json"), (b"location", b"/v1/selections/1")]})
    await send({"type": "http.response.body", "body": b'{"id": 1,', "more_body": True})
    await send({"type": "http.response.body", "body": b' "n": 3}'})


def _call(cat: Catalogue, token: str, key: str, on_send) -> None:
    scope = {"type": "http", "method": "POST", "path": "/v1/selections", "query_string": b"",
             "headers": [(b"idempotency-key", key.encode()), (b"authorization", f"Bearer {token}".encode())],
             "app": SimpleNamespace(state=SimpleNamespace(curator=SimpleNamespace(catalogue=cat)))}

    async def receive():
        return {"type": "http.request", "body": BODY, "more_body": False}

    async def send(msg):
        on_send(msg)

    asyncio.run(idem.IdempotencyMiddleware(_endpoint)(scope, receive, send))


@pytest.fixture
def cat_and_token(tmp_path):
    with Catalogue(f"sqlite:///{tmp_path / 'catalogue.db'}") as cat:
        _, token = create_key(cat, "write")
        yield cat, token


def test_a_retry_at_the_first_byte_of_the_answer_already_gets_the_replay(cat_and_token):
    cat, token = cat_and_token
    principal = str(verify_key(cat, token).id)
    digest = idem.request_digest("POST", "/v1/selections", b"", BODY)
    seen = []

    def on_send(msg):  # what a retry sent at this instant would get
        seen.append((msg["type"], idem.claim(cat, principal, "k-1", "POST", "/v1/selections", digest, 300.0)))

    _call(cat, token, "k-1", on_send)
    assert [t for t, _ in seen] == ["http.response.start", "http.response.body", "http.response.body"]
    for _, (outcome, stored) in seen:
        assert outcome == "replay"
        assert stored["status"] == 201 and stored["body"] == b'{"id": 1, "n": 3}'
        assert stored["headers"] == {"content-type": "application/json", "location": "/v1/selections/1"}


def test_when_the_answer_cannot_be_stored_the_client_still_gets_it_and_a_retry_runs_again(
        cat_and_token, monkeypatch):
    cat, token = cat_and_token

    def broken_store(*args, **kwargs):
        raise OSError("disk full")

    monkeypatch.setattr(idem, "complete", broken_store)
    got = []
    _call(cat, token, "k-2", got.append)
    assert got[0]["status"] == 201 and b"".join(m.get("body", b"") for m in got[1:]) == b'{"id": 1, "n": 3}'
    principal = str(verify_key(cat, token).id)
    digest = idem.request_digest("POST", "/v1/selections", b"", BODY)
    # the claim was released: the same key is new again, not "still in progress" for five minutes
    assert idem.claim(cat, principal, "k-2", "POST", "/v1/selections", digest, 300.0)[0] == "new"


def test_a_claim_is_busy_until_stale_s_then_taken_over(cat_and_token):
    from datetime import datetime, timedelta, timezone

    from storage.catalogue import IdempotencyORM

    cat, token = cat_and_token
    principal = str(verify_key(cat, token).id)
    digest = idem.request_digest("POST", "/v1/selections", b"", BODY)
    assert idem.claim(cat, principal, "k-3", "POST", "/v1/selections", digest, 20.0)[0] == "new"
    assert idem.claim(cat, principal, "k-3", "POST", "/v1/selections", digest, 20.0)[0] == "busy"

    def age(s):  # the first request's server died 21 s ago, mid-request
        row = s.scalar(sa.select(IdempotencyORM).where(IdempotencyORM.principal == principal,
                                                        IdempotencyORM.key == "k-3"))
        row.created_at = datetime.now(timezone.utc) - timedelta(seconds=21)

    cat.transaction(age)
    assert idem.claim(cat, principal, "k-3", "POST", "/v1/selections", digest, 300.0)[0] == "busy"
    assert idem.claim(cat, principal, "k-3", "POST", "/v1/selections", digest, 20.0)[0] == "new"
