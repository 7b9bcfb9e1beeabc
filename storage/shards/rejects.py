"""What an ingest left out or repaired, written next to the shards it produced.

An ingest in quarantine mode (the default) never loses a corpus to one bad scenario: a scenario
whose files cannot be used is skipped and recorded as a :class:`Reject` (file, scenario, track,
field, reason) in ``rejects.jsonl``; a track whose ``object_type`` flickers between frames is
resolved to its majority type and recorded as a :class:`Repair` in ``repairs.jsonl``. An
:class:`IngestLog` collects both while the readers stream, and its :meth:`IngestLog.summary` goes
into the corpus manifest and the ingest summary. ``--strict`` ingests pass no log, and every
problem raises as before.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

from storage import errors as _errors
from storage import uri as _uri
from storage.errors import CorruptFileError, DataError

REJECTS_NAME = "rejects.jsonl"
REPAIRS_NAME = "repairs.jsonl"


@dataclass(frozen=True)
class Reject:
    """One scenario (or source file) left out of a corpus, and why."""

    file: str | None
    reason: str
    error: str  # the DataError class name: SchemaError, CorruptFileError, ...
    field: str | None = None
    track: str | None = None
    scenario: str | None = None

    @staticmethod
    def of(err: DataError, scenario: str | None = None) -> "Reject":
        return Reject(err.path, err.problem, type(err).__name__, err.field, getattr(err, "track", None), scenario)

    def to_error(self) -> DataError:
        """The error this reject stands for (``--strict`` raises it)."""
        cls = getattr(_errors, self.error, DataError)
        if not (isinstance(cls, type) and issubclass(cls, DataError)):
            cls = DataError
        err = cls(self.file, self.reason, self.field)
        err.track = self.track
        return err


@dataclass(frozen=True)
class Repair:
    """A track whose ``object_type`` changed between frames, set to its most frequent type."""

    file: str
    scenario: str
    track: str
    chosen: str
    counts: dict[str, int]  # rows per object_type seen on the track


@dataclass
class IngestLog:
    """Rejects and repairs collected while an ingest streams (picklable: pool workers return one)."""

    rejects: list[Reject] = field(default_factory=list)
    repairs: list[Repair] = field(default_factory=list)

    def reject(self, err: DataError, scenario: str | None = None) -> None:
        self.rejects.append(Reject.of(err, scenario))

    def merge(self, other: "IngestLog") -> None:
        self.rejects.extend(other.rejects)
        self.repairs.extend(other.repairs)

    def summary(self) -> dict:
        return {"rejects": len(self.rejects), "flicker_repairs": len(self.repairs),
                "repaired_scenarios": len({(r.file, r.scenario) for r in self.repairs})}

    def write(self, corpus_dir: Path | str) -> None:
        """``rejects.jsonl`` and ``repairs.jsonl`` (one JSON object a line; empty files when none),
        each replaced atomically."""
        for name, rows in ((REJECTS_NAME, self.rejects), (REPAIRS_NAME, self.repairs)):
            text = "".join(json.dumps(asdict(r), sort_keys=True) + "\n" for r in rows)
            _uri.atomic_write_bytes(_uri.join(corpus_dir, name), text.encode())


def read_jsonl(path: Path | str) -> list[dict]:
    """The records of a ``rejects.jsonl`` / ``repairs.jsonl`` file ([] when it does not exist)."""
    if not _uri.exists(path):
        return []
    out = []
    for i, line in enumerate(_uri.read_bytes(path).decode().splitlines(), 1):
        if line.strip():
            try:
                out.append(json.loads(line))
            except ValueError as e:
                raise CorruptFileError(path, f"line {i} is not JSON ({e})") from None
    return out


__all__ = ["REJECTS_NAME", "REPAIRS_NAME", "IngestLog", "Reject", "Repair", "read_jsonl"]
