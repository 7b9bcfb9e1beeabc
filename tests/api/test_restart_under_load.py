"""kill -9 the server while concurrent clients query scores and create selections (retrying with their
Idempotency-Key) and a scoring job runs: after the restart every client operation completes exactly
once, no request ever gets a 500, and the job's rows are neither lost nor duplicated."""

from __future__ import annotations

import threading
import time
from collections import Counter

import httpx
import pyarrow.parquet as pq
import pytest

from tests.api.conftest import SMALL, client_for, wait_job

CLIENTS, OPS = 6, 6


@pytest.mark.slow
def test_kill_under_concurrent_clients(server, http, scored):
    from curator.corpus import generate_corpus

    corpus = server.data / "load-corpus"
    generate_corpus(corpus, 32, 4, seed=17, config=SMALL, workers=1)
    shards = http.post("/v1/shards", json={"path": str(corpus)}).json()["shards"]
    r = http.post("/v1/scoring-runs", json={"model_id": scored["model_id"], "shard_ids": [s["id"] for s in shards],
                                            "batch_size": 1})
    job_id, run_id = r.json()["job"]["id"], r.json()["scoring_run_id"]
    statuses: Counter = Counter()
    results: dict[str, int] = {}
    lock = threading.Lock()

    def client(i: int) -> None:
        with client_for(server, "write") as c:
            c.timeout = httpx.Timeout(20.0)
            for n in range(OPS):
                key = f"load-{i}-{n}"
                body = {"run_id": scored["run_id"], "strategy": "random", "budget": "5", "seed": 1000 * i + n}
                while True:  # a client that retries until it gets an answer, with the same key
                    try:
                        q = c.get("/v1/scores", params={"run": scored["run_id"], "limit": 20})
                        r = c.post("/v1/selections", json=body, headers={"Idempotency-Key": key})
                    except httpx.TransportError:
                        time.sleep(0.2)
                        continue
                    with lock:
                        statuses[q.status_code] += 1
                        statuses[r.status_code] += 1
                    if r.status_code == 409:  # the first attempt is still in flight (or died with the server)
                        time.sleep(0.5)
                        continue
                    assert q.status_code == 200 and len(q.json()["items"]) == 20
                    assert r.status_code in (200, 201), r.text
                    with lock:
                        results[key] = r.json()["id"]
                    break

    threads = [threading.Thread(target=client, args=(i,)) for i in range(CLIENTS)]
    for t in threads:
        t.start()
    time.sleep(2.0)
    server.kill()  # mid-flight: requests in progress, the scoring job part-way
    time.sleep(0.5)
    server.start()
    for t in threads:
        t.join(300)
    assert not any(t.is_alive() for t in threads)
    assert statuses[500] == 0 and len(results) == CLIENTS * OPS
    assert len(set(results.values())) == CLIENTS * OPS  # every operation made exactly one selection
    job = wait_job(http, job_id, timeout=240)
    assert job["status"] == "succeeded", job
    run = http.get(f"/v1/scoring-runs/{run_id}").json()
    keys: Counter = Counter()
    for f in (server.root / "scores" / f"run={run_id}").glob("shard=*.parquet"):
        t = pq.read_table(f, columns=["scenario_id", "track_id"])
        keys.update(zip(t.column("scenario_id").to_pylist(), t.column("track_id").to_pylist()))
    assert sum(keys.values()) == run["rows"] == len(keys)  # 0 lost, 0 duplicated
