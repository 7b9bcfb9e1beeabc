"""``application/problem+json`` (RFC 9457) for every error the API returns.

A problem body is ``{"type", "title", "status", "detail", "instance"}`` plus, where known, ``field``
(the offending input) and ``errors`` (request validation). The error tree of :mod:`storage.errors`
maps by class (the most specific class wins), here and nowhere else: see :data:`HTTP_STATUS`.

Unexpected exceptions become a 500 whose body names only a request id (the traceback goes to the
server log, never to the client). No detail names the server's configuration: the catalogue URL and
the score / runs / archive roots are replaced by placeholders (``<catalogue>``, ``<scores>``, ...), and an
error about the catalogue itself shows only its problem (see :func:`public_detail`).
"""

from __future__ import annotations

import logging
import uuid
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from jobs.context import redact
from storage.errors import (
    Cancelled,
    ConflictError,
    CuratorError,
    InputError,
    InvalidStateError,
    LeaseLost,
    NotFoundError,
)

log = logging.getLogger("curator.api")

PROBLEM_JSON = "application/problem+json"
TYPE_BASE = "https://curator.dev/problems/"

_SLUGS = {
    400: "bad-request", 401: "unauthorized", 403: "forbidden", 404: "not-found", 405: "method-not-allowed",
    406: "not-acceptable", 409: "conflict", 413: "payload-too-large", 415: "unsupported-media-type",
    422: "invalid-request", 429: "too-many-requests", 500: "internal-error", 503: "unavailable",
}
_TITLES = {
    400: "Bad request", 401: "Unauthorized", 403: "Forbidden", 404: "Not found", 405: "Method not allowed",
    406: "Not acceptable", 409: "Conflict", 413: "Payload too large", 415: "Unsupported media type",
    422: "Unprocessable content", 429: "Too many requests", 500: "Internal server error", 503: "Service unavailable",
}


class Problem(Exception):
    """Raise anywhere in a request to answer with a problem document."""

    def __init__(self, status: int, detail: str | None = None, title: str | None = None, slug: str | None = None,
                 headers: dict[str, str] | None = None, **extra: Any):
        super().__init__(detail or title or str(status))
        self.status, self.detail = int(status), detail
        self.title = title or _TITLES.get(self.status, "Error")
        self.slug = slug or _SLUGS.get(self.status, "error")
        self.headers = headers or {}
        self.extra = extra


def problem_body(status: int, detail: str | None = None, title: str | None = None, slug: str | None = None,
                 instance: str | None = None, **extra: Any) -> dict:
    body: dict[str, Any] = {"type": TYPE_BASE + (slug or _SLUGS.get(status, "error")),
                            "title": title or _TITLES.get(status, "Error"), "status": int(status)}
    if detail is not None:
        body["detail"] = detail
    if instance is not None:
        body["instance"] = instance
    body.update({k: v for k, v in extra.items() if v is not None})
    return body


def problem_response(status: int, detail: str | None = None, title: str | None = None, slug: str | None = None,
                     instance: str | None = None, headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    return JSONResponse(problem_body(status, detail, title, slug, instance, **extra), status_code=status,
                        media_type=PROBLEM_JSON, headers=headers)


HTTP_STATUS: dict[type[CuratorError], int] = {
    InputError: 422,  # SchemaError, ValueRangeError, CorruptFileError, EmptyInputError, DataError ...
    NotFoundError: 404,
    ConflictError: 409,  # IdempotencyConflict too
    InvalidStateError: 409,
    LeaseLost: 409,  # another worker holds the job
    Cancelled: 409,
}


def status_of(err: CuratorError) -> int:
    """The HTTP status of ``err``: that of its most specific class in :data:`HTTP_STATUS` (else 500)."""
    return next((HTTP_STATUS[c] for c in type(err).__mro__ if c in HTTP_STATUS), 500)


def _slug_of(err: CuratorError) -> str:
    return {404: "not-found", 409: "conflict"}.get(status_of(err), "invalid-request")


def _clean_errors(errors: list[dict]) -> list[dict]:
    """Validation errors without pydantic's ``ctx`` / ``input`` (not always JSON-able; may echo secrets)."""
    out = []
    for e in errors:
        out.append({"loc": [x if isinstance(x, (str, int)) else str(x) for x in e.get("loc", ())],
                    "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))})
    return out


def _hidden(request: Request) -> list[tuple[str, str]]:
    return getattr(getattr(request.app.state, "curator", None), "hidden", None) or []


def public_detail(request: Request, exc: Exception) -> str:
    """``str(exc)`` as a client may see it: an :class:`InputError` located in the server's own
    configuration (the catalogue, a score or runs root) shows only its problem; every configured
    location left in the text is replaced by its placeholder."""
    hidden = _hidden(request)
    text = str(exc)
    path = getattr(exc, "path", None)
    if isinstance(exc, InputError) and path and (path.startswith("catalogue") or redact(path, hidden) != path):
        text = exc.problem
    return redact(text, hidden)


def install(app: FastAPI) -> None:
    """Register the exception handlers on ``app``."""

    @app.exception_handler(Problem)
    async def _problem(request: Request, exc: Problem):
        detail = None if exc.detail is None else redact(exc.detail, _hidden(request))
        return problem_response(exc.status, detail, exc.title, exc.slug, request.url.path, exc.headers,
                                **exc.extra)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException):
        detail = exc.detail if isinstance(exc.detail, str) else None
        if detail == _TITLES.get(exc.status_code) or detail in ("Not Found", "Method Not Allowed"):
            detail = None
        return problem_response(exc.status_code, detail, instance=request.url.path,
                                headers=dict(exc.headers or {}))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError):
        errors = _clean_errors(list(exc.errors()))
        first = errors[0] if errors else None
        detail = (f"{'.'.join(map(str, first['loc']))}: {first['msg']}" if first else "invalid request")
        return problem_response(422, detail, "Request validation failed", "validation-error", request.url.path,
                                errors=errors)

    async def _curator_error(request: Request, exc: CuratorError):
        return problem_response(status_of(exc), public_detail(request, exc), slug=_slug_of(exc),
                                instance=request.url.path,
                                field=getattr(exc, "field", None))

    for cls in HTTP_STATUS:
        app.add_exception_handler(cls, _curator_error)

    @app.exception_handler(Exception)
    async def _crash(request: Request, exc: Exception):
        rid = uuid.uuid4().hex[:12]
        log.error("unhandled error %s on %s %s", rid, request.method, request.url.path, exc_info=exc)
        return problem_response(500, f"internal error (request id {rid}); the server log has the details",
                                instance=request.url.path, request_id=rid)
