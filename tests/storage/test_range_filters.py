"""Range, agent-type, map and scenario-list filters of the score store, checked against the same
selection made row by row in Python over the score files."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from storage.errors import SchemaError, ValueRangeError
from storage.scores import ScoreFilters, ScoreStore
from tests.helpers import synthetic_score_table

RUN = 5


@pytest.fixture
def store(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    for sh in range(2):
        t = synthetic_score_table(sh, 40, agents_per_scenario=3, seed=4, latent_dim=3)
        t = t.append_column("agent_type", pa.array(np.arange(t.num_rows) % 3, pa.int8()))
        t = t.append_column("novelty", pa.array(np.linspace(0, 5, t.num_rows)))
        st.write(RUN, sh, t)
    yield st
    st.close()


def rows(st: ScoreStore) -> list[dict]:
    out = []
    for f in st.snapshot(RUN).files:
        out += pq.read_table(f, columns=["scenario_id", "track_id", "scored", "u_agent", "minADE", "agent_type",
                                         "novelty"]).to_pylist()
    return [r for r in out if r["scored"]]


def keys(items) -> set:
    return {(r["scenario_id"], r["track_id"]) for r in items}


def test_ranges_agent_type_and_scenario_lists_match_a_python_filter(store):
    all_rows = rows(store)
    sids = sorted({r["scenario_id"] for r in all_rows})
    keep, drop = sids[:30], sids[5:10]
    f = {"ranges": {"u_agent": {"min": 0.5, "max": 2.0}, "minADE": [None, 3.0], "novelty": {"min": 1.0}},
         "agent_type": ["vehicle", 2], "scenarios": keep, "exclude_scenarios": drop}
    want = [r for r in all_rows if 0.5 <= r["u_agent"] <= 2.0 and r["minADE"] is not None and r["minADE"] <= 3.0
            and r["novelty"] >= 1.0 and r["agent_type"] in (0, 2) and r["scenario_id"] in keep
            and r["scenario_id"] not in drop]
    assert want, "the fixture must leave some rows"
    got = store.top_agents(RUN, k=10_000, filters=f)
    assert keys(got) == keys(want)
    assert store.count(RUN, filters=f) == len(want)
    # the same filters through the scenario-level query
    t = store.scenario_scores(RUN, agg="max", filters=f)
    by = {}
    for r in want:
        by[r["scenario_id"]] = max(by.get(r["scenario_id"], -1), r["u_agent"])
    assert dict(zip(t["scenario_id"].to_pylist(), t["score"].to_pylist())) == pytest.approx(by)


def test_has_map_filter_joins_scenario_metadata(store):
    all_rows = rows(store)
    sids = sorted({r["scenario_id"] for r in all_rows})
    with_map = set(sids[::2])
    meta = pa.table({"scenario_id": sids, "has_map": [s in with_map for s in sids]})
    got = store.top_agents(RUN, k=10_000, filters={"has_map": True}, meta=meta)
    assert {r["scenario_id"] for r in got} == with_map
    got = store.top_agents(RUN, k=10_000, filters={"has_map": False}, meta=meta)
    assert {r["scenario_id"] for r in got} == set(sids) - with_map
    with pytest.raises(ValueRangeError, match="has_map"):
        store.count(RUN, filters={"has_map": True})


def test_canonical_round_trips_and_bad_filters_name_their_field():
    f = ScoreFilters.of({"ranges": {"u_agent": {"min": 1}}, "agent_type": ["pedestrian"], "has_map": False,
                         "exclude_scenarios": ["b", "a", "b"]})
    assert ScoreFilters.of(f.canonical()) == f
    assert f.canonical()["exclude_scenarios"] == ["a", "b"]
    assert ScoreFilters.of({}).canonical() == {"scored_only": True}  # old manifests hash the same
    for bad, field in [({"ranges": {"nope": {"min": 1}}}, "ranges"), ({"ranges": {"u_agent": {"min": 2, "max": 1}}},
                       "ranges"), ({"ranges": {"u_agent": {"min": float("nan")}}}, "ranges"),
                       ({"ranges": {"u_agent": {"lo": 1}}}, "ranges"), ({"agent_type": ["tank"]}, "agent_type"),
                       ({"has_map": "yes"}, "has_map"), ({"scenarios": "abc"}, "scenarios"),
                       ({"scenarios": []}, "scenarios")]:
        with pytest.raises(ValueRangeError) as e:
            ScoreFilters.of(bad)
        assert e.value.field == field, bad


def test_range_on_a_column_the_run_lacks_is_a_schema_error(tmp_path):
    st = ScoreStore(tmp_path / "s")
    st.write(1, 0, synthetic_score_table(0, 5))
    with pytest.raises(SchemaError, match="novelty"):
        st.count(1, filters={"ranges": {"novelty": {"min": 0}}})
    with pytest.raises(SchemaError, match="agent_type"):
        st.count(1, filters={"agent_type": ["vehicle"]})
    st.close()
