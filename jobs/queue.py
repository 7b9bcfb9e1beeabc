"""A persistent job queue in the catalogue database (the ``jobs`` table).

Why not huey / rq / dramatiq: a job's state has to live in the same database — and often the same
transaction — as what it creates (scoring runs, models, selections), on SQLite *and* PostgreSQL; the
API has to show progress, a log tail and a result, and honour cancel between batches; and rq/dramatiq
need a Redis this deployment does not have. huey's SQLite storage keeps its own file, knows neither
progress nor cancellation of a running task, and has no PostgreSQL backend. What is needed is ~one
table and five transactions, so they are written here.

Life of a job::

    queued --claim--> running --finish--> succeeded | failed | cancelled
       ^                 |
       +---- lease expired (worker died), attempts < max_attempts
                         +---> failed ("worker lost ... after N attempts") otherwise

* **Lanes**: every kind belongs to a lane (:data:`LANES`): ``short`` (scoring) or ``long`` (training,
  retraining, evaluation, experiments, curation rounds). A worker runs each lane in its own threads,
  so a scoring job never waits behind a long training; within a lane jobs start oldest first, which
  is what a job's queue position counts (:mod:`jobs.eta`).
* **Claim**: one transaction picks the oldest queued job (PostgreSQL: ``FOR UPDATE SKIP LOCKED``;
  SQLite: the ``BEGIN IMMEDIATE`` write lock serialises claimers) and sets it running with a lease
  (``worker_id`` + ``heartbeat_at``).
* **Lease**: the worker refreshes ``heartbeat_at`` every few seconds. A running job whose heartbeat is
  older than ``lease_s`` belongs to a dead worker: :meth:`JobQueue.requeue_expired` (every worker
  calls it while polling, the server on start) re-queues it, keeping its ``checkpoint`` — the
  handler's record of finished work (scoring run id, training run dir) — so the next attempt resumes.
* **Cancel**: a queued job is cancelled at once; a running one gets ``cancel_requested`` and its
  handler stops at the next batch/epoch boundary.
* **Payloads**: ``submit`` checks each payload against its kind's model (:mod:`jobs.payloads`) and
  stores the JSON the submitter gave (a bad one: ValueRangeError naming the field).
* **Idempotency**: ``submit(idempotency_key=...)`` returns the existing job for a repeated key with the
  same payload and raises :class:`IdempotencyConflict` for the same key with a different payload.
* Every write names the worker that holds the lease; a worker that lost its lease (it was presumed
  dead and the job re-queued) gets :class:`LeaseLost` and stops touching the job.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta, timezone
from typing import Any

import sqlalchemy as sa
from pydantic import BaseModel
from sqlalchemy import exc

from jobs.payloads import PAYLOADS, payload_json
from storage.catalogue import JOB_STATUSES, Catalogue, JobORM, iso_utc
from storage.errors import ConflictError, InvalidStateError, LeaseLost, NotFoundError, ValueRangeError

JOB_KINDS = tuple(PAYLOADS)  # train, score, retrain, evaluate, importance-sampling, curation-round
FINISHED = ("succeeded", "failed", "cancelled")
DEFAULT_LEASE_S = 30.0  # the CLI and the API pass Settings.job_lease_s ($CURATOR_JOB_LEASE_S)
LOG_TAIL_CHARS = 8000  # the log kept in the row: enough for the last ~100 lines
SHORT_KINDS = ("score", "embedding")  # minutes at most, and what users wait for: never queued behind a training
LANES: dict[str, tuple[str, ...]] = {"short": SHORT_KINDS,
                                     "long": tuple(k for k in JOB_KINDS if k not in SHORT_KINDS)}


def lane_of(kind: str) -> str:
    """The lane a job kind runs in (a kind added later without a lane is ``long``)."""
    return "short" if kind in SHORT_KINDS else "long"


__all__ = ["JOB_KINDS", "FINISHED", "DEFAULT_LEASE_S", "LANES", "lane_of", "IdempotencyConflict", "LeaseLost",
           "JobRecord", "JobQueue",
           "payload_hash", "job_payload_jsonable"]


class IdempotencyConflict(ConflictError):
    """The idempotency key was used before with a different request."""


def _now() -> datetime:
    return datetime.now(timezone.utc)


def payload_hash(kind: str, payload: dict) -> str:
    blob = json.dumps({"kind": kind, "payload": payload}, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


@dataclass(frozen=True)
class JobRecord:
    id: int
    kind: str
    status: str
    progress: float
    message: str | None
    payload: dict
    result: dict | None
    error: str | None
    log_tail: str | None
    attempts: int
    max_attempts: int
    cancel_requested: bool
    worker_id: str | None
    checkpoint: dict | None
    idempotency_key: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    heartbeat_at: str | None

    @property
    def finished(self) -> bool:
        return self.status in FINISHED

    def to_dict(self) -> dict:
        return asdict(self)

    @staticmethod
    def of(r: JobORM) -> "JobRecord":
        return JobRecord(r.id, r.kind, r.status, float(r.progress or 0.0), r.message, dict(r.payload or {}),
                         None if r.result is None else dict(r.result), r.error, r.log_tail, r.attempts,
                         r.max_attempts, bool(r.cancel_requested), r.worker_id,
                         None if r.checkpoint is None else dict(r.checkpoint), r.idempotency_key,
                         iso_utc(r.created_at), iso_utc(r.started_at), iso_utc(r.finished_at),
                         iso_utc(r.heartbeat_at))


class JobQueue:
    """Job operations over a :class:`Catalogue` (thread-safe; share one per process)."""

    def __init__(self, catalogue: Catalogue, lease_s: float = DEFAULT_LEASE_S):
        self.cat = catalogue
        self.lease_s = float(lease_s)

    # -- submit / read ---------------------------------------------------------------------------
    def submit(self, kind: str, payload: dict | BaseModel, idempotency_key: str | None = None,
               max_attempts: int = 3) -> tuple[JobRecord, bool]:
        """Queue a job; returns (job, created). A repeated idempotency key returns the first job.

        ``payload`` is the kind's payload model or its JSON; a payload that does not fit the model raises
        ValueRangeError naming the field."""
        if kind not in JOB_KINDS:
            raise ValueRangeError(None, f"unknown job kind {kind!r} (one of {', '.join(JOB_KINDS)})", "kind")
        if not 1 <= int(max_attempts) <= 100:
            raise ValueRangeError(None, "max_attempts must be in 1..100", "max_attempts")
        payload = job_payload_jsonable(payload_json(kind, payload))
        digest = payload_hash(kind, payload)

        def existing(s) -> JobRecord | None:
            row = s.scalar(sa.select(JobORM).where(JobORM.idempotency_key == idempotency_key))
            if row is None:
                return None
            if row.request_hash != digest:
                raise IdempotencyConflict(f"job {row.id}", f"idempotency key {idempotency_key!r} was used for "
                                                           "a different request", "Idempotency-Key")
            return JobRecord.of(row)

        def fn(s) -> tuple[JobRecord, bool]:
            if idempotency_key is not None:
                found = existing(s)
                if found is not None:
                    return found, False
            row = JobORM(kind=kind, status="queued", progress=0.0, payload=payload, attempts=0,
                         max_attempts=int(max_attempts), cancel_requested=False, idempotency_key=idempotency_key,
                         request_hash=digest, created_at=_now())
            s.add(row)
            s.flush()
            return JobRecord.of(row), True

        # a concurrent submit with the same key loses the unique-key race: retry, and find the winner
        return self.cat.transaction(fn, retry_integrity=True)

    def get(self, job_id: int) -> JobRecord:
        def fn(s) -> JobRecord:
            row = s.get(JobORM, job_id)
            if row is None:
                raise NotFoundError(f"job {job_id}", "no such job", "job_id")
            return JobRecord.of(row)

        return self.cat.transaction(fn, readonly=True)

    def find_by_key(self, idempotency_key: str | None) -> JobRecord | None:
        """The job submitted under ``idempotency_key``, if any."""
        if idempotency_key is None:
            return None

        def fn(s) -> JobRecord | None:
            row = s.scalar(sa.select(JobORM).where(JobORM.idempotency_key == idempotency_key))
            return None if row is None else JobRecord.of(row)

        return self.cat.transaction(fn, readonly=True)

    def list(self, status: str | None = None, kind: str | None = None, limit: int = 100,
             before_id: int | None = None) -> list[JobRecord]:
        """Newest first; ``before_id`` is the keyset cursor (the last id of the previous page)."""
        if status is not None and status not in JOB_STATUSES:
            raise ValueRangeError(None, f"unknown status {status!r} (one of {', '.join(JOB_STATUSES)})", "status")
        if kind is not None and kind not in JOB_KINDS:
            raise ValueRangeError(None, f"unknown job kind {kind!r}", "kind")
        if not 1 <= int(limit) <= 1000:
            raise ValueRangeError(None, "limit must be in 1..1000", "limit")

        def fn(s) -> list[JobRecord]:
            q = sa.select(JobORM).order_by(JobORM.id.desc()).limit(int(limit))
            if status is not None:
                q = q.where(JobORM.status == status)
            if kind is not None:
                q = q.where(JobORM.kind == kind)
            if before_id is not None:
                q = q.where(JobORM.id < int(before_id))
            return [JobRecord.of(r) for r in s.scalars(q)]

        return self.cat.transaction(fn, readonly=True)

    def counts(self) -> dict[str, int]:
        """Jobs per status (for /metrics)."""
        def fn(s) -> dict[str, int]:
            rows = s.execute(sa.select(JobORM.status, sa.func.count()).group_by(JobORM.status)).all()
            out = {st: 0 for st in JOB_STATUSES}
            out.update({st: int(n) for st, n in rows})
            return out

        return self.cat.transaction(fn, readonly=True)

    # -- cancel ----------------------------------------------------------------------------------
    def cancel(self, job_id: int) -> JobRecord:
        """Cancel a queued job now, or ask a running one to stop at its next batch. Finished: InvalidStateError."""
        def fn(s) -> JobRecord:
            row = s.get(JobORM, job_id, with_for_update=True)
            if row is None:
                raise NotFoundError(f"job {job_id}", "no such job", "job_id")
            if row.status in FINISHED:
                raise InvalidStateError(f"job {job_id}", f"job already {row.status}", "status")
            row.cancel_requested = True
            if row.status == "queued":
                row.status, row.finished_at, row.message = "cancelled", _now(), "cancelled before it started"
            return JobRecord.of(row)

        return self.cat.transaction(fn)

    # -- worker side -----------------------------------------------------------------------------
    def claim(self, worker_id: str, kinds: Sequence[str] | None = None) -> JobRecord | None:
        """Take the oldest queued job (of ``kinds``) for ``worker_id``, or None when there is none."""
        def fn(s) -> JobRecord | None:
            q = sa.select(JobORM).where(JobORM.status == "queued").order_by(JobORM.id).limit(1)
            if kinds:
                q = q.where(JobORM.kind.in_(list(kinds)))
            if self.cat.dialect == "postgresql":
                q = q.with_for_update(skip_locked=True)
            row = s.scalar(q)
            if row is None:
                return None
            now = _now()
            row.status, row.worker_id, row.heartbeat_at = "running", worker_id, now
            row.attempts = (row.attempts or 0) + 1
            row.started_at = row.started_at or now
            row.error = None
            return JobRecord.of(row)

        return self.cat.transaction(fn)

    def _held(self, s, job_id: int, worker_id: str) -> JobORM:
        row = s.get(JobORM, job_id, with_for_update=True)
        if row is None or row.status != "running" or row.worker_id != worker_id:
            raise LeaseLost(job_id, worker_id)
        return row

    def heartbeat(self, job_id: int, worker_id: str, progress: float | None = None, message: str | None = None,
                  log: str | None = None, checkpoint: dict | None = None) -> bool:
        """Renew the lease and record progress; returns True when a cancel was requested."""
        def fn(s) -> bool:
            row = self._held(s, job_id, worker_id)
            row.heartbeat_at = _now()
            if progress is not None:
                row.progress = min(max(float(progress), 0.0), 1.0)
            if message is not None:
                row.message = message[:2000]
            if log:
                row.log_tail = ((row.log_tail or "") + log)[-LOG_TAIL_CHARS:]
            if checkpoint is not None:
                row.checkpoint = {**(row.checkpoint or {}), **checkpoint}
            return bool(row.cancel_requested)

        return self.cat.transaction(fn)

    def finish(self, job_id: int, worker_id: str, status: str, result: dict | None = None,
               error: str | None = None, message: str | None = None) -> JobRecord:
        if status not in FINISHED:
            raise ValueRangeError(None, f"a job finishes as one of {FINISHED}, not {status!r}", "status")

        def fn(s) -> JobRecord:
            row = self._held(s, job_id, worker_id)
            row.status, row.finished_at, row.heartbeat_at = status, _now(), _now()
            row.result, row.error = result, error
            if status == "succeeded":
                row.progress = 1.0
            if message is not None:
                row.message = message[:2000]
            return JobRecord.of(row)

        return self.cat.transaction(fn)

    def release(self, job_id: int, worker_id: str, message: str = "worker stopped; re-queued") -> JobRecord:
        """Give a running job back to the queue (graceful shutdown): the attempt does not count."""
        def fn(s) -> JobRecord:
            row = self._held(s, job_id, worker_id)
            row.status, row.worker_id, row.message = "queued", None, message
            row.attempts = max((row.attempts or 1) - 1, 0)
            return JobRecord.of(row)

        return self.cat.transaction(fn)

    def requeue_expired(self, lease_s: float | None = None, now: datetime | None = None) -> list[JobRecord]:
        """Re-queue running jobs whose worker stopped heartbeating (or fail them after max_attempts)."""
        cutoff = (now or _now()) - timedelta(seconds=self.lease_s if lease_s is None else lease_s)

        def fn(s) -> list[JobRecord]:
            q = sa.select(JobORM).where(JobORM.status == "running", JobORM.heartbeat_at < cutoff)
            if self.cat.dialect == "postgresql":
                q = q.with_for_update(skip_locked=True)
            out = []
            for row in s.scalars(q):
                lost = f"worker {row.worker_id} stopped heartbeating (attempt {row.attempts} of {row.max_attempts})"
                row.log_tail = ((row.log_tail or "") + f"[queue] {lost}\n")[-LOG_TAIL_CHARS:]
                row.worker_id = None
                if row.cancel_requested:
                    row.status, row.finished_at, row.message = "cancelled", _now(), "cancelled (worker lost)"
                elif row.attempts >= row.max_attempts:
                    row.status, row.finished_at = "failed", _now()
                    row.error = f"{lost}; giving up after {row.attempts} attempts"
                else:
                    row.status, row.message = "queued", f"re-queued: {lost}"
                out.append(JobRecord.of(row))
            return out

        try:
            return self.cat.transaction(fn)
        except exc.OperationalError:  # busy: the next poll tries again
            return []


def job_payload_jsonable(payload: Any) -> dict:
    """Payloads are stored as JSON: reject what would not round-trip, naming the problem."""
    if not isinstance(payload, dict):
        raise ValueRangeError(None, "a job payload is a JSON object", "payload")
    try:
        return json.loads(json.dumps(payload, allow_nan=False))
    except (TypeError, ValueError) as e:
        raise ValueRangeError(None, f"payload is not JSON-serialisable: {e}", "payload") from None
