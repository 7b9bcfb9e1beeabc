"""The dashboard in headless Chromium against a real server: sign in, catalogue, ranking, a scene with
its plot, a selection whose hash matches the API's, a job watched to 100 %, another cancelled."""

from __future__ import annotations

import re
import time

import pytest
from playwright.sync_api import expect

from tests.ui.conftest import TABLET, login, shot, wait_job


def test_wrong_key_shows_an_error_not_a_blank_page(page, ui_server):
    page.goto("/ui/")
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible()
    page.get_by_label("API key").fill("cur_not-a-real-key")
    page.get_by_role("button", name="Sign in").click()
    err = page.locator("#login-error")
    expect(err).to_be_visible()
    expect(err).to_contain_text("not accepted")
    expect(err).to_contain_text("invalid or revoked API key")
    expect(page.get_by_role("navigation", name="Dashboard sections")).to_be_hidden()
    assert page.get_by_label("API key").get_attribute("aria-invalid") == "true"
    assert page.evaluate("sessionStorage.getItem('curator.apiKey')") is None
    shot(page, "login-wrong-key")
    # a key revoked mid-session: the next call sends the user back to sign in, with the reason
    login(page, ui_server.keys["read"])
    # the catalogue's calls done first (a key revoked while they run would sign out before the click)
    expect(page.locator("#histogram")).not_to_be_empty()
    expect(page.locator("#histogram")).not_to_contain_text("Loading")
    if page.locator("#runs-table tbody td.empty").count() == 0:
        expect(page.locator("#mix-summary")).not_to_be_empty()
    page.evaluate("sessionStorage.setItem('curator.apiKey', 'cur_revoked')")
    page.get_by_role("link", name="Jobs").click()
    expect(page.locator("#login-error")).to_contain_text("invalid or revoked")
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible()


def test_key_is_asked_once_per_session(page, ui_server, scored):
    login(page, ui_server.keys["read"])
    assert page.evaluate("sessionStorage.getItem('curator.apiKey')") == ui_server.keys["read"]
    assert page.evaluate("localStorage.length") == 0
    page.reload()  # same tab: still signed in
    expect(page.get_by_role("heading", name="Catalogue")).to_be_visible()
    page.get_by_role("button", name="Sign out").click()
    expect(page.get_by_role("heading", name="Sign in")).to_be_visible()
    assert page.evaluate("sessionStorage.getItem('curator.apiKey')") is None


def test_catalogue_shows_shards_runs_histogram_and_enrichment(page, ui_server, api, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["read"])
    shards = api.get("/v1/shards").json()["items"]
    expect(page.locator("#shards-table tbody tr")).to_have_count(len(shards))
    first = page.locator("#shards-table tbody tr").first
    expect(first).to_contain_text(shards[0]["name"])
    expect(first).to_contain_text(f"{shards[0]['scenario_count']}")
    expect(page.locator("#runs-table tbody")).to_contain_text("succeeded")
    hist = api.get(f"/v1/scoring-runs/{run}/histogram", params={"bins": 30}).json()
    bars = page.locator("#histogram svg rect.bar")
    expect(bars).to_have_count(30)
    expect(page.locator("#histogram figcaption")).to_contain_text(f"{hist['agents']} scored agents")
    mix = api.get(f"/v1/scoring-runs/{run}/behaviour-mix", params={"top_fraction": 0.1}).json()
    expect(page.locator("#mix-table tbody tr")).to_have_count(len(mix["behaviours"]))
    expect(page.locator("#mix-summary")).to_contain_text(f"{mix['top_agents']} of {mix['agents']}")
    shot(page, "catalogue")
    page.get_by_label("Top fraction (%)").fill("25")
    page.get_by_role("button", name="Update").click()
    mix25 = api.get(f"/v1/scoring-runs/{run}/behaviour-mix", params={"top_fraction": 0.25}).json()
    expect(page.locator("#mix-summary")).to_contain_text(f"{mix25['top_agents']} of {mix25['agents']}")
    page.set_viewport_size(TABLET)
    shot(page, "catalogue-tablet")


def test_ranking_pages_filters_and_opens_a_scene_with_its_plot(page, ui_server, api, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["read"], "#/ranking")
    rk = page.locator("#page-ranking")
    rows = page.locator("#rank-table tbody tr")
    expect(rows).to_have_count(20)
    # scenes in order of their most uncertain agent = first appearances in the agent ranking
    agents, token = [], None
    while True:
        body = api.get("/v1/scores", params={"run": run, "limit": 1000, **({"page_token": token} if token else {})}
                       ).json()
        agents += body["items"]
        token = body["next_page_token"]
        if not token:
            break
    order = list(dict.fromkeys(a["scenario_id"] for a in agents))
    links = page.locator("#rank-table a.scene-link")
    expect(links).to_have_text(order[:20])
    shot(page, "ranking")
    page.get_by_role("button", name="Next page").click()
    expect(page.locator("#rank-page")).to_have_text(re.compile("Page 2"))
    expect(links).to_have_text(order[20:40])
    page.get_by_role("button", name="Previous page").click()
    expect(page.locator("#rank-page")).to_have_text(re.compile("Page 1"))
    # filters: a behaviour, then a shard
    beh = next(a["behaviour"] for a in agents if a["behaviour"])
    rk.get_by_label("Behaviour", exact=True).select_option(beh)
    rk.get_by_role("button", name="Apply filters").click()
    want = list(dict.fromkeys(a["scenario_id"] for a in agents if a["behaviour"] == beh))[:20]
    expect(links).to_have_text(want)
    for cell in page.locator("#rank-table tbody tr td:nth-child(5)").all_inner_texts():
        assert cell == beh
    rk.get_by_label("Behaviour", exact=True).select_option("")
    shard = scored["shards"][1]
    rk.get_by_label("Shard", exact=True).select_option(str(shard))
    rk.get_by_role("button", name="Apply filters").click()
    want = list(dict.fromkeys(a["scenario_id"] for a in agents if a["shard_id"] == shard))[:20]
    expect(links).to_have_text(want)
    rk.get_by_label("Shard", exact=True).select_option("")
    rk.get_by_label("Source", exact=True).select_option("synthetic")
    rk.get_by_role("button", name="Apply filters").click()
    expect(links).to_have_text(order[:20])
    # open the top scene
    links.first.click()
    sid = order[0]
    expect(page.get_by_role("heading", name=f"Scenario {sid}")).to_be_visible()
    plot = page.get_by_role("img", name=re.compile(f"Scene {sid}"))
    expect(plot).to_be_visible(timeout=90_000)
    assert plot.bounding_box()["width"] > 200
    info = api.get(f"/v1/scenarios/{sid}", params={"run": run}).json()
    expect(page.locator("#scene-agents tbody tr")).to_have_count(len(info["agents"]))
    top = max((a for a in info["agents"] if a["scored"]), key=lambda a: a["u_agent"])
    hot = page.locator("#scene-agents tbody tr.hot").first
    expect(hot).to_contain_text(top["track_id"])
    expect(hot).to_contain_text(f"{top['aleatoric']:.3f}")
    expect(hot).to_contain_text(f"{top['epistemic']:.3f}")
    expect(hot).to_contain_text(f"{top['u_cls']:.3f}")
    shot(page, "scene")
    page.set_viewport_size(TABLET)
    shot(page, "scene-tablet")
    page.get_by_role("link", name="Back to the ranking").click()
    expect(rows.first).to_be_visible()


def test_selection_manifest_hash_matches_the_api_and_launches_retraining(page, ui_server, api, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["write"], "#/selections")
    sp = page.locator("#page-selections")
    sp.get_by_label("Scoring run").select_option(str(run))
    sp.get_by_label("Strategy").select_option("uncertainty")
    sp.get_by_label("Percent of pool").check()
    sp.get_by_label("Percent of the pool").fill("25")
    sp.get_by_label("Seed").fill("3")
    page.get_by_role("button", name="Create selection").click()
    hash_el = page.locator("#manifest-hash")
    expect(hash_el).to_have_text(re.compile(r"^[0-9a-f]{64}$"))
    ui_hash = hash_el.inner_text()
    same = api.post("/v1/selections", json={"run_id": run, "strategy": "uncertainty", "budget": "25%", "seed": 3})
    assert same.status_code == 200, same.text  # identical request over the same scores: the same manifest
    assert same.json()["content_sha256"] == ui_hash
    sel_id = same.json()["id"]
    assert api.get(f"/v1/selections/{sel_id}").json()["content_sha256"] == ui_hash
    expect(page.locator("#manifest-count")).to_have_text(str(same.json()["count"]))
    expect(page.locator("#sel-table tbody")).to_contain_text(ui_hash[:12])
    shot(page, "selections")
    # the id list downloads
    with page.expect_download() as dl:
        page.get_by_role("button", name="Download ids (text)").click()
    ids = open(dl.value.path()).read().split()
    assert ids == api.get(f"/v1/selections/{sel_id}/ids").json()["items"]
    with page.expect_download() as dl:
        page.get_by_role("button", name="Download ids (Parquet)").click()
    assert dl.value.suggested_filename == f"selection-{sel_id}.parquet"
    assert open(dl.value.path(), "rb").read(4) == b"PAR1"
    # a budget in count: another manifest
    sp.get_by_label("Scenarios", exact=True).check()
    sp.get_by_label("Number of scenarios").fill("5")
    page.get_by_role("button", name="Create selection").click()
    expect(page.locator("#manifest-count")).to_have_text("5")
    # a budget in scored agents to label
    sp.get_by_label("Agents to label").check()
    sp.get_by_label("Scored agents to label").fill("12")
    page.get_by_role("button", name="Create selection").click()
    expect(page.locator("#manifest-strategy")).to_contain_text("budget 12 agents")
    by_agents = api.post("/v1/selections", json={"run_id": run, "strategy": "uncertainty", "budget": "12 agents",
                                                 "seed": 3})
    assert by_agents.status_code == 200 and by_agents.json()["counts"]["agents_selected"] <= 12
    expect(page.locator("#manifest-count")).to_have_text(
        f"{by_agents.json()['count']} ({by_agents.json()['counts']['agents_selected']} scored agents)")
    # retrain from the first selection
    page.get_by_role("button", name=f"Open selection {sel_id}").click()
    expect(hash_el).to_have_text(ui_hash)
    sp.get_by_label("Epochs").fill("1")
    page.get_by_role("button", name="Launch retraining").click()
    link = page.locator("#retrain-status a")
    expect(link).to_have_text(re.compile(r"#\d+"))
    job_id = int(link.inner_text().lstrip("#"))
    job = api.get(f"/v1/jobs/{job_id}").json()
    assert job["kind"] == "retrain"
    assert job["payload"]["selection_ids"] == [sel_id]
    assert job["payload"]["init_model_id"] == scored["model_id"]
    page.set_viewport_size(TABLET)
    shot(page, "selections-tablet")
    assert wait_job(api, job_id, timeout=180)["status"] == "succeeded"


def test_a_read_key_cannot_create_a_selection_and_says_why(page, ui_server, scored):
    login(page, ui_server.keys["read"], "#/selections")
    page.get_by_role("button", name="Create selection").click()
    expect(page.locator("#sel-form .form-error")).to_contain_text("needs a write key")  # in the form
    expect(page.locator("#alert")).to_be_hidden()


def test_jobs_progress_reaches_100_and_another_is_cancelled(page, ui_server, api, scored):
    slow = {"epochs": 3, "batch_size": 8, "model": MODEL_SMALL}
    first = api.post("/v1/training-jobs", json=slow).json()["job"]["id"]
    second = api.post("/v1/training-jobs", json={**slow, "epochs": 200}).json()["job"]["id"]
    login(page, ui_server.keys["write"], f"#/jobs/{first}")
    bar = page.locator(f"#job-progress-{first}")
    expect(bar).to_be_visible()
    seen = set()
    deadline = time.monotonic() + 150
    while time.monotonic() < deadline:
        seen.add(page.locator(f"tr[data-job='{first}'] .pct").inner_text())
        if "100 %" in seen:
            break
        if len(seen) == 2:
            shot(page, "jobs-running")
        time.sleep(0.25)
    expect(page.locator(f"tr[data-job='{first}'] .pct")).to_have_text("100 %")
    expect(page.locator(f"tr[data-job='{first}']")).to_have_attribute("data-status", "succeeded")
    assert len(seen) >= 2, f"the bar never moved: {seen}"  # it was watched, not just found finished
    assert bar.get_attribute("value") == "100"
    expect(page.locator("#job-log")).to_contain_text("epoch 3/3")
    expect(page.locator("#job-result")).to_contain_text('"model_id"')
    # cancel the second (queued behind or running: both honour it)
    page.get_by_role("button", name=f"Cancel job {second}").click()
    expect(page.locator(f"tr[data-job='{second}']")).to_have_attribute("data-status", "cancelled", timeout=120_000)
    assert wait_job(api, second, timeout=60)["status"] == "cancelled"
    expect(page.get_by_role("button", name=f"Cancel job {second}")).to_have_count(0)
    shot(page, "jobs")
    page.set_viewport_size(TABLET)
    shot(page, "jobs-tablet")


MODEL_SMALL = {"embed_dim": 16, "num_heads": 2, "num_temporal_layers": 1, "num_global_layers": 1}


@pytest.mark.parametrize("path", ["/ui", "/ui/"])
def test_the_page_is_served_with_a_strict_csp(ui_server, path):
    import httpx

    r = httpx.get(ui_server.base + path, follow_redirects=True)
    assert r.status_code == 200 and "<main" in r.text
    csp = r.headers["content-security-policy"]
    assert "script-src 'self'" in csp and "'unsafe-inline'" not in csp


def _open_report(page, ui_server, job_id: int):
    login(page, ui_server.keys["read"], f"#/jobs/{job_id}")
    report = page.locator("#job-report")
    expect(report).to_be_visible(timeout=60_000)
    expect(report.locator("table.report-table").first).to_be_visible()
    imgs = report.locator("img")
    expect(imgs.first).to_be_visible()
    # poll from Python: wait_for_function evaluates a string in the page, which the dashboard's CSP
    # (no unsafe-eval) rightly refuses; evaluate_all runs through the DevTools protocol instead
    for _ in range(300):
        if imgs.evaluate_all("els => els.every(i => i.complete && i.naturalWidth > 100)"):
            break
        page.wait_for_timeout(100)
    else:
        raise AssertionError("the report's images did not load")
    return report


def test_an_evaluation_report_shows_its_table_and_plots(page, ui_server, api, evaluated):
    listing = api.get(f"/v1/jobs/{evaluated['id']}/artifacts").json()["items"]
    report = _open_report(page, ui_server, evaluated["id"])
    pngs = [a["name"] for a in listing if a["name"].endswith(".png")]
    expect(report.locator("img")).to_have_count(len(pngs))
    rows = [r["name"] for r in evaluated["result"]["rows"]]
    for name in rows:
        expect(report.locator("table.report-table").first).to_contain_text(name)
    expect(page.locator("#report-files li")).to_have_count(len(listing))
    shot(page, "job-report-evaluation")


def test_a_markdown_report_renders_headings_tables_lists_and_its_images(page, ui_server, api, evaluated):
    """report.md (what an importance-sampling job writes) wins over table.md; its images come from the
    job's artifacts, everything else is text (no HTML from the file reaches the page)."""
    report_dir = ui_server.root / "runs" / "jobs" / f"job-{evaluated['id']}" / "report"
    png = next(p.name for p in sorted(report_dir.glob("*.png")))
    (report_dir / "report.md").write_text(
        "# Importance-sampling experiment\n\nProduced from commit `abc123`; **two** seeds.\n\n"
        "## Table II (test set, mean ± std over seeds)\n\n| method | minADE | minFDE |\n|---|---|---|\n"
        "| Random | 1.20 ± 0.01 | 2.50 ± 0.02 |\n| Uncertainty | 1.10 ± 0.02 | 2.30 ± 0.03 |\n\n"
        "## Findings\n\n- uncertainty beats random\n- <img src=x onerror=alert(1)> stays text\n\n"
        f"![learning curves]({png})\n")
    try:
        report = _open_report(page, ui_server, evaluated["id"])
        expect(report.get_by_role("heading", name="Importance-sampling experiment")).to_be_visible()
        expect(page.locator("#job-run")).to_be_hidden()  # an evaluate job has no run to show
        expect(report.get_by_role("heading", name=re.compile("Table II"))).to_be_visible()
        table = report.locator("table.report-table").first
        expect(table.locator("tbody tr")).to_have_count(2)
        expect(table).to_contain_text("Uncertainty")
        expect(report.locator("li", has_text="uncertainty beats random")).to_have_count(1)
        expect(report.locator("li", has_text="onerror=alert(1)")).to_have_count(1)
        expect(report.get_by_role("img", name="learning curves")).to_be_visible()
        assert report.locator("img[src='x']").count() == 0
        shot(page, "job-report-markdown")
    finally:
        (report_dir / "report.md").unlink()


@pytest.mark.slow
def test_the_importance_sampling_report_shows_its_table_and_plots(page, ui_server, api, scored):
    """A tiny experiment job through the API, then its report (Table II and the PNGs) in the browser."""
    cfg = {"data": [str(scored["corpus"])], "seeds": 1, "epochs": 1, "patience": 5, "batch_size": 16, "lr": 1e-3,
           "test_fraction": 0.2, "val_fraction": 0.15, "strategies": ["random", "uncertainty"],
           "model": MODEL_SMALL, "features": {"lane_radius": 25.0, "max_lane_vectors": 96}, "shard_size": 12,
           "score_batch_size": 16, "eval_batch_size": 16}
    r = api.post("/v1/experiments/importance-sampling", json=cfg)
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job"]["id"], timeout=600)
    assert job["status"] == "succeeded", (job["error"], job["log_tail"])
    names = {a["name"] for a in api.get(f"/v1/jobs/{job['id']}/artifacts").json()["items"]}
    assert {"report.md", "table.md", "learning_curves.png"} <= names
    status = api.get(f"/v1/experiments/{job['id']}/status").json()  # every row done, no server path
    assert status["report"] and "out" not in status and status["trainings"]["waiting"] == 0
    assert status["left"]["train_hours"] == 0.0  # nothing to come
    rows = ["base", "random", "uncertainty", "full-scratch", "full-base"]
    assert [r["row"] for r in status["seeds"][0]["rows"]] == rows
    assert all(r["state"] == "done" and r["epochs"] == 1 for r in status["seeds"][0]["rows"])
    first = next(j for j in api.get("/v1/jobs").json()["items"] if j["kind"] != "importance-sampling")
    assert api.get(f"/v1/experiments/{first['id']}/status").status_code == 409  # another kind of job
    assert api.get("/v1/experiments/987654/status").status_code == 404
    report = _open_report(page, ui_server, job["id"])
    expect(report).to_contain_text("Table II")
    expect(report.locator("table.report-table").first).to_contain_text("Random")
    run = page.locator("#job-run-table")  # the run seed by seed, from /v1/experiments/{id}/status
    expect(run.locator("tbody tr")).to_have_count(5)
    expect(run.locator("td[data-state='done']")).to_have_count(5)
    expect(run.locator("tr[data-row='full-base'] td")).to_contain_text("1 ep")
    expect(page.locator("#job-run-summary")).to_contain_text("5 trainings done, 0 in flight, 0 waiting")
    expect(report.get_by_role("img", name="learning_curves.png").or_(
        report.locator("img[alt*='learning']"))).to_have_count(1)
    shot(page, "job-report-importance-sampling")
