"""Browsing a selection: GET /v1/selections/{id}/summary and /scenes checked against the run's agent
scores paged through the API (independently), then the selections page in Chromium: the pool size,
the behaviour mix, the scenes in order with links to the scene page, and the three exports."""

from __future__ import annotations

import collections
import csv
import io
import json
import re

import pytest
from playwright.sync_api import expect

from tests.ui.conftest import login, shot


def _agents(ui_server, run):
    """The run's scored agent rows, read from its Parquet score files here (not through the API)."""
    import pyarrow.parquet as pq

    files = sorted((ui_server.root / "scores" / f"run={run}").glob("shard=*.parquet"))
    assert files
    return [r for f in files for r in pq.read_table(f).to_pylist() if r["scored"]]


@pytest.fixture(scope="module")
def selection(api, scored):
    r = api.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty", "budget": 25,
                                         "seed": 0})
    assert r.status_code in (200, 201), r.text
    return r.json()


def test_summary_and_scenes_agree_with_the_run_s_scores(api, ui_server, scored, selection):
    run, sid = scored["run_id"], selection["id"]
    ids = api.get(f"/v1/selections/{sid}/ids").json()["items"]
    agents = _agents(ui_server, run)
    s = api.get(f"/v1/selections/{sid}/summary").json()
    field = s["score_field"]
    assert s["selected_scenarios"] == len(ids) == 25
    assert s["pool_scenarios"] == len({a["scenario_id"] for a in agents if a[field] is not None})
    pool = collections.Counter(a["behaviour"] or "" for a in agents)
    chosen = collections.Counter(a["behaviour"] or "" for a in agents if a["scenario_id"] in set(ids))
    assert s["pool_agents"] == sum(pool.values()) and s["selected_agents"] == sum(chosen.values())
    assert {b["behaviour"]: (b["pool"], b["selected"]) for b in s["behaviours"]} == \
        {k: (pool[k], chosen.get(k, 0)) for k in pool}
    for b in s["behaviours"]:
        want = (chosen.get(b["behaviour"], 0) / sum(chosen.values())) / (pool[b["behaviour"]] / sum(pool.values()))
        assert b["lift"] == pytest.approx(want)
    # the scenes: selection order, each scored by the max of its agents' field
    best = collections.defaultdict(float)
    for a in agents:
        best[a["scenario_id"]] = max(best.get(a["scenario_id"], float("-inf")), a[field])
    got, token = [], None
    while True:
        page = api.get(f"/v1/selections/{sid}/scenes", params={"limit": 10, **({"page_token": token} if token else {})}
                       ).json()
        got += page["items"]
        token = page["next_page_token"]
        if not token:
            break
    assert [g["scenario_id"] for g in got] == ids and [g["rank"] for g in got] == list(range(1, 26))
    for g in got:
        assert g["score"] == pytest.approx(best[g["scenario_id"]])
    assert got == sorted(got, key=lambda g: -g["score"])  # an uncertainty selection: best first
    assert api.get("/v1/selections/999999/summary").status_code == 404
    assert api.get(f"/v1/selections/{sid}/scenes", params={"limit": 0}).status_code == 422


def test_the_selections_page_browses_a_selection_and_exports_it(page, ui_server, api, scored, selection):
    sid = selection["id"]
    s = api.get(f"/v1/selections/{sid}/summary").json()
    ids = api.get(f"/v1/selections/{sid}/ids").json()["items"]
    login(page, ui_server.keys["write"], f"#/selections/{sid}")
    expect(page.locator("#manifest-count")).to_have_text(str(len(ids)))
    expect(page.locator("#sel-browse-count")).to_have_text(str(s["selected_scenarios"]))
    expect(page.locator("#sel-browse-pool")).to_have_text(str(s["pool_scenarios"]))
    links = page.locator("#sel-scenes a.scene-link")
    expect(links).to_have_text(ids[:20])
    expect(page.locator("#sel-mix tbody tr")).to_have_count(len(s["behaviours"]))
    top = max(s["behaviours"], key=lambda b: b["lift"] or 0)
    expect(page.locator(f"#sel-mix tbody tr[data-behaviour='{top['behaviour']}'] td.lift")).to_have_text(
        f"×{top['lift']:.2f}")
    shot(page, "selection-browse")
    page.get_by_role("button", name="Next scenes").click()
    expect(links).to_have_text(ids[20:])
    expect(page.locator("#sel-scenes-page")).to_have_text(re.compile(r"^21–25 of 25"))
    # exports: the training manifest in three formats, one row per scene in selection order
    with page.expect_download() as dl:
        page.get_by_role("button", name="Export CSV").click()
    rows = list(csv.DictReader(io.StringIO(open(dl.value.path()).read())))
    assert [r["scenario_id"] for r in rows] == ids and dl.value.suggested_filename == f"selection-{sid}.csv"
    with page.expect_download() as dl:
        page.get_by_role("button", name="Export JSON Lines").click()
    assert [json.loads(ln)["scenario_id"] for ln in open(dl.value.path()).read().splitlines()] == ids
    with page.expect_download() as dl:
        page.get_by_role("button", name="Export Parquet").click()
    assert open(dl.value.path(), "rb").read(4) == b"PAR1"
    # without its near-duplicates: a new selection, what was dropped said
    page.get_by_role("button", name="Drop near-duplicates (a new selection)").click()
    link = page.locator("#sel-dedup-status a")
    expect(link).to_have_text(re.compile(r"selection #\d+"))
    new_id = int(link.inner_text().split("#")[1])
    dropped = int(page.locator("#sel-dedup-status").inner_text().split()[0])
    new_ids = api.get(f"/v1/selections/{new_id}/ids").json()["items"]
    assert len(new_ids) == len(ids) - dropped and set(new_ids) <= set(ids)
    # a scene link opens the scene page of the selection's run
    page.get_by_role("button", name="Previous scenes").click()
    expect(links).to_have_text(ids[:20])  # page 1 is back (else the click can land on page 2's first link)
    links.first.click()
    expect(page.get_by_role("heading", name=f"Scenario {ids[0]}")).to_be_visible()
