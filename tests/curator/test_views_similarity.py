"""Similar scenes against brute-force neighbours on the same vectors: the HNSW index (usearch) and the
exact fallback, on a run large enough for the index to matter."""

from __future__ import annotations

import numpy as np
import pytest

from curator.views import similarity
from curator.views.similarity import scene_index
from storage.errors import NotFoundError, ValueRangeError
from storage.scores import ScoreStore
from tests.helpers import synthetic_score_table


@pytest.fixture
def run(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    for sh in range(3):
        st.write(1, sh, synthetic_score_table(sh, 700, agents_per_scenario=2, seed=3, latent_dim=12))
    similarity._CACHE.clear()
    yield st, st.snapshot(1), tmp_path / "scores"
    similarity._CACHE.clear()
    st.close()


def brute(idx, sid: str, k: int):
    m = idx.vectors.matrix.astype(np.float64)
    i = idx.positions[sid]
    d = np.sqrt(((m - m[i]) ** 2).sum(1))
    ids = np.array(idx.vectors.table.column("scenario_id").to_pylist(), dtype=object)
    order = [j for j in np.lexsort((ids, d)) if j != i][:k]
    return [ids[j] for j in order], d[order]


def test_index_and_exact_fallback_agree_with_brute_force(run, monkeypatch):
    st, snap, root = run
    monkeypatch.setattr(similarity, "EXACT_MAX", 1000)  # index this run's 2100 scenarios
    idx = scene_index(st, snap, root)
    assert idx.kind == "usearch" and len(idx.vectors) == 2100
    rng = np.random.default_rng(0)
    queries = rng.choice(list(idx.positions), size=40, replace=False)
    hits = total = 0
    for q in queries:
        got = idx.neighbours(str(q), 10)
        want_ids, want_d = brute(idx, str(q), 10)
        hits += len({g["scenario_id"] for g in got} & set(want_ids))
        total += 10
        # every distance returned is the exact one of that pair
        m = idx.vectors.matrix.astype(np.float64)
        for g in got:
            exact = np.sqrt(((m[idx.positions[g["scenario_id"]]] - m[idx.positions[str(q)]]) ** 2).sum())
            assert g["distance"] == pytest.approx(exact, rel=1e-9)
    assert hits / total >= 0.97, hits / total
    # a second process-level cache miss loads the saved index instead of rebuilding it
    similarity._CACHE.clear()
    again = scene_index(st, snap, root)
    assert again.neighbours(str(queries[0]), 5) == idx.neighbours(str(queries[0]), 5)
    # without usearch: exact search, the brute-force answer itself
    similarity._CACHE.clear()
    monkeypatch.setattr(similarity, "_usearch", lambda: None)
    exact = scene_index(st, snap, root)
    assert exact.kind == "exact"
    for q in queries[:10]:
        want_ids, want_d = brute(exact, str(q), 7)
        got = exact.neighbours(str(q), 7)
        assert [g["scenario_id"] for g in got] == want_ids
        assert [g["distance"] for g in got] == pytest.approx(list(want_d))


def test_bad_queries_name_their_field(run):
    st, snap, root = run
    idx = scene_index(st, snap, root)
    with pytest.raises(NotFoundError) as e:
        idx.neighbours("nope", 3)
    assert e.value.field == "scenario_id"
    with pytest.raises(ValueRangeError) as e:
        idx.neighbours(next(iter(idx.positions)), 0)
    assert e.value.field == "k"


def test_whitened_space_is_the_mahalanobis_distance(run):
    st, snap, root = run
    idx = scene_index(st, snap, root, space="whitened")
    latent = scene_index(st, snap, root).vectors.matrix.astype(np.float64)
    inv = np.linalg.inv(np.cov(latent, rowvar=False))  # D=12 < 32: every axis kept
    for q in list(idx.positions)[:15]:
        i = idx.positions[q]
        diff = latent - latent[i]
        d = np.sqrt(np.einsum("nd,de,ne->n", diff, inv, diff))
        ids = np.array(idx.vectors.table.column("scenario_id").to_pylist(), dtype=object)
        want = [ids[j] for j in np.lexsort((ids, d)) if j != i][:5]
        got = idx.neighbours(q, 5)
        assert [g["scenario_id"] for g in got] == want
        assert [g["distance"] for g in got] == pytest.approx([d[idx.positions[w]] for w in want], rel=1e-4)
