"""The embeddings page in headless Chromium against a real server: compute a projection (an embedding
job), the scatter drawn from the API's points, colour by behaviour, a box drag that picks the points
inside it (checked against the same points placed here), the pick stored as a tag and as a selection,
a click that opens the scene; and similar scenes on the scene page."""

from __future__ import annotations

import re

from playwright.sync_api import expect

from tests.ui.conftest import login, shot

W, H, PAD = 800, 560, 16  # embeddings.js: EMB_W, EMB_H, EMB_PAD


def _norm(vals, v):
    lo, hi = min(vals), max(vals)
    return 0.5 if hi == lo else (v - lo) / (hi - lo)


def test_embeddings_scatter_box_select_to_tag_and_selection(page, ui_server, api, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["write"], f"#/embeddings?run={run}&method=pca&level=scenario")
    status = page.locator("#emb-status")
    expect(status).to_contain_text(re.compile("No pca projection|points of run"))
    if "No pca projection" in status.inner_text():
        page.get_by_role("button", name="Compute projection").click()
    expect(status).to_contain_text("points of run", timeout=180_000)
    data = api.get(f"/v1/scoring-runs/{run}/embeddings", params={"method": "pca", "level": "scenario"}).json()
    pts = data["points"]
    circles = page.locator("#emb-points circle")
    expect(circles).to_have_count(len(pts))
    assert data["count"] == len(pts) == len({p["scenario_id"] for p in pts})
    # colour by behaviour: one legend entry per label
    page.locator("#page-embeddings").get_by_label("Colour by").select_option("behaviour")
    cats = {p["behaviour"] or "(none)" for p in pts}
    expect(page.locator("#emb-legend .legend-item")).to_have_count(len(cats))
    shot(page, "embeddings")
    # box-drag over the left half of the plot
    box = page.locator("#emb-svg").bounding_box()
    page.mouse.move(box["x"] + 2, box["y"] + 2)
    page.mouse.down()
    page.mouse.move(box["x"] + box["width"] * 0.25, box["y"] + box["height"] * 0.5, steps=4)
    page.mouse.move(box["x"] + box["width"] * 0.5, box["y"] + box["height"] - 2, steps=4)
    page.mouse.up()
    xs = [p["x"] for p in pts]
    sx = [(PAD + _norm(xs, p["x"]) * (W - 2 * PAD)) / W for p in pts]  # fraction of the plot's width
    sure = {p["scenario_id"] for p, f in zip(pts, sx) if f < 0.49}
    maybe = {p["scenario_id"] for p, f in zip(pts, sx) if f < 0.51}
    assert sure, "no point in the left half to pick"
    picked = set(page.locator("#emb-points circle.picked").evaluate_all("cs => cs.map(c => c.dataset.scenario)"))
    assert sure <= picked <= maybe
    expect(page.locator("#emb-count")).to_have_text(f"{len(picked)} scenes selected")
    shot(page, "embeddings-picked")
    # to a tag: the tag holds exactly the picked scenes
    page.get_by_role("button", name="Add to tag").click()
    expect(page.locator("#emb-tag-error")).to_contain_text("Name the tag")
    page.get_by_label("Tag name").fill("left-half")
    page.get_by_role("button", name="Add to tag").click()
    expect(page.locator("#emb-result")).to_contain_text(f"{len(picked)} scenes added to tag")
    tag = next(t for t in api.get("/v1/tags").json()["items"] if t["name"] == "left-half")
    assert set(api.get(f"/v1/tags/{tag['id']}/scenarios", params={"limit": 1000}).json()["items"]) == picked
    # to a selection
    page.get_by_role("button", name="Make a selection").click()
    link = page.locator("#emb-result a")
    expect(link).to_have_text(re.compile(r"selection #\d+"))
    sel_id = int(link.inner_text().split("#")[1])
    assert set(api.get(f"/v1/selections/{sel_id}/ids", params={"limit": 1000}).json()["items"]) == picked
    # a click on a point opens its scene
    first = page.locator("#emb-points circle").first
    sid = first.get_attribute("data-scenario")
    first.click(force=True)
    expect(page.get_by_role("heading", name=f"Scenario {sid}")).to_be_visible()
    # ... whose page lists similar scenes, nearest first, as the API gives them
    sim = api.get(f"/v1/scoring-runs/{run}/similar", params={"scenario_id": sid, "k": 8}).json()
    want = [n["scenario_id"] for n in sim["neighbours"] if n["scenario_id"] != sid]
    expect(page.locator("#scene-similar a.similar-link")).to_have_text(want, timeout=60_000)
    shot(page, "scene-similar")


def test_near_duplicate_groups_listed_and_picked_on_the_plot(page, ui_server, api, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["write"], f"#/embeddings?run={run}&method=pca&level=scenario")
    status = page.locator("#emb-status")
    expect(status).to_contain_text(re.compile("No pca projection|points of run"))
    if "No pca projection" in status.inner_text():
        page.get_by_role("button", name="Compute projection").click()
    expect(status).to_contain_text("points of run", timeout=180_000)
    auto = api.get(f"/v1/scoring-runs/{run}/duplicates", params={"limit": 20}).json()
    page.get_by_role("button", name="Find near-duplicates").click()
    expect(page.locator("#dup-summary")).to_contain_text(f"{auto['groups']} groups hold {auto['grouped_scenarios']} of "
                                                         f"{auto['scenarios']} scenes")
    # a looser threshold (3x the automatic one) so that this small corpus has groups to pick
    th = round(3 * auto["threshold"], 3)
    g = api.get(f"/v1/scoring-runs/{run}/duplicates", params={"limit": 20, "threshold": th}).json()
    assert g["items"], g
    page.get_by_label("Distance threshold (empty: automatic)").fill(str(th))
    page.get_by_role("button", name="Find near-duplicates").click()
    expect(page.locator("#dup-summary")).to_contain_text(f"{g['groups']} groups hold {g['grouped_scenarios']} of "
                                                         f"{g['scenarios']} scenes")
    expect(page.locator("#dup-groups li")).to_have_count(len(g["items"]))
    first = g["items"][0]
    page.get_by_role("button", name=f"Pick group {first['group']} ({first['size']} scenes) on the plot").click()
    picked = page.locator("#emb-points circle.picked").evaluate_all("cs => cs.map(c => c.dataset.scenario)")
    assert set(picked) == set(first["scenario_ids"])
    expect(page.locator("#emb-count")).to_have_text(f"{first['size']} scenes selected")
    # a bad threshold at its field
    page.get_by_label("Distance threshold (empty: automatic)").fill("-1")
    page.get_by_role("button", name="Find near-duplicates").click()
    expect(page.locator("#dup-threshold-error")).to_be_visible()
    page.get_by_label("Distance threshold (empty: automatic)").fill(str(th))
    page.get_by_role("button", name="Find near-duplicates").click()
    expect(page.locator("#dup-threshold-error")).to_be_hidden()
    shot(page, "embeddings-duplicates")
