"""Queue positions and ETAs (jobs.eta) against hand-computed schedules, and lanes in a real worker: a
scoring job runs while a training job holds the long lane."""

from __future__ import annotations

import threading
import time
from datetime import datetime, timedelta, timezone

from jobs.eta import Schedule, schedule
from jobs.queue import JobQueue, JobRecord, lane_of
from jobs.worker import Worker
from storage.catalogue import Catalogue

NOW = datetime(2026, 1, 1, 12, 0, tzinfo=timezone.utc)


def job(id: int, kind: str, status: str, progress: float = 0.0, ran_s: float | None = None) -> JobRecord:
    started = None if ran_s is None else (NOW - timedelta(seconds=ran_s)).isoformat()
    return JobRecord(id, kind, status, progress, None, {}, None, None, None, 1, 3, False, None, None, None,
                     NOW.isoformat(), started, None, None)


def test_positions_and_etas_follow_the_lanes():
    medians = {"train": 100.0, "score": 10.0}
    active = [job(1, "train", "running", progress=0.5, ran_s=50),  # 50 s left (by its progress)
              job(2, "score", "queued"), job(3, "train", "queued"), job(4, "score", "queued"),
              job(5, "evaluate", "queued")]  # evaluate has no history: unknown, and so is what follows it
    sched = Schedule(active, medians, slots=1, now=NOW)
    got = {j.id: sched.of(j) for j in active}
    assert [(got[i].lane, got[i].queue_position, got[i].eta_s) for i in range(1, 6)] == [
        ("long", None, 50.0),  # running
        ("short", 1, 10.0),  # the short lane is free: starts now, not behind the training
        ("long", 1, 150.0),  # after job 1's 50 s, then its own 100 s
        ("short", 2, 20.0),
        ("long", 2, None)]
    assert sched.of(job(6, "score", "succeeded")).eta_s is None


def test_running_job_without_progress_uses_the_median_and_two_slots_share_the_queue():
    active = [job(1, "train", "running", progress=0.01, ran_s=30),  # too little progress: 100 - 30 s
              job(2, "train", "queued"), job(3, "train", "queued"), job(4, "train", "queued")]
    sched = Schedule(active, {"train": 100.0}, slots=2, now=NOW)
    etas = [sched.of(j).eta_s for j in active]
    # slot A frees at 70, slot B at 0: job 2 runs on B (0-100), job 3 on A (70-170), job 4 on B (100-200)
    assert etas == [70.0, 100.0, 170.0, 200.0]
    assert [sched.of(j).queue_position for j in active] == [None, 1, 2, 3]


def test_schedule_reads_medians_from_history(tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'c.db'}")
    q = JobQueue(cat)
    for _ in range(3):
        j, _ = q.submit("score", {})
        q.claim("w", kinds=["score"])
        time.sleep(0.05)
        q.finish(j.id, "w", "succeeded")
    queued, _ = q.submit("score", {})
    sched = schedule(q)
    assert 0.05 <= sched.medians["score"] < 5 and "train" not in sched.medians
    st = sched.of(q.get(queued.id))
    assert st.queue_position == 1 and st.eta_s == round(sched.medians["score"], 1) and lane_of("score") == "short"


def test_scoring_runs_while_a_training_holds_the_long_lane(tmp_path):
    cat = Catalogue(f"sqlite:///{tmp_path / 'c.db'}")
    q = JobQueue(cat)
    release, training = threading.Event(), threading.Event()

    def long_training(ctx):
        training.set()
        while not release.wait(0.05):
            ctx.check_cancel()
        return {"trained": True}

    w = Worker(cat, tmp_path / "s", tmp_path / "r", concurrency=1, poll_s=0.05,
               handlers={"train": long_training, "score": lambda ctx: {"scored": True}})
    train, _ = q.submit("train", {})
    second, _ = q.submit("train", {})
    score, _ = q.submit("score", {})
    w.start()
    try:
        assert training.wait(10)
        deadline = time.monotonic() + 10
        while q.get(score.id).status != "succeeded" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert q.get(score.id).status == "succeeded"  # did not wait for the training
        assert q.get(train.id).status == "running" and q.get(second.id).status == "queued"
        assert w.threads == 2 and set(w.lanes) == {"short", "long"}
        assert schedule(q).of(q.get(second.id)).queue_position == 1
        release.set()
        # the training returns at its next wait; stopping before that would (rightly) hand it back
        # to the queue at its next cancel check, the shutdown's rule
        deadline = time.monotonic() + 10
        while q.get(train.id).status == "running" and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        release.set()
        w.stop()
    assert q.get(train.id).status == "succeeded"
