"""Checkpointed steps: which steps of a long task are finished, with their results, so that a rerun
after a crash or a cancel skips them and resumes at the first unfinished one.

The record is one JSON-able dict::

    {"steps": {name: {...result, "finished_at": iso}}, "partial": {name: value}, ...header fields}

``partial`` holds what an unfinished step must not redo when it is resumed (e.g. the id of the
scoring run it already created); finishing the step drops it. The record is persisted after every
change, either as a JSON file written atomically (:meth:`StepLog.in_file`, the importance-sampling
experiment's ``state.json``) or through a callback (a curation round's job checkpoint).
"""

from __future__ import annotations

import copy
import json
import subprocess
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from storage.errors import DataError
from storage.uri import atomic_write_json

Result = dict[str, Any]


_REPO = Path(__file__).resolve().parents[1]


def git_commit() -> str | None:
    """The short commit of the checkout this code runs from (None outside a git checkout)."""
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=_REPO, capture_output=True, text=True,
                           timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def utc_now() -> str:
    """The current UTC time, ISO 8601 to the second (the ``finished_at`` stamps)."""
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class StepLog:
    """Finished steps and their results; ``save(record)`` is called with a copy after every change."""

    def __init__(self, record: dict | None = None, save: Callable[[dict], None] | None = None):
        self.record: dict = record if record is not None else {}
        self.record.setdefault("steps", {})
        self._save = save

    @classmethod
    def in_file(cls, path: Path, header: dict | None = None, label: str = "step state") -> StepLog:
        """The log kept in the JSON file ``path``: read when it exists, else started with ``header``
        (fields stored beside ``steps``, e.g. a version and a configuration) and written at once.
        ``label`` names the file in errors."""
        path = Path(path)

        def save(record: dict) -> None:
            atomic_write_json(path, record)

        if path.exists():
            try:
                record = json.loads(path.read_text())
            except ValueError as e:
                raise DataError(path, f"{label} does not parse ({e}); remove it to start over") from None
            if not isinstance(record, dict) or not isinstance(record.get("steps", {}), dict):
                raise DataError(path, f"{label} is not a JSON object with a 'steps' object; remove it to start over")
            return cls(record, save)
        log = cls({**(header or {}), "steps": {}, "created_at": utc_now()}, save)
        log.save()
        return log

    def save(self) -> None:
        if self._save is not None:
            self._save(copy.deepcopy(self.record))

    # -- finished steps ------------------------------------------------------------------------
    @property
    def steps(self) -> dict[str, Result]:
        return self.record["steps"]

    def done(self, name: str) -> bool:
        return name in self.steps

    def result(self, name: str) -> Result:
        return self.steps[name]

    def finish(self, name: str, result: Result | None = None) -> Result:
        """Record ``name`` as finished with ``result`` (stamped ``finished_at``); drops its partial value."""
        self.steps[name] = {**(result or {}), "finished_at": utc_now()}
        self.record.get("partial", {}).pop(name, None)
        self.save()
        return self.steps[name]

    def run(self, name: str, compute: Callable[[], Result | None]) -> tuple[Result, bool]:
        """The result of ``name``: recorded, or computed now and recorded; and whether it ran now."""
        if self.done(name):
            return self.result(name), False
        return self.finish(name, compute()), True

    # -- unfinished steps ----------------------------------------------------------------------
    def partial(self, name: str) -> Any:
        """What an unfinished step ``name`` saved with :meth:`keep_partial` (None when nothing)."""
        return self.record.get("partial", {}).get(name)

    def keep_partial(self, name: str, value: Any) -> Any:
        self.record.setdefault("partial", {})[name] = value
        self.save()
        return value


__all__ = ["StepLog", "utc_now"]
