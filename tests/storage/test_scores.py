"""Score store: immutable Parquet files, DuckDB queries checked against plain Python on small data."""

from __future__ import annotations

import math
from collections import Counter, defaultdict

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from scipy import stats

from storage.errors import CorruptFileError, DataError, NotFoundError, SchemaError, ValueRangeError
from storage.scores import (
    SCORE_SCHEMA,
    ScoreFilters,
    ScoreStore,
    score_path,
    validate_score_table,
    write_score_file,
)
from tests.helpers import synthetic_score_table

RUN = 7


@pytest.fixture
def store(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    for sh in range(3):
        st.write(RUN, sh, synthetic_score_table(sh, 40, agents_per_scenario=4, seed=1, latent_dim=4,
                                                source="av2" if sh < 2 else "eth"))
    yield st
    st.close()


def rows_of(st: ScoreStore, run: int = RUN) -> list[dict]:
    out = []
    for f in st.snapshot(run).files:
        out += pq.read_table(f).to_pylist()
    return out


def key(r: dict):
    return (r["scenario_id"], r["track_id"], r["shard_id"])


# --------------------------------------------------------------------------------------------
# writing
# --------------------------------------------------------------------------------------------
def test_write_is_atomic_and_never_overwrites(tmp_path):
    t = synthetic_score_table(3, 10)
    path = score_path(tmp_path, 1, 3)
    assert path == tmp_path / "run=1" / "shard=3.parquet"
    info = write_score_file(path, t)
    assert info["rows"] == 40 and path.exists()
    before = path.read_bytes()
    with pytest.raises(DataError, match="immutable"):
        write_score_file(path, synthetic_score_table(3, 5))
    assert path.read_bytes() == before
    assert sorted(p.name for p in path.parent.iterdir()) == ["shard=3.parquet"]  # no temp files left
    back = pq.read_table(path)
    assert back.schema.field("mode_probs").type == pa.list_(pa.float32())
    assert back.num_rows == 40


def test_write_validates_the_schema(tmp_path):
    t = synthetic_score_table(0, 5)
    with pytest.raises(SchemaError, match="missing score columns") as e:
        write_score_file(tmp_path / "a.parquet", t.drop_columns(["u_agent"]))
    assert e.value.field == "u_agent"
    with pytest.raises(SchemaError, match="unknown columns"):
        write_score_file(tmp_path / "a.parquet", t.append_column("modes_world", pa.array([1.0] * t.num_rows)))
    bad_u = t.set_column(t.schema.get_field_index("u_agent"), "u_agent",
                         pa.array([math.nan] + [1.0] * (t.num_rows - 1)))
    with pytest.raises(ValueRangeError, match="non-finite") as e:
        write_score_file(tmp_path / "a.parquet", bad_u)
    assert e.value.field == "u_agent"
    with pytest.raises(SchemaError, match="expected double"):
        write_score_file(tmp_path / "a.parquet", t.set_column(t.schema.get_field_index("u_agent"), "u_agent",
                                                              pa.array(["x"] * t.num_rows)))
    with pytest.raises(ValueRangeError, match="appears 2 times"):
        write_score_file(tmp_path / "a.parquet", pa.concat_tables([t, t.slice(0, 1)]))
    with pytest.raises(ValueRangeError, match="file is for shard 4"):
        write_score_file(tmp_path / "shard=4.parquet", t)
    with pytest.raises(ValueRangeError, match="null values"):
        write_score_file(tmp_path / "a.parquet", t.set_column(0, "scenario_id", pa.nulls(t.num_rows, pa.string())))
    ragged = t.append_column("latent", pa.array([[1.0, 2.0]] + [[1.0]] * (t.num_rows - 1), pa.list_(pa.float32())))
    with pytest.raises(ValueRangeError, match="share one size"):
        write_score_file(tmp_path / "a.parquet", ragged)
    assert not (tmp_path / "a.parquet").exists() and not (tmp_path / "shard=4.parquet").exists()


def test_write_normalises_equivalent_types(tmp_path):
    t = synthetic_score_table(0, 5, ground_truth=False)
    n = t.num_rows
    probs = pa.FixedSizeListArray.from_arrays(pa.array(np.full(n * 6, 1 / 6, np.float64)), 6)
    t = t.set_column(t.schema.get_field_index("mode_probs"), "mode_probs", probs)
    t = t.set_column(t.schema.get_field_index("agent_index"), "agent_index", pa.array(np.arange(n, dtype=np.int64)))
    t = t.set_column(t.schema.get_field_index("minADE"), "minADE", pa.array([math.nan] * n))
    t = t.append_column("latent", pa.array([[0.5, 1.5]] * n, pa.list_(pa.float64())))
    v = validate_score_table(t)
    for f in SCORE_SCHEMA:
        assert v.schema.field(f.name).type == f.type
    assert v.schema.field("latent").type == pa.list_(pa.float32(), 2)
    assert v["minADE"].null_count == n  # NaN error -> null (no ground truth)
    assert v["mode_probs"][0].as_py() == pytest.approx([1 / 6] * 6)


# --------------------------------------------------------------------------------------------
# queries against plain Python
# --------------------------------------------------------------------------------------------
def test_top_agents_matches_python(store):
    rows = [r for r in rows_of(store) if r["scored"]]
    want = sorted(rows, key=lambda r: (-r["u_agent"], r["scenario_id"], r["track_id"], r["shard_id"]))[:25]
    got = store.top_agents(RUN, 25)
    assert [key(r) for r in got] == [key(r) for r in want]
    assert got[0]["u_agent"] == want[0]["u_agent"]
    # ascending by another field, with filters
    sel = [r for r in rows if r["behaviour"] == "u_turn" and r["shard_id"] in (0, 2)]
    want = sorted(sel, key=lambda r: (r["epistemic"], r["scenario_id"], r["track_id"], r["shard_id"]))[:10]
    got = store.top_agents(RUN, 10, order="epistemic", ascending=True,
                           filters={"behaviour": "u_turn", "shard": [0, 2]})
    assert [key(r) for r in got] == [key(r) for r in want]
    got = store.top_agents(RUN, 1000, filters={"source": "eth"})
    assert {r["shard_id"] for r in got} == {2} and len(got) == sum(r["shard_id"] == 2 for r in rows)
    assert store.count(RUN) == len(rows)
    assert store.count(RUN, {"scored_only": False}) == 3 * 40 * 4


@pytest.mark.parametrize("agg", ["max", "mean", "focal"])
def test_scenario_scores_match_python(store, agg):
    rows = [r for r in rows_of(store) if r["scored"] and (agg != "focal" or r["focal"])]
    by = defaultdict(list)
    for r in rows:
        by[r["scenario_id"]].append(r["u_agent"])
    score = {s: (max(v) if agg != "mean" else sum(v) / len(v)) for s, v in by.items()}
    want = sorted(score, key=lambda s: (-score[s], s))
    t = store.scenario_scores(RUN, agg=agg)
    assert t.column("scenario_id").to_pylist() == want
    assert t.column("score").to_pylist() == pytest.approx([score[s] for s in want], rel=1e-12)
    assert t.column("agents").to_pylist() == [len(by[s]) for s in want]
    lim = store.scenario_scores(RUN, agg=agg, limit=5)
    assert lim.column("scenario_id").to_pylist() == want[:5]


def test_scenario_mean_is_bit_identical_across_calls(store):
    a = store.scenario_scores(RUN, agg="mean")
    for _ in range(3):
        assert store.scenario_scores(RUN, agg="mean").equals(a)


def test_behaviour_mix_matches_python(store):
    rows = [r for r in rows_of(store) if r["scored"]]
    n_top = math.ceil(0.2 * len(rows))
    top = sorted(rows, key=lambda r: (-r["u_agent"], r["scenario_id"], r["track_id"], r["shard_id"]))[:n_top]
    all_c, top_c = Counter(r["behaviour"] for r in rows), Counter(r["behaviour"] for r in top)
    mix = store.behaviour_mix(RUN, 0.2)
    assert mix["agents"] == len(rows) and mix["top_agents"] == n_top
    got = {b["behaviour"]: (b["all"], b["top"]) for b in mix["behaviours"]}
    assert got == {b: (all_c[b], top_c.get(b, 0)) for b in all_c}
    for b in mix["behaviours"]:
        assert b["lift"] == pytest.approx((top_c.get(b["behaviour"], 0) / n_top) / (all_c[b["behaviour"]] / len(rows)))
    with pytest.raises(ValueRangeError):
        store.behaviour_mix(RUN, 0)


def test_correlation_matches_scipy(store):
    rows = [r for r in rows_of(store) if r["scored"] and r["minADE"] is not None]
    u = np.array([r["u_agent"] for r in rows])
    for err in ("minADE", "minFDE"):
        e = np.array([r[err] for r in rows])
        res = store.correlation(RUN, errors=(err,))
        assert res["n"][err] == len(rows)
        assert res["pearson"][err] == pytest.approx(stats.pearsonr(u, e)[0], abs=1e-9)
        assert res["spearman"][err] == pytest.approx(stats.spearmanr(u, e)[0], abs=1e-9)
    by = defaultdict(list)
    for r in rows:
        by[r["scenario_id"]].append(r)
    su = np.array([max(x["u_agent"] for x in v) for v in by.values()])
    se = np.array([max(x["minADE"] for x in v) for v in by.values()])
    res = store.correlation(RUN, errors=("minADE",), level="scenario")
    assert res["n"]["minADE"] == len(by)
    assert res["pearson"]["minADE"] == pytest.approx(stats.pearsonr(su, se)[0], abs=1e-9)
    assert res["spearman"]["minADE"] == pytest.approx(stats.spearmanr(su, se)[0], abs=1e-9)


def test_spearman_uses_average_ranks_for_ties(tmp_path):
    st = ScoreStore(tmp_path)
    t = synthetic_score_table(0, 60, agents_per_scenario=2, seed=4)
    rounded = {c: pa.array(np.round(t[c].to_numpy(zero_copy_only=False), 0)) for c in ("u_agent", "minADE")}
    for c, arr in rounded.items():  # heavily tied values on both sides
        t = t.set_column(t.schema.get_field_index(c), c, pa.array(arr.to_numpy(zero_copy_only=False),
                                                                   mask=~t["scored"].to_numpy(zero_copy_only=False)
                                                                   if c == "minADE" else None))
    st.write(1, 0, t)
    rows = [r for r in t.to_pylist() if r["scored"]]
    u, e = np.array([r["u_agent"] for r in rows]), np.array([r["minADE"] for r in rows])
    assert len(set(u)) < len(u) / 4 and len(set(e)) < len(e) / 4
    res = st.correlation(1, errors=("minADE",))
    assert res["spearman"]["minADE"] == pytest.approx(stats.spearmanr(u, e)[0], abs=1e-9)


def test_correlation_without_ground_truth_is_empty(tmp_path):
    st = ScoreStore(tmp_path)
    st.write(1, 0, synthetic_score_table(0, 10, ground_truth=False))
    res = st.correlation(1)
    assert res["n"] == {"minADE": 0, "minFDE": 0} and res["pearson"]["minADE"] is None
    assert st.top_agents(1, 5, order="minADE") == []


def test_meta_join_and_metadata_filters(store):
    meta = [{"shard_id": 0, "shard_name": "alpha", "city": "PIT"}, {"shard_id": 1, "shard_name": "beta", "city": "MIA"},
            {"shard_id": 2, "shard_name": "gamma", "city": "PIT"}]
    summary = store.shard_summary(RUN, meta=meta)
    rows = [r for r in rows_of(store) if r["scored"]]
    assert [(s["shard_id"], s["shard_name"], s["agents"]) for s in summary] == \
        [(i, n, sum(r["shard_id"] == i for r in rows)) for i, n in enumerate(["alpha", "beta", "gamma"])]
    got = store.top_agents(RUN, 1000, filters={"metadata": {"city": "PIT"}}, meta=meta)
    assert {r["shard_id"] for r in got} == {0, 2} and {r["city"] for r in got} == {"PIT"}
    assert len(got) == sum(r["shard_id"] in (0, 2) for r in rows)
    with pytest.raises(ValueRangeError, match="unknown column"):
        store.top_agents(RUN, 5, filters={"metadata": {"nope": 1}}, meta=meta)
    with pytest.raises(ValueRangeError, match="needs a metadata table"):
        store.top_agents(RUN, 5, filters={"metadata": {"city": "PIT"}})
    with pytest.raises(ValueRangeError, match="identifier"):
        store.top_agents(RUN, 5, filters={"metadata": {"city; DROP TABLE x": 1}}, meta=meta)


def test_user_values_are_bound_and_names_whitelisted(store):
    assert store.top_agents(RUN, 5, filters={"behaviour": "x' OR '1'='1"}) == []
    with pytest.raises(ValueRangeError, match="unknown score field"):
        store.top_agents(RUN, 5, order="u_agent; DROP TABLE t")
    with pytest.raises(ValueRangeError, match="unknown aggregation"):
        store.scenario_scores(RUN, agg="sum")
    with pytest.raises(ValueRangeError, match="unknown filter keys"):
        store.top_agents(RUN, 5, filters={"city": "x"})
    with pytest.raises(ValueRangeError, match="k="):
        store.top_agents(RUN, 0)
    with pytest.raises(ValueRangeError, match="empty list"):
        store.top_agents(RUN, 5, filters={"behaviour": []})


def test_missing_run_and_corrupt_files(store, tmp_path):
    with pytest.raises(NotFoundError, match="scoring run 99"):
        store.top_agents(99, 5)
    (store.root / f"run={RUN}" / "shard=9.parquet").write_bytes(b"PAR1 truncated")
    with pytest.raises(CorruptFileError):
        store.top_agents(RUN, 5)
    (store.root / "run=8").mkdir()
    with pytest.raises(NotFoundError, match="no score files"):
        store.snapshot(8)
    assert store.runs() == [RUN, 8]


def test_filters_canonical_form_is_order_independent():
    a = ScoreFilters.of({"behaviour": ["b", "a"], "shard": [3, 1], "metadata": {"y": [2, 1], "x": "q"}})
    b = ScoreFilters.of({"metadata": {"x": ["q"], "y": [1, 2]}, "shard": ["1", 3], "behaviour": ["a", "b"]})
    assert a == b and a.canonical() == b.canonical()
    assert a.canonical() == {"scored_only": True, "behaviour": ["a", "b"], "shard": [1, 3],
                             "metadata": {"x": ["q"], "y": [1, 2]}}
    with pytest.raises(ValueRangeError, match="not a shard id"):
        ScoreFilters.of({"shard": ["abc"]})


# --------------------------------------------------------------------------------------------
# pagination
# --------------------------------------------------------------------------------------------
def test_pagination_visits_every_row_once_while_files_arrive(store):
    original = {key(r) for r in rows_of(store) if r["scored"]}
    seen: list[tuple] = []
    token = None
    pages = 0
    last_u = math.inf
    while True:
        page = store.page(RUN, limit=37, page_token=token)
        for r in page["items"]:
            assert r["u_agent"] <= last_u
            last_u = r["u_agent"]
        seen += [key(r) for r in page["items"]]
        pages += 1
        if pages == 2:  # a new shard's file lands between pages
            store.write(RUN, 5, synthetic_score_table(5, 30, seed=9))
        token = page["next_page_token"]
        if token is None:
            break
    assert len(seen) == len(set(seen))  # no row twice
    assert original <= set(seen)  # every row that existed when paging started
    new = {key(r) for r in rows_of(store) if r["scored"]} - original
    assert set(seen) - original <= new


def test_pagination_with_filters_and_ascending_order(store):
    rows = [r for r in rows_of(store) if r["scored"] and r["behaviour"] == "turn" and r["shard_id"] == 1]
    want = [key(r) for r in sorted(rows, key=lambda r: (r["u_cls"], r["scenario_id"], r["track_id"]))]
    seen, token = [], None
    while True:
        page = store.page(RUN, order="u_cls", ascending=True, limit=4, page_token=token, behaviour="turn", shard=1)
        seen += [key(r) for r in page["items"]]
        token = page["next_page_token"]
        if not token:
            break
    assert seen == want


def test_page_tokens_are_checked(store):
    page = store.page(RUN, limit=3)
    token = page["next_page_token"]
    assert token and "u_agent" not in token  # opaque
    with pytest.raises(ValueRangeError, match="different query"):
        store.page(RUN, limit=3, page_token=token, behaviour="turn")
    with pytest.raises(ValueRangeError, match="different query"):
        store.page(RUN, order="epistemic", limit=3, page_token=token)
    with pytest.raises(ValueRangeError, match="not a valid page token"):
        store.page(RUN, limit=3, page_token="garbage!!")
    with pytest.raises(ValueRangeError, match="not a valid page token"):
        store.page(RUN, limit=3, page_token="eyJ2IjoxfQ")  # {"v":1}


def test_scenario_pool_latent_comes_from_the_representative_agent(tmp_path):
    st = ScoreStore(tmp_path)
    t = synthetic_score_table(0, 20, agents_per_scenario=3, latent_dim=3)
    st.write(1, 0, t)
    rows = [r for r in t.to_pylist() if r["scored"]]
    best = {}
    for r in rows:
        cur = best.get(r["scenario_id"])
        if cur is None or (r["u_agent"], ) > (cur["u_agent"], ):
            best[r["scenario_id"]] = r
    with st.scenario_pool(1, latent=True) as pool:
        assert pool.size == len(best) and pool.total_bytes == sum(r["size_bytes"] for r in best.values())
        ids = sorted(best)[:7]
        lat = pool.latent(ids)
        assert lat.shape == (7, 3)
        np.testing.assert_allclose(lat, np.array([best[s]["latent"] for s in ids], np.float32))
        top = pool.top_within(300_000, "size_bytes")
        sizes = top.column("size_bytes").to_pylist()
        assert sum(sizes) <= 300_000
        order = pool.top(pool.size).column("size_bytes").to_pylist()
        assert sizes == order[:len(sizes)] and sum(order[:len(sizes) + 1]) > 300_000


def test_representative_latent_ties_are_broken_by_track_id(tmp_path):
    st = ScoreStore(tmp_path)
    t = synthetic_score_table(0, 1, agents_per_scenario=3, latent_dim=2)
    t = t.set_column(t.schema.get_field_index("u_agent"), "u_agent", pa.array([2.0, 2.0, 1.0]))
    t = t.set_column(t.schema.get_field_index("scored"), "scored", pa.array([True, True, True]))
    t = t.set_column(t.schema.get_field_index("latent"), "latent",
                     pa.FixedSizeListArray.from_arrays(pa.array(np.array([0, 0, 1, 1, 2, 2], np.float32)), 2))
    st.write(1, 0, t)
    with st.scenario_pool(1, latent=True) as pool:
        np.testing.assert_array_equal(pool.latent([t["scenario_id"][0].as_py()]), [[1.0, 1.0]])  # track t1 > t0
    with pytest.raises(SchemaError, match="latent"):
        with st.scenario_pool(1) as pool:
            pool.latent(["x"])
