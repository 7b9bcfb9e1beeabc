"""Argoverse 2 reader: the real sample, a synthetic split for the process pool, and bad inputs."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from storage.av2 import iter_av2_scenarios, list_av2_scenarios, parse_av2_map, read_av2_scenario
from storage.errors import CorruptFileError, DataError, EmptyInputError, NotFoundError, SchemaError
from storage.errors import ValueRangeError
from storage.scenario import AGENT_TYPE_CODE, LaneType, Scenario, TrackCategory

SAMPLE_ID = "0a1e6f0a-1817-4a98-b02e-db8c9327d151"


@pytest.fixture(scope="module")
def sample_dir(av2_val_dir: Path) -> Path:
    d = av2_val_dir / SAMPLE_ID
    assert d.is_dir(), f"expected the av2-api sample scenario at {d}"
    return d


@pytest.fixture(scope="module")
def raw(sample_dir: Path):
    return pq.read_table(sample_dir / f"scenario_{SAMPLE_ID}.parquet").to_pandas()


@pytest.fixture(scope="module")
def raw_map(sample_dir: Path) -> dict:
    return json.loads((sample_dir / f"log_map_archive_{SAMPLE_ID}.json").read_text())


@pytest.fixture(scope="module")
def scen(sample_dir: Path) -> Scenario:
    return read_av2_scenario(sample_dir)


def _copy(sample_dir: Path, dst_root: Path, new_id: str = SAMPLE_ID) -> Path:
    d = dst_root / new_id
    d.mkdir(parents=True)
    shutil.copy(sample_dir / f"scenario_{SAMPLE_ID}.parquet", d / f"scenario_{new_id}.parquet")
    shutil.copy(sample_dir / f"log_map_archive_{SAMPLE_ID}.json", d / f"log_map_archive_{new_id}.json")
    return d


def _rewrite(d: Path, fn) -> Path:
    """Apply fn(table) -> table to the scenario parquet in d, in place; returns its path."""
    p = next(d.glob("scenario_*.parquet"))
    pq.write_table(fn(pq.read_table(p)), p)
    return p


def _set_col(table: pa.Table, name: str, values) -> pa.Table:
    return table.set_column(table.schema.get_field_index(name), name, pa.array(values))


# -- the real sample ---------------------------------------------------------------------------
def test_sample_shape_and_metadata(scen: Scenario, raw):
    assert scen.scenario_id == SAMPLE_ID
    assert scen.source == "av2"
    assert scen.city == "austin"
    assert scen.num_agents == 58 == raw.track_id.nunique()
    assert scen.num_steps == 110
    assert scen.num_observed == 50 and scen.num_future == 60
    assert scen.sample_rate_hz == 10
    assert scen.positions.dtype == np.float64 and scen.positions.shape == (58, 110, 2)
    assert scen.valid.dtype == bool and int(scen.valid.sum()) == len(raw)
    assert scen.agent_type.dtype == np.int8 and scen.category.dtype == np.int8
    assert scen.headings.shape == (58, 110) and scen.velocities.shape == (58, 110, 2)
    # one focal agent, and it is the parquet's focal_track_id
    assert int((scen.category == TrackCategory.FOCAL).sum()) == 1
    assert scen.track_ids[scen.focal_index] == raw.focal_track_id.iloc[0]
    scen.validate()


def test_sample_track_order_and_attributes(scen: Scenario, raw):
    # first-appearance order of the parquet
    assert list(scen.track_ids) == list(dict.fromkeys(raw.track_id.tolist()))
    first = raw.drop_duplicates("track_id").set_index("track_id")
    for i, tid in enumerate(scen.track_ids):
        assert scen.category[i] == first.loc[tid, "object_category"]
        assert scen.agent_type[i] == AGENT_TYPE_CODE[first.loc[tid, "object_type"]]
        rows = raw[raw.track_id == tid]
        assert scen.valid[i].sum() == len(rows)
        assert np.array_equal(np.flatnonzero(scen.valid[i]), np.sort(rows.timestep.to_numpy()))


def test_sample_values_match_pyarrow(scen: Scenario, raw):
    focal = raw.focal_track_id.iloc[0]
    fi = scen.focal_index
    for ts in (0, 49, 50, 77, 109):
        row = raw[(raw.track_id == focal) & (raw.timestep == ts)].iloc[0]
        assert scen.valid[fi, ts]
        assert scen.positions[fi, ts].tolist() == [row.position_x, row.position_y]
        assert scen.headings[fi, ts] == row.heading
        assert scen.velocities[fi, ts].tolist() == [row.velocity_x, row.velocity_y]
    # every row lands at (track, timestep)
    idx = {t: i for i, t in enumerate(scen.track_ids)}
    ti = raw.track_id.map(idx).to_numpy()
    ts = raw.timestep.to_numpy()
    assert np.array_equal(scen.positions[ti, ts, 0], raw.position_x.to_numpy())
    assert np.array_equal(scen.positions[ti, ts, 1], raw.position_y.to_numpy())
    assert np.array_equal(scen.velocities[ti, ts, 1], raw.velocity_y.to_numpy())
    assert (scen.positions[~scen.valid] == 0).all()


def test_sample_map(scen: Scenario, raw_map: dict):
    m = scen.map
    assert m is not None
    assert m.num_lanes == 71 == len(raw_map["lane_segments"])
    assert m.num_crossings == len(raw_map["pedestrian_crossings"]) > 0
    assert np.all(np.diff(m.lane_ids) > 0)  # sorted by id
    assert m.lane_offsets[-1] == len(m.lane_points)
    for i in (0, 35, 70):
        seg = raw_map["lane_segments"][str(m.lane_ids[i])]
        assert m.lane(i).tolist() == [[p["x"], p["y"]] for p in seg["centerline"]]
        assert m.is_intersection[i] == seg["is_intersection"]
        assert m.lane_type[i] == LaneType[seg["lane_type"]]
    types = [s["lane_type"] for s in raw_map["lane_segments"].values()]
    assert int((m.lane_type == LaneType.BIKE).sum()) == types.count("BIKE")
    assert int((m.lane_type == LaneType.VEHICLE).sum()) == types.count("VEHICLE")
    cid = int(m.crossing_ids[0])
    pc_ = raw_map["pedestrian_crossings"][str(cid)]
    want = [[p["x"], p["y"]] for p in pc_["edge1"]] + [[p["x"], p["y"]] for p in pc_["edge2"][::-1]]
    assert m.crossing(0).tolist() == want


def test_static_map_without_centerlines(av2_val_dir: Path):
    static = next((av2_val_dir.parents[1] / "static_maps").glob("log_map_archive_*.json"))
    m = parse_av2_map(static)
    assert m.num_lanes == 3 and m.num_crossings == 2
    assert m.lane_points.shape == (30, 2)  # midpoints of the boundaries, 10 points each
    assert np.isfinite(m.lane_points).all()


def test_list_and_iter_sample(av2_val_dir: Path, sample_dir: Path, scen: Scenario):
    assert list_av2_scenarios(av2_val_dir) == [sample_dir]
    assert list_av2_scenarios(sample_dir) == [sample_dir]
    got = list(iter_av2_scenarios(av2_val_dir))
    assert len(got) == 1 and got[0].scenario_id == SAMPLE_ID


def test_missing_map_and_lenient_map_name(sample_dir: Path, tmp_path: Path):
    d = _copy(sample_dir, tmp_path)
    (d / f"log_map_archive_{SAMPLE_ID}.json").rename(d / "log_map_archive_other_name.json")
    assert read_av2_scenario(d).map.num_lanes == 71
    (d / "log_map_archive_other_name.json").unlink()
    s = read_av2_scenario(d)
    assert s.map is None and s.num_agents == 58


# -- process pool --------------------------------------------------------------------------------
def _assert_same(a: Scenario, b: Scenario):
    assert a.scenario_id == b.scenario_id and a.city == b.city and a.source == b.source
    for name in ("track_ids", "agent_type", "category", "positions", "valid", "headings", "velocities"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.map is None) == (b.map is None)
    if a.map is not None:
        for name in ("lane_ids", "lane_points", "lane_offsets", "is_intersection", "lane_type",
                     "crossing_ids", "crossing_points", "crossing_offsets"):
            assert np.array_equal(getattr(a.map, name), getattr(b.map, name)), name


def test_workers_match_serial(sample_dir: Path, tmp_path: Path):
    split = tmp_path / "val"
    ids = [f"{k:02d}-{SAMPLE_ID[3:]}" for k in (5, 1, 4, 0, 3, 2)]
    for k, sid in enumerate(ids):
        d = _copy(sample_dir, split, sid)
        _rewrite(d, lambda t, sid=sid, k=k: _set_col(
            _set_col(t, "scenario_id", [sid] * t.num_rows), "position_x",
            pc.add(t.column("position_x"), float(k)).combine_chunks()))
    (split / "not_a_scenario").mkdir()  # ignored: no parquet inside
    assert [p.name for p in list_av2_scenarios(split)] == sorted(ids)
    serial = list(iter_av2_scenarios(split, workers=1))
    pooled = list(iter_av2_scenarios(split, workers=2, chunksize=1))
    assert [s.scenario_id for s in serial] == sorted(ids)
    assert len(pooled) == len(serial) == 6
    for a, b in zip(serial, pooled):
        _assert_same(a, b)
    # the position offset written per folder survives, so the order really is folder order
    assert serial[0].positions[0, 0, 0] != serial[1].positions[0, 0, 0]

    # a typed error raised inside a worker reaches the caller with its type and file name
    bad = split / sorted(ids)[4]
    _rewrite(bad, lambda t: t.rename_columns(["pos_x" if c == "position_x" else c for c in t.column_names]))
    with pytest.raises(SchemaError, match=bad.name) as ei:
        list(iter_av2_scenarios(split, workers=2, chunksize=1))
    assert "position_x" in str(ei.value)


# -- bad input ------------------------------------------------------------------------------------
def _bad_case(name: str, t: pa.Table) -> pa.Table:
    n = t.num_rows
    if name == "renamed_column":
        return t.rename_columns(["pos_x" if c == "position_x" else c for c in t.column_names])
    if name == "dropped_column":
        return t.drop(["timestep"])
    if name == "string_position":
        return t.set_column(t.schema.get_field_index("position_x"), "position_x",
                            pc.cast(t.column("position_x"), pa.string()))
    if name == "float_timestep":
        return t.set_column(t.schema.get_field_index("timestep"), "timestep",
                            pc.cast(t.column("timestep"), pa.float64()))
    if name in ("nan_position", "inf_position"):
        x = t.column("position_x").to_numpy().copy()
        x[n // 2] = np.nan if name == "nan_position" else np.inf
        return _set_col(t, "position_x", x)
    if name == "null_position":
        x = t.column("position_x").to_pylist()
        x[3] = None
        return _set_col(t, "position_x", pa.array(x, pa.float64()))
    if name == "duplicate_rows":
        return pa.concat_tables([t, t.slice(100, 1)])
    if name == "bad_category":
        c = t.column("object_category").to_numpy().copy()
        c[0] = 7
        return _set_col(t, "object_category", c)
    if name == "zero_rows":
        return t.slice(0, 0)
    raise AssertionError(name)


@pytest.mark.parametrize(
    "case,err,field",
    [
        ("renamed_column", SchemaError, "position_x"),
        ("dropped_column", SchemaError, "timestep"),
        ("string_position", SchemaError, "position_x"),
        ("float_timestep", SchemaError, "timestep"),
        ("nan_position", ValueRangeError, "position_x"),
        ("inf_position", ValueRangeError, "position_x"),
        ("null_position", ValueRangeError, "position_x"),
        ("duplicate_rows", ValueRangeError, "timestep"),
        ("bad_category", ValueRangeError, "object_category"),
        ("zero_rows", EmptyInputError, None),
    ],
)
def test_bad_parquet(sample_dir: Path, tmp_path: Path, case: str, err, field):
    d = _copy(sample_dir, tmp_path)
    p = _rewrite(d, lambda t: _bad_case(case, t))
    with pytest.raises(err) as ei:
        read_av2_scenario(d)
    assert p.name in str(ei.value)
    if field:
        assert field in str(ei.value)


@pytest.mark.parametrize("case,err", [("empty", EmptyInputError), ("truncated", CorruptFileError),
                                      ("garbage", CorruptFileError), ("footer_only", CorruptFileError)])
def test_unreadable_parquet(sample_dir: Path, tmp_path: Path, case: str, err):
    d = _copy(sample_dir, tmp_path)
    p = d / f"scenario_{SAMPLE_ID}.parquet"
    data = p.read_bytes()
    p.write_bytes({"empty": b"", "truncated": data[: len(data) // 2], "garbage": b"not parquet\n" * 50,
                   "footer_only": data[:4] + data[-200:]}[case])
    with pytest.raises(err, match=p.name):
        read_av2_scenario(d)


@pytest.mark.parametrize(
    "content,err",
    [
        ('{"lane_segments": {', CorruptFileError),
        ("\xff\xfe not json", CorruptFileError),
        ('{"pedestrian_crossings": {}}', SchemaError),
        ("[1, 2, 3]", SchemaError),
        ('{"lane_segments": {"1": {"id": 1, "lane_type": "VEHICLE"}}}', SchemaError),
        ('{"lane_segments": {"1": {"id": 1, "centerline": [{"x": "a", "y": 1}]}}}', SchemaError),
        ('{"lane_segments": {"1": {"id": 1, "centerline": [{"x": NaN, "y": 1}]}}}', ValueRangeError),
        ('{"lane_segments": {"1": {"id": 1, "centerline": []}}}', SchemaError),
        ('{"lane_segments": {}, "pedestrian_crossings": {"2": {"id": 2, "edge1": []}}}', SchemaError),
        ("", EmptyInputError),
    ],
)
def test_bad_map(sample_dir: Path, tmp_path: Path, content: str, err):
    d = _copy(sample_dir, tmp_path)
    m = d / f"log_map_archive_{SAMPLE_ID}.json"
    m.write_bytes(content.encode("latin-1"))
    with pytest.raises(err, match=m.name):
        read_av2_scenario(d)
    with pytest.raises(err, match=m.name):
        parse_av2_map(m)


def test_bad_paths(sample_dir: Path, tmp_path: Path):
    with pytest.raises(NotFoundError, match="nope"):
        list_av2_scenarios(tmp_path / "nope")
    with pytest.raises(EmptyInputError, match=str(tmp_path)):
        list_av2_scenarios(tmp_path)
    with pytest.raises(EmptyInputError, match=str(tmp_path)):
        iter_av2_scenarios(tmp_path)  # raises at call time, before iteration
    (tmp_path / "x").mkdir()
    with pytest.raises(NotFoundError, match="x"):
        read_av2_scenario(tmp_path / "x")
    with pytest.raises(NotFoundError):
        read_av2_scenario(tmp_path / "missing")


def test_errors_are_data_errors_only(sample_dir: Path, tmp_path: Path):
    """Random byte flips never escape as anything but a DataError (or succeed)."""
    rng = np.random.default_rng(0)
    d = _copy(sample_dir, tmp_path)
    p = d / f"scenario_{SAMPLE_ID}.parquet"
    good = p.read_bytes()
    for _ in range(25):
        buf = bytearray(good)
        for i in rng.integers(0, len(buf), size=8):
            buf[i] = int(rng.integers(0, 256))
        p.write_bytes(bytes(buf))
        try:
            read_av2_scenario(d)
        except DataError:
            pass
