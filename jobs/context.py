"""What a job handler sees of the queue (:class:`JobContext`) and what a handler is (:class:`Handler`).

The worker (:mod:`jobs.worker`) builds one context per attempt and the handlers (:mod:`jobs.handlers`)
use it; both import this module and neither imports the other's internals. A handler reports
progress and log lines through the context and checks for cancellation at batch/epoch boundaries;
the worker asks it to stop with :meth:`JobContext.request_cancel`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

from jobs.queue import JobQueue, JobRecord
from storage.catalogue import Catalogue, safe_url
from storage.errors import Cancelled

log = logging.getLogger("curator.jobs")


def server_locations(catalogue_url: str | None, **roots: Path | str | None) -> list[tuple[str, str]]:
    """``(text, placeholder)`` pairs of this server's configuration that clients must not see: the
    catalogue URL (as given and as messages render it) and the named roots (``scores=...`` ->
    ``<scores>``), longest first so a root inside another is replaced whole."""
    pairs: list[tuple[str, str]] = []
    if catalogue_url:
        pairs += [(catalogue_url, "<catalogue>"), (safe_url(catalogue_url), "<catalogue>")]
    for name, root in roots.items():
        if root:
            pairs += [(str(root), f"<{name}>"), (str(Path(root).resolve()), f"<{name}>")]
    return sorted({p for p in pairs if len(p[0]) > 1}, key=lambda p: -len(p[0]))


def redact(text: str, locations: list[tuple[str, str]]) -> str:
    """``text`` with every server location replaced by its placeholder."""
    for raw, placeholder in locations:
        text = text.replace(raw, placeholder)
    return text


@dataclass
class JobContext:
    """One attempt of one job: progress, log lines, cancellation, its checkpoint and work directory."""

    queue: JobQueue
    job: JobRecord
    worker_id: str
    catalogue: Catalogue
    scores_root: Path
    runs_root: Path
    _cancel: threading.Event = field(default_factory=threading.Event)
    _lock: threading.Lock = field(default_factory=threading.Lock)
    _pending_log: list[str] = field(default_factory=list)

    @property
    def job_id(self) -> int:
        return self.job.id

    @property
    def checkpoint(self) -> dict:
        return dict(self.job.checkpoint or {})

    @property
    def work_dir(self) -> Path:
        """This job's own directory (stable across attempts, so a re-queued job resumes there)."""
        d = self.runs_root / "jobs" / f"job-{self.job.id}"
        d.mkdir(parents=True, exist_ok=True)
        return d

    # -- handler side ------------------------------------------------------------------------------
    def log(self, line: str) -> None:
        """Queue a log line for the job's log tail (written with the next heartbeat)."""
        with self._lock:
            self._pending_log.append(line.rstrip("\n") + "\n")
        log.info("job %s: %s", self.job.id, line)

    def progress(self, fraction: float | None, message: str | None = None, checkpoint: dict | None = None) -> None:
        """Record progress (0..1; None keeps it) and, optionally, resume state; notes a requested cancel."""
        if checkpoint:
            self.job = JobRecord(**{**self.job.to_dict(), "checkpoint": {**self.checkpoint, **checkpoint}})
        if self.queue.heartbeat(self.job.id, self.worker_id, fraction, message, self.take_log(), checkpoint):
            self.request_cancel()

    def should_cancel(self) -> bool:
        return self._cancel.is_set()

    def check_cancel(self) -> None:
        """Raise :class:`Cancelled` when a cancel was requested."""
        if self._cancel.is_set():
            raise Cancelled(f"job {self.job.id} cancelled")

    # -- worker side -------------------------------------------------------------------------------
    def request_cancel(self) -> None:
        """Ask the handler to stop at its next boundary (a user cancel, a lost lease or a shutdown)."""
        self._cancel.set()

    def take_log(self) -> str | None:
        """The log lines written since the last call (None when there are none)."""
        with self._lock:
            text, self._pending_log = "".join(self._pending_log), []
        return text or None


class Handler(Protocol):
    """Runs one job kind: reads ``ctx.job.payload`` (through its payload model), returns the JSON result."""

    def __call__(self, ctx: JobContext) -> dict: ...
