"""Where a job stands: its lane, its position in the lane's queue and when it should finish (``eta_s``).

Estimates come from the catalogue's own history, nothing else:

* a kind's typical duration is the median (started -> finished) of its last :data:`HISTORY` succeeded
  jobs;
* a running job's remaining time is extrapolated from its progress once it has some (>= 5 %), else it
  is the kind's median less the time it has run;
* a queued job starts when a slot of its lane frees up: the lane's running jobs and the queued jobs
  ahead of it (oldest first, as :meth:`jobs.queue.JobQueue.claim` takes them) are laid on ``slots``
  slots (the lane's threads: the API passes its embedded worker's, 1 otherwise; never fewer than the
  jobs running), each finishing after its estimate; then it runs for its kind's median.

``eta_s`` is None while an estimate it depends on is unknown (a kind that has never succeeded).
"""

from __future__ import annotations

import heapq
import statistics
from dataclasses import dataclass
from datetime import datetime, timezone

import sqlalchemy as sa

from jobs.queue import JOB_KINDS, JobQueue, JobRecord, lane_of
from storage.catalogue import JobORM, iso_utc

HISTORY = 20
MIN_PROGRESS = 0.05  # below this a progress-based extrapolation is noise


@dataclass(frozen=True)
class Standing:
    lane: str
    queue_position: int | None  # 1: the next job of its lane to start; None unless queued
    eta_s: float | None  # seconds until it should finish; None when finished or unknown


def _t(iso: str | None) -> datetime | None:
    if iso is None:
        return None
    t = datetime.fromisoformat(iso)
    return t if t.tzinfo else t.replace(tzinfo=timezone.utc)


class Schedule:
    """A snapshot of the queued and running jobs with their kinds' median durations."""

    def __init__(self, active: list[JobRecord], medians: dict[str, float], slots: int = 1,
                 now: datetime | None = None):
        self.now = now or datetime.now(timezone.utc)
        self.medians, self.slots = medians, max(int(slots), 1)
        self.lanes: dict[str, tuple[list[JobRecord], list[JobRecord]]] = {}
        for j in sorted(active, key=lambda j: j.id):
            running, queued = self.lanes.setdefault(lane_of(j.kind), ([], []))
            if j.status == "running":
                running.append(j)
            elif j.status == "queued":
                queued.append(j)
        self._finish: dict[int, float | None] = {}
        for running, queued in self.lanes.values():
            self._lay_out(running, queued)

    def remaining_s(self, job: JobRecord) -> float | None:
        """A running job's estimated time left."""
        started = _t(job.started_at)
        elapsed = max((self.now - started).total_seconds(), 0.0) if started else 0.0
        if job.progress >= MIN_PROGRESS and elapsed > 0:
            return elapsed * (1 - job.progress) / job.progress
        median = self.medians.get(job.kind)
        return None if median is None else max(median - elapsed, 0.0)

    def _lay_out(self, running: list[JobRecord], queued: list[JobRecord]) -> None:
        free: list[float] = []  # when each slot frees up (inf: after an unknown estimate)
        for j in running:
            r = self.remaining_s(j)
            self._finish[j.id] = r
            free.append(float("inf") if r is None else r)
        free += [0.0] * max(self.slots - len(free), 0)
        heapq.heapify(free)
        for j in queued:
            start, median = heapq.heappop(free), self.medians.get(j.kind)
            end = float("inf") if median is None else start + median
            self._finish[j.id] = None if end == float("inf") else end
            heapq.heappush(free, end)

    def of(self, job: JobRecord) -> Standing:
        lane = lane_of(job.kind)
        if job.status not in ("queued", "running"):
            return Standing(lane, None, None)
        position = None
        if job.status == "queued":
            queued = self.lanes.get(lane, ([], []))[1]
            position = next((i + 1 for i, j in enumerate(queued) if j.id == job.id), None)
        eta = self._finish.get(job.id)
        return Standing(lane, position, None if eta is None else round(eta, 1))


def schedule(queue: JobQueue, slots: int = 1) -> Schedule:
    """The current :class:`Schedule` of ``queue`` (two small reads: active jobs, recent durations)."""

    def fn(s) -> tuple[list[JobRecord], dict[str, float]]:
        rows = s.scalars(sa.select(JobORM).where(JobORM.status.in_(("queued", "running"))).order_by(JobORM.id))
        active = [JobRecord.of(r) for r in rows]
        medians: dict[str, float] = {}
        for kind in JOB_KINDS:
            q = (sa.select(JobORM.started_at, JobORM.finished_at)
                 .where(JobORM.kind == kind, JobORM.status == "succeeded", JobORM.started_at.is_not(None),
                        JobORM.finished_at.is_not(None))
                 .order_by(JobORM.id.desc()).limit(HISTORY))
            took = [(_t(iso_utc(b)) - _t(iso_utc(a))).total_seconds() for a, b in s.execute(q).all()]
            if took:
                medians[kind] = max(statistics.median(took), 0.0)
        return active, medians

    active, medians = queue.cat.transaction(fn, readonly=True)
    return Schedule(active, medians, slots)
