"""Projections of the embeddings view: t-SNE keeps designed near-duplicates together and is seeded;
projections are cached per score snapshot (a new score file gives a new projection)."""

from __future__ import annotations

import numpy as np
import pytest

from curator.views.embeddings import available_methods, compute_embedding, find_embedding, project
from curator.views.vectors import load_vectors
from storage.errors import ValueRangeError
from storage.scores import ScoreStore
from tests.api.views_helpers import DUP_PAIRS, score_table


@pytest.fixture
def store(tmp_path):
    st = ScoreStore(tmp_path / "scores")
    st.write(1, 0, score_table(0, 0))
    yield st
    st.close()


@pytest.mark.skipif("tsne" not in available_methods(), reason="openTSNE is not installed")
def test_tsne_is_seeded_and_keeps_duplicates_together(store):
    vec = load_vectors(store, store.snapshot(1))
    xy, info = project(vec.matrix, "tsne", seed=3)
    again, _ = project(vec.matrix, "tsne", seed=3)
    np.testing.assert_allclose(xy, again)
    d = np.sqrt(((xy[:, None] - xy[None]) ** 2).sum(-1))
    np.fill_diagonal(d, np.inf)
    ids = vec.table.column("scenario_id").to_pylist()
    for j in range(DUP_PAIRS):  # each designed pair: mutual nearest neighbours in the 2-D map
        a, b = ids.index(f"test-{2 * j:05d}"), ids.index(f"test-{2 * j + 1:05d}")
        assert d[a].argmin() == b and d[b].argmin() == a
    assert info["perplexity"] > 0


def test_projection_is_cached_per_snapshot(store, tmp_path):
    root = tmp_path / "scores"
    first = compute_embedding(store, store.snapshot(1), root, "pca")
    assert first["cached"] is False and first["count"] == first["total"] == 30
    assert compute_embedding(store, store.snapshot(1), root, "pca")["cached"] is True
    t, meta = find_embedding(root, store.snapshot(1), "pca", "scenario", 0, 50_000)
    assert t.num_rows == 30 and meta["explained_variance"][0] >= meta["explained_variance"][1]
    store.write(1, 1, score_table(1, 1))  # a new score file: a new snapshot, no projection yet
    assert find_embedding(root, store.snapshot(1), "pca", "scenario", 0, 50_000) is None
    sampled = compute_embedding(store, store.snapshot(1), root, "pca", level="agent", max_points=50, seed=1)
    assert sampled["count"] == 50 and sampled["total"] == store.count(1)  # every scored agent of both files
    with pytest.raises(ValueRangeError) as e:
        project(np.zeros((5, 3)), "nope")
    assert e.value.field == "method"
