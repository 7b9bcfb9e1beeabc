"""The job worker: claims jobs from the catalogue queue and runs their handlers.

``Worker(...).start()`` runs ``concurrency`` threads per lane (:data:`jobs.queue.LANES`) in this
process (what ``curator serve`` embeds); ``curator worker`` runs the same class in the foreground of its
own process. A lane's threads claim only its kinds, so with the default (one thread per lane) a
scoring job starts at once even while a long training runs, and trainings run one at a time (one
saturates a 2-core box). Threads are enough: the heavy lifting is torch / Arrow / DuckDB, which
release the GIL. Run more ``curator worker`` processes to scale out: leases keep every job on one
worker at a time, whatever the number of processes and threads.

Each running job has a heartbeat thread renewing its lease every ``lease_s / 4`` seconds, so a long
epoch never looks like a dead worker; a handler reports progress and checks for cancellation through
its :class:`jobs.context.JobContext` at batch/epoch boundaries.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from pathlib import Path

from jobs.context import Handler, JobContext, redact, server_locations
from jobs.handlers import HANDLERS
from jobs.queue import DEFAULT_LEASE_S, LANES, JobQueue, JobRecord
from storage.catalogue import Catalogue
from storage.errors import Cancelled, CuratorError, LeaseLost

log = logging.getLogger("curator.jobs")

__all__ = ["Worker", "JobContext", "Handler"]  # JobContext's old home: `from jobs.worker import JobContext`


class Worker:
    """Polls the queue and runs jobs in ``concurrency`` threads per lane until :meth:`stop` (``lanes``:
    lane name -> kinds, default :data:`jobs.queue.LANES`; kinds without a handler are left alone)."""

    def __init__(self, catalogue: Catalogue, scores_root: Path, runs_root: Path, concurrency: int = 1,
                 poll_s: float = 0.5, lease_s: float = DEFAULT_LEASE_S, worker_id: str | None = None,
                 handlers: dict[str, Handler] | None = None, lanes: dict[str, tuple[str, ...]] | None = None):
        self.cat = catalogue
        self.queue = JobQueue(catalogue, lease_s)
        self.scores_root, self.runs_root = Path(scores_root), Path(runs_root)
        self.concurrency, self.poll_s, self.lease_s = int(concurrency), float(poll_s), float(lease_s)
        self.id = worker_id or f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self.handlers = dict(handlers or HANDLERS)
        self.lanes = {name: [k for k in kinds if k in self.handlers] for name, kinds in (lanes or LANES).items()}
        self.lanes = {name: kinds for name, kinds in self.lanes.items() if kinds}
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._running: dict[int, JobContext] = {}
        self._lock = threading.Lock()
        self._hidden = server_locations(catalogue.url, scores=self.scores_root, runs=self.runs_root)

    # -- lifecycle -------------------------------------------------------------------------------
    def start(self) -> "Worker":
        self.queue.requeue_expired()
        for lane, kinds in self.lanes.items():
            for i in range(self.concurrency):
                t = threading.Thread(target=self._loop, args=(kinds,), name=f"curator-worker-{lane}-{i}", daemon=True)
                t.start()
                self._threads.append(t)
        return self

    @property
    def threads(self) -> int:
        return self.concurrency * len(self.lanes)

    def request_stop(self) -> None:
        """Make :meth:`run_forever` return (and stop the workers); safe to call from a signal handler."""
        self._stop.set()

    def stop(self, timeout: float = 10.0) -> None:
        """Ask running handlers to stop at their next boundary; re-queue what does not finish in time."""
        self._stop.set()
        with self._lock:
            running = list(self._running.values())
        for ctx in running:
            ctx.request_cancel()
        for t in self._threads:
            t.join(timeout)

    def run_forever(self) -> None:
        self.start()
        try:
            while not self._stop.wait(1.0):
                pass
        finally:
            self.stop()

    @property
    def running_jobs(self) -> list[int]:
        with self._lock:
            return sorted(self._running)

    # -- the loop --------------------------------------------------------------------------------
    def _loop(self, kinds: list[str]) -> None:
        while not self._stop.is_set():
            try:
                self.queue.requeue_expired()
                job = self.queue.claim(self.id, kinds=kinds)
            except Exception:  # database briefly unavailable: keep polling
                log.exception("worker %s: claim failed", self.id)
                job = None
            if job is None:
                self._stop.wait(self.poll_s)
                continue
            self.run_job(job)

    def run_job(self, job: JobRecord) -> JobRecord | None:
        ctx = JobContext(self.queue, job, self.id, self.cat, self.scores_root, self.runs_root)
        with self._lock:
            self._running[job.id] = ctx
        beat_stop = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(ctx, beat_stop), daemon=True,
                                name=f"curator-heartbeat-{job.id}")
        beat.start()
        try:
            ctx.log(f"attempt {job.attempts}/{job.max_attempts} on {self.id}")
            ctx.progress(job.progress, f"running ({job.kind})")
            result = self.handlers[job.kind](ctx)
            return self._finish(ctx, "succeeded", result=result, message="done")
        except Cancelled:
            if self._stop.is_set() and not self._cancel_requested(job.id):
                return self._release(ctx)  # shutting down, not a user cancel: resume later
            return self._finish(ctx, "cancelled", message="cancelled")
        except LeaseLost:
            log.warning("worker %s lost job %s", self.id, job.id)
            return None
        except CuratorError as e:  # bad input, an unknown id, a bad state: retrying cannot help
            return self._fail(ctx, self._reason(str(e)))
        except Exception as e:  # a bug or an environment failure: the traceback goes to the server log only
            log.error("job %s (%s) failed on %s", job.id, job.kind, self.id, exc_info=e)
            return self._fail(ctx, self._reason(f"{type(e).__name__}: {e}") + " (traceback in the worker's log)")
        finally:
            beat_stop.set()
            beat.join(5)
            with self._lock:
                self._running.pop(job.id, None)

    REASON_CHARS = 300

    def _reason(self, text: str) -> str:
        """A failure as one line a client may see: the first line, no server paths, at most REASON_CHARS."""
        line = next((ln.strip() for ln in text.splitlines() if ln.strip()), "failed")
        line = redact(line, self._hidden)
        return line if len(line) <= self.REASON_CHARS else line[:self.REASON_CHARS - 3] + "..."

    def _fail(self, ctx: JobContext, reason: str) -> JobRecord | None:
        ctx.log(f"failed: {reason}")
        return self._finish(ctx, "failed", error=reason, message=f"failed: {reason}")

    def _cancel_requested(self, job_id: int) -> bool:
        try:
            return self.queue.get(job_id).cancel_requested
        except Exception:
            return False

    def _finish(self, ctx: JobContext, status: str, **kw) -> JobRecord | None:
        try:
            tail = ctx.take_log()
            if tail:
                self.queue.heartbeat(ctx.job_id, self.id, log=tail)
            return self.queue.finish(ctx.job_id, self.id, status, **kw)
        except LeaseLost:
            return None

    def _release(self, ctx: JobContext) -> JobRecord | None:
        try:
            return self.queue.release(ctx.job_id, self.id)
        except LeaseLost:
            return None

    def _heartbeat(self, ctx: JobContext, stop: threading.Event) -> None:
        every = max(self.lease_s / 4, 0.2)
        while not stop.wait(every):
            try:
                if self.queue.heartbeat(ctx.job_id, self.id, log=ctx.take_log()):
                    ctx.request_cancel()
            except LeaseLost:
                ctx.request_cancel()
                return
            except Exception:  # transient database error: the next beat retries
                log.exception("heartbeat for job %s failed", ctx.job_id)
