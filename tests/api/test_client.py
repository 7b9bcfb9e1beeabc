"""curator.client against the real server: typed calls, CuratorAPIError with the problem, wait_for_job."""

from __future__ import annotations

import io

import pyarrow.parquet as pq
import pytest

from curator.client import CuratorAPIError, CuratorClient, JobFailed


def test_client_round_trip(server, scored):
    with CuratorClient(server.base, api_key=server.keys["write"]) as c:
        assert c.health()["status"] == "ok"
        assert [s["id"] for s in c.iter_shards(limit=1)][:2] == [s["id"] for s in scored["shards"]]
        assert c.get_model(scored["model_id"])["id"] == scored["model_id"]
        rows = list(c.iter_scores(scored["run_id"], limit=50))
        assert len(rows) == len({(r["scenario_id"], r["track_id"]) for r in rows}) > 50
        assert c.scores(scored["run_id"], limit=3)["items"] == rows[:3]
        sid = rows[0]["scenario_id"]
        assert c.scenario(sid, scored["run_id"])["agents"]
        assert c.scenario_plot(sid, scored["run_id"])[:4] == b"\x89PNG"
        sel = c.create_selection(scored["run_id"], "uncertainty", "25%", include_ids=True)
        assert c.all_selection_ids(sel["id"]) == sel["scenario_ids"]
        pq_ids = pq.read_table(io.BytesIO(c.selection_parquet(sel["id"]))).column("scenario_id").to_pylist()
        assert pq_ids == sel["scenario_ids"]
        assert c.get_scoring_run(scored["run_id"])["status"] == "succeeded"
        assert "curator_http_requests_total" in c.metrics()
        with pytest.raises(CuratorAPIError) as e:
            c.get_shard(987654)
        assert e.value.status == 404 and e.value.problem["field"] == "shard_id" and "987654" in e.value.detail
        with pytest.raises(CuratorAPIError) as e:
            c.create_selection(scored["run_id"], "uncertainty", "lots")
        assert e.value.status == 422
        job = c.create_training_job(epochs=500, batch_size=8, model={"embed_dim": 16})["job"]
        with pytest.raises(TimeoutError):
            c.wait_for_job(job["id"], timeout=0.5, poll=0.1)
        c.cancel_job(job["id"])
        with pytest.raises(JobFailed):
            c.wait_for_job(job["id"], timeout=120, raise_on_failure=True)
        assert c.wait_for_job(job["id"])["status"] == "cancelled"
        assert job["id"] in [j["id"] for j in c.list_jobs(status="cancelled")["items"]]
    with CuratorClient(server.base, api_key=server.keys["read"]) as ro:
        with pytest.raises(CuratorAPIError) as e:
            ro.register_shards(str(server.data))
        assert e.value.status == 403
    with CuratorClient(server.base, api_key="") as anon:
        with pytest.raises(CuratorAPIError) as e:
            anon.list_jobs()
        assert e.value.status == 401
