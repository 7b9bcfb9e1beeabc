"""The read-only /v1 endpoints the dashboard added (api/routers/dashboard.py), over real HTTP:
histogram, behaviour enrichment and job report files (confined to the job's report directory)."""

from __future__ import annotations

import math
import os

import httpx
import numpy as np
import pytest

from storage.scores import ScoreStore
from tests.api.conftest import client_for
from tests.ui.conftest import wait_job


def _all_scores(api, run):
    out, token = [], None
    while True:
        body = api.get("/v1/scores", params={"run": run, "limit": 1000, **({"page_token": token} if token else {})}
                       ).json()
        out += body["items"]
        token = body["next_page_token"]
        if not token:
            return out


@pytest.mark.parametrize("field", ["u_agent", "epistemic", "minADE"])
def test_histogram_equals_one_computed_from_the_score_pages(api, scored, field):
    run = scored["run_id"]
    h = api.get(f"/v1/scoring-runs/{run}/histogram", params={"field": field, "bins": 12}).json()
    rows = _all_scores(api, run)  # /v1/scores: scored agents
    vals = np.array([r[field] for r in rows if r[field] is not None], dtype=float)
    assert h["agents"] == len(vals) and h["missing"] == len(rows) - len(vals)
    assert h["min"] == pytest.approx(vals.min()) and h["max"] == pytest.approx(vals.max())
    assert len(h["edges"]) == 13 and len(h["counts"]) == 12 and sum(h["counts"]) == len(vals)
    assert all(a < b for a, b in zip(h["edges"], h["edges"][1:]))
    w = (h["max"] - h["min"]) / 12
    want = np.bincount(np.minimum(np.floor((vals - h["min"]) / w).astype(int), 11), minlength=12)
    assert h["counts"] == want.tolist()


def test_histogram_errors(api, ui_server, scored):
    run = scored["run_id"]
    assert httpx.get(f"{ui_server.base}/v1/scoring-runs/{run}/histogram").status_code == 401
    assert api.get("/v1/scoring-runs/999999/histogram").status_code == 404
    for params in ({"bins": 0}, {"bins": 201}, {"field": "nope"}):
        r = api.get(f"/v1/scoring-runs/{run}/histogram", params=params)
        assert r.status_code == 422 and r.headers["content-type"].startswith("application/problem+json")


def test_behaviour_mix_is_the_store_s(api, ui_server, scored):
    run = scored["run_id"]
    for frac in (0.1, 0.5, 1.0):
        got = api.get(f"/v1/scoring-runs/{run}/behaviour-mix", params={"top_fraction": frac}).json()
        with ScoreStore(ui_server.root / "scores") as store:
            want = store.behaviour_mix(run, top_fraction=frac)
        assert got["agents"] == want["agents"] and got["top_agents"] == want["top_agents"]
        assert got["behaviours"] == want["behaviours"]
        assert sum(b["top"] for b in got["behaviours"]) == got["top_agents"] == max(1, math.ceil(frac * got["agents"]))
    for bad in (0, 1.5, -1):
        assert api.get(f"/v1/scoring-runs/{run}/behaviour-mix", params={"top_fraction": bad}).status_code == 422
    assert api.get("/v1/scoring-runs/424242/behaviour-mix").status_code == 404


def test_job_artifacts_list_and_serve_report_files(api, ui_server, evaluated):
    jid = evaluated["id"]
    listing = api.get(f"/v1/jobs/{jid}/artifacts").json()
    names = {a["name"]: a for a in listing["items"]}
    assert "table.md" in names and any(n.endswith(".png") for n in names)
    png = next(n for n in names if n.endswith(".png"))
    r = api.get(names[png]["url"])
    assert r.status_code == 200 and r.headers["content-type"] == "image/png" and r.content[:4] == b"\x89PNG"
    assert len(r.content) == names[png]["bytes"]
    r = api.get(f"/v1/jobs/{jid}/artifacts/table.md")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/markdown") and "|" in r.text
    assert r.headers["x-content-type-options"] == "nosniff"
    with client_for(ui_server, "read") as reader:
        assert reader.get(f"/v1/jobs/{jid}/artifacts/table.md").status_code == 200
    assert httpx.get(f"{ui_server.base}/v1/jobs/{jid}/artifacts/table.md").status_code == 401


def test_job_artifacts_cannot_escape_the_report_dir(api, ui_server, evaluated, scored):
    jid = evaluated["id"]
    report = ui_server.root / "runs" / "jobs" / f"job-{jid}" / "report"
    assert report.is_dir()
    secret = ui_server.root / "secret.md"
    secret.write_text("| not | yours |\n")
    os.symlink(secret, report / "link.md")  # a symlink out of the directory is neither listed nor served
    (report / "sub").mkdir(exist_ok=True)
    (report / "sub" / "x.md").write_text("nested")
    (report / "notes.exe").write_text("x")
    names = {a["name"] for a in api.get(f"/v1/jobs/{jid}/artifacts").json()["items"]}
    assert not names & {"link.md", "sub", "notes.exe"}
    for bad in ("link.md", "sub", "notes.exe", "...", ".hidden.md", "..%2Fsecret.md", "%2e%2e%2fsecret.md",
                "..%5Csecret.md", "sub%2Fx.md", "%2Fetc%2Fpasswd", "table.md%00.png"):
        r = api.get(f"/v1/jobs/{jid}/artifacts/{bad}")
        assert r.status_code == 404, (bad, r.status_code, r.text[:200])
    for bad in ("../../../secret.md", "sub/x.md", "../report/table.md"):
        r = api.get(f"/v1/jobs/{jid}/artifacts/{bad}")
        assert r.status_code == 404 and "yours" not in r.text and "nested" not in r.text
    # a job whose result has no report_dir (a training job) has no artifacts
    train = api.get("/v1/jobs", params={"kind": "train", "status": "succeeded"}).json()["items"][0]
    assert api.get(f"/v1/jobs/{train['id']}/artifacts").json()["items"] == []
    assert api.get(f"/v1/jobs/{train['id']}/artifacts/table.md").status_code == 404
    assert api.get("/v1/jobs/987654/artifacts").status_code == 404


def test_ui_files_are_a_fixed_set(ui_server):
    base = ui_server.base
    for name in ("index.html", "app.js", "style.css"):
        r = httpx.get(f"{base}/ui/{name}")
        assert r.status_code == 200 and "default-src 'none'" in r.headers["content-security-policy"]
    for bad in ("../app.py", "..%2Fapp.py", "%2e%2e%2frouters%2fui.py", "nope.js", "", "app.js%00"):
        r = httpx.get(f"{base}/ui/{bad}")
        assert r.status_code in (200, 404) and "create_app" not in r.text and "APIRouter" not in r.text
        if bad:
            assert r.status_code == 404, bad
    # the dashboard endpoints are in the OpenAPI document like every other /v1 route; the page is not
    paths = httpx.get(f"{base}/openapi.json").json()["paths"]
    assert "/v1/scoring-runs/{run_id}/histogram" in paths and "/v1/jobs/{job_id}/artifacts/{name}" in paths
    assert not any(p.startswith("/ui") for p in paths)
