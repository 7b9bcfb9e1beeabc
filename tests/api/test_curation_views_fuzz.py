"""Schemathesis on the curation-view resources (issue 20) against a real server holding a scoring run
with latent vectors: fuzzed inputs aimed at the real run (its id put into every run parameter), so the
filters, embeddings, similarity, duplicate and tag/view code run on data. No 5xx whatever the input,
every error is problem+json, every success conforms to the schema."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from api.app import create_app
from tests.api.conftest import Server, make_keys, wait_job
from tests.api.test_fuzz import _check
from tests.api.views_helpers import seed_run

VIEW_PATHS = (r"^/v1/(scores$|embedding-methods$|tags|views|scoring-runs/\{run_id\}/"
              r"(embeddings|similar|duplicates))")
SCHEMA = schemathesis.openapi.from_dict(create_app(workers=0).openapi()).include(path_regex=VIEW_PATHS)
FUZZ = settings(max_examples=30, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                       HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def views_fuzz(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("views-fuzz"), workers=1)
    srv.keys = make_keys(srv.url_db)
    srv.info = seed_run(srv.data, srv.url_db, srv.root / "scores")
    srv.start()
    h = {"Authorization": f"Bearer {srv.keys['write']}"}
    r = httpx.post(f"{srv.base}/v1/scoring-runs/{srv.info['run_id']}/embeddings", json={"method": "pca"}, headers=h)
    with httpx.Client(base_url=srv.base, headers=h) as c:
        assert wait_job(c, r.json()["job"]["id"])["status"] == "succeeded"
        c.post("/v1/tags", json={"name": "t1"}).raise_for_status()
    yield srv
    srv.stop()


def _aim(case, srv) -> None:
    """Point the case at the seeded run (most of the time a random id would only be a 404)."""
    run = srv.info["run_id"]
    if case.path_parameters and "run_id" in case.path_parameters:
        case.path_parameters = {**case.path_parameters, "run_id": run}
    if case.query and "run" in case.query:
        case.query = {**case.query, "run": run}


@SCHEMA.parametrize()
@FUZZ
def test_views_no_server_errors_and_conformance(case, views_fuzz):
    _aim(case, views_fuzz)
    response = case.call(base_url=views_fuzz.base, headers={"Authorization": f"Bearer {views_fuzz.keys['write']}"},
                         timeout=60)
    _check(case, response)
    if response.status_code < 400:
        case.validate_response(response, checks=[response_schema_conformance, content_type_conformance])


@SCHEMA.parametrize()
@settings(max_examples=5, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
def test_views_without_a_key_are_401(case, views_fuzz):
    _aim(case, views_fuzz)
    response = case.call(base_url=views_fuzz.base, timeout=60)
    _check(case, response)
    assert 400 <= response.status_code < 500, (case.method, case.formatted_path, response.status_code)
