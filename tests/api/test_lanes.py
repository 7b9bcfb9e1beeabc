"""Worker lanes over HTTP (issue 19.5): while a long training runs in the server's embedded worker, a
scoring job is not queued behind it, and a queued job shows its lane, queue position and ETA."""

from __future__ import annotations

import time

from tests.api.conftest import MODEL, wait_job


def test_scoring_does_not_wait_behind_a_training(server, http, trained):
    long = http.post("/v1/training-jobs", json={"epochs": 5000, "batch_size": 8, "model": MODEL})
    assert long.status_code == 202, long.text
    long_id = long.json()["job"]["id"]
    try:
        wait_job(http, long_id, timeout=60, until=("running", "failed", "succeeded", "cancelled"))
        nxt = http.post("/v1/training-jobs", json={"epochs": 1, "batch_size": 8, "model": MODEL}).json()["job"]
        assert nxt["status"] == "queued" and nxt["lane"] == "long" and nxt["queue_position"] == 1
        assert nxt["eta_s"] is not None and nxt["eta_s"] > 0  # the earlier training's duration is known
        queued = http.get(f"/v1/jobs/{nxt['id']}").json()
        assert (queued["lane"], queued["queue_position"]) == ("long", 1) and queued["eta_s"] > 0
        assert http.get(f"/v1/jobs/{long_id}").json()["queue_position"] is None
        r = http.post("/v1/scoring-runs", json={"model_id": trained["model_id"]})
        assert r.status_code == 202 and r.json()["job"]["lane"] == "short", r.text
        t0 = time.monotonic()
        scored = wait_job(http, r.json()["job"]["id"], timeout=120)
        assert scored["status"] == "succeeded", scored
        assert http.get(f"/v1/jobs/{long_id}").json()["status"] == "running"  # the training is still going
        print(f"scoring finished in {time.monotonic() - t0:.1f} s while training job {long_id} ran")
        assert http.get("/healthz").json()["worker"]["lanes"] == {"short": 1, "long": 1}
        http.post(f"/v1/jobs/{nxt['id']}/cancel")
    finally:
        http.post(f"/v1/jobs/{long_id}/cancel")
    assert wait_job(http, long_id, timeout=120)["status"] == "cancelled"
