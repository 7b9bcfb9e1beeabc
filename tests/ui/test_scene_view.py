"""GET /v1/scenarios/{id}/scene over real HTTP: the JSON the interactive scene plot draws, checked
against the shard read independently, the stored scores and a prediction made here with the same model."""

from __future__ import annotations

import httpx
import numpy as np
import pytest


def _top_scene(api, run):
    r = api.get("/v1/scores", params={"run": run, "limit": 1})
    assert r.status_code == 200, r.text
    return r.json()["items"][0]["scenario_id"]


def test_scene_json_matches_the_shard_the_scores_and_the_model(api, ui_server, scored):
    from curator.predict import predict_tables
    from model.checkpoint import load_model
    from storage.shards import ShardReader

    run = scored["run_id"]
    sid = _top_scene(api, run)
    r = api.get(f"/v1/scenarios/{sid}/scene", params={"run": run})
    assert r.status_code == 200, r.text
    sc = r.json()
    info = api.get(f"/v1/scenarios/{sid}", params={"run": run}).json()
    shard = api.get(f"/v1/shards/{info['shard_id']}").json()
    scn = ShardReader(shard["uri"].removeprefix("file://")).read(sid)
    obs = scn.num_observed
    assert (sc["num_observed"], sc["num_future"]) == (obs, scn.num_future)
    by_track = {a["track_id"]: a for a in sc["agents"]}
    # every agent with a valid step is drawn; its history and future are the shard's valid positions
    assert set(by_track) == {str(t) for i, t in enumerate(scn.track_ids) if scn.valid[i].any()}
    for i, t in enumerate(scn.track_ids):
        if not scn.valid[i].any():
            continue
        a = by_track[str(t)]
        np.testing.assert_allclose(np.reshape(a["history"], (-1, 2)), scn.positions[i, :obs][scn.valid[i, :obs]],
                                   atol=1e-3)
        fut = scn.positions[i, obs:][scn.valid[i, obs:]]
        if len(fut):
            np.testing.assert_allclose(a["future"], fut, atol=1e-3)
        else:
            assert a["future"] is None
    # scores: the stored rows, by track id; the agents with scores come first, in the table's order
    rows = info["agents"]
    assert [a["track_id"] for a in sc["agents"][:len(rows)]] == [r["track_id"] for r in rows]
    for row in rows:
        a = by_track[row["track_id"]]
        assert a["predicted"] and a["scored"] == row["scored"]
        for k in ("u_agent", "aleatoric", "epistemic", "u_cls"):
            assert a[k] == pytest.approx(row[k])
    assert not any(a["predicted"] for a in sc["agents"][len(rows):])
    # the header's max: over scored agents only, and the same as /v1/scenarios' score_max
    scored_rows = [r for r in rows if r["scored"]]
    top = max(scored_rows, key=lambda r: r["u_agent"])
    assert sc["score_max"] == pytest.approx(top["u_agent"]) == pytest.approx(info["score_max"])
    assert sc["score_max_track"] == top["track_id"] and sc["scored_agents"] == len(scored_rows)
    # modes: the model's, predicted here independently, most probable first, probabilities summing to 1
    model = api.get(f"/v1/models/{scored['model_id']}").json()
    t = next(predict_tables(load_model(model["uri"]), [scn], batch_size=1, include_modes=True))
    k = len(t.column("mode_probs")[0])
    for j, ai in enumerate(t.column("agent_index").to_pylist()):
        a = by_track[str(scn.track_ids[ai])]
        probs = np.asarray(t.column("mode_probs")[j].as_py())
        modes = np.asarray(t.column("modes_world")[j].as_py()).reshape(k, -1, 2)
        got = [m["probability"] for m in a["modes"]]
        assert got == sorted(got, reverse=True) and sum(got) == pytest.approx(1, abs=1e-4)
        order = np.argsort(-probs, kind="stable")
        np.testing.assert_allclose(got, probs[order], atol=1e-6)
        np.testing.assert_allclose(a["modes"][0]["points"], modes[order[0]], atol=2e-3)
    # the map and the bounds
    if scn.map is not None:
        assert len(sc["map"]["lanes"]) == sum(len(scn.map.lane(i)) > 1 for i in range(scn.map.num_lanes))
    pts = np.concatenate([np.reshape(a["history"], (-1, 2)) for a in sc["agents"] if a["history"]])
    x0, y0, x1, y1 = sc["bounds"]
    assert x0 <= pts[:, 0].min() and pts[:, 0].max() <= x1 and y0 <= pts[:, 1].min() and pts[:, 1].max() <= y1


def test_scene_json_errors(api, ui_server, scored):
    run = scored["run_id"]
    sid = _top_scene(api, run)
    assert httpx.get(f"{ui_server.base}/v1/scenarios/{sid}/scene", params={"run": run}).status_code == 401
    r = api.get("/v1/scenarios/no-such-scene/scene", params={"run": run})
    assert r.status_code == 404 and r.json()["field"] == "scenario_id"
    assert r.headers["content-type"].startswith("application/problem+json")
    assert api.get(f"/v1/scenarios/{sid}/scene", params={"run": 987654}).status_code == 404
    assert api.get(f"/v1/scenarios/{sid}/scene").status_code == 422  # run is required
    assert "/v1/scenarios/{scenario_id}/scene" in httpx.get(f"{ui_server.base}/openapi.json").json()["paths"]
