"""The dashboard breakages of issue 20, each driven in headless Chromium against a real server: the
enrichment table's Lift column at laptop widths, shards of different corpora told apart, a failed
job's one-line reason, and errors shown at the form field they concern."""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import expect

from tests.api.conftest import SMALL
from tests.ui.conftest import login, shot, wait_job


@pytest.mark.parametrize("width", [1280, 1366, 1400, 1600])
def test_the_enrichment_table_shows_its_lift_column(page, ui_server, scored, width):
    page.set_viewport_size({"width": width, "height": 900})
    login(page, ui_server.keys["read"])
    expect(page.locator("#mix-table tbody tr").first).to_be_visible()
    wrap = page.locator("#mix-table").locator("xpath=..")
    assert wrap.evaluate("w => w.scrollWidth <= w.clientWidth + 1"), "the table overflows its card"
    lift, box = page.locator("#mix-table th", has_text="Lift").bounding_box(), wrap.bounding_box()
    assert lift["x"] + lift["width"] <= box["x"] + box["width"] + 1
    if width == 1400:
        shot(page, "catalogue-1400")


def test_shards_of_different_corpora_are_told_apart(page, ui_server, api, scored):
    from curator.corpus import generate_corpus

    for name in ("east", "west"):  # each a corpus whose one shard is shard-00000, like the scored one
        d = ui_server.data / name
        if not d.exists():
            generate_corpus(d, 3, 1, seed=11, config=SMALL, workers=1)
        r = api.post("/v1/shards", json={"path": str(d)})
        assert r.status_code in (200, 201), r.text
    shards = api.get("/v1/shards").json()["items"]
    assert sum(s["name"] == "shard-00000" for s in shards) >= 3
    login(page, ui_server.keys["read"])
    expect(page.locator("#shards-table tbody tr")).to_have_count(len(shards))
    names = page.locator("#shards-table .shard-name").all_inner_texts()
    assert len(set(names)) == len(names), names
    assert "east/shard-00000" in names and "west/shard-00000" in names and "corpus/shard-00000" in names
    assert "shard-00001" in names  # a name no other shard has stays short
    shot(page, "catalogue-shards-told-apart")
    # the ranking's shard filter tells them apart too
    page.get_by_role("link", name="Ranked scenarios").click()
    for name in ("east/shard-00000", "west/shard-00000", "corpus/shard-00000"):
        expect(page.locator("#rank-shard option", has_text=name)).to_have_count(1)


def test_a_failed_job_shows_one_line_why_and_no_pending_result(page, ui_server, api, scored):
    from jobs.queue import JobQueue
    from storage.catalogue import Catalogue

    empty = ui_server.data / "empty-corpus"
    empty.mkdir(exist_ok=True)
    cat = Catalogue(ui_server.url_db)
    try:  # queued directly: the API would refuse this corpus up front, the worker must fail it
        job, _ = JobQueue(cat).submit("evaluate", {"data": str(empty), "model_ids": [scored["model_id"]]},
                                      max_attempts=1)
    finally:
        cat.close()
    done = wait_job(api, job.id, timeout=120)
    assert done["status"] == "failed", done
    login(page, ui_server.keys["read"], f"#/jobs/{job.id}")
    err = page.locator("#job-error")
    expect(err).to_be_visible()
    expect(err).to_have_text(re.compile(r"^Failed: \S"))
    text = err.inner_text()
    assert "\n" not in text.strip() and "Traceback" not in text
    expect(page.locator("#job-result")).to_have_text("No result: the job failed (the reason is above).")
    row = page.locator(f"tr[data-job='{job.id}'] .message")
    expect(row).to_contain_text("failed: ")
    assert "Traceback" not in row.inner_text()
    shot(page, "job-failed")


def test_errors_show_at_the_field_they_concern(page, ui_server, scored):
    login(page, ui_server.keys["write"], "#/selections")
    sp = page.locator("#page-selections")
    sp.get_by_label("Scoring run").select_option(str(scored["run_id"]))
    # the server's 422 names the budget: shown under the budget input, not in a banner
    sp.get_by_label("Scenarios", exact=True).check()
    sp.get_by_label("Number of scenarios").fill("100000")
    page.get_by_role("button", name="Create selection").click()
    budget_err = page.locator("#sel-budget-error")
    expect(budget_err).to_be_visible()
    expect(budget_err).to_have_text(re.compile(r"^'100000': 100000 scenarios is larger than the pool"))
    expect(sp.get_by_label("Number of scenarios")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#alert")).to_be_hidden()
    assert "sel-budget-error" in sp.get_by_label("Number of scenarios").get_attribute("aria-describedby")
    shot(page, "selection-field-error")
    # the browser's own check, same place; fixing the value clears it
    sp.get_by_label("Number of scenarios").fill("abc")
    page.get_by_role("button", name="Create selection").click()
    expect(budget_err).to_contain_text("whole number")
    sp.get_by_label("Number of scenarios").fill("3")
    page.get_by_role("button", name="Create selection").click()
    expect(page.locator("#manifest-count")).to_have_text("3")
    expect(budget_err).to_be_hidden()
    expect(sp.get_by_label("Number of scenarios")).not_to_have_attribute("aria-invalid", "true")
