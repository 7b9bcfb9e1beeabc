"""Schemathesis, second angle: responses must conform to the OpenAPI schema (bodies, content types),
and without a key every protected operation answers a 4xx problem+json (401 with a Bearer challenge for
well-formed requests) — never a 500, never data."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi.checks import content_type_conformance, response_schema_conformance

from tests.api.test_fuzz import SCHEMA, _check, fuzz_server  # noqa: F401  (fixture)

PUBLIC = ("/healthz", "/openapi.json", "/docs", "/redoc", "/ui")
FUZZ = settings(max_examples=5, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much,
                                       HealthCheck.function_scoped_fixture])


@SCHEMA.parametrize()
@FUZZ
def test_responses_conform_to_the_schema(case, fuzz_server):  # noqa: F811
    response = case.call(base_url=fuzz_server.base, headers={"Authorization": f"Bearer {fuzz_server.keys['read']}"},
                         timeout=30)
    _check(case, response)
    if response.status_code < 400:  # error bodies are problem+json (checked above), successes match the schema
        case.validate_response(response, checks=[response_schema_conformance, content_type_conformance])


@SCHEMA.parametrize()
@FUZZ
def test_without_a_key_everything_protected_is_401(case, fuzz_server):  # noqa: F811
    response = case.call(base_url=fuzz_server.base, timeout=30)
    _check(case, response)
    if not any(case.formatted_path == p or case.formatted_path.startswith(p + "/") for p in PUBLIC):
        # a 4xx whatever the input: 401 normally; 400 / 405 / 413 / 422 when the request is malformed
        # before authentication matters; never a 2xx (no data, no effect without a key)
        assert 400 <= response.status_code < 500, (case.method, case.formatted_path, response.status_code)
        if response.status_code == 401:
            challenge = response.headers.get("www-authenticate") or [""]
            challenge = challenge[0] if isinstance(challenge, list) else challenge
            assert challenge.lower().startswith("bearer")
