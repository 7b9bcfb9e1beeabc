"""GET /v1/scoring-runs/{id} carries the run's U quality (real server, real scoring run), the same
numbers as curator.signal_report.run_u_quality on the server's score store."""

from __future__ import annotations

import pytest


def test_scoring_run_resource_has_u_quality(server, reader, scored):
    from curator.signal_report import run_u_quality
    from storage.scores import ScoreStore

    r = reader.get(f"/v1/scoring-runs/{scored['run_id']}")
    assert r.status_code == 200, r.text
    q = r.json()["u_quality"]
    with ScoreStore(server.root / "scores") as store:
        want = run_u_quality(store, scored["run_id"])
    assert q["labelled_agents"] == want["labelled_agents"] > 0 and q["signal"] == want["signal"]
    assert q["spearman_minADE"] == pytest.approx(want["spearman_minADE"])
    assert q["gap_closure_minADE"] == pytest.approx(want["gap_closure_minADE"])
    assert (q["warning"] is None) == (want["spearman_minADE"] >= 0.1) == q["ranks_errors"]
    schema = reader.get("/openapi.json").json()["components"]["schemas"]
    assert "u_quality" in schema["ScoringRun"]["properties"] and "UQuality" in schema
