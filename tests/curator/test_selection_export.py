"""A selection exported as a training manifest (Parquet, JSONL, CSV), checked against the score files
read independently with pandas; the CLI's --ids-out by extension, --export and ``selections export``."""

import json
import subprocess
import sys

import pandas as pd
import pyarrow.parquet as pq
import pytest

from curator.select import read_subset_ids, select
from curator.selection_export import encode_table, export_format, selection_table, write_export
from storage.catalogue import Catalogue
from storage.errors import ValueRangeError
from storage.scores import ScoreStore
from curator.score import score
from tests.helpers import tiny_corpus_and_model


@pytest.fixture(scope="module")
def scored(tmp_path_factory):
    d = tmp_path_factory.mktemp("export")
    corpus, model = tiny_corpus_and_model(d, scenarios=30, seed=4, shard_size=10)
    url = f"sqlite:///{d / 'c.db'}"
    with Catalogue(url) as cat:
        cat.register_corpus(corpus)
        run = score(cat, model, scores_root=d / "scores", progress=False)
    return {"dir": d, "url": url, "run": run.id, "corpus": corpus, "model": model}


def _scores_frame(root, run_id) -> pd.DataFrame:
    return pd.concat([pq.read_table(p).to_pandas() for p in sorted((root / f"run={run_id}").glob("*.parquet"))])


def test_manifest_rows_match_the_score_files(scored):
    d = scored["dir"]
    with Catalogue(scored["url"]) as cat, ScoreStore(d / "scores") as store:
        man = select(store, cat, scored["run"], "uncertainty", "0.3", 0)
        table = selection_table(store, cat, man.selection_id)
        uris = {s.id: s.uri for s in cat.iter_shards()}
    df = table.to_pandas()
    assert list(df.scenario_id) == man.scenario_ids and list(df["rank"]) == list(range(1, 10))
    field = man.inputs["score_field"]
    agents = _scores_frame(d / "scores", scored["run"])
    agents = agents[agents.scored]
    for row in df.itertuples():
        a = agents[agents.scenario_id == row.scenario_id]
        assert row.score == pytest.approx(a[field].max()) and row.score_field == field
        assert row.u_agent_max == pytest.approx(a.u_agent.max()) and row.u_agent_mean == pytest.approx(a.u_agent.mean())
        assert row.agents == len(a) and row.shard_uri == uris[row.shard_id] and row.shard_id == a.shard_id.iloc[0]
        assert row.behaviour == a.sort_values("u_agent", ascending=False).behaviour.iloc[0]
        assert row.behaviours == ";".join(sorted(set(a.behaviour) - {""}))
        assert row.minADE_mean == pytest.approx(a.minADE.mean())
    assert list(df.score) == sorted(df.score, reverse=True)  # uncertainty picks the top scores, in order


def test_formats_by_extension_or_flag_round_trip(scored, tmp_path):
    d = scored["dir"]
    with Catalogue(scored["url"]) as cat, ScoreStore(d / "scores") as store:
        man = select(store, cat, scored["run"], "random", "5", 1)
        table = selection_table(store, cat, man.selection_id)
    for name, fmt in (("m.parquet", None), ("m.jsonl", None), ("m.csv", None), ("m.txt", "csv")):
        res = write_export(table, tmp_path / name, fmt)
        assert res["rows"] == 5 and res["format"] == (fmt or name.split(".")[1])
    assert pq.read_table(tmp_path / "m.parquet").equals(table)
    rows = [json.loads(line) for line in (tmp_path / "m.jsonl").read_text().splitlines()]
    assert [r["scenario_id"] for r in rows] == man.scenario_ids and rows[0]["shard_uri"]
    csv = pd.read_csv(tmp_path / "m.csv", dtype={"scenario_id": str})
    assert list(csv.scenario_id) == man.scenario_ids and csv.score.tolist() == pytest.approx(table["score"].to_pylist())
    assert (tmp_path / "m.txt").read_bytes() == encode_table(table, "csv")
    for name in ("m.parquet", "m.jsonl", "m.csv"):  # train --subset takes every export
        assert read_subset_ids(tmp_path / name) == man.scenario_ids
    with pytest.raises(ValueRangeError, match="extension"):
        export_format(tmp_path / "m.txt")
    with pytest.raises(ValueRangeError, match="xml"):
        export_format(None, "xml")


def test_cli_ids_out_by_extension_export_and_selections_export(scored, tmp_path):
    d = scored["dir"]
    cli = [sys.executable, "-m", "curator.cli", "--catalogue", scored["url"], "--scores", str(d / "scores")]

    def run(*a, check=True):
        p = subprocess.run([*cli, *map(str, a)], capture_output=True, text=True, timeout=600)
        if check:
            assert p.returncode == 0, p.stderr
        return p

    sel = ["select", "--run", scored["run"], "--strategy", "uncertainty", "--budget", "4"]
    man = json.loads(run(*sel, "--ids-out", tmp_path / "ids.txt", "--export", tmp_path / "m.csv").stdout)
    assert (tmp_path / "ids.txt").read_text().splitlines() == man["scenario_ids"]
    assert list(pd.read_csv(tmp_path / "m.csv", dtype={"scenario_id": str}).scenario_id) == man["scenario_ids"]
    run(*sel, "--ids-out", tmp_path / "ids.json", "--export", tmp_path / "m.bin", "--format", "jsonl")
    assert json.loads((tmp_path / "ids.json").read_text()) == man["scenario_ids"]
    assert len((tmp_path / "m.bin").read_text().splitlines()) == 4
    run(*sel, "--ids-out", tmp_path / "ids.parquet")
    assert pq.read_table(tmp_path / "ids.parquet").column("scenario_id").to_pylist() == man["scenario_ids"]
    bad = run(*sel, "--ids-out", tmp_path / "ids.csv", check=False)
    assert bad.returncode == 2 and "ids.csv" in bad.stderr and not (tmp_path / "ids.csv").exists()
    with Catalogue(scored["url"]) as cat:
        sid = cat.list_selections()[-1].id
    out = json.loads(run("selections", "export", sid, "--out", tmp_path / "e.jsonl").stdout)
    assert out["rows"] == 4 and out["format"] == "jsonl"
    bad = run("selections", "export", sid, "--out", tmp_path / "e.xlsx", check=False)
    assert bad.returncode == 2 and "extension" in bad.stderr
