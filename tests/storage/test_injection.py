"""SQL injection through every user-supplied value that reaches DuckDB or the catalogue: values are
bound parameters (hostile strings match nothing and change nothing), identifiers (sort fields,
metadata columns, aggregations) are whitelisted and refused with a typed error."""

from __future__ import annotations

import pyarrow as pa
import pytest

from storage.errors import DataError
from storage.scores import ScoreStore
from tests.helpers import synthetic_score_table

RUN = 3
HOSTILE = ["' OR '1'='1", "x'; DROP TABLE shards; --", "\" OR 1=1 --", "1); SELECT * FROM pg_catalog.pg_user; --",
           "%' --", "\\'", "');COPY (SELECT 1) TO '/tmp/pwned.csv';--"]


@pytest.fixture
def store(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    for sh in range(2):
        st.write(RUN, sh, synthetic_score_table(sh, 20, agents_per_scenario=3, seed=2, source="av2"))
    yield st
    st.close()


@pytest.mark.parametrize("evil", HOSTILE)
def test_score_filter_values_are_bound(store, evil, tmp_path):
    total = store.count(RUN)
    for filters in ({"behaviour": [evil]}, {"source": [evil]}, {"metadata": {"region": [evil]}}):
        meta = pa.table({"shard_id": [0, 1], "region": ["a", "b"]}) if "metadata" in filters else None
        assert store.count(RUN, filters, meta) == 0  # matches nothing ...
        assert store.top_agents(RUN, 5, filters=filters, meta=meta) == []
    assert store.count(RUN) == total  # ... and changed nothing
    assert store.page(RUN, behaviour=evil)["items"] == []
    assert not (tmp_path / "pwned.csv").exists()


@pytest.mark.parametrize("evil", HOSTILE + ["u_agent; DROP TABLE x", "u_agent DESC, (SELECT 1)"])
def test_identifiers_are_whitelisted(store, evil):
    with pytest.raises(DataError):
        store.top_agents(RUN, 5, order=evil)
    with pytest.raises(DataError):
        store.scenario_scores(RUN, agg=evil)
    with pytest.raises(DataError):
        store.count(RUN, {"metadata": {evil: ["a"]}}, pa.table({"shard_id": [0], "region": ["a"]}))
    with pytest.raises(DataError):
        store.page(RUN, page_token=evil)  # a forged cursor is refused, not interpolated


@pytest.mark.parametrize("evil", HOSTILE)
def test_catalogue_lookups_bind_their_arguments(catalogue, evil):
    before = catalogue.counts()
    assert catalogue.find_model(evil) is None
    assert catalogue.find_selection(evil) is None
    with pytest.raises(DataError):
        catalogue.list_models(stage=evil)
    with pytest.raises((DataError, TypeError, ValueError)):
        catalogue.get_shard(evil)  # ids are integers
    assert catalogue.counts() == before
