"""The catalogue job queue: claim, lease expiry, attempts, cancel, idempotent submit (SQLite + PostgreSQL)."""

from __future__ import annotations

import multiprocessing as mp
from datetime import datetime, timedelta, timezone

import pytest

from jobs.queue import IdempotencyConflict, JobQueue, LeaseLost
from storage.catalogue import Catalogue, StateError
from storage.errors import NotFoundError, ValueRangeError


def test_submit_claim_progress_finish(catalogue):
    q = JobQueue(catalogue, lease_s=30)
    a, created = q.submit("score", {"run_id": 1})
    b, _ = q.submit("train", {"epochs": 2})
    assert created and a.status == "queued" and a.attempts == 0
    got = q.claim("w1")
    assert got.id == a.id and got.status == "running" and got.attempts == 1 and got.worker_id == "w1"
    assert q.claim("w2", kinds=["score"]) is None  # only b is left, and it is a train job
    assert q.heartbeat(a.id, "w1", 0.5, "half", log="line 1\n", checkpoint={"run_id": 7}) is False
    q.heartbeat(a.id, "w1", log="line 2\n", checkpoint={"shard": 3})
    rec = q.get(a.id)
    assert rec.progress == 0.5 and rec.message == "half" and rec.log_tail == "line 1\nline 2\n"
    assert rec.checkpoint == {"run_id": 7, "shard": 3}  # merged, not replaced
    with pytest.raises(LeaseLost):
        q.heartbeat(a.id, "w2")  # not the holder
    done = q.finish(a.id, "w1", "succeeded", result={"scoring_run_id": 7})
    assert done.status == "succeeded" and done.progress == 1.0 and done.finished_at and done.result == {
        "scoring_run_id": 7}
    with pytest.raises(LeaseLost):
        q.finish(a.id, "w1", "failed")  # finished jobs are not touched again
    assert [j.id for j in q.list()] == [b.id, a.id]  # newest first
    assert [j.id for j in q.list(status="succeeded")] == [a.id]
    assert [j.id for j in q.list(before_id=b.id)] == [a.id]
    assert q.counts()["queued"] == 1 and q.counts()["succeeded"] == 1


def test_bad_requests_name_the_field(catalogue):
    q = JobQueue(catalogue)
    with pytest.raises(ValueRangeError, match="kind"):
        q.submit("mine-bitcoin", {})
    with pytest.raises(ValueRangeError, match="status"):
        q.list(status="done")
    with pytest.raises(NotFoundError):
        q.get(12345)
    with pytest.raises(NotFoundError):
        q.cancel(12345)


def test_idempotent_submit(catalogue):
    q = JobQueue(catalogue)
    a, created = q.submit("train", {"epochs": 2}, idempotency_key="k1")
    b, created2 = q.submit("train", {"epochs": 2}, idempotency_key="k1")
    assert created and not created2 and a.id == b.id
    with pytest.raises(IdempotencyConflict, match="different request"):
        q.submit("train", {"epochs": 3}, idempotency_key="k1")
    c, _ = q.submit("train", {"epochs": 2}, idempotency_key="k2")
    assert c.id != a.id and len(q.list()) == 2


def test_cancel_queued_and_running(catalogue):
    q = JobQueue(catalogue)
    a, _ = q.submit("score", {"run_id": 1})
    assert q.cancel(a.id).status == "cancelled"
    assert q.claim("w") is None  # a cancelled job is never claimed
    b, _ = q.submit("score", {"run_id": 2})
    q.claim("w")
    rec = q.cancel(b.id)
    assert rec.status == "running" and rec.cancel_requested  # the handler stops at its next batch
    assert q.heartbeat(b.id, "w") is True
    q.finish(b.id, "w", "cancelled")
    with pytest.raises(StateError, match="already cancelled"):
        q.cancel(b.id)


def test_expired_lease_requeues_then_fails_after_max_attempts(catalogue):
    q = JobQueue(catalogue, lease_s=10)
    a, _ = q.submit("score", {"run_id": 1}, max_attempts=2)
    q.claim("dead-1")
    q.heartbeat(a.id, "dead-1", 0.4, checkpoint={"run_id": 9})
    assert q.requeue_expired() == []  # lease still fresh
    later = datetime.now(timezone.utc) + timedelta(seconds=11)
    [re] = q.requeue_expired(now=later)
    assert re.status == "queued" and re.attempts == 1 and re.checkpoint == {"run_id": 9}
    assert "dead-1 stopped heartbeating" in re.log_tail
    with pytest.raises(LeaseLost):
        q.heartbeat(a.id, "dead-1")  # the dead worker, if it wakes up, cannot write any more
    again = q.claim("dead-2")
    assert again.id == a.id and again.attempts == 2 and again.checkpoint == {"run_id": 9}
    [gone] = q.requeue_expired(now=later + timedelta(seconds=30))
    assert gone.status == "failed" and "giving up after 2 attempts" in gone.error


def test_release_does_not_count_an_attempt(catalogue):
    q = JobQueue(catalogue)
    a, _ = q.submit("train", {})
    q.claim("w")
    rel = q.release(a.id, "w")
    assert rel.status == "queued" and rel.attempts == 0 and rel.worker_id is None


def _claimer(url: str, n_jobs: int, out) -> None:
    cat = Catalogue(url)
    q = JobQueue(cat)
    got = []
    while True:
        j = q.claim(f"p{mp.current_process().pid}")
        if j is None:
            break
        got.append(j.id)
    out.put(got)
    cat.close()


@pytest.mark.parametrize("procs", [4])
def test_concurrent_claimers_never_share_a_job(catalogue, procs):
    q = JobQueue(catalogue)
    ids = [q.submit("score", {"run_id": i})[0].id for i in range(1, 61)]
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    ps = [ctx.Process(target=_claimer, args=(catalogue.url, 60, out)) for _ in range(procs)]
    for p in ps:
        p.start()
    claimed = [i for _ in ps for i in out.get(timeout=120)]
    for p in ps:
        p.join(30)
    assert sorted(claimed) == ids  # every job claimed exactly once
    assert all(j.status == "running" and j.attempts == 1 for j in q.list(limit=100))
