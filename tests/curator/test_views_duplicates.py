"""Near-duplicate grouping details, and the ground truth of the ETH/UCY measurement (which windows
overlap) on a hand-written file: windows are counted in the file's own frame list, gaps included."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest

from curator.views.duplicates import find_duplicates
from curator.views.measure_duplicates import SEQ_LEN, overlap_pairs
from curator.views.vectors import Vectors
from storage.errors import ValueRangeError
from storage.eth_ucy import iter_eth_ucy_scenarios
from storage.scores import Snapshot


def test_overlap_pairs_follow_the_windowing(tmp_path):
    d = tmp_path / "tiny" / "test"
    d.mkdir(parents=True)
    frames = [10 * i for i in range(30)] + [10 * i for i in range(40, 45)]  # a gap after frame 290
    lines = [f"{fr}\t1\t{0.1 * k}\t0.0" for k, fr in enumerate(frames)]
    (d / "tiny.txt").write_text("\n".join(lines) + "\n")
    ids = [s.scenario_id for s in iter_eth_ucy_scenarios(d, skip=1)]
    assert len(ids) == len(frames) - SEQ_LEN + 1
    pairs = overlap_pairs(["tiny"], set(ids), data=tmp_path)
    for i, a in enumerate(ids):
        for j, b in enumerate(ids[i + 1:], i + 1):
            assert (pairs.get((a, b)) == j - i) if j - i < SEQ_LEN else ((a, b) not in pairs)
    # windows not kept are not counted
    assert overlap_pairs(["tiny"], set(ids[:3]), data=tmp_path) == {(ids[0], ids[1]): 1, (ids[0], ids[2]): 2,
                                                                    (ids[1], ids[2]): 1}


def vectors(points, u, source=None) -> Vectors:
    n = len(points)
    t = pa.table({"scenario_id": [f"s{i}" for i in range(n)], "track_id": pa.nulls(n, pa.string()),
                  "shard_id": [0] * n, "source": source or ["a"] * n, "behaviour": [None] * n, "u": u,
                  "novelty": [None] * n, "error": [None] * n})
    return Vectors("scenario", t, np.asarray(points, np.float32), Snapshot(1, (), (), "d"))


def test_groups_are_balls_around_the_highest_u_not_chains():
    # a chain 0 - 1 - 2 - 3 with steps 0.9 < threshold 1: single-linkage would make one group
    v = vectors([[0.0], [0.9], [1.8], [2.7]], u=[1.0, 4.0, 2.0, 3.0])
    g = find_duplicates(v, threshold=1.0)
    # s1 (highest U) takes s0 and s2; s3 is left alone (1.8 away from s1; its neighbour s2 is taken)
    assert [(x["representative"], x["scenario_ids"]) for x in g.groups] == [("s1", ["s1", "s0", "s2"])]
    assert g.duplicates == ["s0", "s2"] and g.summary()["groups"] == 1
    # per source: identical vectors of two sources are not duplicates of each other
    v = vectors([[0.0], [0.0], [0.0]], u=[1.0, 2.0, 3.0], source=["a", "b", "a"])
    assert [x["scenario_ids"] for x in find_duplicates(v, threshold=0.5).groups] == [["s2", "s0"]]
    assert len(find_duplicates(v, threshold=0.5, per_source=False).groups[0]["scenario_ids"]) == 3
    with pytest.raises(ValueRangeError) as e:
        find_duplicates(v, threshold=-1)
    assert e.value.field == "threshold"


def test_hnsw_candidates_find_exact_groups_on_clear_duplicates(monkeypatch):
    from curator.views import duplicates
    from curator.views.similarity import EXACT_MAX, _build_ann

    rng = np.random.default_rng(1)
    base = rng.normal(size=(1500, 16)) * 3
    pts = np.concatenate([base, base[:300] + rng.normal(size=(300, 16)) * 1e-3])  # 300 planted pairs
    v = vectors(pts, u=list(rng.random(len(pts))))
    exact = find_duplicates(v, threshold=0.05)
    monkeypatch.setattr(duplicates, "EXACT_NEIGHBOURS", 100)
    monkeypatch.setattr("curator.views.similarity.EXACT_MAX", 0)
    ann = _build_ann(v.matrix)
    assert ann is not None and EXACT_MAX > 0
    approx = find_duplicates(v, threshold=0.05, ann=ann)
    # HNSW is approximate (and its parallel build is not deterministic): every group it finds is an
    # exact group with the exact distance, and it finds almost all of them - recall, not equality
    exact_by_ids = {tuple(g["scenario_ids"]): g for g in exact.groups}
    found = {tuple(g["scenario_ids"]): g for g in approx.groups}
    assert len(exact.groups) == 300 and set(found) <= set(exact_by_ids)
    assert len(found) >= 294, f"HNSW recall {len(found)}/300"
    for ids, g in found.items():
        assert g["max_distance"] == pytest.approx(exact_by_ids[ids]["max_distance"])
        assert g["representative"] == exact_by_ids[ids]["representative"]
