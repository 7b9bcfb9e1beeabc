"""Where derived results of a run live: ``<scores root>/run=<id>/derived/<name>-<snapshot digest>.<ext>``
(beside the score files; a new score file changes the digest, so a stale result is never read), and
writing them atomically (a temp name renamed into place)."""

from __future__ import annotations

import os
import re
import uuid
from collections.abc import Callable
from pathlib import Path

from storage import uri as _uri
from storage.scores import Snapshot

SAFE = re.compile(r"^[A-Za-z0-9_.\-]{1,120}$")


def derived_path(scores_root: str | Path, snap: Snapshot, name: str, ext: str) -> Path | None:
    """The cache file for ``name`` of this snapshot, or None under a remote (``s3://``) root (not cached)."""
    if _uri.is_remote(scores_root):
        return None
    if not SAFE.match(name) or not SAFE.match(ext):
        raise ValueError(f"unsafe derived name {name!r}.{ext!r}")
    return Path(scores_root) / f"run={snap.run_id}" / "derived" / f"{name}-{snap.digest[:16]}.{ext}"


def write_atomic(path: Path, write: Callable[[Path], None]) -> Path:
    """``write(tmp)`` then rename ``tmp`` to ``path`` (readers see the whole file or none)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp"
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path
