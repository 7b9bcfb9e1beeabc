"""The models page in headless Chromium against a real server: the registry, the lineage tree, a
model's stages and events, promote / rollback with an admin key only (the reason at its field when
missing), and the metrics of ticked models side by side."""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import expect

from tests.ui.conftest import login, shot


@pytest.fixture(scope="module")
def family(ui_server, scored):
    """Two descendants of the scored model (child, grandchild) with their own metrics."""
    from storage.catalogue import Catalogue

    with Catalogue(ui_server.url_db) as cat:
        child = cat.add_model(str(ui_server.root / "child.pt"), "evidential", config={},
                              metrics={"best": {"minADE": 1.25, "minFDE": 2.5}}, parent_id=scored["model_id"],
                              training_selection_id=None, stage="candidate")
        grand = cat.add_model(str(ui_server.root / "grand.pt"), "evidential", config={},
                              metrics={"best": {"minADE": 1.0, "minFDE": 2.0}}, parent_id=child.id,
                              training_selection_id=None, stage="candidate")
    return {"root": scored["model_id"], "child": child.id, "grand": grand.id}


def test_registry_and_lineage_with_a_read_key(page, ui_server, api, family):
    login(page, ui_server.keys["read"], "#/models")
    n = len(api.get("/v1/models").json()["items"])
    expect(page.locator("#models-table tbody tr")).to_have_count(n)
    root = page.locator(f"#lineage-tree > li[data-model='{family['root']}']")
    expect(root).to_have_count(1)
    child = root.locator(f":scope > ul > li[data-model='{family['child']}']")
    expect(child).to_have_count(1)
    expect(child.locator(f":scope > ul > li[data-model='{family['grand']}']")).to_have_count(1)
    expect(page.locator("#models-scope")).to_contain_text("need an admin key")
    page.get_by_role("link", name=f"Open model {family['grand']}").click()
    expect(page.locator("#model-h")).to_have_text(f"Model #{family['grand']}")
    expect(page.locator("#model-lineage")).to_contain_text(f"#{family['grand']} ← #{family['child']}")
    expect(page.locator("#model-admin")).to_be_hidden()  # no promote/rollback for a read key
    # metrics side by side: tick the child and the grandchild
    page.get_by_label(f"Compare model {family['child']}").check()
    page.get_by_label(f"Compare model {family['grand']}").check()
    row = page.locator("#gate-table tbody tr[data-metric='best.minADE']")
    expect(row).to_contain_text("1.250")
    expect(row).to_contain_text("1.000 (-0.250)")
    shot(page, "models-read")


def test_promote_and_rollback_with_an_admin_key(page, ui_server, api, family):
    login(page, ui_server.keys["admin"], f"#/models/{family['child']}")
    expect(page.locator("#model-admin")).to_be_visible()
    page.get_by_role("button", name="Promote to production").click()
    expect(page.locator("#stage-reason-error")).to_contain_text("reason")  # said at the field
    expect(page.get_by_label("Reason (recorded with the change)")).to_have_attribute("aria-invalid", "true")
    page.get_by_label("Reason (recorded with the change)").fill("child beats its parent on val minADE")
    page.get_by_role("button", name="Promote to production").click()
    expect(page.locator("#stage-status")).to_contain_text(f"Model #{family['child']} is now production")
    assert api.get(f"/v1/models/{family['child']}").json()["stage"] == "production"
    expect(page.locator("#model-events tbody")).to_contain_text("child beats its parent on val minADE")
    # the grandchild next; then roll back to the child
    page.get_by_role("link", name=f"Open model {family['grand']}").click()
    expect(page.locator("#model-h")).to_have_text(f"Model #{family['grand']}")
    page.get_by_label("Reason (recorded with the change)").fill("grandchild better still")
    page.get_by_role("button", name="Promote to production").click()
    expect(page.locator("#stage-status")).to_contain_text(f"Model #{family['grand']} is now production")
    assert api.get(f"/v1/models/{family['child']}").json()["stage"] == "archived"
    page.get_by_label("Reason (recorded with the change)").fill("regression in the field")
    page.get_by_role("button", name="Roll back production").click()
    expect(page.locator("#stage-status")).to_contain_text(f"model #{family['child']} is in production again")
    assert api.get(f"/v1/models/{family['child']}").json()["stage"] == "production"
    assert api.get(f"/v1/models/{family['grand']}").json()["stage"] == "archived"
    events = api.get(f"/v1/models/{family['child']}/events").json()["items"]
    assert [e["to_stage"] for e in events][-3:] == ["production", "archived", "production"]
    expect(page.locator("#model-events tbody tr")).to_have_count(len(events))
    expect(page.locator(f"#models-table tbody tr[data-model='{family['child']}']")).to_contain_text("production")
    shot(page, "models-admin")
    expect(page.locator("#alert")).to_be_hidden()
    assert re.search("production", page.locator("#model-stage").inner_text())
