"""The ranking's curation filters in headless Chromium against a real server: a U range, a tag, a saved
view made from the form and chosen again, and a bad range shown at its field. Expected scenes are the
first appearances in the run's agent ranking, filtered here."""

from __future__ import annotations

import re

from playwright.sync_api import expect

from tests.ui.conftest import login, shot


def _agents(api, run):
    out, token = [], None
    while True:
        body = api.get("/v1/scores", params={"run": run, "limit": 1000, **({"page_token": token} if token else {})}
                       ).json()
        out += body["items"]
        token = body["next_page_token"]
        if not token:
            return out


def _scenes(agents, keep=lambda a: True):
    return list(dict.fromkeys(a["scenario_id"] for a in agents if keep(a)))


def test_ranking_range_tag_and_saved_view(page, ui_server, api, scored):
    run = scored["run_id"]
    agents = _agents(api, run)
    us = sorted(a["u_agent"] for a in agents)
    lo = round(us[len(us) // 2], 3)  # the upper half of the agents
    tagged = _scenes(agents)[3:6]
    r = api.post("/v1/tags", json={"name": "ranking-three"})
    assert r.status_code in (200, 201), r.text
    assert api.post(f"/v1/tags/{r.json()['id']}/scenarios", json={"scenario_ids": tagged}).status_code == 200
    login(page, ui_server.keys["write"], f"#/ranking?run={run}")
    rk = page.locator("#page-ranking")
    links = page.locator("#rank-table a.scene-link")
    expect(links).to_have_count(20)
    # a U range
    rk.locator("#rank-umin").fill(str(lo))
    rk.get_by_role("button", name="Apply filters").click()
    want = _scenes(agents, lambda a: a["u_agent"] >= lo)
    expect(links).to_have_text(want[:20])
    for cell in page.locator("#rank-table tbody tr td:nth-child(3)").all_inner_texts():
        assert float(cell) >= lo - 5e-4
    # saved as a view, then chosen again from a clean form
    rk.get_by_label("Save these filters as a view").fill("upper-half")
    rk.get_by_role("button", name="Save view").click()
    expect(page.locator("#view-status")).to_contain_text("Saved view “upper-half”")
    view = next(v for v in api.get("/v1/views").json()["items"] if v["name"] == "upper-half")
    assert view["filters"]["ranges"]["u_agent"]["min"] == lo
    rk.locator("#rank-umin").fill("")
    rk.get_by_label("Saved view").select_option(str(view["id"]))
    rk.get_by_role("button", name="Apply filters").click()
    expect(links).to_have_text(want[:20])
    rk.get_by_label("Saved view").select_option("")
    # a tag: exactly its scenes, in ranking order
    rk.get_by_label("Tag", exact=True).select_option("ranking-three")
    rk.get_by_role("button", name="Apply filters").click()
    expect(links).to_have_text(tagged)
    shot(page, "ranking-filters")
    rk.get_by_label("Tag", exact=True).select_option("")
    # an empty range is said at the range's field, not in a banner
    rk.locator("#rank-umin").fill("5")
    rk.locator("#rank-umax").fill("1")
    rk.get_by_role("button", name="Apply filters").click()
    expect(page.locator("#rank-umin-error")).to_be_visible()
    expect(rk.locator("#rank-umin")).to_have_attribute("aria-invalid", "true")
    expect(page.locator("#alert")).to_be_hidden()
    shot(page, "ranking-filter-error")
    rk.locator("#rank-umin").fill("")
    rk.locator("#rank-umax").fill("")
    rk.get_by_role("button", name="Apply filters").click()
    expect(links).to_have_text(_scenes(agents)[:20])
    expect(page.locator("#rank-umin-error")).to_be_hidden()
    assert re.match(r"Page 1", page.locator("#rank-page").inner_text())


def test_a_selection_starts_from_a_saved_view(page, ui_server, api, scored):
    """The selections form can start from a saved view: the selection is drawn from the view's pool
    only (checked against the run's scores through the API), and a second filter beside the view is
    refused at its field."""
    run = scored["run_id"]
    agents = _agents(api, run)
    us = sorted(a["u_agent"] for a in agents)
    hi = round(us[len(us) // 3], 3)  # the lower third of the agents
    r = api.post("/v1/views", json={"name": "lower-third", "filters": {"ranges": {"u_agent": {"max": hi}}}})
    assert r.status_code in (200, 201), r.text
    view_id = r.json()["id"]
    login(page, ui_server.keys["write"], "#/selections")
    sp = page.locator("#page-selections")
    sp.get_by_label("Scoring run").select_option(str(run))
    sp.get_by_label("Strategy").select_option("random")
    sp.get_by_label("Start from saved view").select_option(str(view_id))
    sp.get_by_label("Number of scenarios").fill("5")
    page.get_by_role("button", name="Create selection").click()
    expect(page.locator("#manifest-count")).to_have_text("5")
    sel = max(api.get("/v1/selections").json()["items"], key=lambda s: s["id"])
    ids = api.get(f"/v1/selections/{sel['id']}/ids").json()["items"]
    pool = set(_scenes(agents, lambda a: a["u_agent"] <= hi))
    assert len(ids) == 5 and set(ids) <= pool
    shot(page, "selection-from-view")
    # a behaviour filter beside the view is said at that field
    beh = sp.locator("#sel-behaviour")
    options = [o for o in beh.locator("option").all_inner_texts() if o != "Any behaviour"]
    if options:
        beh.select_option(label=options[0])
        page.get_by_role("button", name="Create selection").click()
        expect(beh).to_have_attribute("aria-invalid", "true")
        expect(page.locator("#alert")).to_be_hidden()
