"""The curation-view resources (issue 20) through a real server: scenario-level scores and filters,
embeddings (a real job), lasso to tags and selections, similar scenes, near-duplicate groups, tags and
saved views. Numbers are checked against independent computations on the score files."""

from __future__ import annotations

import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.api.conftest import Server, client_for, make_keys, wait_job
from tests.api.views_helpers import seed_run


@pytest.fixture(scope="module")
def views(tmp_path_factory):
    srv = Server(tmp_path_factory.mktemp("views"), workers=1)
    srv.keys = make_keys(srv.url_db)
    srv.info = seed_run(srv.data, srv.url_db, srv.root / "scores")
    srv.start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def c(views):
    with client_for(views, "write") as cl:
        yield cl


def agent_rows(views) -> list[dict]:
    out = []
    for f in sorted((views.root / "scores" / f"run={views.info['run_id']}").glob("shard=*.parquet")):
        out += pq.read_table(f).to_pylist()
    return [r for r in out if r["scored"]]


def test_scenario_level_scores_max_and_mean(views, c):
    run = views.info["run_id"]
    rows = agent_rows(views)
    by: dict[str, list[float]] = {}
    for r in rows:
        by.setdefault(r["scenario_id"], []).append(r["u_agent"])
    for agg, fn in (("max", max), ("mean", lambda v: sum(v) / len(v))):
        got, token = [], None
        while True:
            params = {"run": run, "level": "scenario", "agg": agg, "limit": 17}
            if token:
                params["page_token"] = token
            r = c.get("/v1/scores", params=params)
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["level"] == "scenario" and body["agg"] == agg
            got += body["items"]
            token = body["next_page_token"]
            if not token:
                break
        assert [g["scenario_id"] for g in got] == sorted(by, key=lambda s: (-fn(by[s]), s))
        assert {g["scenario_id"]: g["score"] for g in got} == pytest.approx({s: fn(v) for s, v in by.items()})
        assert all(g["agents"] == len(by[g["scenario_id"]]) for g in got)


def test_score_filters_in_the_query(views, c):
    run = views.info["run_id"]
    rows = agent_rows(views)
    want = {(r["scenario_id"], r["track_id"]) for r in rows if 0.5 <= r["u_agent"] and r["agent_type"] == 1
            and r["source"] == "src0"}
    r = c.get("/v1/scores", params={"run": run, "range": "u_agent:0.5:", "agent_type": "pedestrian",
                                    "source": "src0", "limit": 1000})
    assert r.status_code == 200, r.text
    assert {(x["scenario_id"], x["track_id"]) for x in r.json()["items"]} == want
    # map presence comes from the shards: even scenarios were written with a map
    r = c.get("/v1/scores", params={"run": run, "has_map": "false", "level": "scenario", "limit": 1000})
    assert r.status_code == 200, r.text
    assert r.json()["items"] and all(int(x["scenario_id"][-2:]) % 2 == 1 for x in r.json()["items"])
    for bad in ({"range": "nope:1:2"}, {"range": "u_agent:3:1"}, {"agent_type": "tank"}, {"range": "u_agent:x:"}):
        r = c.get("/v1/scores", params={"run": run, **bad})
        assert r.status_code == 422, (bad, r.text)
        assert r.headers["content-type"].startswith("application/problem+json")


def test_embedding_job_points_and_lasso(views, c):
    run = views.info["run_id"]
    r = c.get(f"/v1/scoring-runs/{run}/embeddings", params={"method": "pca"})
    assert r.status_code == 404 and r.json()["field"] == "method"
    r = c.post(f"/v1/scoring-runs/{run}/embeddings", json={"method": "pca", "level": "scenario"})
    assert r.status_code == 202, r.text
    job = wait_job(c, r.json()["job"]["id"])
    assert job["status"] == "succeeded", job
    r = c.get(f"/v1/scoring-runs/{run}/embeddings", params={"method": "pca"})
    assert r.status_code == 200, r.text
    body = r.json()
    rows = agent_rows(views)
    sids = sorted({x["scenario_id"] for x in rows})
    assert body["count"] == body["total"] == len(sids) and [p["scenario_id"] for p in body["points"]] == sids
    # PCA coordinates: the scenario means projected on their top-2 principal axes (up to sign)
    lat = {}
    for x in rows:
        lat.setdefault(x["scenario_id"], []).append(x["latent"])
    means = np.array([np.mean(lat[s], axis=0) for s in sids])
    centred = means - means.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    ref = centred @ vt[:2].T
    xy = np.array([[p["x"], p["y"]] for p in body["points"]])
    for k in range(2):
        assert np.allclose(np.abs(xy[:, k]), np.abs(ref[:, k]), atol=1e-3)
    p0 = body["points"][0]
    assert p0["u"] == pytest.approx(max(x["u_agent"] for x in rows if x["scenario_id"] == p0["scenario_id"]))
    assert p0["source"] in ("src0", "src1") and "novelty" in p0 and "error" in p0
    # filtered points: only scenarios with a map
    r = c.get(f"/v1/scoring-runs/{run}/embeddings", params={"method": "pca", "has_map": "true"})
    assert r.status_code == 200 and {int(p["scenario_id"][-2:]) % 2 for p in r.json()["points"]} == {0}
    # lasso: to a new tag and a manual selection
    picked = [p["scenario_id"] for p in body["points"][:5]] + ["not-a-scenario"]
    r = c.post(f"/v1/scoring-runs/{run}/embeddings/lasso", json={"scenario_ids": picked, "tag": "lasso-a",
                                                                  "selection": True})
    assert r.status_code == 200, r.text
    res = r.json()
    assert res["count"] == 5 and res["unknown"] == ["not-a-scenario"] and res["tag"]["count"] == 5
    sel = c.get(f"/v1/selections/{res['selection_id']}/ids").json()
    assert sel["items"] == picked[:5]
    r = c.get("/v1/scores", params={"run": run, "tag": "lasso-a", "level": "scenario"})
    assert sorted(x["scenario_id"] for x in r.json()["items"]) == sorted(picked[:5])
    assert c.post(f"/v1/scoring-runs/{run}/embeddings/lasso", json={"scenario_ids": ["x"]}).status_code == 422
    r = c.post(f"/v1/scoring-runs/{run}/embeddings", json={"method": "nope"})
    assert r.status_code == 422


def scenario_means(views) -> tuple[list[str], np.ndarray]:
    lat: dict[str, list] = {}
    for x in agent_rows(views):
        lat.setdefault(x["scenario_id"], []).append(x["latent"])
    sids = sorted(lat)
    return sids, np.array([np.mean(lat[s], axis=0) for s in sids])


def test_similar_matches_brute_force_neighbours(views, c):
    run = views.info["run_id"]
    sids, means = scenario_means(views)
    for q in (sids[0], sids[7], sids[-1]):
        r = c.get(f"/v1/scoring-runs/{run}/similar", params={"scenario_id": q, "k": 6})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["index"] == "exact" and len(body["neighbours"]) == 6  # 60 scenarios: below EXACT_MAX
        i = sids.index(q)
        d = np.sqrt(((means - means[i]) ** 2).sum(1))
        order = [j for j in np.lexsort((np.array(sids, dtype=object), d)) if j != i][:6]
        assert [n["scenario_id"] for n in body["neighbours"]] == [sids[j] for j in order]
        assert [n["distance"] for n in body["neighbours"]] == pytest.approx([d[j] for j in order], rel=1e-5)
    # a duplicate pair (scenarios 0 and 1 of a shard share their latent base) are each other's nearest
    r = c.get(f"/v1/scoring-runs/{run}/similar", params={"scenario_id": "test-00000", "k": 1}).json()
    assert r["neighbours"][0]["scenario_id"] == "test-00001"
    r = c.get(f"/v1/scoring-runs/{run}/similar", params={"scenario_id": "nope"})
    assert r.status_code == 404 and r.json()["field"] == "scenario_id"
    assert c.get(f"/v1/scoring-runs/{run}/similar", params={"scenario_id": "x", "k": 0}).status_code == 422
    assert c.get("/v1/scoring-runs/999/similar", params={"scenario_id": "x"}).status_code == 404


def brute_groups(sids: list[str], means: np.ndarray, u: dict[str, float], source: dict[str, str], thr: float):
    """The greedy groups computed independently: O(n^2) distances, representatives by descending U."""
    n = len(sids)
    d = np.sqrt(((means[:, None, :] - means[None, :, :]) ** 2).sum(-1))
    order = sorted(range(n), key=lambda i: (-u[sids[i]], sids[i]))
    taken, groups = set(), []
    for i in order:
        if i in taken:
            continue
        taken.add(i)
        members = [j for j in range(n) if j not in taken and source[sids[j]] == source[sids[i]] and d[i, j] <= thr]
        taken.update(members)
        if members:
            groups.append((sids[i], sorted(sids[j] for j in members)))
    return groups


def test_duplicate_groups_match_an_independent_grouping(views, c):
    run = views.info["run_id"]
    sids, means = scenario_means(views)
    rows = agent_rows(views)
    u = {s: max(r["u_agent"] for r in rows if r["scenario_id"] == s) for s in sids}
    src = {r["scenario_id"]: r["source"] for r in rows}
    r = c.get(f"/v1/scoring-runs/{run}/duplicates", params={"threshold": 0.2, "space": "latent"})
    assert r.status_code == 200, r.text
    body = r.json()
    want = brute_groups(sids, means, u, src, 0.2)
    got = [(g["representative"], sorted(g["scenario_ids"][1:])) for g in body["items"]]
    assert sorted(got) == sorted(want)
    # the fixture's duplicate pairs (scenarios 2j, 2j+1 of each shard, j < 4) are exactly the groups
    assert sorted(tuple(sorted(g["scenario_ids"])) for g in body["items"]) == sorted(
        (f"test-{k * 1000 + 2 * j:05d}", f"test-{k * 1000 + 2 * j + 1:05d}") for k in range(2) for j in range(4))
    assert body["groups"] == 8 and body["duplicates"] == 8 and body["auto_threshold"] is False
    auto = c.get(f"/v1/scoring-runs/{run}/duplicates").json()  # whitened space, automatic threshold
    assert auto["auto_threshold"] is True and auto["threshold"] > 0 and auto["space"] == "whitened"
    assert sorted(tuple(sorted(g["scenario_ids"])) for g in auto["items"]) == sorted(
        tuple(sorted(g["scenario_ids"])) for g in body["items"])
    # a pool selection without duplicates: the dropped ones are recorded in the manifest
    r = c.post(f"/v1/scoring-runs/{run}/duplicates/selections",
               json={"strategy": "uncertainty", "budget": "100%", "threshold": 0.2, "space": "latent"})
    assert r.status_code == 201, r.text
    res = r.json()
    assert res["count"] == len(sids) - 8 and res["dropped"] == 8
    sel = c.get(f"/v1/selections/{res['selection_id']}").json()
    dropped = {s for g in body["items"] for s in g["scenario_ids"] if s != g["representative"]}
    assert set(sel["inputs"]["filters"]["exclude_scenarios"]) == dropped
    assert sel["inputs"]["duplicates"]["groups"] == 8
    ids = c.get(f"/v1/selections/{res['selection_id']}/ids", params={"limit": 1000}).json()["items"]
    assert not set(ids) & dropped and len(ids) == len(sids) - 8
    again = c.post(f"/v1/scoring-runs/{run}/duplicates/selections",
                   json={"strategy": "uncertainty", "budget": "100%", "threshold": 0.2, "space": "latent"})
    assert again.status_code == 200 and again.json()["selection_id"] == res["selection_id"]
    # deduplicating an existing selection
    full = c.post("/v1/selections", json={"run_id": run, "strategy": "random", "budget": 40, "seed": 1}).json()
    r = c.post(f"/v1/scoring-runs/{run}/duplicates/selections", json={"selection_id": full["id"], "threshold": 0.2,
                                                                           "space": "latent"})
    assert r.status_code == 201, r.text
    before = c.get(f"/v1/selections/{full['id']}/ids").json()["items"]
    after = c.get(f"/v1/selections/{r.json()['selection_id']}/ids").json()["items"]
    assert after == [s for s in before if s not in {x for g in brute_groups(
        sorted(before), np.array([means[sids.index(s)] for s in sorted(before)]), u, src, 0.2) for x in g[1]}]
    assert c.post(f"/v1/scoring-runs/{run}/duplicates/selections", json={"budget": 3}).status_code == 422


def test_tags_and_saved_views(views, c):
    run = views.info["run_id"]
    r = c.post("/v1/tags", json={"name": "by-hand"})
    assert r.status_code == 201, r.text
    tag = r.json()
    assert c.post("/v1/tags", json={"name": "by-hand"}).status_code == 409
    r = c.post(f"/v1/tags/{tag['id']}/scenarios", json={"scenario_ids": ["test-00003", "test-00004", "test-00005"]})
    assert r.json() == {"tag_id": tag["id"], "added": 3, "removed": None, "count": 3}
    r = c.post(f"/v1/tags/{tag['id']}/scenarios/remove", json={"scenario_ids": ["test-00004"]})
    assert r.json()["removed"] == 1 and r.json()["count"] == 2
    assert c.get(f"/v1/tags/{tag['id']}/scenarios").json()["items"] == ["test-00003", "test-00005"]
    assert "by-hand" in [t["name"] for t in c.get("/v1/tags").json()["items"]]
    assert c.get("/v1/tags/99999").status_code == 404
    # a view: pedestrians (agent_type 1) of the tag with U >= 0
    r = c.post("/v1/views", json={"name": "peds-by-hand", "tag": "by-hand",
                                  "filters": {"agent_type": ["pedestrian"], "ranges": {"u_agent": {"min": 0}}}})
    assert r.status_code == 201, r.text
    view = r.json()
    assert view["filters"] == {"scored_only": True, "agent_type": [1], "ranges": {"u_agent": {"min": 0.0}}}
    rows = agent_rows(views)
    want = {(x["scenario_id"], x["track_id"]) for x in rows
            if x["scenario_id"] in ("test-00003", "test-00005") and x["agent_type"] == 1}
    got = c.get("/v1/scores", params={"run": run, "view": view["id"], "limit": 1000}).json()["items"]
    assert {(x["scenario_id"], x["track_id"]) for x in got} == want
    r = c.post(f"/v1/views/{view['id']}/selections", json={"run_id": run, "strategy": "uncertainty", "budget": "100%"})
    assert r.status_code == 201, r.text
    sel = r.json()
    assert sel["inputs"]["view"] == {"id": view["id"], "name": "peds-by-hand"}
    ids = c.get(f"/v1/selections/{sel['id']}/ids").json()["items"]
    assert sorted(ids) == sorted({s for s, _ in want})
    assert c.post("/v1/views", json={"name": "bad", "filters": {"ranges": {"nope": {"min": 1}}}}).status_code == 422
    assert c.post("/v1/views", json={"name": "peds-by-hand"}).status_code == 409
    assert c.delete(f"/v1/views/{view['id']}").status_code == 204
    assert c.get(f"/v1/views/{view['id']}").status_code == 404
