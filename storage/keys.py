"""API keys: created once (the secret is shown only then), stored as SHA-256 digests.

A key looks like ``cur_<prefix>_<secret>``: ``prefix`` (8 url-safe characters) is stored in clear so
people can tell keys apart in listings; the whole key is stored only as its SHA-256. Keys are 256-bit
random tokens, so a fast unsalted digest is enough (a slow KDF protects *guessable* passwords; nothing
here is guessable), and lookup is one indexed equality.

Scopes are ordered: ``read`` < ``write`` < ``admin``; a key satisfies every scope up to its own.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta, timezone

import sqlalchemy as sa

from storage.catalogue import ApiKeyORM, Catalogue, iso_utc
from storage.errors import NotFoundError, ValueRangeError

SCOPES = ("read", "write", "admin")
KEY_PREFIX = "cur_"
_TOUCH_EVERY = timedelta(seconds=60)  # last_used_at is advisory: write it at most once a minute per key


@dataclass(frozen=True)
class ApiKeyRecord:
    id: int
    name: str
    scope: str
    prefix: str
    created_at: str
    revoked_at: str | None
    last_used_at: str | None

    def to_dict(self) -> dict:
        return asdict(self)

    def allows(self, needed: str) -> bool:
        return scope_allows(self.scope, needed)

    @staticmethod
    def of(r: ApiKeyORM) -> "ApiKeyRecord":
        return ApiKeyRecord(r.id, r.name, r.scope, r.prefix, iso_utc(r.created_at), iso_utc(r.revoked_at),
                            iso_utc(r.last_used_at))


def scope_allows(have: str, needed: str) -> bool:
    return SCOPES.index(have) >= SCOPES.index(needed)


def digest(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def create_key(cat: Catalogue, scope: str, name: str = "") -> tuple[ApiKeyRecord, str]:
    """A new key with ``scope``; returns (record, the plaintext key — shown once, never stored)."""
    if scope not in SCOPES:
        raise ValueRangeError(None, f"unknown scope {scope!r} (one of {', '.join(SCOPES)})", "scope")
    if len(name) > 255:
        raise ValueRangeError(None, "key name longer than 255 characters", "name")
    prefix = secrets.token_urlsafe(6)[:8].replace("_", "x")
    key = f"{KEY_PREFIX}{prefix}_{secrets.token_urlsafe(32)}"

    def fn(s) -> ApiKeyRecord:
        row = ApiKeyORM(key_hash=digest(key), name=name, scope=scope, prefix=prefix,
                        created_at=datetime.now(timezone.utc))
        s.add(row)
        s.flush()
        return ApiKeyRecord.of(row)

    return cat.transaction(fn), key


def verify_key(cat: Catalogue, key: str | None) -> ApiKeyRecord | None:
    """The live (not revoked) key record for ``key``, or None. Constant-time digest comparison."""
    if not key or not key.startswith(KEY_PREFIX) or len(key) > 200:
        return None
    d = digest(key)

    def fn(s) -> ApiKeyRecord | None:
        row = s.scalar(sa.select(ApiKeyORM).where(ApiKeyORM.key_hash == d))
        if row is None or row.revoked_at is not None or not hmac.compare_digest(row.key_hash, d):
            return None
        return ApiKeyRecord.of(row)

    rec = cat.transaction(fn, readonly=True)
    if rec is not None:
        _touch(cat, rec)
    return rec


def _touch(cat: Catalogue, rec: ApiKeyRecord) -> None:
    now = datetime.now(timezone.utc)
    if rec.last_used_at is not None and now - datetime.fromisoformat(rec.last_used_at) < _TOUCH_EVERY:
        return

    def fn(s) -> None:
        s.execute(sa.update(ApiKeyORM).where(ApiKeyORM.id == rec.id).values(last_used_at=now))

    try:
        cat.transaction(fn, retries=1)
    except sa.exc.OperationalError:  # advisory only: a busy database must not fail the request
        pass


def list_keys(cat: Catalogue, include_revoked: bool = False) -> list[ApiKeyRecord]:
    def fn(s) -> list[ApiKeyRecord]:
        q = sa.select(ApiKeyORM).order_by(ApiKeyORM.id)
        if not include_revoked:
            q = q.where(ApiKeyORM.revoked_at.is_(None))
        return [ApiKeyRecord.of(r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def revoke_key(cat: Catalogue, key_id: int) -> ApiKeyRecord:
    def fn(s) -> ApiKeyRecord:
        row = s.get(ApiKeyORM, key_id)
        if row is None:
            raise NotFoundError(f"api key {key_id}", "no such API key", "id")
        if row.revoked_at is None:
            row.revoked_at = datetime.now(timezone.utc)
        return ApiKeyRecord.of(row)

    return cat.transaction(fn)
