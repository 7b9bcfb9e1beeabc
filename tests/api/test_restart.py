"""kill -9 the server while a scoring job runs; after the restart the job is re-queued (lease expiry)
and resumes from its last finished shard: every agent is scored exactly once."""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

import pyarrow.parquet as pq

from storage.shards import ShardReader
from tests.api.conftest import SMALL, wait_job


def test_restart_while_scoring_loses_and_duplicates_nothing(server, http, trained):
    from curator.corpus import generate_corpus

    corpus = server.data / "restart-corpus"
    generate_corpus(corpus, 96, 8, seed=11, config=SMALL, workers=1)
    shards = http.post("/v1/shards", json={"path": str(corpus)}).json()["shards"]
    assert len(shards) == 8
    r = http.post("/v1/scoring-runs", json={"model_id": trained["model_id"], "shard_ids": [s["id"] for s in shards],
                                            "batch_size": 1})
    assert r.status_code == 202
    job_id, run_id = r.json()["job"]["id"], r.json()["scoring_run_id"]
    deadline = time.monotonic() + 120
    while True:  # wait until the job is part-way: some shards done, some not
        run = http.get(f"/v1/scoring-runs/{run_id}").json()
        if 2 <= run["shards_done"] < 8:
            break
        assert run["shards_done"] < 8, "scoring finished before the kill: make it slower"
        assert time.monotonic() < deadline
        time.sleep(0.05)
    server.kill()
    done_at_kill = run["shards_done"]
    server.start()
    job = wait_job(http, job_id, timeout=180)
    assert job["status"] == "succeeded", job
    assert job["attempts"] == 2 and "stopped heartbeating" in job["log_tail"]
    run = http.get(f"/v1/scoring-runs/{run_id}").json()
    assert run["status"] == "succeeded" and run["shards_done"] == 8 and run["shards_failed"] == 0
    assert done_at_kill >= 2
    # the store: one file per shard, rows == what the catalogue counted, each agent once, no scenario lost
    files = sorted((server.root / "scores" / f"run={run_id}").glob("shard=*.parquet"))
    assert len(files) == 8
    rows, keys = 0, Counter()
    for f in files:
        t = pq.read_table(f, columns=["scenario_id", "track_id"])
        rows += t.num_rows
        keys.update(zip(t.column("scenario_id").to_pylist(), t.column("track_id").to_pylist()))
    assert rows == run["rows"] == sum(s["rows"] for s in run["shards"]) == len(keys)
    assert max(keys.values()) == 1
    scenarios_scored = {sid for sid, _ in keys}
    scenarios_in_corpus = {sid for p in sorted(corpus.glob("*.tracks.parquet")) for sid in ShardReader(Path(p)).scenario_ids}
    assert scenarios_scored == scenarios_in_corpus
    # and the API pages over exactly those rows
    seen, token = 0, None
    while True:
        page = http.get("/v1/scores", params={"run": run_id, "limit": 1000, **({"page_token": token} if token else {})})
        seen += len(page.json()["items"])
        token = page.json()["next_page_token"]
        if not token:
            break
    total_scored = sum(pq.read_table(f, columns=["scored"]).column("scored").to_pylist().count(True) for f in files)
    assert seen == total_scored
