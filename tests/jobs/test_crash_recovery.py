"""Crash recovery under SIGKILL at random points (several seeds): a `curator worker` process is
killed and restarted until its job finishes; the result must equal an uninterrupted run — the same
score rows (0 lost, 0 duplicated) and, for training, the same final weights (resume restores
optimizer, schedule and RNG state, so the run is bit-for-bit the uninterrupted one)."""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest
import torch

from curator.score import register_model, score
from jobs.queue import JobQueue
from storage.catalogue import Catalogue
from tests.helpers import tiny_corpus_and_model

REPO = Path(__file__).resolve().parents[2]
TRAIN = {"head": "evidential", "epochs": 5, "batch_size": 8, "threads": 1, "patience": 50, "seed": 3,
         "model": {"embed_dim": 16}}


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    return tiny_corpus_and_model(tmp_path_factory.mktemp("crash"), scenarios=60, seed=13, shard_size=6)


def _env(tmp: Path, url: str) -> dict:
    return {**os.environ, "CURATOR_CATALOGUE": url, "CURATOR_SCORES": str(tmp / "scores"),
            "CURATOR_RUNS": str(tmp / "runs"), "CURATOR_JOB_LEASE_S": "1.5", "PYTHONPATH": str(REPO)}


def _run_with_kills(q: JobQueue, job_id: int, env: dict, log: Path, rng: random.Random,
                    max_kills: int = 3, timeout: float = 300) -> tuple:
    """Start workers and SIGKILL each at a seeded random point of the job's progress (so every kill lands
    mid-job, on a fast box as on a slow one), until the job has finished. Returns (job, kills)."""
    targets = sorted(rng.uniform(0.1, 0.85) for _ in range(max_kills))
    kills, t0 = 0, time.time()
    while time.time() - t0 < timeout:
        p = subprocess.Popen([sys.executable, "-m", "curator.cli", "worker", "--poll", "0.1"], cwd=REPO, env=env,
                             stdout=log.open("ab"), stderr=subprocess.STDOUT, start_new_session=True)
        target = targets[kills] if kills < len(targets) else None
        attempt = q.get(job_id).attempts
        while time.time() - t0 < timeout:
            j = q.get(job_id)
            if j.finished:
                break
            if (target is not None and j.status == "running" and j.attempts > attempt and j.progress >= target):
                break
            time.sleep(0.02)
        if q.get(job_id).finished:
            p.send_signal(signal.SIGTERM)
            p.wait(30)
            return q.get(job_id), kills
        os.killpg(p.pid, signal.SIGKILL)
        p.wait()
        kills += 1
    raise AssertionError(f"job {job_id} not finished: {q.get(job_id)}")


def _rows(root: Path, run_id: int) -> list[tuple]:
    rows = []
    for f in sorted((root / f"run={run_id}").glob("*.parquet")):
        t = pq.read_table(f, columns=["scenario_id", "track_id", "u_agent", "minADE"])
        rows += list(zip(*[t.column(c).to_pylist() for c in t.column_names]))
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1])
def test_scoring_survives_random_kills(corpus, tmp_path, seed):
    corpus_dir, model_path = corpus
    url = f"sqlite:///{tmp_path / 'cat.db'}"
    cat = Catalogue(url)
    cat.register_corpus(corpus_dir)
    model = register_model(cat, model_path)
    reference = score(cat, model_path, scores_root=tmp_path / "reference", batch_size=2, progress=False)
    q = JobQueue(cat)
    job, _ = q.submit("score", {"model_id": model.id, "batch_size": 2}, max_attempts=10)
    done, kills = _run_with_kills(q, job.id, _env(tmp_path, url), tmp_path / "w.log", random.Random(seed))
    assert done.status == "succeeded", (done.error, (tmp_path / "w.log").read_text()[-3000:])
    run = cat.get_run(done.result["scoring_run_id"])
    got, want = _rows(tmp_path / "scores", run.id), _rows(tmp_path / "reference", reference.id)
    assert len(got) == len(set(got)) == len(want) == run.rows  # 0 lost, 0 duplicated
    assert got == want  # and the same values as the uninterrupted run
    assert kills >= 1 and done.attempts == kills + 1  # every kill interrupted a running attempt
    print(f"seed {seed}: {kills} kills survived, {len(got)} rows compared")


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0])
def test_training_survives_random_kills_bit_for_bit(corpus, tmp_path, seed):
    corpus_dir, _ = corpus
    url = f"sqlite:///{tmp_path / 'cat.db'}"
    cat = Catalogue(url)
    cat.register_corpus(corpus_dir)
    q = JobQueue(cat)
    ref_job, _ = q.submit("train", TRAIN)
    ref, _ = _run_with_kills(q, ref_job.id, _env(tmp_path, url), tmp_path / "ref.log", random.Random(0), max_kills=0)
    assert ref.status == "succeeded", ref.error
    job, _ = q.submit("train", {**TRAIN, "tag": "killed"}, max_attempts=10)
    done, kills = _run_with_kills(q, job.id, _env(tmp_path, url), tmp_path / "w.log", random.Random(100 + seed))
    assert done.status == "succeeded", (done.error, (tmp_path / "w.log").read_text()[-3000:])
    import json

    hist = json.loads((Path(done.result["run_dir"]) / "history.json").read_text())["history"]
    assert [h["epoch"] for h in hist] == list(range(TRAIN["epochs"]))
    a = torch.load(Path(ref.result["run_dir"]) / "last.pt", weights_only=False)["state_dict"]
    b = torch.load(Path(done.result["run_dir"]) / "last.pt", weights_only=False)["state_dict"]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)  # bit for bit
    assert kills >= 1 and done.attempts == kills + 1
    print(f"seed {seed}: {kills} kills survived, resumed {done.attempts - 1} times")


def _start(env: dict, log: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "curator.cli", "worker", "--poll", "0.1"], cwd=REPO, env=env,
                            stdout=log.open("ab"), stderr=subprocess.STDOUT, start_new_session=True)


@pytest.mark.slow
def test_two_workers_under_kills_lose_and_duplicate_no_rows(corpus, tmp_path):
    """Two `curator worker` processes (each with a short and a long lane) on one catalogue: a training
    and two scoring runs, with one worker SIGKILLed mid-scoring at seeded random points and restarted.
    Every run has exactly the uninterrupted run's rows, and scoring ran beside the training."""
    corpus_dir, model_path = corpus
    url = f"sqlite:///{tmp_path / 'cat.db'}"
    cat = Catalogue(url)
    cat.register_corpus(corpus_dir)
    model = register_model(cat, model_path)
    reference = _rows(tmp_path / "reference", score(cat, model_path, scores_root=tmp_path / "reference",
                                                    batch_size=2, progress=False).id)
    q = JobQueue(cat)
    train, _ = q.submit("train", {**TRAIN, "epochs": 2}, max_attempts=10)
    jobs = [q.submit("score", {"model_id": model.id, "batch_size": 2, "tag": i}, max_attempts=10)[0].id
            for i in range(2)]
    env, log, rng = _env(tmp_path, url), tmp_path / "w.log", random.Random(7)
    procs = [_start(env, log), _start(env, log)]
    kills, t0 = 0, time.time()
    try:
        while not all(q.get(j).finished for j in jobs + [train.id]):
            assert time.time() - t0 < 400, [q.get(j) for j in jobs + [train.id]]
            victim = rng.randrange(2)
            target = rng.uniform(0.1, 0.8)
            held = [q.get(j) for j in jobs]
            if kills < 2 and any(j.status == "running" and f":{procs[victim].pid}:" in (j.worker_id or "")
                                 and j.progress >= target for j in held):
                os.killpg(procs[victim].pid, signal.SIGKILL)
                procs[victim].wait()
                kills += 1
                procs[victim] = _start(env, log)
            time.sleep(0.05)
    finally:
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                p.wait(30)
    done = [q.get(j) for j in jobs]
    assert all(j.status == "succeeded" for j in done) and q.get(train.id).status == "succeeded", \
        ([j.error for j in done], log.read_text()[-3000:])
    for j in done:
        run = cat.get_run(j.result["scoring_run_id"])
        got = _rows(tmp_path / "scores", run.id)
        assert len(got) == len(set(got)) == run.rows == len(reference) and got == reference  # 0 lost, 0 duplicated
    assert kills >= 1 and sum(j.attempts for j in done) >= len(done) + kills  # every kill hit a running attempt
    # scoring was not queued behind the training: some scoring attempt started before the training finished
    t = q.get(train.id)
    assert min(j.started_at for j in done) < t.finished_at
    workers = {ln.split(" on ")[1] for j in done for ln in (j.log_tail or "").splitlines() if ln.startswith("attempt")}
    assert len(workers) >= 2, workers  # the jobs were spread over more than one worker process
    print(f"{kills} kills, {sum(j.attempts for j in done)} scoring attempts on {len(workers)} workers")
