"""Where curator keeps its state, from the environment (one place, so CLI, jobs and API agree).

- ``CURATOR_CATALOGUE``: SQLAlchemy URL of the catalogue (default ``sqlite:///./curator.db``)
- ``CURATOR_SCORES``: root directory of the score store (default ``./scores``; may be ``s3://bucket/prefix``)
- ``CURATOR_DATA_ROOTS``: ``:``-separated directories (or ``s3://`` prefixes) shards may be registered from
  (default: any)
- ``CURATOR_RUNS``: root of job working directories (default ``./runs``)
"""

from __future__ import annotations

import os
from pathlib import Path

DEFAULT_CATALOGUE = "sqlite:///./curator.db"


def catalogue_url(url: str | None = None) -> str:
    return url or os.environ.get("CURATOR_CATALOGUE") or DEFAULT_CATALOGUE


def scores_root(root: str | Path | None = None) -> Path:
    return Path(root or os.environ.get("CURATOR_SCORES") or "scores")


def data_roots(roots: list[str] | None = None) -> list[Path | str] | None:
    """Local roots as Paths, ``s3://bucket/prefix`` roots as URI strings (kept whole when splitting the env)."""
    from storage.uri import normalize, split_roots

    if roots:
        return [normalize(r) for r in roots]
    env = os.environ.get("CURATOR_DATA_ROOTS")
    return [normalize(r) for r in split_roots(env)] if env else None


def runs_root(root: str | Path | None = None) -> Path:
    """Where jobs keep their working directories (training runs, reports): ``$CURATOR_RUNS`` or ./runs."""
    return Path(root or os.environ.get("CURATOR_RUNS") or "runs")
