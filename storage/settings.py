"""curator's settings: one typed object, and the only code that reads ``CURATOR_*`` variables.

:class:`Settings` lists every setting as a field with its environment variable, default and meaning.
:meth:`Settings.from_env` reads them all; the CLI overlays its global flags (``--catalogue``,
``--scores``, ``--server``, ``--api-key``) with :meth:`Settings.replace`, and the composition root
(``curator/cli/wiring.py``) hands the values down as plain arguments: the API app factory takes a
``Settings``, the job queue and worker take ``lease_s``, the catalogue takes its URL and data roots.
``docs/configuration.md`` is generated from these fields (:func:`markdown_table`) and a test keeps
it in step.

Why this module lives in ``storage/``: storage is the bottom layer, the one every other layer may
import, and it needs the settings itself where no caller can pass them down — the S3 endpoint is
resolved inside every object-store access (:mod:`storage.uri`), and ``Catalogue()`` without a URL
or data roots falls back to :func:`env_setting` (documented library behaviour, used by scripts and
tests). Nothing else in ``storage/`` reads the environment for curator (``AWS_*`` stays the AWS
convention, read in :mod:`storage.uri`). An empty variable counts as unset.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import MISSING, dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from storage.errors import ValueRangeError

DEFAULT_CATALOGUE_URL = "sqlite:///./curator.db"
DEFAULT_LEASE_S = 30.0
DEFAULT_IDEMPOTENCY_STALE_S = 300.0
DEFAULT_MAX_BODY_BYTES = 1 << 20


def split_roots(value: str) -> list[str]:
    """Split an ``os.pathsep``-separated list of roots, keeping ``s3://`` / ``file://`` URIs whole."""
    if os.pathsep != ":":
        return [p for p in value.split(os.pathsep) if p]
    out: list[str] = []
    toks = value.split(":")
    i = 0
    while i < len(toks):
        t = toks[i]
        if t.lower() in ("s3", "file") and i + 1 < len(toks) and toks[i + 1].startswith("/"):
            out.append(f"{t}:{toks[i + 1]}")
            i += 2
            continue
        if t:
            out.append(t)
        i += 1
    return out


def _roots(value: str) -> tuple[str, ...]:
    return tuple(split_roots(value))


def _setting(env: str, meaning: str, parse: Callable[[str], Any] = str, type_name: str = "string",
             unset: str = "unset", note: str = "", **kw) -> Any:
    """A dataclass field that knows its environment variable and how to document itself: ``unset`` says
    what a ``None`` default means, ``note`` follows a default value in the table."""
    meta = {"env": env, "meaning": meaning, "parse": parse, "type": type_name, "unset": unset, "note": note}
    return field(metadata=meta, **kw)


@dataclass(frozen=True)
class Settings:
    """Every setting of curator (see the module docstring); build with :meth:`from_env`."""

    catalogue_url: str = _setting(
        "CURATOR_CATALOGUE", "SQLAlchemy URL of the catalogue, e.g. "
        "`postgresql+psycopg://user:pw@127.0.0.1:5432/curator` (PostgreSQL for several machines). CLI: `--catalogue`.", type_name="SQLAlchemy URL",
        default=DEFAULT_CATALOGUE_URL)
    scores_root: Path = _setting(
        "CURATOR_SCORES", "Root of the score store; may be `s3://bucket/prefix`. CLI: `--scores`.",
        parse=Path, type_name="path or s3:// URI", default=Path("scores"))
    data_roots: tuple[str, ...] | None = _setting(
        "CURATOR_DATA_ROOTS", "`:`-separated directories or `s3://` prefixes (e.g. `s3://lake/av2:/mnt/data`) "
        "that shard registration is confined to (`..` and symlinks resolved, `s3://` keys normalised first).",
        parse=_roots, type_name="list of paths / s3:// URIs", unset="unset (CLI: anywhere; API: refused)",
        default=None)
    runs_root: Path = _setting(
        "CURATOR_RUNS", "Root of the job working directories (`$CURATOR_RUNS/jobs/job-<id>/`), curation rounds "
        "and retention plans.", parse=Path, type_name="path", default=Path("runs"))
    job_lease_s: float = _setting(
        "CURATOR_JOB_LEASE_S", "Job lease in seconds: a running job's worker renews its heartbeat every "
        "lease/4 s, and a job whose heartbeat is older than the lease is re-queued.", parse=float,
        type_name="float (seconds)",
        default=DEFAULT_LEASE_S)
    idempotency_stale_s: float = _setting(
        "CURATOR_IDEMPOTENCY_STALE_S", "A POST with an `Idempotency-Key` still unanswered after this many "
        "seconds (its server died mid-request) is run again by the next retry with that key; until then a "
        "retry gets 409 and `Retry-After`.", parse=float, type_name="float (seconds)",
        default=DEFAULT_IDEMPOTENCY_STALE_S)
    archive_dir: Path | None = _setting(
        "CURATOR_ARCHIVE", "Where the server moves shards when a retention plan is applied through the API "
        "(never the caller's choice; see [SECURITY.md](../SECURITY.md)).", parse=Path, type_name="path",
        unset="`$CURATOR_RUNS/archive`", default=None)
    max_body_bytes: int = _setting(
        "CURATOR_MAX_BODY_BYTES", "Request bodies larger than this get a 413 before any handler reads them.",
        parse=int, type_name="int (bytes)", note="(1 MiB)", default=DEFAULT_MAX_BODY_BYTES)
    server_url: str | None = _setting(
        "CURATOR_SERVER", "Base URL of a `curator serve` (`http://host:8000`): the CLI's shards, score, "
        "select, train and jobs commands then go over HTTP. CLI: `--server`.", type_name="URL",
        default=None)
    api_key: str | None = _setting(
        "CURATOR_API_KEY", "API key the CLI and `curator.client` send as `Authorization: Bearer`. "
        "CLI: `--api-key`.",
        default=None)
    s3_endpoint: str | None = _setting(
        "CURATOR_S3_ENDPOINT", "Endpoint of an S3-compatible server (MinIO, Ceph, moto), e.g. "
        "`http://10.0.0.5:9000`; takes precedence over `AWS_ENDPOINT_URL_S3` and `AWS_ENDPOINT_URL`.",
        type_name="URL", default=None)
    # not a setting: the names of the fields that were given (environment or flag), not defaulted;
    # the experiment keeps its stores inside --out unless a catalogue / score store was named
    explicit: frozenset[str] = field(default=frozenset(), repr=False, compare=False)

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> "Settings":
        """Every setting from ``environ`` (default ``os.environ``); unset or empty ones keep their default."""
        given = {f.name: v for f in setting_fields() if (v := env_setting(f.name, environ)) is not None}
        return cls(**given, explicit=frozenset(given))

    def replace(self, **changes: Any) -> "Settings":
        """A copy with ``changes`` applied; ``None`` values are ignored (a flag that was not given)."""
        given = {k: v for k, v in changes.items() if v is not None}
        return replace(self, **given, explicit=self.explicit | frozenset(given))

    @property
    def archive_path(self) -> Path:
        """:attr:`archive_dir`, or its default under the runs root."""
        return self.archive_dir if self.archive_dir is not None else Path(self.runs_root) / "archive"

    def given(self, name: str) -> Any:
        """The field's value if it was given (environment or flag), else None."""
        return getattr(self, name) if name in self.explicit else None


def setting_fields() -> list:
    """The dataclass fields of :class:`Settings` that are settings (each has an environment variable)."""
    return [f for f in fields(Settings) if "env" in f.metadata]


def env_setting(name: str, environ: Mapping[str, str] | None = None) -> Any:
    """One setting parsed from ``environ`` (default ``os.environ``), or None when unset or empty."""
    f = next((f for f in setting_fields() if f.name == name), None)
    if f is None:
        raise KeyError(f"no setting {name!r}")
    raw = (os.environ if environ is None else environ).get(f.metadata["env"])
    if not raw:
        return None
    try:
        return f.metadata["parse"](raw)
    except ValueError:
        raise ValueRangeError(None, f"{raw!r} is not a {f.metadata['type']}", f.metadata["env"]) from None


def _default_text(f) -> str:
    value = f.default if f.default is not MISSING else f.default_factory()
    if value is None:
        return f.metadata["unset"]
    if isinstance(value, float):
        value = f"{value:g}"
    elif isinstance(value, Path) and not value.is_absolute():
        value = f"./{value}"
    return f"`{value}` {f.metadata['note']}".rstrip()


def markdown_table() -> str:
    """The table of every setting in ``docs/configuration.md`` (variable, type, default, meaning)."""
    lines = ["| Variable | Type | Default | Meaning |", "|---|---|---|---|"]
    for f in setting_fields():
        m = f.metadata
        lines.append(f"| `{m['env']}` | {m['type']} | {_default_text(f)} | {m['meaning']} |")
    return "\n".join(lines) + "\n"
