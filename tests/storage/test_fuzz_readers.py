"""Hypothesis fuzzing of the readers: generated malformed inputs (wrong types, NaN/inf, missing and
extra columns, truncated files, huge values, empty tracks, duplicated timesteps) must end in a typed
DataError or a valid record — never another exception."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from storage.av2 import read_av2_scenario
from storage.errors import DataError
from storage.eth_ucy import iter_eth_ucy_scenarios
from storage.shards import ShardReader, write_shard
from storage.synthetic import SyntheticConfig, generate_scenarios

FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])
CASES: dict[str, int] = {}


def _outcome(fn, name: str) -> str:
    """Run ``fn``; a typed error or a valid result passes, anything else fails the test."""
    try:
        out = fn()
    except DataError:
        CASES[f"{name}:typed-error"] = CASES.get(f"{name}:typed-error", 0) + 1
        return "error"
    for scn in out:
        scn.validate()  # what a reader returns is always a valid record
    CASES[f"{name}:valid"] = CASES.get(f"{name}:valid", 0) + 1
    return "ok"


# -- ETH/UCY text ---------------------------------------------------------------------------------
_num = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                 st.integers(-10**12, 10**12).map(float), st.sampled_from([0.0, 10.0, 1e300, -1e300]))
_token = st.one_of(_num.map(repr), st.sampled_from(["nan", "inf", "-inf", "x", "1_0", "0x10", "", "1e999", "—"]))
_row = st.lists(_token, min_size=0, max_size=6).map(lambda toks: "\t".join(toks))


def _valid_rows(draw_frames, peds):
    return [f"{f * 10}\t{p}\t{1.0 + p + f * 0.4:.3f}\t{2.0 - f * 0.3:.3f}" for f in range(draw_frames) for p in peds]


@given(base=st.integers(0, 30), peds=st.lists(st.integers(1, 5), min_size=0, max_size=4, unique=True),
       junk=st.one_of(st.just([]), st.lists(_row, max_size=4)), dup=st.booleans(), where=st.integers(0, 1000))
@FUZZ
def test_eth_ucy_reader_fuzz(tmp_path_factory, base, peds, junk, dup, where):
    d = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    rows = _valid_rows(base, peds)
    if dup and rows:
        rows.append(rows[len(rows) // 2])  # a duplicated (frame, ped) timestep
    for j in junk:
        rows.insert(where % (len(rows) + 1), j)
    (d / "scene.txt").write_text("\n".join(rows) + "\n")
    _outcome(lambda: list(iter_eth_ucy_scenarios(d, obs_len=8, pred_len=12)), "eth_ucy")
    shutil.rmtree(d)


# -- Argoverse 2 Parquet ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def av2_table(av2_val_dir):
    scn_dir = sorted(p for p in av2_val_dir.iterdir() if p.is_dir())[0]
    return scn_dir, pq.read_table(next(scn_dir.glob("scenario_*.parquet")))


def _mutate(table: pa.Table, op: str, col: str, rng: np.random.Generator, value: float) -> pa.Table:
    if op == "drop" and col in table.column_names:
        return table.drop([col])
    if op == "extra":
        return table.append_column("extra_" + col, pa.array(rng.random(table.num_rows)))
    if op == "empty":
        return table.slice(0, 0)
    if op == "dup_timestep":
        return pa.concat_tables([table, table.slice(0, max(table.num_rows // 10, 1))])
    if op == "one_track_empty":
        tid = table.column("track_id").to_pylist()
        return table.filter(pa.array([t != tid[0] for t in tid]))
    i = table.column_names.index(col) if col in table.column_names else None
    if i is None:
        return table
    n = table.num_rows
    if op == "as_string":
        return table.set_column(i, col, pa.array([str(v) for v in table.column(col).to_pylist()]))
    if op == "values":
        vals = np.asarray(table.column(col).to_pylist(), dtype=object)
        idx = rng.integers(0, n, max(n // 20, 1))
        if pa.types.is_floating(table.schema.field(col).type):
            arr = np.asarray(table.column(col).to_pylist(), dtype=np.float64)
            arr[idx] = value
            return table.set_column(i, col, pa.array(arr))
        if pa.types.is_integer(table.schema.field(col).type):
            arr = np.asarray(table.column(col).to_pylist(), dtype=np.int64)
            arr[idx] = int(value) if math.isfinite(value) and abs(value) < 2**62 else -1
            return table.set_column(i, col, pa.array(arr))
        vals[idx] = None
        return table.set_column(i, col, pa.array(list(vals), type=table.schema.field(col).type))
    if op == "nulls":
        mask = rng.random(n) < 0.05
        return table.set_column(i, col, pa.array(table.column(col).to_pylist(), mask=mask,
                                                 type=table.schema.field(col).type))
    return table


@given(op=st.sampled_from(["drop", "extra", "empty", "dup_timestep", "one_track_empty", "as_string", "values",
                           "nulls", "truncate"]),
       col=st.sampled_from(["track_id", "timestep", "position_x", "position_y", "heading", "velocity_x",
                            "object_type", "object_category", "observed", "focal_track_id", "scenario_id"]),
       value=st.sampled_from([math.nan, math.inf, -math.inf, 1e308, -1e12, 0.0, 3e9]),
       seed=st.integers(0, 2**16), cut=st.floats(0.0, 1.0))
@FUZZ
def test_av2_reader_fuzz(av2_table, tmp_path_factory, op, col, value, seed, cut):
    scn_dir, table = av2_table
    d = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp())) / scn_dir.name
    d.mkdir()
    for m in scn_dir.glob("log_map_archive_*.json"):
        shutil.copy(m, d / m.name)
    target = d / f"scenario_{scn_dir.name}.parquet"
    if op == "truncate":
        raw = next(scn_dir.glob("scenario_*.parquet")).read_bytes()
        target.write_bytes(raw[: int(len(raw) * cut)])
    else:
        pq.write_table(_mutate(table, op, col, np.random.default_rng(seed), value), target)
    _outcome(lambda: [read_av2_scenario(d)], "av2")
    shutil.rmtree(d.parent)


# -- curator shards ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def shard_bytes(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz-shard")
    cfg = SyntheticConfig(num_observed=20, num_future=30, min_agents=3, max_agents=5)
    write_shard(d / "s", list(generate_scenarios(6, seed=2, config=cfg)))
    return (d / "s.tracks.parquet").read_bytes(), (d / "s.map.parquet").read_bytes()


@given(which=st.sampled_from(["tracks", "map"]), kind=st.sampled_from(["truncate", "flip", "zero"]),
       at=st.floats(0.0, 1.0), n=st.integers(1, 64), seed=st.integers(0, 2**16))
@FUZZ
def test_shard_reader_fuzz(shard_bytes, tmp_path_factory, which, kind, at, n, seed):
    tracks, mp = shard_bytes
    d = Path(tempfile.mkdtemp(dir=tmp_path_factory.getbasetemp()))
    data = bytearray(tracks if which == "tracks" else mp)
    pos = int(len(data) * at)
    if kind == "truncate":
        data = data[:pos]
    elif kind == "flip":
        rng = np.random.default_rng(seed)
        for p in rng.integers(0, len(data), n):
            data[p] ^= 0xFF
    else:
        data[pos: pos + n] = bytes(len(data[pos: pos + n]))
    (d / "s.tracks.parquet").write_bytes(bytes(data) if which == "tracks" else tracks)
    (d / "s.map.parquet").write_bytes(bytes(data) if which == "map" else mp)
    _outcome(lambda: list(ShardReader(d / "s.tracks.parquet")), "shard")
    shutil.rmtree(d)


def test_report_fuzz_case_counts():
    """Runs last in this file: prints how many generated cases each reader survived."""
    print(f"fuzzed cases: {CASES}")
