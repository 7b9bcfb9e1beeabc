"""End to end over HTTP against a real uvicorn server: register a synthetic corpus, train a small model,
score it, select by every strategy, retrain from a selection."""

from __future__ import annotations

import io

import pyarrow.parquet as pq
import pytest

from tests.api.conftest import MODEL, wait_job


def test_openapi_and_docs(server, http):
    spec = http.get("/openapi.json").json()
    for p in ("/v1/shards", "/v1/shards/{shard_id}", "/v1/models", "/v1/models/{model_id}", "/v1/scoring-runs",
              "/v1/scoring-runs/{run_id}", "/v1/scores", "/v1/scenarios/{scenario_id}", "/v1/selections",
              "/v1/selections/{selection_id}", "/v1/selections/{selection_id}/ids", "/v1/training-jobs",
              "/v1/jobs", "/v1/jobs/{job_id}", "/v1/jobs/{job_id}/cancel", "/healthz", "/metrics"):
        assert p in spec["paths"], p
    assert "examples" in str(spec["components"]["schemas"]["SelectionCreate"])
    assert http.get("/docs").status_code == 200


def test_registered_and_trained(http, trained, corpus):
    assert len(trained["shards"]) == 2
    assert sum(s["scenario_count"] for s in trained["shards"]) == 40
    page = http.get("/v1/shards").json()
    assert [s["id"] for s in page["items"]] == [s["id"] for s in trained["shards"]]
    one = http.get(f"/v1/shards/{trained['shards'][0]['id']}").json()
    assert one["checksum"] == trained["shards"][0]["checksum"]
    m = http.get(f"/v1/models/{trained['model_id']}").json()
    assert m["head"] == "evidential" and m["config"]["model"]["embed_dim"] == MODEL["embed_dim"]
    assert m["lineage"] == [] and m["training_selection"] is None
    assert trained["train_job"]["progress"] == 1.0 and trained["train_job"]["log_tail"]
    # registering again is idempotent (same rows)
    again = http.post("/v1/shards", json={"path": str(corpus)}).json()["shards"]
    assert [s["id"] for s in again] == [s["id"] for s in trained["shards"]]


def test_scores_pages_and_scenario(http, scored):
    run = http.get(f"/v1/scoring-runs/{scored['run_id']}").json()
    assert run["status"] == "succeeded" and run["shards_done"] == 2
    seen, token = [], None
    while True:
        params = {"run": scored["run_id"], "limit": 37}
        if token:
            params["page_token"] = token
        page = http.get("/v1/scores", params=params).json()
        seen += page["items"]
        token = page["next_page_token"]
        if not token:
            break
    keys = [(r["scenario_id"], r["track_id"]) for r in seen]
    assert len(keys) == len(set(keys)) > 0
    us = [r["u_agent"] for r in seen]
    assert us == sorted(us, reverse=True)
    asc = http.get("/v1/scores", params={"run": scored["run_id"], "order": "asc", "limit": 5}).json()["items"]
    assert asc[0]["u_agent"] == min(us)
    beh = seen[0]["behaviour"]
    only = http.get("/v1/scores", params={"run": scored["run_id"], "behaviour": beh, "limit": 1000}).json()["items"]
    assert only and all(r["behaviour"] == beh for r in only)
    sh = seen[0]["shard_id"]
    only = http.get("/v1/scores", params={"run": scored["run_id"], "shard": sh, "limit": 1000}).json()["items"]
    assert only and all(r["shard_id"] == sh for r in only)
    sid = seen[0]["scenario_id"]
    scn = http.get(f"/v1/scenarios/{sid}", params={"run": scored["run_id"]}).json()
    assert scn["scenario_id"] == sid and scn["agents"] and scn["score_max"] == pytest.approx(seen[0]["u_agent"])
    png = http.get(f"/v1/scenarios/{sid}", params={"run": scored["run_id"], "plot": "png"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert http.get("/v1/scenarios/nope", params={"run": scored["run_id"]}).status_code == 404


@pytest.fixture(scope="module")
def selections(http, scored):
    out = {}
    for strategy in ("random", "uncertainty", "error", "uncertainty-diverse"):
        r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": strategy, "budget": 10,
                                              "seed": 1})
        assert r.status_code == 201, r.text
        out[strategy] = r.json()
    return out


def test_select_each_strategy(http, scored, selections, server):
    for strategy, man in selections.items():
        assert man["strategy"] == strategy and man["count"] == 10 and man["counts"]["selected"] == 10
        assert man["created"] is True and len(man["content_sha256"]) == 64
        got = http.get(f"/v1/selections/{man['id']}").json()
        assert got["content_sha256"] == man["content_sha256"]
        ids, token = [], None
        while True:
            page = http.get(man["ids_url"], params={"limit": 3, **({"page_token": token} if token else {})}).json()
            ids += page["items"]
            token = page["next_page_token"]
            if not token:
                break
        assert len(ids) == len(set(ids)) == 10
        pq_resp = http.get(man["ids_url"], params={"format": "parquet"})
        assert pq_resp.headers["content-type"] == "application/vnd.apache.parquet"
        assert pq.read_table(io.BytesIO(pq_resp.content)).column("scenario_id").to_pylist() == ids
        acc = http.get(man["ids_url"], headers={"Accept": "application/vnd.apache.parquet"})
        assert acc.content == pq_resp.content
    # most uncertain scenario first, by the field the manifest says (u_top for runs scored by this version),
    # computed here from the run's score files
    field = selections["uncertainty"]["inputs"]["score_field"]
    assert field == "u_top"
    run_dir = server.root / "scores" / f"run={scored['run_id']}"
    rows = pq.ParquetDataset(sorted(str(f) for f in run_dir.glob("*.parquet"))).read().to_pylist()
    best: dict[str, float] = {}
    for row in rows:
        if row["scored"]:
            best[row["scenario_id"]] = max(best.get(row["scenario_id"], float("-inf")), row[field])
    unc_ids = http.get(selections["uncertainty"]["ids_url"]).json()["items"]
    assert unc_ids[0] == min(best, key=lambda sid: (-best[sid], sid))
    # the same request again: the same manifest, not a new row
    r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "random", "budget": 10, "seed": 1})
    assert r.status_code == 200 and r.json()["id"] == selections["random"]["id"] and r.json()["created"] is False


def test_select_under_a_budget_of_scored_agents(http, scored, server):
    """"N agents" over HTTP: the top-U prefix whose scored agents (counted here from the score files) fit."""
    run_dir = server.root / "scores" / f"run={scored['run_id']}"
    rows = pq.ParquetDataset(sorted(str(f) for f in run_dir.glob("*.parquet"))).read().to_pylist()
    agents: dict[str, int] = {}
    for row in rows:
        agents[row["scenario_id"]] = agents.get(row["scenario_id"], 0) + bool(row["scored"])
    r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty",
                                          "budget": "25 agents", "include_ids": True})
    assert r.status_code == 201, r.text
    man = r.json()
    ids = http.get(man["ids_url"]).json()["items"]
    assert man["budget"] == {"kind": "agents", "value": 25}
    assert man["counts"]["agents_selected"] == sum(agents[i] for i in ids) <= 25
    assert man["counts"]["agents_pool"] == sum(agents.values())
    r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty",
                                          "budget": {"kind": "agents", "value": sum(agents.values()) + 1}})
    assert r.status_code == 422 and "more than the pool" in r.json()["detail"]


def test_retrain_from_selection(http, scored, selections):
    sel = selections["uncertainty-diverse"]
    r = http.post("/v1/training-jobs", json={"init_model": scored["model_id"], "selection": sel["id"], "epochs": 1,
                                             "batch_size": 4, "model": MODEL})
    assert r.status_code == 202 and r.headers["location"] == f"/v1/jobs/{r.json()['job']['id']}"
    assert r.json()["job"]["kind"] == "retrain"
    job = wait_job(http, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    assert job["result"]["num_train"] <= 10
    child = http.get(f"/v1/models/{job['result']['model_id']}").json()
    assert child["parent_id"] == scored["model_id"] and child["training_selection_id"] == sel["id"]
    assert [s["id"] for s in child["lineage"]] == [scored["model_id"]]
    assert child["training_selection"]["content_sha256"] == sel["content_sha256"]
    models = http.get("/v1/models").json()["items"]
    assert {m["id"] for m in models} >= {scored["model_id"], child["id"]}
