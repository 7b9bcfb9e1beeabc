"""Request size limit: bodies over ``max_bytes`` (``Settings.max_body_bytes``, default 1 MiB; every
request body of this API is a small JSON document) are refused with a 413 problem before any handler
buffers them — by ``Content-Length`` up front, or while a chunked body streams in."""

from __future__ import annotations

from api.idempotency import _send_problem
from curator.settings import DEFAULT_MAX_BODY_BYTES

DEFAULT_MAX_BODY = DEFAULT_MAX_BODY_BYTES


class BodyLimitMiddleware:
    def __init__(self, app, max_bytes: int | None = None):
        self.app = app
        self.max_bytes = DEFAULT_MAX_BODY if max_bytes is None else int(max_bytes)  # Settings.max_body_bytes

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        for k, v in scope.get("headers", ()):
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    return await _send_problem(send, 400, "Content-Length is not a number", "bad-request", path)
                if n > self.max_bytes:
                    return await _send_problem(send, 413, f"request body of {n} bytes is over the limit of "
                                                          f"{self.max_bytes}", "payload-too-large", path)
        seen, too_large, started = 0, False, False

        async def limited_receive():
            # over the limit: the app sees a disconnect (not an exception, which FastAPI would turn into
            # a 400 "error parsing the body") and this middleware answers 413 instead of it
            nonlocal seen, too_large
            if too_large:
                return {"type": "http.disconnect"}
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > self.max_bytes:
                    too_large = True
                    return {"type": "http.disconnect"}
            return msg

        async def guarded_send(msg):
            nonlocal started
            if too_large:
                return  # the 413 below replaces whatever the app makes of the cut-off body
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not too_large:
                raise
        if too_large and not started:
            await _send_problem(send, 413, f"request body is over the limit of {self.max_bytes} bytes",
                                "payload-too-large", path)
