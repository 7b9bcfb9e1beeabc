"""Bits shared by the routers: problem responses for the OpenAPI docs, limits, data roots, job responses."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict
from typing import Annotated

from fastapi import Path, Query, Response
from pydantic import BaseModel

from api import pagination
from api.problems import Problem as ProblemError
from api.schemas import Job, Problem
from jobs.eta import Schedule, schedule
from jobs.queue import IdempotencyConflict, JobRecord
from storage.catalogue import resolve_roots

MAX_ID = 2**63 - 1
PathId = Annotated[int, Path(ge=1, le=MAX_ID)]
Limit = Annotated[int, Query(ge=1, le=1000, description="Page size.")]
Token = Annotated[str | None, Query(max_length=2000, description="The previous page's next_page_token.")]


def problems(*codes: int) -> dict:
    desc = {400: "Bad request", 401: "Missing or invalid API key", 403: "The key's scope is too low",
            404: "Not found", 409: "Conflict (state, or an Idempotency-Key still in progress)",
            422: "Invalid request", 503: "Unavailable"}
    return {c: {"model": Problem, "description": desc.get(c, "Error"),
                "content": {"application/problem+json": {}}} for c in codes}


READ = problems(401, 403, 422)
WRITE = problems(401, 403, 404, 409, 422)


def keyset_page(resource: str, page_token: str | None, limit: int,
                fetch: Callable[..., list]) -> tuple[list, str | None]:
    """The page of ``fetch(limit=, after_id=)`` (a catalogue listing by id) after ``page_token``, and the
    next page's token (None at the end)."""
    rows = fetch(limit=limit + 1, after_id=pagination.decode(resource, page_token))
    return pagination.page(resource, rows, limit)


def job_schedule(st) -> Schedule:
    """The queue's standing now, with the embedded worker's threads per lane as its slots."""
    return schedule(st.queue, slots=st.worker.concurrency if st.worker is not None else 1)


def job_out(rec: JobRecord, sched: Schedule | None = None) -> Job:
    """The job resource; with ``sched`` also its lane, queue position and ETA."""
    d = rec.to_dict()
    extra = asdict(sched.of(rec)) if sched is not None else {}
    return Job(**{k: d[k] for k in Job.model_fields if k in d}, **extra)


def accepted(response: Response, rec: JobRecord) -> None:
    response.status_code = 202
    response.headers["Location"] = f"/v1/jobs/{rec.id}"


def data_roots(st, refused: str = "") -> list:
    """The server's data roots; a server without any refuses every request that names a path (403)."""
    roots = st.data_roots if st.data_roots is not None else resolve_roots(None)
    if not roots:
        raise ProblemError(403, f"this server has no data roots configured (CURATOR_DATA_ROOTS){refused}",
                           slug="no-data-roots")
    return list(roots)


def submit(st, who, kind: str, payload: BaseModel, idempotency_key: str | None) -> JobRecord:
    """Queue a ``kind`` job with ``payload`` (its payload model, stored as ``model_dump(mode="json")``)
    under the caller's namespaced idempotency key (a reused key with another payload: 422)."""
    from api.deps import job_key

    try:
        rec, _ = st.queue.submit(kind, payload.model_dump(mode="json"), idempotency_key=job_key(who, idempotency_key))
    except IdempotencyConflict:
        raise ProblemError(422, "Idempotency-Key reused with a different request", slug="idempotency-key-reused",
                           field="Idempotency-Key") from None
    return rec
