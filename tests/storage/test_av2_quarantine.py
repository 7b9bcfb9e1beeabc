"""Quarantine ingest on real Argoverse 2 files: the real sample copied under new ids, some of them
corrupted (object_type flicker on a track, a truncated Parquet, a missing column, a NaN position, a
map that does not parse), among good ones and one without a map. The good ones land; the rejects
report names each bad file (and track); flicker is repaired to the track's majority type;
``strict`` refuses as before, naming the track."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curator.corpus import ingest_corpus, inspect_path
from storage.av2 import iter_av2_scenarios, read_av2_scenario
from storage.errors import CorruptFileError, SchemaError, ValueRangeError
from storage.scenario import AGENT_TYPE_CODE
from storage.shards import iter_corpus
from storage.shards.rejects import REJECTS_NAME, REPAIRS_NAME, IngestLog, read_jsonl

SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"
FLICKER_TRACK = "139208"  # an unscored vehicle present at all 110 steps


def _copy(sample: Path, root: Path, new_id: str, with_map: bool = True) -> Path:
    """The real scenario under a new id (folder, file names and its scenario_id column)."""
    d = root / new_id
    d.mkdir(parents=True)
    t = pq.read_table(sample / f"scenario_{SAMPLE_ID}.parquet")
    t = t.set_column(t.schema.get_field_index("scenario_id"), "scenario_id",
                     pa.array([new_id] * t.num_rows, t.schema.field("scenario_id").type))
    pq.write_table(t, d / f"scenario_{new_id}.parquet")
    if with_map:
        shutil.copy(sample / f"log_map_archive_{SAMPLE_ID}.json", d / f"log_map_archive_{new_id}.json")
    return d


def _parquet(d: Path) -> Path:
    return next(d.glob("scenario_*.parquet"))


def _flicker(d: Path, track: str = FLICKER_TRACK, every: int = 4) -> dict:
    """Relabel every ``every``-th row of ``track`` as a cyclist (as per-frame perception labels do);
    returns the track's true row counts per type."""
    p = _parquet(d)
    df = pq.read_table(p).to_pandas()
    rows = np.flatnonzero(df.track_id.to_numpy() == track)
    df.loc[rows[::every], "object_type"] = "cyclist"
    pq.write_table(pa.Table.from_pandas(df, preserve_index=False), p)
    return df.iloc[rows].object_type.value_counts().to_dict()


@pytest.fixture()
def split(av2_val_dir: Path, tmp_path: Path) -> dict:
    sample = av2_val_dir / SAMPLE_ID
    root = tmp_path / "val"
    made = {name: _copy(sample, root, f"{i:02d}-{name}", with_map=name != "nomap")
            for i, name in enumerate(["good-a", "flicker", "truncated", "good-b", "missing-col", "nan", "badmap",
                                      "nomap"])}
    counts = _flicker(made["flicker"])
    p = _parquet(made["truncated"])
    p.write_bytes(p.read_bytes()[: p.stat().st_size // 2])
    p = _parquet(made["missing-col"])
    pq.write_table(pq.read_table(p).drop(["heading"]), p)
    p = _parquet(made["nan"])
    t = pq.read_table(p)
    x = t.column("position_x").to_numpy().copy()
    bad_row = 500
    x[bad_row] = np.nan
    pq.write_table(t.set_column(t.schema.get_field_index("position_x"), "position_x", pa.array(x)), p)
    nan_track = t.column("track_id")[bad_row].as_py()
    next(made["badmap"].glob("*.json")).write_text('{"lane_segments": {')
    return {"root": root, "dirs": made, "flicker_counts": counts, "nan_track": nan_track}


def test_flicker_is_repaired_to_the_majority_type_or_refused_naming_the_track(split):
    d = split["dirs"]["flicker"]
    with pytest.raises(ValueRangeError, match=f"object_type changes within track '{FLICKER_TRACK}'") as ei:
        read_av2_scenario(d)
    assert ei.value.track == FLICKER_TRACK
    log = IngestLog()
    scn = read_av2_scenario(d, log=log)
    i = list(scn.track_ids).index(FLICKER_TRACK)
    truth = split["flicker_counts"]  # every 4th of its 110 rows relabelled: vehicle stays the majority
    assert scn.agent_type[i] == AGENT_TYPE_CODE["vehicle"]
    [rep] = log.repairs
    assert (rep.track, rep.chosen, rep.scenario) == (FLICKER_TRACK, "vehicle", d.name)
    assert rep.counts == {"vehicle": 110 - 28, "cyclist": 28} and sum(rep.counts.values()) == sum(truth.values())
    # every other track is read exactly as from the untouched file
    good = read_av2_scenario(split["dirs"]["good-a"])
    np.testing.assert_array_equal(np.delete(scn.agent_type, i), np.delete(good.agent_type, i))


@pytest.mark.parametrize("workers", [1, 2])
def test_quarantine_keeps_the_good_and_names_the_bad(split, workers):
    log = IngestLog()
    got = [s.scenario_id for s in iter_av2_scenarios(split["root"], workers=workers, chunksize=2, log=log)]
    dirs = split["dirs"]
    assert got == [dirs[k].name for k in ("good-a", "flicker", "good-b", "nomap")]
    by_scenario = {r.scenario: r for r in log.rejects}
    assert sorted(by_scenario) == sorted(dirs[k].name for k in ("truncated", "missing-col", "nan", "badmap"))
    assert by_scenario[dirs["truncated"].name].error == CorruptFileError.__name__
    missing = by_scenario[dirs["missing-col"].name]
    assert missing.error == SchemaError.__name__ and missing.field == "heading"
    nan = by_scenario[dirs["nan"].name]
    assert nan.field == "position_x" and nan.track == split["nan_track"]
    assert by_scenario[dirs["badmap"].name].file.endswith(".json")
    for k in ("truncated", "missing-col", "nan"):
        assert by_scenario[dirs[k].name].file == str(_parquet(dirs[k]))
    assert [r.track for r in log.repairs] == [FLICKER_TRACK]


@pytest.mark.parametrize("workers", [1, 2])
def test_strict_refuses_at_the_first_bad_scenario(split, workers):
    shutil.rmtree(split["dirs"]["truncated"])  # the first bad one in folder order is now the flicker
    with pytest.raises(ValueRangeError, match=FLICKER_TRACK):
        list(iter_av2_scenarios(split["root"], workers=workers, chunksize=2))


def test_ingest_writes_the_good_shards_and_the_reports(split, tmp_path):
    out = tmp_path / "corpus"
    man = ingest_corpus("av2", split["root"], out, shard_size=2, workers=1)
    ing = man.extra["ingest"]
    assert (ing["scenarios"], ing["rejects"], ing["flicker_repairs"], ing["without_map"]) == (4, 4, 1, 1)
    assert sorted(s.scenario_id for s in iter_corpus(out)) == sorted(
        split["dirs"][k].name for k in ("good-a", "flicker", "good-b", "nomap"))
    rejects = read_jsonl(out / REJECTS_NAME)
    assert {r["scenario"] for r in rejects} == {split["dirs"][k].name for k in ("truncated", "missing-col", "nan",
                                                                                "badmap")}
    assert all(r["file"] and r["reason"] for r in rejects)
    assert [r["track"] for r in read_jsonl(out / REPAIRS_NAME)] == [FLICKER_TRACK]
    assert json.loads((out / "manifest.json").read_text())["extra"]["ingest"]["rejects"] == 4
    info = inspect_path(out)
    assert info["scenarios"] == 4 and info["with_map"] == 3
    assert info["rejects"]["count"] == 4 and info["flicker_repairs"]["count"] == 1
    assert {r["scenario"] for r in info["rejects"]["first"]} == {r["scenario"] for r in rejects}
    # strict: refused at the first bad scenario in folder order (the flicker), nothing written at all
    with pytest.raises(ValueRangeError, match=FLICKER_TRACK):
        ingest_corpus("av2", split["root"], tmp_path / "strict", strict=True, workers=1)
    assert not (tmp_path / "strict").exists()
    assert not list(tmp_path.glob(".strict*"))


def test_all_rejected_is_an_error_naming_the_first_bad_file(split, tmp_path):
    for k in ("good-a", "flicker", "good-b", "nomap"):
        shutil.rmtree(split["dirs"][k])
    with pytest.raises(CorruptFileError, match="truncated.*all 4 scenario"):
        ingest_corpus("av2", split["root"], tmp_path / "none", workers=1)
    assert not (tmp_path / "none").exists()
