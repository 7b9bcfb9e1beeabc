"""Opaque keyset cursors for the catalogue listings (shards, models, runs, selections, jobs).

A token is the URL-safe base64 of ``{"v": 1, "r": <resource>, "k": <last id>}``. Listings are ordered by
id (jobs: newest first) and continue strictly after the last id seen, so rows inserted while a client
pages never shift a page: nothing is returned twice or skipped.
"""

from __future__ import annotations

import base64
import json

from api.problems import Problem

MAX_ID = 2**63 - 1


def encode(resource: str, last_id: int) -> str:
    raw = json.dumps({"v": 1, "r": resource, "k": int(last_id)}, separators=(",", ":")).encode()
    return base64.urlsafe_b64encode(raw).decode().rstrip("=")


def decode(resource: str, token: str | None) -> int | None:
    if token is None or token == "":
        return None
    try:
        d = json.loads(base64.urlsafe_b64decode(token + "=" * (-len(token) % 4)))
        k = d["k"]
        ok = d.get("v") == 1 and d.get("r") == resource and isinstance(k, int) and not isinstance(k, bool) \
            and 0 <= k <= MAX_ID
    except (ValueError, KeyError, TypeError, AttributeError):
        ok = False
    if not ok:
        raise Problem(422, f"not a valid page token for {resource}", slug="invalid-page-token", field="page_token")
    return k


def page(resource: str, rows: list, limit: int) -> tuple[list, str | None]:
    """``rows`` fetched with ``limit + 1``: (the page, the next token or None at the end)."""
    if len(rows) > limit:
        rows = rows[:limit]
        return rows, encode(resource, rows[-1].id)
    return rows, None
