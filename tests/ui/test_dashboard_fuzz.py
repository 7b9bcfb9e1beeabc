"""Schemathesis on the dashboard's own resources (scene JSON, selection summary and scenes) against the
real server of the browser tests, aimed at its scored run, a real scene and a real selection: no 5xx
whatever the input, every error problem+json, every success conforming to the schema."""

from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from api.app import create_app
from tests.api.test_fuzz import _check

PATHS = r"^/v1/(scenarios/\{scenario_id\}/scene|selections/\{selection_id\}/(summary|scenes))$"
SCHEMA = schemathesis.openapi.from_dict(create_app(workers=0).openapi()).include(path_regex=PATHS)
FUZZ = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                       HealthCheck.function_scoped_fixture])


@pytest.fixture(scope="module")
def aim(api, scored):
    sid = api.get("/v1/scores", params={"run": scored["run_id"], "limit": 1}).json()["items"][0]["scenario_id"]
    r = api.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "random", "budget": 5, "seed": 1})
    assert r.status_code in (200, 201), r.text
    return {"run": scored["run_id"], "scenario_id": sid, "selection_id": r.json()["id"]}


def test_the_fuzzed_paths_are_in_the_schema():
    paths = create_app(workers=0).openapi()["paths"]
    assert {"/v1/scenarios/{scenario_id}/scene", "/v1/selections/{selection_id}/summary",
            "/v1/selections/{selection_id}/scenes"} <= set(paths)


@SCHEMA.parametrize()
@FUZZ
def test_dashboard_resources_no_server_errors_and_conformance(case, ui_server, aim):
    # most cases aimed at real data (a random id would only ever be a 404)
    if case.path_parameters:
        pp = dict(case.path_parameters)
        if "scenario_id" in pp and len(str(pp["scenario_id"])) % 2 == 0:
            pp["scenario_id"] = aim["scenario_id"]
        if "selection_id" in pp and len(str(pp["selection_id"])) % 2 == 0:
            pp["selection_id"] = aim["selection_id"]
        case.path_parameters = pp
    if case.query and "run" in case.query and len(str(case.query["run"])) % 2 == 0:
        case.query = {**case.query, "run": aim["run"]}
    response = case.call(base_url=ui_server.base, headers={"Authorization": f"Bearer {ui_server.keys['read']}"},
                         timeout=120)
    _check(case, response)
    if response.status_code < 400:
        case.validate_response(response, checks=[response_schema_conformance, content_type_conformance])
