"""The API traps of issue 19, replayed against the real server of conftest.py: each test fails on the
behaviour the issue reported (the curl commands in the comments replay them by hand)."""

from __future__ import annotations

import re

import httpx

from tests.api.test_service import is_problem


# curl -H "Authorization: $KEY" localhost:8000/v1/shards  (no "Bearer")
def test_authorization_without_bearer_is_named(server):
    key = server.keys["read"]
    for header, says in ((key, "needs the Bearer scheme"), (f"Token {key}", "unsupported Authorization scheme 'Token'"),
                         ("Basic dXNlcjpwYXNz", "unsupported Authorization scheme 'Basic'")):
        body = is_problem(httpx.get(server.base + "/v1/shards", headers={"Authorization": header}), 401)
        assert says in body["detail"] and "Bearer <key>" in body["detail"], body
        assert key not in body["detail"]  # the key is never echoed
    assert "missing API key" in is_problem(httpx.get(server.base + "/v1/shards"), 401)["detail"]
    assert httpx.get(server.base + "/v1/shards", headers={"Authorization": f"Bearer {key}"}).status_code == 200


# curl -H "Authorization: Bearer $KEY" "localhost:8000/v1/scores?run=1&agg=max"
def test_unknown_query_parameters_are_422_everywhere(server, reader, scored):
    run = scored["run_id"]
    for path, params in (("/v1/shards", {"limit": 5}), ("/v1/jobs", {"status": "succeeded"}),
                         ("/v1/scores", {"run": run}), (f"/v1/scoring-runs/{run}", {}), ("/v1/models", {}),
                         (f"/v1/scoring-runs/{run}/histogram", {"bins": 5}), ("/metrics", {})):
        assert reader.get(path, params=params).status_code == 200, path
        body = is_problem(reader.get(path, params={**params, "agg_typo": "max"}), 422)
        assert body["field"] == "agg_typo" and "agg_typo" in body["detail"], (path, body)
        assert body["errors"] == [{"loc": ["query", "agg_typo"], "msg": "unknown query parameter",
                                   "type": "extra_forbidden"}]
    # the endpoint says what it does take
    assert "limit, page_token" in is_problem(reader.get("/v1/shards", params={"lmit": 1}), 422)["detail"]


# curl -H "Authorization: Bearer $KEY" localhost:8000/v1/shards/987654
def test_error_details_do_not_name_server_configuration(server, http, reader):
    secrets = [server.url_db, str(server.db), str(server.root / "scores"), str(server.root / "runs")]
    for r in (reader.get("/v1/shards/987654"), reader.get("/v1/models/987654"), reader.get("/v1/scoring-runs/987654"),
              reader.get("/v1/scores", params={"run": 987654}), reader.get("/v1/selections/987654"),
              http.post("/v1/training-jobs", json={"epochs": 1, "init_model": 987654}),
              http.post("/v1/scoring-runs", json={"model_id": 987654})):
        body = is_problem(r, 404)
        assert not any(s in r.text for s in secrets) and "sqlite" not in r.text, r.text
        assert re.search(r"\b987654\b", body["detail"]), body  # still says what is missing


def test_redaction_replaces_every_configured_location(tmp_path):
    from jobs.context import redact, server_locations

    hidden = server_locations("sqlite:////srv/cat.db", scores=tmp_path / "s", runs="/srv/runs")
    text = f"catalogue sqlite:////srv/cat.db: {tmp_path / 's'}/run=3 and /srv/runs/jobs/job-1 and /srv/data/x"
    assert redact(text, hidden) == "catalogue <catalogue>: <scores>/run=3 and <runs>/jobs/job-1 and /srv/data/x"


# curl localhost:8000/docs   (offline: every asset from this server, none from a CDN)
def test_docs_work_offline(server):
    page = httpx.get(server.base + "/docs")
    assert page.status_code == 200 and "SwaggerUIBundle" in page.text
    assets = re.findall(r'(?:src|href)="([^"]+)"', page.text)
    assert assets and all(a.startswith("/") for a in assets), assets  # no https://cdn...
    for a in assets:
        r = httpx.get(server.base + a)
        assert r.status_code == 200 and len(r.content) > 1000, a
    assert "/openapi.json" in page.text and httpx.get(server.base + "/openapi.json").status_code == 200
    redoc = httpx.get(server.base + "/redoc")
    assert redoc.status_code == 200 and all(a.startswith("/") for a in re.findall(r'src="([^"]+)"', redoc.text))


# curl -H "$H" -H 'content-type: application/json' -X POST localhost:8000/v1/selections \
#      -d '{"run_id": 1, "strategy": "uncertainty", "budget": 0.25}'
def test_budget_has_one_meaning_for_numbers_strings_and_objects(http, scored):
    def pick(budget):
        r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty", "seed": 3,
                                              "budget": budget, "include_ids": True})
        assert r.status_code in (200, 201), (budget, r.text)
        return r.json()["count"], r.json()["scenario_ids"], r.json()["budget"]

    quarter = pick(0.25)
    assert quarter[2] == {"kind": "fraction", "value": "0.25"} and quarter[0] > 1
    for same in ("0.25", "25%", {"kind": "fraction", "value": 0.25}, {"kind": "fraction", "value": "0.25"}):
        assert pick(same) == quarter, same
    one = pick(1)
    assert one[0] == 1 and pick("1") == one and pick({"kind": "count", "value": 1}) == one
    whole = pick("100%")
    assert whole[0] > quarter[0] and pick({"kind": "fraction", "value": 1})[:2] == whole[:2]
    # a decimal of 1 or more could mean one scenario or the whole pool: refused, never guessed
    for ambiguous in (1.0, "1.0", 2.5, "2.5"):
        body = is_problem(http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty",
                                                            "budget": ambiguous}), 422)
        assert body["field"] == "budget" and "100% for the whole pool" in body["detail"], body
    for bad in (0, -1, 0.0, True, [1], {"kind": "count"}, {"kind": "count", "value": 1, "x": 2}):
        is_problem(http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty",
                                                     "budget": bad}), 422)


def test_cli_parses_budgets_like_the_api(server, scored, tmp_path):
    """`curator select --budget` (local, on the server's catalogue) picks what the API picks for the same text."""
    import json
    import subprocess
    import sys

    from tests.api.conftest import REPO

    env = {**server.env}
    args = [sys.executable, "-m", "curator.cli", "select", "--run", str(scored["run_id"]), "--strategy",
            "uncertainty", "--seed", "3"]
    out = subprocess.run(args + ["--budget", "0.25"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout[out.stdout.index("{"):])["inputs"]["budget"] == {"kind": "fraction", "value": "0.25"}
    bad = subprocess.run(args + ["--budget", "1.0"], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "100% for the whole pool" in bad.stderr + bad.stdout


# curl -H "$H" -H 'content-type: application/json' -X POST localhost:8000/v1/training-jobs -d '{"epochs": 1}'
#   (with shards of two horizons registered: was 202, then a traceback in the worker)
def test_training_jobs_are_validated_up_front(tmp_path):
    from fastapi.testclient import TestClient

    from api.app import create_app
    from curator.corpus import generate_corpus
    from storage.catalogue import Catalogue
    from storage.keys import create_key
    from storage.synthetic import SyntheticConfig
    from tests.api.conftest import SMALL

    url = f"sqlite:///{tmp_path / 'c.db'}"
    generate_corpus(tmp_path / "a", 4, 1, seed=1, config=SMALL, workers=1)
    generate_corpus(tmp_path / "b", 4, 1, seed=2, workers=1,
                    config=SyntheticConfig(num_observed=8, num_future=12, min_agents=3, max_agents=4))
    with Catalogue(url) as cat:
        key = create_key(cat, "write", "t")[1]
        (a,), (b,) = cat.register_corpus(tmp_path / "a"), cat.register_corpus(tmp_path / "b")
        short = cat.add_model(tmp_path / "m.pt", "evidential", config={"model": {"num_observed": 8, "num_future": 12}})
    app = create_app(catalogue_url=url, scores_root=tmp_path / "s", data_roots=[tmp_path], runs_root=tmp_path / "r",
                     workers=0, scheduler=False)
    with TestClient(app, headers={"Authorization": f"Bearer {key}"}) as c:
        body = is_problem(c.post("/v1/training-jobs", json={"epochs": 1}), 422)
        assert body["field"] == "shard_ids" and "2 different horizons" in body["detail"], body
        assert f"20+30 steps: shards [{a.id}]" in body["detail"] and f"8+12 steps: shards [{b.id}]" in body["detail"]
        is_problem(c.post("/v1/training-jobs", json={"epochs": 1, "shard_ids": [a.id, b.id]}), 422)
        body = is_problem(c.post("/v1/training-jobs", json={"epochs": 1, "shard_ids": [a.id], "init_model": short.id}),
                          422)
        assert body["field"] == "init_model" and "8+12" in body["detail"] and "20+30" in body["detail"], body
        assert c.get("/v1/jobs").json()["items"] == []  # nothing was queued
        ok = c.post("/v1/training-jobs", json={"epochs": 1, "shard_ids": [b.id], "init_model": short.id})
        assert ok.status_code == 202, ok.text
        assert c.post("/v1/training-jobs", json={"epochs": 1, "shard_ids": [a.id]}).status_code == 202
