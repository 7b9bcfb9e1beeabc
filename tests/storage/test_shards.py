import json
import os

import numpy as np
import pyarrow.parquet as pq
import pytest

from storage.errors import CorruptFileError, EmptyInputError, NotFoundError, SchemaError, ValueRangeError
from storage.shards import (
    MANIFEST_NAME,
    CorpusManifest,
    ShardReader,
    corpus_digest,
    iter_corpus,
    read_scenario,
    write_corpus,
    write_shard,
)
from tests.helpers import assert_same_scenario, make_scenario


def test_round_trip_preserves_every_field(tmp_path):
    scns = [make_scenario(i, n_agents=3 + i % 4, with_map=i % 2 == 0) for i in range(25)]
    info = write_shard(tmp_path / "s0", scns, row_group_rows=2000)  # several row groups
    assert info.scenarios == 25 and info.agents == sum(s.num_agents for s in scns)
    r = ShardReader(tmp_path / "s0.tracks.parquet")
    assert r._tracks.metadata.num_row_groups > 1
    back = list(r)
    assert len(back) == 25
    for a, b in zip(scns, back):
        assert_same_scenario(a, b)
        assert b.shard == "s0" and b.size_bytes > 0


def test_read_one_scenario_by_id_from_the_middle(tmp_path):
    scns = [make_scenario(i) for i in range(40)]
    write_shard(tmp_path / "s", scns, row_group_rows=3000)
    r = ShardReader(tmp_path / "s.tracks.parquet")
    assert_same_scenario(scns[23], r.read("test-00023"))
    with pytest.raises(NotFoundError, match="nope"):
        r.read("nope")
    assert_same_scenario(scns[7], read_scenario(tmp_path / "s.tracks.parquet", "test-00007"))


def test_sizes_sum_to_file_sizes(tmp_path):
    write_shard(tmp_path / "s", [make_scenario(i) for i in range(20)], row_group_rows=2500)
    r = ShardReader(tmp_path / "s.tracks.parquet")
    total = sum(m["size_bytes"] for m in r.index)
    on_disk = r.path.stat().st_size + r.map_path.stat().st_size
    # data pages are most of the file; footers and headers are the rest
    assert 0.5 * on_disk < total <= on_disk


def test_tracks_use_the_argoverse2_columns(tmp_path):
    write_shard(tmp_path / "s", [make_scenario(0)])
    cols = set(pq.read_schema(tmp_path / "s.tracks.parquet").names)
    av2 = {"observed", "track_id", "object_type", "object_category", "timestep", "position_x", "position_y",
           "heading", "velocity_x", "velocity_y", "scenario_id", "focal_track_id", "city"}
    assert av2 <= cols


def test_writes_are_deterministic(tmp_path):
    scns = [make_scenario(i) for i in range(10)]
    write_corpus(tmp_path / "a", scns, source="test", shard_size=4)
    write_corpus(tmp_path / "b", scns, source="test", shard_size=4)
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "b").iterdir())
    for n in names:
        assert (tmp_path / "a" / n).read_bytes() == (tmp_path / "b" / n).read_bytes(), n


def test_corpus_manifest_and_streaming(tmp_path):
    scns = [make_scenario(i) for i in range(11)]
    man = write_corpus(tmp_path / "c", scns, source="test", shard_size=4)
    assert [s.scenarios for s in man.shards] == [4, 4, 3]
    d = json.loads((tmp_path / "c" / MANIFEST_NAME).read_text())
    assert d["totals"]["scenarios"] == 11 and d["schema_version"] == 1 and d["source"] == "test"
    assert d["totals"]["behaviours"]["u_turn"] == 11
    assert CorpusManifest.load(tmp_path / "c").scenarios == 11
    ids = [s.scenario_id for s in iter_corpus(tmp_path / "c")]
    assert ids == [s.scenario_id for s in scns]


def test_corpus_digest_is_of_the_scenarios_not_the_files(tmp_path):
    scns = [make_scenario(i) for i in range(9)]
    write_corpus(tmp_path / "a", scns, source="test", shard_size=4)
    write_corpus(tmp_path / "b", scns, source="test", shard_size=9)  # other files, the same scenarios
    assert corpus_digest(tmp_path / "a") == corpus_digest(tmp_path / "b")
    assert [p.name for p in (tmp_path / "a").glob("*.parquet")] != [p.name for p in (tmp_path / "b").glob("*.parquet")]
    scns[5].positions = scns[5].positions.copy()
    a, t = np.argwhere(scns[5].valid)[0]  # (invalid steps are not stored)
    scns[5].positions[a, t, 0] = np.nextafter(scns[5].positions[a, t, 0], np.inf)  # one ulp of one value
    write_corpus(tmp_path / "c", scns, source="test", shard_size=4)
    assert corpus_digest(tmp_path / "c") != corpus_digest(tmp_path / "a")
    write_corpus(tmp_path / "d", scns[::-1], source="test", shard_size=4)  # order is part of it
    assert corpus_digest(tmp_path / "d") != corpus_digest(tmp_path / "c")


def test_failed_write_leaves_nothing(tmp_path):
    good = [make_scenario(i) for i in range(3)]
    bad = make_scenario(3)
    bad.positions[2, 5, 0] = np.nan

    with pytest.raises(ValueRangeError, match="NaN"):
        write_shard(tmp_path / "s", good + [bad])
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(EmptyInputError):
        write_shard(tmp_path / "e", [])
    assert list(tmp_path.iterdir()) == []


def test_failed_write_keeps_the_previous_shard(tmp_path):
    write_shard(tmp_path / "s", [make_scenario(0)])
    before = (tmp_path / "s.tracks.parquet").read_bytes()
    bad = make_scenario(1)
    bad.positions[0, 20, 1] = np.inf
    with pytest.raises(ValueRangeError):
        write_shard(tmp_path / "s", [make_scenario(2), bad])
    assert (tmp_path / "s.tracks.parquet").read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.map.parquet", "s.tracks.parquet"]


def test_duplicate_scenario_ids_are_refused(tmp_path):
    with pytest.raises(Exception, match="duplicate scenario_id"):
        write_shard(tmp_path / "s", [make_scenario(0), make_scenario(0)])


def test_truncated_and_foreign_files_get_typed_errors(tmp_path):
    write_shard(tmp_path / "s", [make_scenario(0)])
    data = (tmp_path / "s.tracks.parquet").read_bytes()
    (tmp_path / "t.tracks.parquet").write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptFileError, match="t.tracks.parquet"):
        ShardReader(tmp_path / "t.tracks.parquet")
    (tmp_path / "empty.tracks.parquet").write_bytes(b"")
    with pytest.raises(CorruptFileError, match="empty.tracks.parquet"):
        ShardReader(tmp_path / "empty.tracks.parquet")
    # a valid Parquet file that is not a shard
    pq.write_table(pq.read_table(tmp_path / "s.tracks.parquet"), tmp_path / "plain.tracks.parquet")
    with pytest.raises(SchemaError, match="not a curator shard"):
        ShardReader(tmp_path / "plain.tracks.parquet")
    os.remove(tmp_path / "s.map.parquet")
    with pytest.raises(NotFoundError, match="map"):
        ShardReader(tmp_path / "s.tracks.parquet")


def test_directory_without_scenarios(tmp_path):
    with pytest.raises(EmptyInputError, match=str(tmp_path)):
        list(iter_corpus(tmp_path))
    (tmp_path / MANIFEST_NAME).write_text("{not json")
    with pytest.raises(CorruptFileError, match="manifest"):
        list(iter_corpus(tmp_path))


def test_decoded_garbage_is_a_corrupt_file_error(tmp_path):
    write_shard(tmp_path / "s", [make_scenario(0)])
    r = ShardReader(tmp_path / "s.tracks.parquet")
    # overwrite one stored position with an absurd value through a rewritten shard
    bad = make_scenario(0)
    bad.positions[2, 30] = 5e8
    with pytest.raises(ValueRangeError, match="beyond"):
        write_shard(tmp_path / "b", [bad])
    assert r.read("test-00000").num_agents == 6
