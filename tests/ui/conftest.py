"""Browser tests of the /ui dashboard: headless Chromium (Debian's ``chromium``, driven by Playwright
without its own browser download) against a real ``curator serve`` on 127.0.0.1 with a small scored
corpus. Screenshots of every page go to ``tests/ui/artifacts/`` (``CURATOR_UI_ARTIFACTS`` overrides).

Chromium missing: the tests skip, or fail under CI (``CURATOR_REQUIRE_SHARED_DATA=1``, set by
``.ci/run``, which also installs the package)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import httpx
import pytest

from tests.api.conftest import MODEL, SMALL, Server, client_for, make_keys, wait_job

CHROMIUM = os.environ.get("CURATOR_CHROMIUM", "/usr/bin/chromium")
ARTIFACTS = Path(os.environ.get("CURATOR_UI_ARTIFACTS", Path(__file__).resolve().parent / "artifacts"))
LAPTOP = {"width": 1366, "height": 900}
TABLET = {"width": 820, "height": 1180}


def _need_browser():
    why = None
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        why = "playwright is not installed (pip install -e '.[test]')"
    if why is None and not (Path(CHROMIUM).exists() or shutil.which(CHROMIUM)):
        why = f"no Chromium at {CHROMIUM} (apt-get install chromium)"
    if why:
        if os.environ.get("CURATOR_REQUIRE_SHARED_DATA") == "1" or os.environ.get("CURATOR_REQUIRE_BROWSER") == "1":
            pytest.fail(f"browser tests required but {why}")
        pytest.skip(why)


@pytest.fixture(scope="session")
def ui_server(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("ui"), workers=1)
    srv.keys = make_keys(srv.url_db)
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def api(ui_server):
    with client_for(ui_server, "write") as c:
        yield c


@pytest.fixture(scope="session")
def scored(ui_server, api):
    """Two shards of 40 synthetic scenarios, a tiny model trained on them and a finished scoring run."""
    from curator.corpus import generate_corpus

    corpus = ui_server.data / "corpus"
    generate_corpus(corpus, 40, 2, seed=5, config=SMALL, workers=1)
    r = api.post("/v1/shards", json={"path": str(corpus)})
    assert r.status_code == 201, r.text
    r = api.post("/v1/training-jobs", json={"epochs": 1, "batch_size": 8, "model": MODEL})
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    model_id = job["result"]["model_id"]
    r = api.post("/v1/scoring-runs", json={"model_id": model_id})
    assert r.status_code == 202, r.text
    sjob = wait_job(api, r.json()["job"]["id"])
    assert sjob["status"] == "succeeded", sjob
    return {"shards": [s["id"] for s in api.get("/v1/shards").json()["items"]], "model_id": model_id,
            "run_id": r.json()["scoring_run_id"], "corpus": corpus}


@pytest.fixture(scope="session")
def evaluated(api, ui_server, scored):
    """An evaluate job over the corpus: its result names a report_dir (table.md + PNGs)."""
    r = api.post("/v1/evaluations", json={"data": str(scored["corpus"]), "model_ids": [scored["model_id"]]})
    assert r.status_code == 202, r.text
    job = wait_job(api, r.json()["job"]["id"], timeout=240)
    assert job["status"] == "succeeded", job
    return job


@pytest.fixture(scope="session")
def browser():
    _need_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True,
                              args=["--no-sandbox", "--disable-dev-shm-usage", "--disable-gpu"])
        yield b
        b.close()


@pytest.fixture
def page(browser, ui_server):
    """A fresh browser context (so a fresh sessionStorage) per test; page errors fail the test."""
    ctx = browser.new_context(viewport=LAPTOP, base_url=ui_server.base, accept_downloads=True)
    pg = ctx.new_page()
    pg.set_default_timeout(30_000)
    errors: list[str] = []
    pg.on("pageerror", lambda e: errors.append(str(e)))
    yield pg
    ctx.close()
    assert not errors, f"JavaScript errors on the page: {errors}"


def shot(page, name: str, full_page: bool = True) -> Path:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    out = ARTIFACTS / f"{name}.png"
    page.screenshot(path=str(out), full_page=full_page)
    return out


def login(page, key: str, hash_: str = "#/catalogue") -> None:
    page.goto("/ui/" + hash_)
    page.get_by_label("API key").fill(key)
    page.get_by_role("button", name="Sign in").click()
    page.get_by_role("navigation", name="Dashboard sections").wait_for()


__all__ = ["LAPTOP", "TABLET", "shot", "login", "wait_job", "httpx"]
