"""``curator --server URL`` runs shards add/list, score, select, train and jobs over HTTP."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
from typer.testing import CliRunner

from curator.cli import app


def _run(*args, ok=True):
    res = CliRunner().invoke(app, [str(a) for a in args])
    if ok:
        assert res.exit_code == 0, (res.output, res.exception)
    return res


def _json(out: str):
    start = min(i for i in (out.find("{"), out.find("[")) if i >= 0)
    return json.JSONDecoder().raw_decode(out[start:])[0]


def test_cli_over_http(server, scored, corpus, monkeypatch, tmp_path):
    monkeypatch.setenv("CURATOR_SERVER", server.base)
    monkeypatch.setenv("CURATOR_API_KEY", server.keys["write"])
    monkeypatch.setenv("CURATOR_CATALOGUE", "sqlite:////nonexistent/should-not-be-used.db")
    added = _json(_run("shards", "add", corpus).stdout)
    assert [s["id"] for s in added["shards"]] == [s["id"] for s in scored["shards"]]
    assert _json(_run("shards", "list").stdout)["items"]
    res = _run("score", "--model-id", scored["model_id"], "--shards", scored["shards"][1]["id"])
    run_id = int(res.stdout.strip().splitlines()[-1])
    assert _json(res.stdout)["status"] == "succeeded"
    ids = tmp_path / "ids.parquet"
    res = _run("select", "--run", run_id, "--strategy", "uncertainty", "--budget", 5, "--ids-out", ids)
    man = _json(res.stdout)
    assert man["count"] == 5 and len(man["scenario_ids"]) == 5
    assert pq.read_table(ids).column("scenario_id").to_pylist() == man["scenario_ids"]
    job = _json(_run("train", "--epochs", 300, "--embed-dim", 16, "--init-model-id", scored["model_id"],
                     "--selection", man["id"], "--no-wait").stdout)
    assert job["kind"] == "retrain" and job["status"] in ("queued", "running")
    cancelled = _json(_run("jobs", "cancel", job["id"]).stdout)
    assert cancelled["cancel_requested"] is True
    shown = _json(_run("jobs", "show", job["id"]).stdout)
    assert shown["id"] == job["id"]
    listed = _json(_run("jobs", "list", "--kind", "retrain").stdout)
    assert job["id"] in [j["id"] for j in listed]
    # errors are one line from the problem detail, exit 2
    bad = _run("jobs", "show", 987654, ok=False)
    assert bad.exit_code == 2 and "404" in bad.output
    monkeypatch.setenv("CURATOR_API_KEY", server.keys["read"])
    bad = _run("shards", "add", corpus, ok=False)
    assert bad.exit_code == 2 and "403" in bad.output
