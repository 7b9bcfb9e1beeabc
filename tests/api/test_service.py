"""Auth, problem+json errors, idempotency, cancel, cursor pagination under concurrent inserts, health and
metrics — against the real server of conftest.py."""

from __future__ import annotations

import shutil
import threading
import uuid

import httpx

from tests.api.conftest import client_for, wait_job

PROBLEM = "application/problem+json"


def is_problem(r: httpx.Response, status: int) -> dict:
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith(PROBLEM), r.headers
    body = r.json()
    assert body["status"] == status and body["title"] and body["type"].startswith("https://")
    return body


# -- auth ---------------------------------------------------------------------------------------------
def test_auth_401_403(server, http, reader, admin):
    base = server.base
    r = httpx.get(base + "/v1/shards")
    is_problem(r, 401)
    assert r.headers["www-authenticate"].startswith("Bearer")
    r = httpx.get(base + "/v1/shards", headers={"Authorization": "Bearer cur_nope_nope"})
    assert is_problem(r, 401)["detail"] == "invalid or revoked API key"
    is_problem(httpx.get(base + "/v1/jobs", headers={"Authorization": "Basic dXNlcjpwYXNz"}), 401)
    is_problem(httpx.get(base + "/metrics"), 401)
    assert httpx.get(base + "/healthz").json()["database"] == "ok"  # the one open endpoint
    # read cannot mutate; write cannot manage keys
    assert reader.get("/v1/shards").status_code == 200
    is_problem(reader.post("/v1/shards", json={"path": str(server.data)}), 403)
    is_problem(reader.post("/v1/selections", json={"run_id": 1, "strategy": "random", "budget": 1}), 403)
    is_problem(reader.post("/v1/jobs/1/cancel"), 403)
    is_problem(http.get("/v1/keys"), 403)
    is_problem(http.post("/v1/keys", json={"scope": "read"}), 403)
    # admin manages keys; a revoked key is a 401 from then on
    made = admin.post("/v1/keys", json={"scope": "read", "name": "temp"})
    assert made.status_code == 201 and made.json()["key"].startswith("cur_")
    listed = admin.get("/v1/keys").json()["items"]
    assert made.json()["id"] in [k["id"] for k in listed] and all("key" not in k for k in listed)
    temp = {"Authorization": f"Bearer {made.json()['key']}"}
    assert httpx.get(base + "/v1/models", headers=temp).status_code == 200
    assert admin.post(f"/v1/keys/{made.json()['id']}/revoke").json()["revoked_at"]
    is_problem(httpx.get(base + "/v1/models", headers=temp), 401)
    is_problem(admin.post("/v1/keys/999999/revoke"), 404)


# -- errors -------------------------------------------------------------------------------------------
def test_problem_json_errors(server, http, trained, tmp_path):
    is_problem(http.get("/v1/nope"), 404)
    b = is_problem(http.get("/v1/shards/987654"), 404)
    assert b["field"] == "shard_id" and b["instance"] == "/v1/shards/987654"
    is_problem(http.get("/v1/jobs/987654"), 404)
    is_problem(http.get("/v1/models/987654"), 404)
    is_problem(http.get("/v1/scoring-runs/987654"), 404)
    is_problem(http.get("/v1/selections/987654"), 404)
    is_problem(http.get("/v1/scores", params={"run": 987654}), 404)
    b = is_problem(http.get("/v1/shards", params={"limit": 0}), 422)
    assert b["errors"][0]["loc"] == ["query", "limit"]
    is_problem(http.get("/v1/shards", params={"page_token": "garbage"}), 422)
    is_problem(http.get("/v1/shards/abc"), 422)
    is_problem(http.post("/v1/shards", content=b"{not json", headers={"content-type": "application/json"}), 422)
    is_problem(http.post("/v1/selections", json={"run_id": 1, "strategy": "best", "budget": 1}), 422)
    is_problem(http.post("/v1/training-jobs", json={"epochs": 1, "model": {"embed_dimm": 8}}), 422)
    is_problem(http.post("/v1/training-jobs", json={"epochs": 1, "init_model": 987654}), 404)
    is_problem(http.post("/v1/scoring-runs", json={"model_id": 987654}), 404)
    is_problem(http.delete("/v1/shards"), 405)
    run_id = http.get("/v1/scoring-runs").json()["items"]
    # bad budget / filters from the selection layer (ValueRangeError -> 422)
    if run_id:
        rid = run_id[0]["id"]
        is_problem(http.post("/v1/selections", json={"run_id": rid, "strategy": "random", "budget": "lots"}), 422)
        is_problem(http.get("/v1/scores", params={"run": rid, "page_token": "xyz"}), 422)


def test_shard_paths_confined_to_data_roots(server, http, corpus, tmp_path):
    outside = tmp_path / "outside"
    shutil.copytree(corpus, outside)
    b = is_problem(http.post("/v1/shards", json={"path": str(outside)}), 422)
    assert "outside the data roots" in b["detail"]
    is_problem(http.post("/v1/shards", json={"path": str(server.data / ".." / "outside")}), 422)
    is_problem(http.post("/v1/shards", json={"path": "/etc/passwd"}), 422)
    # a symlink inside the root pointing outside it does not get in
    link = server.data / f"escape-{uuid.uuid4().hex[:6]}"
    link.symlink_to(outside, target_is_directory=True)
    is_problem(http.post("/v1/shards", json={"path": str(link)}), 422)
    shard = next(outside.glob("*.tracks.parquet"))
    flink = server.data / f"escape-{uuid.uuid4().hex[:6]}.tracks.parquet"
    flink.symlink_to(shard)
    is_problem(http.post("/v1/shards", json={"path": str(flink)}), 422)
    is_problem(http.post("/v1/shards", json={"path": str(server.data / "missing.tracks.parquet")}), 404)
    # odd paths are 4xx problems, never 500s (the fuzzer found "~0": expanduser of an unknown user)
    d = str(server.data)
    for p in ("~0", "~", "relative/path", d + "/" + "a" * 300, d + "/" + ("b" * 200 + "/") * 9, "/" + "c" * 1999):
        for ep, body in (("/v1/shards", {"path": p}), ("/v1/evaluations", {"data": p, "model_ids": [1]}),
                         ("/v1/experiments/importance-sampling", {"data": [p]})):
            r = http.post(ep, json=body)
            assert 400 <= r.status_code < 500 and r.headers["content-type"] == PROBLEM, (ep, p[:30], r.text)


def test_error_tree_maps_to_problems(tmp_path):
    """Each class of storage.errors answers with its status (api.problems.HTTP_STATUS) and names the field."""
    from fastapi.testclient import TestClient

    from api.app import create_app
    from jobs.queue import IdempotencyConflict
    from storage import errors as E

    app = create_app(catalogue_url=f"sqlite:///{tmp_path / 'c.db'}", scores_root=tmp_path / "s",
                     data_roots=[tmp_path], runs_root=tmp_path / "r", workers=0)
    cases = {"input": (E.DataError("/d/x.parquet", "bad", "col"), 422),
             "range": (E.ValueRangeError(None, "x", "f"), 422),
             "schema": (E.SchemaError("p", "x"), 422),
             "missing": (E.NotFoundError("job 9", "no such job", "job_id"), 404),
             "conflict": (E.ConflictError("p", "x"), 409),
             "key": (IdempotencyConflict("job 1", "x", "k"), 409),
             "state": (E.InvalidStateError("job 1", "already done", "status"), 409),
             "lease": (E.LeaseLost(1, "w"), 409),
             "cancelled": (E.Cancelled("stopped"), 409)}

    @app.get("/raise/{name}")
    def boom(name: str):
        raise cases[name][0]

    with TestClient(app, raise_server_exceptions=False) as c:
        for name, (err, status) in cases.items():
            body = is_problem(c.get(f"/raise/{name}"), status)
            assert body["detail"] == str(err) and body.get("field") == getattr(err, "field", None), name


def test_500_is_a_problem_without_traceback(tmp_path):
    from fastapi.testclient import TestClient

    from api.app import create_app

    app = create_app(catalogue_url=f"sqlite:///{tmp_path / 'c.db'}", scores_root=tmp_path / "s",
                     data_roots=[tmp_path], runs_root=tmp_path / "r", workers=0)

    @app.get("/boom")
    def boom():
        raise RuntimeError("secret database password hunter2")

    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/boom")
    body = is_problem(r, 500)
    assert "hunter2" not in r.text and "Traceback" not in r.text and body["request_id"]


# -- idempotency --------------------------------------------------------------------------------------
def test_idempotent_post_replays_and_rejects_other_body(server, http, scored):
    key = {"Idempotency-Key": f"sel-{uuid.uuid4()}"}
    body = {"run_id": scored["run_id"], "strategy": "random", "budget": 7, "seed": 99}
    first = http.post("/v1/selections", json=body, headers=key)
    assert first.status_code == 201
    again = http.post("/v1/selections", json=dict(reversed(list(body.items()))), headers=key)  # key order irrelevant
    assert again.status_code == 201 and again.content == first.content
    assert again.headers["location"] == first.headers["location"] and again.headers["idempotent-replayed"] == "true"
    b = is_problem(http.post("/v1/selections", json={**body, "seed": 100}, headers=key), 422)
    assert "Idempotency-Key" in b["detail"]
    # another caller's identical key is a different key
    with client_for(server, "admin") as other:
        r = other.post("/v1/selections", json=body, headers=key)
        assert r.status_code == 200 and "idempotent-replayed" not in r.headers  # same manifest, not a replay


def test_idempotent_job_submission(http, trained):
    key = {"Idempotency-Key": f"train-{uuid.uuid4()}"}
    body = {"epochs": 200, "batch_size": 8, "model": {"embed_dim": 16}}
    first = http.post("/v1/training-jobs", json=body, headers=key)
    assert first.status_code == 202
    again = http.post("/v1/training-jobs", json=body, headers=key)
    assert again.status_code == 202 and again.headers["location"] == first.headers["location"]
    job_id = first.json()["job"]["id"]
    assert http.post(f"/v1/jobs/{job_id}/cancel").status_code == 202
    assert wait_job(http, job_id)["status"] == "cancelled"
    is_problem(http.post("/v1/training-jobs", json={**body, "epochs": 3}, headers=key), 422)
    is_problem(http.post("/v1/training-jobs", json=body, headers={"Idempotency-Key": "x" * 300}), 422)


def test_concurrent_duplicate_in_progress_is_409(server, http, scored):
    from datetime import datetime, timezone

    from api.idempotency import request_digest
    from storage.catalogue import Catalogue, IdempotencyORM
    from storage.keys import verify_key

    key = f"busy-{uuid.uuid4()}"
    body = b'{"run_id": %d, "strategy": "random", "budget": 3}' % scored["run_id"]
    with Catalogue(server.url_db) as cat:
        principal = str(verify_key(cat, server.keys["write"]).id)

        def fn(s):  # a first request with this key that is still being handled
            s.add(IdempotencyORM(principal=principal, key=key, method="POST", path="/v1/selections",
                                 request_hash=request_digest("POST", "/v1/selections", b"", body),
                                 created_at=datetime.now(timezone.utc)))

        cat.transaction(fn)
    r = http.post("/v1/selections", content=body, headers={"Idempotency-Key": key, "content-type": "application/json"})
    is_problem(r, 409)
    assert r.headers["retry-after"]


# -- jobs ---------------------------------------------------------------------------------------------
def test_cancel_running_and_queued_jobs(http, trained):
    long = http.post("/v1/training-jobs", json={"epochs": 500, "batch_size": 8, "model": {"embed_dim": 16}}).json()
    queued = http.post("/v1/training-jobs", json={"epochs": 500, "batch_size": 8, "model": {"embed_dim": 16},
                                                  "seed": 1}).json()
    wait_job(http, long["job"]["id"], until=("running",))
    r = http.post(f"/v1/jobs/{queued['job']['id']}/cancel")
    assert r.status_code == 202 and r.json()["status"] == "cancelled"  # never started
    r = http.post(f"/v1/jobs/{long['job']['id']}/cancel")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    done = wait_job(http, long["job"]["id"])
    assert done["status"] == "cancelled" and done["finished_at"]
    b = is_problem(http.post(f"/v1/jobs/{long['job']['id']}/cancel"), 409)
    assert "already cancelled" in b["detail"]
    listed = http.get("/v1/jobs", params={"status": "cancelled", "kind": "train"}).json()["items"]
    assert {long["job"]["id"], queued["job"]["id"]} <= {j["id"] for j in listed}


# -- pagination ---------------------------------------------------------------------------------------
def _copies(server, corpus, n: int, tag: str) -> list:
    """``n`` more registrable shards: copies of one shard (a shard names its map file, so each copy
    keeps the file names in a directory of its own)."""
    src = sorted(corpus.glob("*.tracks.parquet"))[0]
    out = []
    for i in range(n):
        d = server.data / "copies" / f"{tag}-{i:03d}"
        d.mkdir(parents=True, exist_ok=True)
        shutil.copy(src, d / src.name)
        shutil.copy(str(src).replace(".tracks.parquet", ".map.parquet"), d)
        out.append(str(d / src.name))
    return out


def test_pagination_stable_under_concurrent_inserts(server, http, scored, corpus):
    for p in _copies(server, corpus, 12, "before"):
        assert http.post("/v1/shards", json={"path": p}).status_code == 201
    before = [s["id"] for s in http.get("/v1/shards", params={"limit": 1000}).json()["items"]]
    jobs_before = [j["id"] for j in http.get("/v1/jobs", params={"limit": 1000}).json()["items"]]
    new_paths = _copies(server, corpus, 12, "during")
    stop = threading.Event()
    inserted = {"shards": 0, "runs": 0}

    def writer():
        with client_for(server, "write") as c:
            for i, p in enumerate(new_paths):
                if stop.is_set():
                    return
                assert c.post("/v1/shards", json={"path": p}).status_code == 201
                inserted["shards"] += 1
                if i % 4 == 0:  # and new scoring runs (= new jobs) meanwhile
                    r = c.post("/v1/scoring-runs", json={"model_id": scored["model_id"],
                                                         "shard_ids": [scored["shards"][0]["id"]]})
                    assert r.status_code == 202
                    inserted["runs"] += 1

    t = threading.Thread(target=writer)
    t.start()
    try:
        got = {"shards": [], "jobs": []}
        tokens: dict = {"shards": None, "jobs": None}
        live = {"shards", "jobs"}
        while live:  # page both listings, interleaved, while the writer inserts
            for name in sorted(live):
                params = {"limit": 2, **({"page_token": tokens[name]} if tokens[name] else {})}
                page = http.get(f"/v1/{name}", params=params).json()
                got[name] += [x["id"] for x in page["items"]]
                tokens[name] = page["next_page_token"]
                if not tokens[name]:
                    live.discard(name)
        shard_ids, job_ids = got["shards"], got["jobs"]
    finally:
        t.join()
    assert inserted["shards"] == 12 and inserted["runs"] >= 1
    assert len(shard_ids) == len(set(shard_ids)) and shard_ids == sorted(shard_ids)
    assert set(before) <= set(shard_ids)  # nothing that existed was skipped
    assert len(job_ids) == len(set(job_ids)) and job_ids == sorted(job_ids, reverse=True)
    assert set(jobs_before) <= set(job_ids)
    # the cursor of the last page picks up what arrived after it
    final = [s["id"] for s in http.get("/v1/shards", params={"limit": 1000}).json()["items"]]
    assert len(final) == len(before) + 12
    for j in http.get("/v1/jobs", params={"kind": "score", "status": "queued"}).json()["items"]:
        http.post(f"/v1/jobs/{j['id']}/cancel")


# -- health, metrics ----------------------------------------------------------------------------------
def test_healthz_and_metrics(server, http, reader):
    h = httpx.get(server.base + "/healthz").json()
    assert h["status"] == "ok" and h["revision"] and h["worker"]["threads"] == 2  # one per lane (short, long)
    http.get("/v1/shards")
    http.get("/v1/shards/987654")
    m = reader.get("/metrics")
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/plain")
    text = m.text
    assert 'curator_http_requests_total{method="GET",route="/v1/shards",status="200"}' in text
    assert 'curator_http_requests_total{method="GET",route="/v1/shards/{shard_id}",status="404"}' in text
    assert 'curator_http_request_duration_seconds_bucket{le="0.1",method="GET",route="/v1/shards",status="200"}' \
        in text
    assert 'curator_jobs{status="succeeded"}' in text and 'curator_jobs{status="queued"}' in text
    assert "/v1/shards/987654" not in text  # route templates, not raw paths


def test_register_a_shipped_reference_model_by_name(http, reader):
    """POST /v1/models/reference registers reference:<name> once (201, then 200 with the same row); a name
    that is not shipped is a 404; a path is refused by the name pattern (422); read keys cannot write."""
    r = http.post("/v1/models/reference", json={"name": "driving"})
    assert r.status_code == 201, r.text
    again = http.post("/v1/models/reference", json={"name": "driving"})
    assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
    assert r.json()["head"] == "evidential" and r.json()["uri"].endswith("reference_models/driving/model.pt")
    assert is_problem(http.post("/v1/models/reference", json={"name": "nope"}), 404)
    assert is_problem(http.post("/v1/models/reference", json={"name": "../../etc/passwd"}), 422)
    assert is_problem(reader.post("/v1/models/reference", json={"name": "driving"}), 403)
