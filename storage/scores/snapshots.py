"""Snapshots: the score files of one run at one moment.

Score files are immutable, so the list of a run's files (with their sizes) pins the data a query
sees; :attr:`Snapshot.digest` changes when a file is added. A pagination cursor stays valid while
new files arrive.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

from storage import uri as _uri
from storage.errors import NotFoundError
from storage.scores.files import RUN_DIR_NAME, SCORE_FILE_NAME
from storage.scores.schema import check_id


@dataclass(frozen=True)
class Snapshot:
    """The score files of one run at one moment (files are immutable, so this pins the data)."""

    run_id: int
    files: tuple[str, ...]
    shard_ids: tuple[int, ...]
    digest: str  # sha256 over "name size" lines: changes when a file is added

    def to_dict(self) -> dict:
        return {"run_id": self.run_id, "files": len(self.files), "digest": self.digest}


def list_runs(root: Path | _uri.RemotePath) -> list[int]:
    """The run ids that have a ``run=<id>`` directory under ``root``."""
    if isinstance(root, str):  # a RemotePath
        return sorted(int(m.group(1)) for name, _, is_file in _uri.list_dir(root)
                      if not is_file and (m := RUN_DIR_NAME.match(name)))
    if not root.is_dir():
        return []
    return sorted(int(m.group(1)) for p in root.iterdir() if (m := RUN_DIR_NAME.match(p.name)) and p.is_dir())


def _digest(names_and_sizes) -> str:
    h = hashlib.sha256()
    for name, size in names_and_sizes:
        h.update(f"{name} {size}\n".encode())
    return h.hexdigest()


def _remote_snapshot(root: _uri.RemotePath, run_id: int) -> Snapshot:
    d = root / f"run={run_id}"
    found = sorted((int(m.group(1)), name, size) for name, size, is_file in _uri.list_dir(d)
                   if is_file and (m := SCORE_FILE_NAME.match(name)))
    if not found:
        raise NotFoundError(d, f"scoring run {run_id} has no score files under {root}")
    return Snapshot(run_id, tuple(str(d / name) for _, name, _ in found), tuple(i for i, _, _ in found),
                    _digest((name, size) for _, name, size in found))


def take_snapshot(root: Path | _uri.RemotePath, run_id: int) -> Snapshot:
    """The score files of run ``run_id`` under ``root`` now, in shard order; NotFoundError when none."""
    run_id = check_id(run_id, "run_id")
    if isinstance(root, str):  # a RemotePath
        return _remote_snapshot(root, run_id)
    d = root / f"run={run_id}"
    if not d.is_dir():
        raise NotFoundError(d, f"scoring run {run_id} has no score files under {root}")
    found = []
    for p in d.iterdir():
        m = SCORE_FILE_NAME.match(p.name)
        if m and p.is_file():
            found.append((int(m.group(1)), p))
    if not found:
        raise NotFoundError(d, f"scoring run {run_id} has no score files")
    found.sort()
    return Snapshot(run_id, tuple(str(p) for _, p in found), tuple(i for i, _ in found),
                    _digest((p.name, p.stat().st_size) for _, p in found))
