"""Curation over HTTP: policies and rounds, promotion / rollback with reasons, retention plans
(plan as write, apply / revert as admin only, byte-exact), against the real uvicorn server."""

from __future__ import annotations

import hashlib

from tests.api.conftest import wait_job


def _digests(d):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(d.glob("*.parquet"))}


def test_promote_rollback_and_events(http, reader, scored):
    mid = scored["model_id"]
    r = http.post(f"/v1/models/{mid}/promote", json={"reason": "first production model"})
    assert r.status_code == 200, r.text
    assert r.json()["stage"] == "production"
    prod = http.get("/v1/models", params={"stage": "production"}).json()["items"]
    assert [m["id"] for m in prod] == [mid]
    ev = http.get(f"/v1/models/{mid}/events").json()["items"]
    assert ev[0]["to_stage"] == "production" and ev[0]["reason"] == "first production model"
    assert ev[0]["actor"].startswith("key:")
    assert reader.post(f"/v1/models/{mid}/promote", json={"reason": "x"}).status_code == 403
    r = http.post(f"/v1/models/{mid}/promote", json={"reason": ""})
    assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json")
    r = http.post("/v1/models/rollback", json={"reason": "nothing earlier"})
    assert r.status_code == 409 and "no earlier production model" in r.json()["detail"]
    # scoring defaults to the production model
    r = http.post("/v1/scoring-runs", json={"shard_ids": [scored["shards"][0]["id"]]})
    assert r.status_code == 202, r.text
    run = http.get(f"/v1/scoring-runs/{r.json()['scoring_run_id']}").json()
    assert run["model_id"] == mid
    assert wait_job(http, r.json()["job"]["id"])["status"] == "succeeded"


def test_policy_create_list_and_round_now(http, server, scored):
    src = server.data / "incoming"
    src.mkdir(exist_ok=True)
    spec = {"source": str(src), "gate": {"validation": str(server.data / "corpus")},
            "schedule": {"interval_s": 86400}, "retrain": {"epochs": 1}}
    r = http.post("/v1/policies", json={"name": "nightly-http", "spec": spec})
    assert r.status_code == 201, r.text
    pol = r.json()
    assert r.headers["Location"] == f"/v1/policies/{pol['id']}" and pol["spec"]["strategy"] == "uncertainty"
    assert http.post("/v1/policies", json={"name": "nightly-http", "spec": spec}).status_code == 409
    bad = http.post("/v1/policies", json={"name": "bad", "spec": {**spec, "schedule": {"cron": "61 * * * *"}}})
    assert bad.status_code == 422
    assert [p["name"] for p in http.get("/v1/policies").json()["items"]] == ["nightly-http"]
    r = http.post(f"/v1/policies/{pol['id']}/rounds")
    assert r.status_code == 202 and r.headers["Location"] == f"/v1/jobs/{r.json()['job']['id']}"
    job = wait_job(http, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    [rnd] = http.get(f"/v1/policies/{pol['id']}/rounds").json()["items"]
    assert rnd["status"] == "succeeded" and rnd["report"]["arrived"]["shards"] == 0
    assert rnd["report"]["decision"] == {"promoted": False, "reason": "nothing arrived: no retraining"}


def test_retention_plan_apply_revert(http, admin, server, scored):
    corpus = server.data / "corpus"
    before = _digests(corpus)
    total = sum(s["bytes"] for s in http.get("/v1/shards").json()["items"])
    r = http.post("/v1/retention-plans", json={"budget": total // 2, "run_id": scored["run_id"]})
    assert r.status_code == 201, r.text
    plan = r.json()
    assert plan["kept_bytes"] <= total // 2 and plan["drop_count"] > 0 and plan["status"] == "planned"
    png = http.get(plan["plot_url"])
    assert png.status_code == 200 and png.content[:4] == b"\x89PNG"
    full = http.get(f"/v1/retention-plans/{plan['plan_id']}", params={"include_ids": "true"}).json()
    assert len(full["keep"]) == plan["keep_count"] and len(full["drop"]) == plan["drop_count"]
    assert http.post("/v1/retention-plans", json={"budget": "25%", "run_id": scored["run_id"]}).status_code == 422
    assert http.post(f"/v1/retention-plans/{plan['plan_id']}/apply").status_code == 403  # write is not admin
    assert _digests(corpus) == before  # planning and a refused apply touch nothing
    r = admin.post(f"/v1/retention-plans/{plan['plan_id']}/apply")
    assert r.status_code == 200, r.text
    assert r.json()["status"] == "applied" and r.json()["moves"]
    assert _digests(corpus) != before
    r = admin.post(f"/v1/retention-plans/{plan['plan_id']}/revert")
    assert r.status_code == 200 and r.json()["status"] == "reverted"
    assert _digests(corpus) == before  # byte for byte
    assert admin.post(f"/v1/retention-plans/{plan['plan_id']}/revert").status_code == 409


def test_keys_are_never_logged(http, server, scored):
    http.get("/v1/shards")
    http.get("/v1/shards", headers={"Authorization": "Bearer cur_wrong_key"})
    log = server.log_text()
    for secret in server.keys.values():
        assert secret not in log and secret[12:] not in log


def test_request_body_limit(http, server):
    big = {"name": "x", "spec": {"source": "/x" * 600_000}}  # ~1.2 MB of JSON
    r = http.post("/v1/policies", json=big)
    assert r.status_code == 413 and r.headers["content-type"].startswith("application/problem+json")

    def chunks():
        for _ in range(40):
            yield b"x" * 65536  # 2.6 MB, no Content-Length (chunked)

    r = http.post("/v1/policies", content=chunks(), headers={"Content-Type": "application/json"})
    assert r.status_code == 413
    assert http.get("/healthz").status_code == 200  # the server is fine afterwards
