"""The worker runs real pipeline jobs: scoring, training, cancel between batches, resume after a
worker is killed mid-training (real processes, real SQLite catalogue, real Parquet)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from curator.score import register_model
from jobs.queue import JobQueue
from jobs.worker import Worker
from storage.catalogue import Catalogue
from storage.errors import DataError
from tests.helpers import tiny_corpus_and_model

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def corpus_and_model(tmp_path_factory):
    return tiny_corpus_and_model(tmp_path_factory.mktemp("jobs"), scenarios=48, seed=5)


def _wait(q: JobQueue, job_id: int, until=lambda j: j.finished, timeout: float = 120.0):
    t0 = time.time()
    while time.time() - t0 < timeout:
        j = q.get(job_id)
        if until(j):
            return j
        time.sleep(0.1)
    raise AssertionError(f"job {job_id} still {q.get(job_id).status} after {timeout} s")


def _score_keys(root: Path) -> list[tuple]:
    keys = []
    for p in root.rglob("*.parquet"):
        t = pq.read_table(p, columns=["scenario_id", "track_id"])
        keys += list(zip(t.column("scenario_id").to_pylist(), t.column("track_id").to_pylist()))
    return keys


def test_score_job_runs_to_completion(corpus_and_model, tmp_path):
    corpus, model_path = corpus_and_model
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    shards = cat.register_corpus(corpus)
    model = register_model(cat, model_path)
    q = JobQueue(cat)
    job, _ = q.submit("score", {"model_id": model.id, "batch_size": 8})
    w = Worker(cat, tmp_path / "scores", tmp_path / "runs", poll_s=0.05, lease_s=5).start()
    try:
        done = _wait(q, job.id)
    finally:
        w.stop()
    assert done.status == "succeeded", done.error
    run = cat.get_run(done.result["scoring_run_id"])
    assert run.status == "succeeded" and run.shards_done == len(shards) == 4
    keys = _score_keys(tmp_path / "scores")
    assert len(keys) == len(set(keys)) == run.rows == done.result["rows"]
    assert done.checkpoint["run_id"] == run.id and "scoring run" in done.log_tail


def test_cancel_is_honoured_between_batches(corpus_and_model, tmp_path):
    corpus, model_path = corpus_and_model
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    cat.register_corpus(corpus)
    model = register_model(cat, model_path)
    q = JobQueue(cat)
    job, _ = q.submit("score", {"model_id": model.id, "batch_size": 1})  # 48 batches: time to cancel
    w = Worker(cat, tmp_path / "scores", tmp_path / "runs", poll_s=0.05, lease_s=2).start()
    try:
        _wait(q, job.id, until=lambda j: j.progress > 0.05 or j.finished)
        q.cancel(job.id)
        done = _wait(q, job.id)
    finally:
        w.stop()
    assert done.status == "cancelled"
    run = cat.get_run(done.checkpoint["run_id"])
    assert run.status == "running" and run.shards_done < 4  # stopped early, resumable later
    # the interrupted run resumes through a new job with the same run: nothing lost or duplicated
    job2, _ = q.submit("score", {"run_id": run.id})
    w = Worker(cat, tmp_path / "scores", tmp_path / "runs", poll_s=0.05, lease_s=2).start()
    try:
        done2 = _wait(q, job2.id)
    finally:
        w.stop()
    assert done2.status == "succeeded", done2.error
    keys = _score_keys(tmp_path / "scores")
    assert len(keys) == len(set(keys)) == cat.get_run(run.id).rows


def test_failures_are_recorded_not_retried(tmp_path, caplog):
    """A failed job shows a one-line reason (no traceback, no server path); the traceback is in the
    worker's log."""
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    q = JobQueue(cat)

    def bad_input(ctx):
        raise DataError("x.parquet", "no such shard", "path")

    def bug(ctx):
        raise ZeroDivisionError(f"oops in {tmp_path / 'r' / 'jobs' / 'x.pt'}\nsecond line of detail")

    w = Worker(cat, tmp_path / "s", tmp_path / "r", poll_s=0.05, handlers={"score": bad_input, "train": bug})
    a, _ = q.submit("score", {})
    b, _ = q.submit("train", {})
    with caplog.at_level("ERROR", logger="curator.jobs"):
        w.start()
        try:
            ja, jb = _wait(q, a.id), _wait(q, b.id)
        finally:
            w.stop()
    assert ja.status == "failed" and ja.error == "x.parquet [path]: no such shard" and ja.attempts == 1
    assert jb.status == "failed" and jb.attempts == 1
    assert jb.error == "ZeroDivisionError: oops in <runs>/jobs/x.pt (traceback in the worker's log)", jb.error
    assert jb.message == f"failed: {jb.error}" and "\n" not in jb.error
    assert "Traceback" not in jb.log_tail and str(tmp_path) not in jb.log_tail + jb.error
    logged = [r for r in caplog.records if r.exc_info and f"job {b.id}" in r.getMessage()]
    assert logged and logged[0].exc_info[0] is ZeroDivisionError  # the whole traceback, server side


def _start_worker(env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "curator.cli", "worker", "--poll", "0.1"], cwd=REPO, env=env,
                            stdout=log.open("ab"), stderr=subprocess.STDOUT, start_new_session=True)


@pytest.mark.slow
def test_killed_worker_training_job_resumes_from_last_epoch(corpus_and_model, tmp_path):
    """kill -9 a `curator worker` mid-training; a new worker re-queues the job once the lease expires and
    resumes from last.pt: every epoch appears exactly once in the history."""
    corpus, _ = corpus_and_model
    url = f"sqlite:///{tmp_path / 'cat.db'}"
    cat = Catalogue(url)
    cat.register_corpus(corpus)
    q = JobQueue(cat)
    job, _ = q.submit("train", {"head": "evidential", "epochs": 6, "batch_size": 8, "threads": 1, "patience": 50,
                                "model": {"embed_dim": 16}})
    env = {**os.environ, "CURATOR_CATALOGUE": url, "CURATOR_SCORES": str(tmp_path / "scores"),
           "CURATOR_RUNS": str(tmp_path / "runs"), "CURATOR_JOB_LEASE_S": "2", "PYTHONPATH": str(REPO)}
    p = _start_worker(env, tmp_path / "w1.log")
    try:
        _wait(q, job.id, until=lambda j: (j.checkpoint or {}).get("epoch", -1) >= 1 or j.finished, timeout=180)
    finally:
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
    killed = q.get(job.id)
    assert killed.status == "running" and killed.attempts == 1  # the dead worker still "holds" it
    p2 = _start_worker(env, tmp_path / "w2.log")
    try:
        done = _wait(q, job.id, timeout=240)
    finally:
        p2.send_signal(signal.SIGTERM)
        p2.wait(30)
    assert done.status == "succeeded", (done.error, (tmp_path / "w2.log").read_text()[-2000:])
    assert done.attempts == 2 and "stopped heartbeating" in done.log_tail and "resuming from" in done.log_tail
    history = json.loads((Path(done.result["run_dir"]) / "history.json").read_text())["history"]
    assert [h["epoch"] for h in history] == list(range(6))
    model = cat.get_model(done.result["model_id"])
    assert Path(model.uri).exists() and model.head == "evidential"
