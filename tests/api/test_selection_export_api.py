"""GET /v1/selections/{id}/export on a real server: CSV, JSONL and Parquet, the same rows as
curator.selection_export builds from the server's own score store and catalogue."""

from __future__ import annotations

import io
import json

import pyarrow.parquet as pq


def test_export_in_each_format_matches_the_pipeline(server, http, reader, scored):
    from curator.selection_export import encode_table, selection_table
    from storage.catalogue import Catalogue
    from storage.scores import ScoreStore

    r = http.post("/v1/selections", json={"run_id": scored["run_id"], "strategy": "uncertainty", "budget": "5"})
    assert r.status_code in (200, 201), r.text
    sel = r.json()
    with Catalogue(server.url_db) as cat, ScoreStore(server.root / "scores") as store:
        want = selection_table(store, cat, sel["id"])
    got = reader.get(f"/v1/selections/{sel['id']}/export", params={"format": "csv"})
    assert got.status_code == 200 and got.headers["content-type"].startswith("text/csv")
    assert f'selection-{sel["id"]}.csv' in got.headers["content-disposition"]
    assert got.content == encode_table(want, "csv")
    lines = reader.get(f"/v1/selections/{sel['id']}/export", params={"format": "jsonl"}).text.splitlines()
    rows = [json.loads(x) for x in lines]
    assert [x["scenario_id"] for x in rows] == want["scenario_id"].to_pylist()
    assert all(x["shard_uri"] and x["score"] is not None for x in rows)
    pqt = reader.get(f"/v1/selections/{sel['id']}/export", params={"format": "parquet"})
    assert pq.read_table(io.BytesIO(pqt.content)).equals(want)
    assert reader.get(f"/v1/selections/{sel['id']}/export").content == encode_table(want, "csv")  # csv default
    bad = reader.get(f"/v1/selections/{sel['id']}/export", params={"format": "xml"})
    assert bad.status_code == 422 and bad.headers["content-type"].startswith("application/problem+json")
    assert reader.get("/v1/selections/987654/export").status_code == 404
