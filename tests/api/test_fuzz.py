"""Schemathesis (hypothesis) fuzzing of every operation in the OpenAPI schema against a real server:
whatever the inputs, no 5xx, and every error is application/problem+json.

A server of its own with no job worker (fuzzed POSTs queue jobs that never run) and a write key, so
admin operations answer 403; key revocation is left out (it could revoke the fuzzer's own key)."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings

from api.app import create_app
from tests.api.conftest import Server, make_keys

SCHEMA = schemathesis.openapi.from_dict(create_app(workers=0).openapi()).exclude(
    path_regex=r"^/v1/keys/\{key_id\}/revoke$")


@pytest.fixture(scope="module")
def fuzz_server(tmp_path_factory, corpus):
    import shutil

    srv = Server(tmp_path_factory.mktemp("fuzz"), workers=0)
    shutil.copytree(corpus, srv.data / "corpus")
    srv.keys = make_keys(srv.url_db)
    srv.start()
    import httpx

    httpx.post(srv.base + "/v1/shards", json={"path": str(srv.data / "corpus")},
               headers={"Authorization": f"Bearer {srv.keys['write']}"}).raise_for_status()
    yield srv
    srv.stop()


def _check(case, response) -> None:
    assert response.status_code < 500, f"{case.method} {case.formatted_path}: {response.status_code} {response.text}"
    if response.status_code >= 400 and response.status_code != 405:
        ctype = response.headers.get("content-type") or [""]
        ctype = ctype[0] if isinstance(ctype, list) else ctype
        assert ctype.startswith("application/problem+json"), (case.method, case.formatted_path, response.headers)


@SCHEMA.parametrize()
@settings(max_examples=25, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_server_errors(case, fuzz_server):
    response = case.call(base_url=fuzz_server.base, headers={"Authorization": f"Bearer {fuzz_server.keys['write']}"},
                         timeout=30)
    _check(case, response)


@pytest.mark.slow
@SCHEMA.parametrize()
@settings(max_examples=200, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_no_server_errors_long(case, fuzz_server):
    response = case.call(base_url=fuzz_server.base, headers={"Authorization": f"Bearer {fuzz_server.keys['write']}"},
                         timeout=30)
    _check(case, response)


def test_evaluation_and_experiment_jobs(fuzz_server, tmp_path):
    import httpx

    h = {"Authorization": f"Bearer {fuzz_server.keys['write']}"}
    base = fuzz_server.base
    corpus = str(fuzz_server.data / "corpus")

    def post(path, body):
        return httpx.post(base + path, json=body, headers=h)

    assert post("/v1/evaluations", {"data": str(tmp_path), "model_ids": [1]}).status_code == 422  # outside roots
    assert post("/v1/evaluations", {"data": str(fuzz_server.data / "nope"), "model_ids": [1]}).status_code == 404
    assert post("/v1/evaluations", {"data": corpus, "model_ids": [987654]}).status_code == 404
    assert post("/v1/evaluations", {"data": corpus, "model_ids": []}).status_code == 422
    r = post("/v1/experiments/importance-sampling", {"data": [corpus], "seeds": 1, "epochs": 1})
    assert r.status_code == 202, r.text
    job = r.json()["job"]
    assert job["kind"] == "importance-sampling" and job["payload"]["data"] == [corpus]
    assert r.headers["location"] == f"/v1/jobs/{job['id']}"
    assert post("/v1/experiments/importance-sampling", {"data": [corpus], "no_such_knob": 1}).status_code == 422
    assert post("/v1/experiments/importance-sampling", {"data": [str(tmp_path)]}).status_code == 422
    assert post("/v1/experiments/importance-sampling", [1, 2]).status_code == 422
    assert httpx.post(base + f"/v1/jobs/{job['id']}/cancel", headers=h).json()["status"] == "cancelled"
