"""The policy scheduler: turns each enabled policy's schedule into ``curation-round`` jobs.

APScheduler (BackgroundScheduler, UTC) owns the timing: one job per enabled policy with its cron or
interval trigger, plus a sync job that picks up policies created, changed or disabled since. When a
trigger fires, the round's key is the *due time* — the latest fire time of the policy's trigger at or
before now — and :func:`storage.registry.claim_round` inserts (policy, due time) under a unique key:

* a fire and a catch-up for the same due time collapse into one round;
* on start, a policy whose latest due time has no round (the server was down then) gets exactly one
  catch-up round — several missed fire times coalesce into the latest one — and a restart right after
  finds that round and adds nothing: a missed run runs once, never twice;
* several schedulers on one catalogue (several servers) cannot double-run a round.
"""

from __future__ import annotations

import logging
from datetime import datetime, timedelta, timezone

from apscheduler.schedulers.background import BackgroundScheduler
from apscheduler.triggers.cron import CronTrigger
from apscheduler.triggers.interval import IntervalTrigger

from jobs.queue import JobQueue
from storage.catalogue import Catalogue
from storage.registry import PolicyRecord, claim_round, last_round_time, list_policies, update_round

log = logging.getLogger("curator.scheduler")


def _utc(t: str | datetime) -> datetime:
    t = datetime.fromisoformat(t) if isinstance(t, str) else t
    return t if t.tzinfo else t.replace(tzinfo=timezone.utc)


def trigger_for(policy: PolicyRecord):
    sched = policy.spec["schedule"]
    if sched.get("cron"):
        return CronTrigger.from_crontab(sched["cron"], timezone="UTC")
    # anchored at the policy's creation, so due times are the same in every process
    return IntervalTrigger(seconds=float(sched["interval_s"]), start_date=_utc(policy.created_at), timezone="UTC")


def due_time(policy: PolicyRecord, now: datetime, since: datetime | None = None) -> datetime | None:
    """The latest fire time of the policy's trigger at or before ``now`` (None before the first).
    ``since`` (the last round's due time) only shortens the cron walk."""
    sched = policy.spec["schedule"]
    created = _utc(policy.created_at)
    if sched.get("interval_s"):
        step = timedelta(seconds=float(sched["interval_s"]))
        if now < created + step:
            return None  # the first round is due one interval after creation
        n = int((now - created) / step)
        return (created + n * step).replace(microsecond=0)
    trig = trigger_for(policy)
    start = max(created, since) if since is not None else created
    last, t = None, trig.get_next_fire_time(None, start)
    while t is not None and t <= now:
        last = t
        t = trig.get_next_fire_time(t, t + timedelta(microseconds=1))
    return last


class PolicyScheduler:
    """Schedules rounds of every enabled policy on ``catalogue`` (see the module docstring)."""

    def __init__(self, catalogue: Catalogue, queue: JobQueue | None = None, sync_s: float = 5.0):
        self.cat = catalogue
        self.queue = queue or JobQueue(catalogue)
        self.sync_s = sync_s
        self._sched = BackgroundScheduler(timezone="UTC")
        self._specs: dict[int, dict] = {}

    def start(self) -> "PolicyScheduler":
        self.sync()
        self.catch_up()
        self._sched.add_job(self.sync, IntervalTrigger(seconds=self.sync_s), id="sync-policies",
                            coalesce=True, max_instances=1)
        self._sched.start()
        return self

    def stop(self) -> None:
        if self._sched.running:
            self._sched.shutdown(wait=False)

    def sync(self) -> None:
        """Add, replace or remove APScheduler jobs to match the enabled policies."""
        try:
            policies = {p.id: p for p in list_policies(self.cat, enabled_only=True)}
        except Exception:  # database briefly unavailable: keep the current schedule
            log.exception("policy sync failed")
            return
        for pid in list(self._specs):
            if pid not in policies:
                self._sched.remove_job(f"policy-{pid}")
                del self._specs[pid]
        for pid, p in policies.items():
            if self._specs.get(pid) == p.spec:
                continue
            self._sched.add_job(self.fire, trigger_for(p), args=[pid], id=f"policy-{pid}", replace_existing=True,
                                coalesce=True, max_instances=1, misfire_grace_time=None)
            self._specs[pid] = p.spec

    def catch_up(self, now: datetime | None = None) -> list[int]:
        """One round per enabled policy whose latest due time has none yet (missed while down)."""
        return [r for p in list_policies(self.cat, enabled_only=True)
                if (r := self._enqueue(p, now or datetime.now(timezone.utc))) is not None]

    def fire(self, policy_id: int) -> int | None:
        for p in list_policies(self.cat, enabled_only=True):
            if p.id == policy_id:
                return self._enqueue(p, datetime.now(timezone.utc))
        return None

    def _enqueue(self, policy: PolicyRecord, now: datetime) -> int | None:
        when = due_time(policy, now, last_round_time(self.cat, policy.id))
        if when is None:
            return None
        rnd = claim_round(self.cat, policy.id, when)
        if rnd is None:
            return None  # this due time already has its round
        job, _ = self.queue.submit("curation-round", {"round_id": rnd.id}, idempotency_key=f"curation-round-{rnd.id}",
                                   max_attempts=3)
        update_round(self.cat, rnd.id, job_id=job.id)
        log.info("policy %s: round %s due %s -> job %s", policy.name, rnd.id, when.isoformat(), job.id)
        return rnd.id
