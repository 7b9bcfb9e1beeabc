"""The interactive scene page in headless Chromium against a real server: the SVG drawn from the scene
JSON (one track per predicted agent, linked to its table row both ways), the modes with their
probabilities, zoom and pan, layer toggles, the PNG kept for reports, the header's max U over the
scored agents only, and an unknown scene that says so instead of loading forever."""

from __future__ import annotations

import re

from playwright.sync_api import expect

from tests.ui.conftest import TABLET, login, shot


def _scene(api, run):
    sid = api.get("/v1/scores", params={"run": run, "limit": 1}).json()["items"][0]["scenario_id"]
    return sid, api.get(f"/v1/scenarios/{sid}/scene", params={"run": run}).json()


def _zoom(page) -> float:
    return float(page.locator("#scene-svg").get_attribute("data-zoom"))


def _viewbox(page) -> list[float]:
    return [float(v) for v in page.locator("#scene-svg").get_attribute("viewBox").split()]


def test_scene_plot_links_tracks_and_rows_shows_modes_and_zooms(page, ui_server, api, scored):
    run = scored["run_id"]
    sid, sc = _scene(api, run)
    login(page, ui_server.keys["read"], f"#/scene/{sid}?run={run}")
    plot = page.get_by_role("img", name=re.compile(f"Scene {sid}"))
    expect(plot).to_be_visible(timeout=90_000)
    predicted = [a for a in sc["agents"] if a["predicted"]]
    tracks = page.locator("#scene-tracks g.track")
    expect(tracks).to_have_count(len(predicted))
    assert sorted(tracks.evaluate_all("gs => gs.map(g => g.dataset.track)")) == sorted(a["track_id"] for a in predicted)
    rows = page.locator("#scene-agents tbody tr")
    assert sorted(rows.evaluate_all("rs => rs.map(r => r.dataset.track)")) == sorted(a["track_id"] for a in predicted)
    # context agents and lanes are drawn too
    expect(page.locator("#scene-context polyline")).to_have_count(
        sum(1 for a in sc["agents"] if not a["predicted"] and len(a["history"]) > 1))
    expect(page.locator("#scene-map polyline.lane")).to_have_count(len(sc["map"]["lanes"]))

    # the header: max U over the scored agents, the same number as the table's max-U row
    top = sc["score_max_track"]
    expect(page.locator("#scene-maxu-value")).to_have_text(f"{sc['score_max']:.3f}")
    expect(page.locator("#scene-maxu")).to_contain_text(f"track {top}")
    expect(page.locator("#scene-maxu")).to_contain_text(f"{sc['scored_agents']} scored agents")
    hot = page.locator("#scene-agents tbody tr.hot")
    expect(hot).to_have_count(1)
    expect(hot).to_contain_text(f"{sc['score_max']:.3f}")
    unscored = [a for a in predicted if not a["scored"]]
    expect(page.locator("#scene-agents tbody tr.unscored")).to_have_count(len(unscored))

    # the top agent is pinned: its modes with their probabilities, most probable first, on the plot too
    a_top = next(a for a in sc["agents"] if a["track_id"] == top)
    items = page.locator("#scene-modes li .pval")
    expect(items).to_have_count(len(a_top["modes"]))
    expect(items).to_have_text([f"{100 * m['probability']:.1f} %" for m in a_top["modes"]])
    labels = page.locator(f"#scene-tracks g.track[data-track='{top}'] text.mode-label")
    expect(labels).to_have_count(len(a_top["modes"]))
    expect(labels.first).to_be_visible()
    expect(labels.first).to_have_text(f"{100 * a_top['modes'][0]['probability']:.0f} %")

    # hover a track -> its row lights up; hover a row -> its track does
    page.locator(f"#scene-tracks g.track[data-track='{top}'] circle.marker").hover()
    row_top = page.locator(f"#scene-agents tbody tr[data-track='{top}']")
    expect(row_top).to_have_class(re.compile(r"\blinked\b"))
    expect(page.locator("#scene-hover")).to_contain_text(f"Track {top}")
    other = next((a for a in predicted if a["track_id"] != top), None)
    if other is not None:
        page.locator(f"#scene-agents tbody tr[data-track='{other['track_id']}']").hover()
        expect(page.locator(f"#scene-tracks g.track[data-track='{other['track_id']}']")).to_have_class(
            re.compile(r"\blinked\b"))
        expect(row_top).not_to_have_class(re.compile(r"\blinked\b"))
        # clicking a row pins that agent: its modes are listed
        page.locator(f"#scene-agents tbody tr[data-track='{other['track_id']}']").click()
        expect(page.locator("#scene-modes-for")).to_contain_text(f"Track {other['track_id']}")
        expect(items).to_have_count(len(other["modes"]))
    shot(page, "scene-interactive")

    # zoom with the buttons, the wheel, and pan by dragging
    assert _zoom(page) == 1.0
    page.get_by_role("button", name="Zoom in").click()
    assert _zoom(page) > 1.3
    box = plot.bounding_box()
    cx, cy = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(cx, cy)
    before = _zoom(page)
    page.mouse.wheel(0, -400)
    expect(page.locator("#scene-zoom")).not_to_have_text(f"zoom {round(100 * before)} %")
    assert _zoom(page) > before
    x0 = _viewbox(page)[0]
    page.mouse.move(cx, cy)
    page.mouse.down()
    page.mouse.move(cx + 120, cy + 40, steps=6)
    page.mouse.up()
    assert _viewbox(page)[0] < x0  # dragged right: the view moved left over the world
    shot(page, "scene-zoomed")
    page.get_by_role("button", name="Fit").click()
    assert _zoom(page) == 1.0

    # layers: hide the modes and the map
    expect(page.locator("#scene-tracks .modes").first).to_be_visible()
    page.get_by_role("checkbox", name="Predicted modes").uncheck()
    expect(page.locator("#scene-tracks .modes").first).to_be_hidden()
    page.get_by_role("checkbox", name="Predicted modes").check()
    # colour by another score: the legend's scale follows
    page.locator("#page-scene").get_by_label("Colour by").select_option("epistemic")
    eps = [a["epistemic"] for a in predicted if a["scored"]]
    expect(page.locator("#scene-scale-hi")).to_have_text(f"{max(eps):.3f}")

    # the PNG stays, for reports
    with page.expect_download(timeout=90_000) as dl:
        page.get_by_role("button", name="Download PNG (for reports)").click()
    assert open(dl.value.path(), "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    page.set_viewport_size(TABLET)
    shot(page, "scene-tablet")


def test_an_unknown_scene_says_not_found_instead_of_loading(page, ui_server, scored):
    run = scored["run_id"]
    login(page, ui_server.keys["read"], f"#/scene/no-such-scene?run={run}")
    err = page.locator("#scene-error")
    expect(err).to_be_visible()
    expect(err).to_contain_text("no-such-scene")
    expect(err).to_contain_text(f"no scores in run {run}")
    expect(page.get_by_role("heading", name=re.compile("not found"))).to_be_visible()
    expect(page.locator("#scene-plot-status")).to_be_hidden()
    expect(page.locator("#alert")).to_be_hidden()  # said where it belongs, not in a banner
    expect(page.locator("#scene-agents-card")).to_be_hidden()
    shot(page, "scene-not-found")
