"""Scoring on Ray (local cluster, 2 CPUs) writes exactly the score files of the local pipeline,
resumes like it, and runs through the CLI and the score job."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from curator.score import register_model, score
from storage.catalogue import Catalogue
from storage.errors import ValueRangeError
from tests.helpers import tiny_corpus_and_model

ray = pytest.importorskip("ray")  # the [ray] extra; `make test` installs it
REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    d = tmp_path_factory.mktemp("ray")
    _, model = tiny_corpus_and_model(d, scenarios=48, seed=9)
    from curator.score_ray import RayExecutor

    ex = RayExecutor(num_cpus=2)
    yield d, model, ex
    RayExecutor.shutdown()


def _tables(root: Path, run_id: int) -> dict[str, object]:
    return {p.name: pq.read_table(p) for p in sorted((root / f"run={run_id}").glob("*.parquet"))}


@pytest.mark.slow
def test_ray_scoring_equals_local_and_resumes(setup, tmp_path):
    d, model_path, ex = setup
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    shards = cat.register_corpus(d / "corpus")
    local = score(cat, model_path, scores_root=tmp_path / "local", progress=False)
    # a run whose first shard was scored before a crash (file written, catalogue not told)
    model = register_model(cat, model_path)
    run = cat.create_scoring_run(model.id, [s.id for s in shards])
    from curator.score import ShardTask, run_shard_task

    first = shards[0]
    run_shard_task(ShardTask(run.id, model.id, model.uri, first.id, first.uri, first.checksum, first.scenario_count,
                             str(tmp_path / "ray")))
    pre = (tmp_path / "ray" / f"run={run.id}" / f"shard={first.id}.parquet").stat().st_mtime_ns
    done = score(cat, run_id=run.id, scores_root=tmp_path / "ray", progress=False, executor=ex)
    assert done.status == "succeeded" and done.shards_done == 4 and done.rows == local.rows
    assert len(ex.worker_pids) >= 1 and os.getpid() not in ex.worker_pids  # scored in Ray actors
    assert (tmp_path / "ray" / f"run={run.id}" / f"shard={first.id}.parquet").stat().st_mtime_ns == pre  # adopted
    a, b = _tables(tmp_path / "local", local.id), _tables(tmp_path / "ray", run.id)
    assert list(a) == list(b)
    for name in a:
        assert a[name].equals(b[name])  # same rows, same values, same order


@pytest.mark.slow
def test_ray_engine_from_the_cli(setup, tmp_path):
    d, model_path, _ = setup
    env = {**os.environ, "CURATOR_CATALOGUE": f"sqlite:///{tmp_path / 'cat.db'}",
           "CURATOR_SCORES": str(tmp_path / "scores"), "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-m", "curator.cli", "shards", "add", str(d / "corpus")], env=env, check=True,
                   capture_output=True)
    p = subprocess.run([sys.executable, "-m", "curator.cli", "score", "--model", str(model_path), "--engine", "ray",
                        "--actors", "2"], env=env, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    run_id = int(p.stdout.strip().splitlines()[-1])
    assert len(_tables(tmp_path / "scores", run_id)) == 4
    bad = subprocess.run([sys.executable, "-m", "curator.cli", "score", "--model", str(model_path), "--engine",
                          "spark"], env=env, capture_output=True, text=True)
    assert bad.returncode == 2 and "unknown engine 'spark'" in bad.stderr


@pytest.mark.slow
def test_score_job_with_the_ray_engine(setup, tmp_path):
    """The API's `engine: ray` reaches the worker as the job payload; the job scores through Ray."""
    import time

    from jobs.queue import JobQueue
    from jobs.worker import Worker

    d, model_path, _ = setup
    cat = Catalogue(f"sqlite:///{tmp_path / 'cat.db'}")
    cat.register_corpus(d / "corpus")
    model = register_model(cat, model_path)
    q = JobQueue(cat)
    job, _ = q.submit("score", {"model_id": model.id, "engine": "ray", "ray_actors": 2})
    with pytest.raises(ValueRangeError, match="'spark'") as bad:  # the queue checks the payload
        q.submit("score", {"model_id": model.id, "engine": "spark"})
    assert bad.value.field == "engine"
    w = Worker(cat, tmp_path / "scores", tmp_path / "runs", poll_s=0.05).start()
    try:
        t0 = time.time()
        while not q.get(job.id).finished and time.time() - t0 < 240:
            time.sleep(0.2)
    finally:
        w.stop()
    done = q.get(job.id)
    assert done.status == "succeeded", done.error
    assert len(_tables(tmp_path / "scores", done.result["scoring_run_id"])) == 4
