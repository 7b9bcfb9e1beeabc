"""Selection strategies, budgets, manifests; with and without a catalogue (SQLite and PostgreSQL)."""

from __future__ import annotations

import json
from collections import defaultdict
from decimal import Decimal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from curator.select import (
    Budget,
    Manifest,
    diverse_order,
    parse_budget,
    read_subset_ids,
    run_select,
    select,
)
from storage.catalogue import Catalogue
from storage.errors import CorruptFileError, EmptyInputError, NotFoundError, SchemaError, ValueRangeError
from storage.scores import ScoreStore
from storage.shards import write_shard
from tests.helpers import make_scenario, synthetic_score_table

RUN = 3


@pytest.fixture
def store(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    for sh in range(4):
        st.write(RUN, sh, synthetic_score_table(sh, 50, agents_per_scenario=3, seed=2, latent_dim=4))
    yield st
    st.close()


def scenario_table(st: ScoreStore, run: int = RUN, field: str = "u_agent") -> dict[str, dict]:
    rows = []
    for f in st.snapshot(run).files:
        rows += pq.read_table(f).to_pylist()
    by: dict[str, dict] = defaultdict(lambda: {"score": -np.inf, "size": 0})
    for r in rows:
        if r["scored"] and r[field] is not None:
            d = by[r["scenario_id"]]
            d["score"] = max(d["score"], r[field])
            d["size"] = r["size_bytes"]
    return dict(by)


# --------------------------------------------------------------------------------------------
# budgets
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("text,kind,value", [
    ("500", "count", 500), (" 7 ", "count", 7), (12, "count", 12),
    ("0.25", "fraction", Decimal("0.25")), ("25%", "fraction", Decimal("0.25")), (".5", "fraction", Decimal("0.5")),
    ("100%", "fraction", Decimal("1")), (0.1, "fraction", Decimal("0.1")), (0.25, "fraction", Decimal("0.25")),
    (1e-05, "fraction", Decimal("0.00001")), ({"kind": "count", "value": 3}, "count", 3),
    ({"kind": "fraction", "value": 1}, "fraction", Decimal("1")), ({"kind": "fraction", "value": "0.5"}, "fraction",
                                                                   Decimal("0.5")),
    ({"kind": "bytes", "value": "2MB"}, "bytes", 2_000_000), ({"kind": "bytes", "value": 64}, "bytes", 64),
    ("200MB", "bytes", 200_000_000), ("1.5GiB", "bytes", 1_610_612_736), ("64kib", "bytes", 65_536),
    ("10 B", "bytes", 10), ("2tb", "bytes", 2 * 10**12), ("1500 agents", "agents", 1500), ("1 agent", "agents", 1),
    ("40Agents", "agents", 40), ({"kind": "agents", "value": 40}, "agents", 40),
    ({"kind": "agents", "value": "7"}, "agents", 7),
])
def test_parse_budget(text, kind, value):
    b = parse_budget(text)
    assert (b.kind, b.value) == (kind, value)
    json.dumps(b.canonical())


@pytest.mark.parametrize("text,match", [
    ("0", "> 0"), ("-5", "> 0"), ("0.0", "> 0"), ("0%", "> 0"), ("0MB", "> 0"), ("1.5", "below 1"),
    ("1.0", "100% for the whole pool"), (1.0, "100% for the whole pool"), (2.5, "below 1"),
    ({"kind": "fraction", "value": 2}, "at most 1"), ({"kind": "count", "value": 0.5}, "whole number"),
    ({"kind": "count"}, "kind and value"), ({"kind": "items", "value": 1}, "kind must be"),
    ("150%", "at most 1"), ("abc", "not a budget"), ("10XB", "not a budget"), ("", "not a budget"),
    ("nan", "not a budget"), (float("inf"), "finite"), (True, "not a budget"), ("5 scenarios", "not a budget"),
    ("0 agents", "> 0"), ("1.5 agents", "not a budget"), ({"kind": "agents", "value": 1.5}, "whole number"),
])
def test_parse_budget_refuses(text, match):
    with pytest.raises(ValueRangeError, match=match) as e:
        parse_budget(text)
    assert e.value.field == "budget"


def test_fraction_budgets_round_half_up():
    assert parse_budget("0.25").count_for(10) == 3  # 2.5 -> 3
    assert parse_budget("0.1").count_for(7) == 1
    assert parse_budget("0.01").count_for(10) == 0


# --------------------------------------------------------------------------------------------
# strategies
# --------------------------------------------------------------------------------------------
def test_uncertainty_picks_the_top_scenarios(store):
    sc = scenario_table(store)
    want = sorted(sc, key=lambda s: (-sc[s]["score"], s))
    m = select(store, None, RUN, "uncertainty", "20")
    assert m.scenario_ids == want[:20]
    assert m.counts == {"selected": 20, "pool": len(sc)}
    assert m.bytes["selected"] == sum(sc[s]["size"] for s in want[:20])
    assert m.bytes["pool"] == sum(v["size"] for v in sc.values())
    frac = select(store, None, RUN, "uncertainty", "0.25")
    assert frac.scenario_ids == want[:50]


def test_byte_budgets_take_the_prefix_that_fits(store):
    sc = scenario_table(store)
    want = sorted(sc, key=lambda s: (-sc[s]["score"], s))
    budget = 1_000_000
    m = select(store, None, RUN, "uncertainty", "1MB")
    k = len(m.scenario_ids)
    assert m.scenario_ids == want[:k]
    assert sum(sc[s]["size"] for s in want[:k]) <= budget < sum(sc[s]["size"] for s in want[:k + 1])
    assert m.bytes["selected"] <= budget
    for strategy in ("random", "uncertainty-diverse", "error"):
        r = select(store, None, RUN, strategy, "1MB", seed=5)
        assert 0 < r.bytes["selected"] <= budget
    with pytest.raises(ValueRangeError, match="larger than the pool"):
        select(store, None, RUN, "uncertainty", "1GB")
    with pytest.raises(ValueRangeError, match="smaller than the first scenario"):
        select(store, None, RUN, "uncertainty", "10B")


def scored_agents(st: ScoreStore, run: int = RUN) -> dict[str, int]:
    """Each scenario's scored agents, counted from the score files' rows by hand."""
    n: dict[str, int] = defaultdict(int)
    for f in st.snapshot(run).files:
        for r in pq.read_table(f, columns=["scenario_id", "scored"]).to_pylist():
            n[r["scenario_id"]] += bool(r["scored"])
    return dict(n)


def test_agent_budgets_take_the_prefix_of_scored_agents_that_fits(store):
    """A budget in scored agents (the labelling cost) takes each strategy's order while the scenarios'
    scored agents fit; they are counted whatever the filters (labelling a scenario labels all)."""
    sc, agents = scenario_table(store), scored_agents(store)
    assert len(set(agents.values())) > 1  # scenarios differ in cost, or the test could not fail
    want = sorted(sc, key=lambda s: (-sc[s]["score"], s))
    m = select(store, None, RUN, "uncertainty", "100 agents")
    k = len(m.scenario_ids)
    assert m.scenario_ids == want[:k]
    assert sum(agents[s] for s in want[:k]) <= 100 < sum(agents[s] for s in want[:k + 1])
    assert (m.counts["agents_selected"], m.counts["agents_pool"]) == (sum(agents[s] for s in want[:k]),
                                                                       sum(agents.values()))
    assert m.inputs["budget"] == {"kind": "agents", "value": 100}
    whole = select(store, None, RUN, "random", str(len(sc)), seed=4).scenario_ids
    rand = select(store, None, RUN, "random", "100 agents", seed=4).scenario_ids
    assert rand == whole[:len(rand)]
    assert sum(agents[s] for s in rand) <= 100 < sum(agents[s] for s in whole[:len(rand) + 1])
    for strategy in ("uncertainty-diverse", "error"):
        r = select(store, None, RUN, strategy, "100 agents", seed=5)
        assert r.counts["agents_selected"] == sum(agents[s] for s in r.scenario_ids) <= 100
    turns = select(store, None, RUN, "uncertainty", "30 agents", filters={"behaviour": ["turn"]})
    assert turns.counts["agents_selected"] == sum(agents[s] for s in turns.scenario_ids) <= 30
    assert "agents_selected" not in select(store, None, RUN, "uncertainty", "20").counts
    with pytest.raises(ValueRangeError, match="more than the pool"):
        select(store, None, RUN, "uncertainty", f"{sum(agents.values()) + 1} agents")


def test_byte_budget_needs_sizes(tmp_path):
    st = ScoreStore(tmp_path)
    st.write(1, 0, synthetic_score_table(0, 10, size_bytes=False))
    with pytest.raises(SchemaError, match="size_bytes"):
        select(st, None, 1, "uncertainty", "1MB")
    assert select(st, None, 1, "uncertainty", "3").bytes == {"selected": None, "pool": None}


def test_error_strategy_uses_ground_truth_and_refuses_without(store, tmp_path):
    sc = scenario_table(store, field="minADE")
    want = sorted(sc, key=lambda s: (-sc[s]["score"], s))
    m = select(store, None, RUN, "error", "15")
    assert m.scenario_ids == want[:15] and m.inputs["score_field"] == "minADE"
    unl = ScoreStore(tmp_path / "unlabelled")
    unl.write(1, 0, synthetic_score_table(0, 10, ground_truth=False))
    with pytest.raises(SchemaError, match="no ground truth"):
        select(unl, None, 1, "error", "5")
    assert len(select(unl, None, 1, "uncertainty", "5").scenario_ids) == 5


def test_random_is_seeded_and_independent_of_file_layout(store, tmp_path):
    a = select(store, None, RUN, "random", "30", seed=1)
    b = select(store, None, RUN, "random", "30", seed=1)
    c = select(store, None, RUN, "random", "30", seed=2)
    assert a.to_json() == b.to_json()
    assert a.scenario_ids != c.scenario_ids and a.content_sha256 != c.content_sha256
    assert len(set(a.scenario_ids)) == 30
    # the same scenarios stored in a different file layout (other shard split, shuffled rows)
    rows = pa.concat_tables([pq.read_table(f) for f in store.snapshot(RUN).files])
    rows = rows.take(pa.array(np.random.default_rng(0).permutation(rows.num_rows)))
    other = ScoreStore(tmp_path / "other")
    half = rows.num_rows // 2
    for sid, part in ((10, rows.slice(0, half)), (11, rows.slice(half))):
        other.write(RUN, sid, part.set_column(part.schema.get_field_index("shard_id"), "shard_id",
                                              pa.array(np.full(part.num_rows, sid, np.int64))))
    d = select(other, None, RUN, "random", "30", seed=1)
    assert d.scenario_ids == a.scenario_ids
    assert select(other, None, RUN, "uncertainty", "30").scenario_ids == \
        select(store, None, RUN, "uncertainty", "30").scenario_ids


def test_same_request_gives_a_byte_identical_manifest(store, tmp_path):
    for strategy in ("uncertainty", "random", "error", "uncertainty-diverse"):
        a = select(store, None, RUN, strategy, "0.2", seed=11, filters={"behaviour": ["turn", "u_turn"]}, agg="mean")
        fresh = ScoreStore(store.root)
        b = select(fresh, None, RUN, strategy, "0.2", seed=11, filters={"behaviour": ["u_turn", "turn"]}, agg="mean")
        assert a.to_json() == b.to_json() and a.content_sha256 == b.content_sha256
        a.write_json(tmp_path / "a.json")
        b.write_json(tmp_path / "b.json")
        assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
        a.write_parquet_ids(tmp_path / "a.parquet")
        b.write_parquet_ids(tmp_path / "b.parquet")
        assert (tmp_path / "a.parquet").read_bytes() == (tmp_path / "b.parquet").read_bytes()
        assert read_subset_ids(tmp_path / "a.parquet") == a.scenario_ids
        assert pq.read_table(tmp_path / "a.parquet").column_names == ["scenario_id"]
        assert "created" not in a.to_json()
    # a new score file changes the snapshot, hence the hash
    before = select(store, None, RUN, "uncertainty", "10")
    store.write(RUN, 9, synthetic_score_table(9, 5, seed=3))
    after = select(store, None, RUN, "uncertainty", "10")
    assert after.inputs["score_snapshot"] != before.inputs["score_snapshot"]
    assert after.content_sha256 != before.content_sha256


def test_manifest_round_trip_and_tamper_check(store, tmp_path):
    m = select(store, None, RUN, "uncertainty", "12", seed=4)
    p = m.write_json(tmp_path / "sel.json")
    back = Manifest.read_json(p)
    assert back == m and back.to_json() == m.to_json()
    assert read_subset_ids(p) == m.scenario_ids
    d = json.loads(p.read_text())
    d["scenario_ids"][0] = "someone-else"
    p.write_text(json.dumps(d))
    with pytest.raises(CorruptFileError, match="content_sha256"):
        Manifest.read_json(p)
    with pytest.raises(NotFoundError):
        Manifest.read_json(tmp_path / "missing.json")


def test_selection_refuses_bad_requests(store):
    with pytest.raises(ValueRangeError, match="unknown strategy"):
        select(store, None, RUN, "coreset", "10")
    with pytest.raises(ValueRangeError, match="larger than the pool"):
        select(store, None, RUN, "uncertainty", "201")
    with pytest.raises(ValueRangeError, match="> 0"):
        select(store, None, RUN, "uncertainty", "0")
    with pytest.raises(ValueRangeError, match="> 0"):
        select(store, None, RUN, "random", "-3")
    with pytest.raises(ValueRangeError, match="selects no scenario"):
        select(store, None, RUN, "uncertainty", "0.001")
    with pytest.raises(EmptyInputError, match="match no scored agent"):
        select(store, None, RUN, "uncertainty", "10", filters={"behaviour": "flying"})
    with pytest.raises(EmptyInputError, match="match no scored agent"):
        select(store, None, RUN, "uncertainty", "10", filters={"shard": [42]})
    with pytest.raises(ValueRangeError, match="unknown filter keys"):
        select(store, None, RUN, "uncertainty", "10", filters={"colour": "red"})
    with pytest.raises(ValueRangeError, match="unknown aggregation"):
        select(store, None, RUN, "uncertainty", "10", agg="median")
    with pytest.raises(ValueRangeError, match="seed"):
        select(store, None, RUN, "random", "10", seed=-1)
    with pytest.raises(NotFoundError, match="scoring run 99"):
        select(store, None, 99, "uncertainty", "10")
    assert len(select(store, None, RUN, "uncertainty", "200").scenario_ids) == 200  # the whole pool is fine


def test_filters_restrict_the_pool(store):
    m = select(store, None, RUN, "uncertainty", "100%", filters={"shard": [1], "behaviour": "u_turn"})
    assert all(s.startswith("s00001-") for s in m.scenario_ids)
    assert m.counts["pool"] == m.counts["selected"] < 50
    focal = select(store, None, RUN, "uncertainty", "100%", agg="focal")
    assert focal.counts["pool"] == 200


# --------------------------------------------------------------------------------------------
# diversity
# --------------------------------------------------------------------------------------------
def clustered_scores(n_dup: int = 20, n_other: int = 80, seed: int = 0) -> pa.Table:
    """20 near-duplicate scenarios (latent within 1e-3 of one point) with the highest U, 80 spread out."""
    rng = np.random.default_rng(seed)
    n = n_dup + n_other
    t = synthetic_score_table(0, n, agents_per_scenario=1, latent_dim=8, seed=seed)
    u = np.r_[10 + rng.random(n_dup), 5 + rng.random(n_other)]
    lat = np.r_[np.ones((n_dup, 8)) + rng.normal(scale=1e-3, size=(n_dup, 8)),
                rng.normal(scale=5.0, size=(n_other, 8))].astype(np.float32)
    t = t.set_column(t.schema.get_field_index("u_agent"), "u_agent", pa.array(u))
    return t.set_column(t.schema.get_field_index("latent"), "latent",
                        pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel()), 8))


def near_duplicate_pairs(ids: list[str], lat: dict[str, np.ndarray], eps: float = 0.1) -> int:
    return sum(np.linalg.norm(lat[a] - lat[b]) < eps for i, a in enumerate(ids) for b in ids[i + 1:])


def test_diverse_picks_fewer_near_duplicates_than_top_u(tmp_path):
    st = ScoreStore(tmp_path)
    t = clustered_scores()
    st.write(1, 0, t)
    lat = {r["scenario_id"]: np.array(r["latent"]) for r in t.to_pylist()}
    dup = {r["scenario_id"] for r in t.to_pylist()[:20]}
    top = select(st, None, 1, "uncertainty", "10")
    div = select(st, None, 1, "uncertainty-diverse", "10", seed=0)
    assert set(top.scenario_ids) <= dup  # plain top-U: all ten are near-duplicates
    assert near_duplicate_pairs(top.scenario_ids, lat) == 45
    n_dup = len(set(div.scenario_ids) & dup)
    # candidates: the 30 most uncertain = 20 near-duplicates + 10 others; one cell holds the duplicates
    assert n_dup == 1 and near_duplicate_pairs(div.scenario_ids, lat) == 0
    assert div.scenario_ids[0] == top.scenario_ids[0]  # still led by the most uncertain scenario
    assert div.inputs["method"]["candidate_count"] == 30 and div.inputs["method"]["centers"] == 10
    assert select(st, None, 1, "uncertainty-diverse", "10", seed=0).to_json() == div.to_json()
    # a bigger budget: still far fewer duplicates than top-U (which takes all 20 first)
    big = select(st, None, 1, "uncertainty-diverse", "20", seed=0)
    assert select(st, None, 1, "uncertainty", "20").scenario_ids == sorted(dup, key=lambda s: -t.to_pylist()[
        int(s.split("-")[1])]["u_agent"])
    assert len(set(big.scenario_ids) & dup) <= 10


def test_diverse_needs_latent_features(tmp_path):
    st = ScoreStore(tmp_path)
    st.write(1, 0, synthetic_score_table(0, 20))
    with pytest.raises(SchemaError, match="latent"):
        select(st, None, 1, "uncertainty-diverse", "5")


def test_diverse_order_is_a_deterministic_permutation():
    x = np.random.default_rng(0).normal(size=(500, 6)).astype(np.float32)
    p1, info = diverse_order(x, 40, seed=3)
    p2, _ = diverse_order(x, 40, seed=3)
    assert sorted(p1.tolist()) == list(range(500)) and p1[0] == 0 and (p1 == p2).all()
    assert info["centers"] == 40
    q1, info = diverse_order(x, 40, seed=3, subsample=100)  # centres from a seeded subsample
    q2, _ = diverse_order(x, 40, seed=4, subsample=100)
    assert info["subsampled"] and sorted(q1.tolist()) == list(range(500)) and not (q1 == q2).all()
    same = np.zeros((5, 3), np.float32)  # identical points: one cell, U order kept
    assert diverse_order(same, 5)[0].tolist() == [0, 1, 2, 3, 4]


# --------------------------------------------------------------------------------------------
# with a catalogue (SQLite and PostgreSQL)
# --------------------------------------------------------------------------------------------
def setup_catalogue_run(cat: Catalogue, tmp_path, st: ScoreStore) -> tuple[int, list[int]]:
    shards = []
    for i in range(2):
        write_shard(tmp_path / f"shard-{i}", [make_scenario(10 * i + j, n_agents=3) for j in range(2)])
        shards.append(cat.register_shard(tmp_path / f"shard-{i}.tracks.parquet"))
    model = cat.add_model("runs/ev/model.pt", "evidential", config={"num_observed": 50, "num_future": 60})
    run = cat.create_scoring_run(model.id, [s.id for s in shards])
    for s in shards:
        info = st.write(run.id, s.id, synthetic_score_table(s.id, 30, seed=s.id, latent_dim=4))
        cat.mark_shard_done(run.id, s.id, info["rows"], info["path"])
    cat.finish_run(run.id)
    return run.id, [s.id for s in shards]


def test_selection_is_recorded_in_the_catalogue(catalogue, tmp_path):
    st = ScoreStore(tmp_path / "scores")
    run_id, shard_ids = setup_catalogue_run(catalogue, tmp_path, st)
    m = select(st, catalogue, run_id, "uncertainty-diverse", "0.25", seed=9)
    assert m.selection_id is not None and m.inputs["model_id"] == catalogue.get_run(run_id).model_id
    rec = catalogue.get_selection(m.selection_id)
    assert rec.scenario_ids == m.scenario_ids and rec.content_sha256 == m.content_sha256
    assert rec.inputs == m.inputs and rec.strategy == "uncertainty-diverse" and rec.seed == 9
    assert rec.scoring_run_id == run_id and rec.bytes == m.bytes["selected"] and rec.count == 15
    again = select(st, catalogue, run_id, "uncertainty-diverse", "0.25", seed=9)
    assert again.selection_id == m.selection_id and again.to_json() == m.to_json()
    assert catalogue.counts()["selections"] == 1
    # metadata filters use the catalogue's shard metadata
    only = select(st, catalogue, run_id, "uncertainty", "100%", filters={"metadata": {"shard_name": "shard-1"}})
    assert only.counts["pool"] == 30 and all(s.startswith(f"s{shard_ids[1]:05d}-") for s in only.scenario_ids)
    st.write(999, 1, synthetic_score_table(1, 3))  # score files for a run the catalogue does not know
    with pytest.raises(NotFoundError, match="scoring run 999"):
        select(st, catalogue, 999, "uncertainty", "1")
    trained = catalogue.add_model("runs/next/model.pt", "evidential", training_selection_id=m.selection_id)
    assert trained.training_selection_id == m.selection_id


def test_run_select_writes_files_and_returns_json(catalogue, tmp_path):
    st = ScoreStore(tmp_path / "scores")
    run_id, _ = setup_catalogue_run(catalogue, tmp_path, st)
    res = run_select(tmp_path / "scores", run_id, "random", "10", seed=1, catalogue_url=catalogue.url,
                     out=tmp_path / "out" / "sel.json", ids_out=tmp_path / "out" / "ids.parquet")
    json.dumps(res)
    assert res["counts"]["selected"] == 10 and res["selection_id"] is not None
    man = Manifest.read_json(tmp_path / "out" / "sel.json")
    assert man.content_sha256 == res["content_sha256"]
    assert read_subset_ids(tmp_path / "out" / "ids.parquet") == man.scenario_ids
    rec = catalogue.get_selection(res["selection_id"])
    assert rec.manifest_uri == str((tmp_path / "out" / "sel.json").resolve())
    res2 = run_select(tmp_path / "scores", run_id, "random", "10", seed=1, use_catalogue=False,
                      out=tmp_path / "out2.json")
    assert res2["selection_id"] is None and res2["inputs"]["model_id"] is None  # no catalogue: model unknown
    assert Manifest.read_json(tmp_path / "out2.json").scenario_ids == man.scenario_ids
    assert res2["content_sha256"] != res["content_sha256"]  # ... and the inputs (hence the hash) say so


def test_budget_dataclass_is_hashable_and_printable():
    b = parse_budget("25%")
    assert isinstance(b, Budget) and str(b) == "25%" and b.canonical() == {"kind": "fraction", "value": "0.25"}
    assert parse_budget(b) is b


# --------------------------------------------------------------------------------------------
# novelty strategies
# --------------------------------------------------------------------------------------------
@pytest.fixture
def novelty_store(tmp_path):
    st = ScoreStore(tmp_path / "scores-novelty")
    for sh in range(2):
        t = synthetic_score_table(sh, 40, agents_per_scenario=3, seed=5)
        nov = np.random.default_rng([9, sh]).normal(size=t.num_rows)
        st.write(RUN, sh, t.append_column("novelty", pa.array(nov)))
    yield st
    st.close()


def test_novelty_picks_the_top_scenarios_by_novelty(novelty_store):
    sc = scenario_table(novelty_store, field="novelty")
    want = sorted(sc, key=lambda s: (-sc[s]["score"], s))
    m = select(novelty_store, None, RUN, "novelty", "15")
    assert m.scenario_ids == want[:15] and m.inputs["score_field"] == "novelty"


def test_uncertainty_novelty_ranks_by_mean_percentile_rank(novelty_store):
    u, nov = scenario_table(novelty_store), scenario_table(novelty_store, field="novelty")
    ids = sorted(u)

    def pct(d):  # hand ranks: 1 + number smaller + half the ties (no ties in these draws)
        vals = [d[i]["score"] for i in ids]
        return {i: (1 + sum(v < d[i]["score"] for v in vals)) / len(ids) for i in ids}

    pu, pn = pct(u), pct(nov)
    want = sorted(ids, key=lambda i: (-(pu[i] + pn[i]) / 2, i))
    m = select(novelty_store, None, RUN, "uncertainty-novelty", "0.25")
    assert m.scenario_ids == want[:20]
    by_bytes = select(novelty_store, None, RUN, "uncertainty-novelty", f"{sum(u[i]['size'] for i in want[:7])}B")
    assert by_bytes.scenario_ids == want[:7]
    agents = scored_agents(novelty_store)
    by_agents = select(novelty_store, None, RUN, "uncertainty-novelty", f"{sum(agents[i] for i in want[:9])} agents")
    assert by_agents.scenario_ids == want[:9]


def test_novelty_needs_a_run_scored_with_a_density(store):
    with pytest.raises(SchemaError, match="no novelty column"):
        select(store, None, RUN, "novelty", "10")
