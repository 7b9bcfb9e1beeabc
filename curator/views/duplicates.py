"""Near-duplicate scenarios: groups of scenarios of one source whose vectors (:mod:`curator.views.vectors`)
lie within a latent distance ``threshold`` of the group's representative.

Groups are made greedily, like non-maximum suppression: scenarios in descending U (ties by id); each one
not yet grouped becomes a representative and takes every ungrouped scenario of its source within
``threshold`` of it. So a group is a ball of radius ``threshold`` around its representative (never a
chain of small steps that ends far from where it began, as single-linkage would give on a sliding
window), and deduplication keeps the representatives: the scenario a U ranking would pick first.

``threshold`` defaults to :data:`AUTO_FRACTION` of the median distance between random pairs of
scenarios of the run (a scale-free default; pass an absolute distance to override). The API groups
whitened vectors by default (:func:`curator.views.vectors.whiten`): on the ETH/UCY stride-1 pool the
stored latent space puts many unrelated slow scenes as close as overlapping windows, so grouping there
drops mostly non-duplicates (docs/results/duplicates.md)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from sklearn.neighbors import NearestNeighbors

from curator.views.vectors import Vectors
from storage.errors import ValueRangeError

AUTO_FRACTION = 0.2  # with whitened vectors: precision 0.94 on ETH/UCY overlaps (docs/results/duplicates.md)
AUTO_PAIRS = 20_000
EXACT_NEIGHBOURS = 100_000  # per source: exact radius search up to here (100k: ~3 min either way here), HNSW candidates above
ANN_CANDIDATES = 64  # neighbours asked of the HNSW index per scenario (then filtered by exact distance)


@dataclass
class DuplicateGroups:
    threshold: float
    auto: bool
    scenarios: int
    groups: list[dict] = field(default_factory=list)  # only groups of 2+ scenarios
    space: str = "whitened"  # the vectors' space (curator.views.vectors.SPACES)

    @property
    def duplicates(self) -> list[str]:
        """Every grouped scenario but the representatives: what deduplication drops."""
        return sorted(s for g in self.groups for s in g["scenario_ids"] if s != g["representative"])

    def summary(self) -> dict:
        grouped = sum(g["size"] for g in self.groups)
        return {"threshold": self.threshold, "auto_threshold": self.auto, "space": self.space,
                "scenarios": self.scenarios,
                "groups": len(self.groups), "grouped_scenarios": grouped, "duplicates": grouped - len(self.groups)}


def auto_threshold(mat: np.ndarray, seed: int = 0) -> float:
    """:data:`AUTO_FRACTION` x the median distance between random pairs of rows (seeded)."""
    n = len(mat)
    if n < 2:
        return 0.0
    rng = np.random.default_rng(seed)
    i, j = rng.integers(0, n, AUTO_PAIRS), rng.integers(0, n, AUTO_PAIRS)
    keep = i != j
    d = np.sqrt(((mat[i[keep]].astype(np.float64) - mat[j[keep]]) ** 2).sum(1))
    return float(AUTO_FRACTION * np.median(d)) if d.size else 0.0


def find_duplicates(vec: Vectors, threshold: float | None = None, per_source: bool = True,
                    only: Sequence[str] | None = None, ann=None) -> DuplicateGroups:
    """The near-duplicate groups among ``vec`` (scenario level), restricted to ``only`` when given.
    ``ann``: an HNSW index over ``vec.matrix`` (keys = row numbers, :mod:`curator.views.similarity`);
    sources with more than :data:`EXACT_NEIGHBOURS` scenarios take their neighbours from it (the
    :data:`ANN_CANDIDATES` nearest, kept when within the threshold) instead of an exact radius search."""
    if vec.level != "scenario":
        raise ValueRangeError("duplicates", "duplicate groups are made of scenario vectors", "level")
    if threshold is not None and (isinstance(threshold, bool) or not np.isfinite(threshold) or threshold <= 0):
        raise ValueRangeError("duplicates", f"threshold={threshold!r} must be a positive distance", "threshold")
    t, mat = vec.table, vec.matrix
    rows = np.arange(t.num_rows)
    if only is not None:
        wanted = set(only)
        rows = np.array([i for i, s in enumerate(t.column("scenario_id").to_pylist()) if s in wanted], np.int64)
    auto = threshold is None
    thr = auto_threshold(mat) if auto else float(threshold)
    out = DuplicateGroups(thr, auto, len(rows))
    if len(rows) < 2 or thr <= 0:
        return out
    sids = np.array(t.column("scenario_id").to_pylist(), dtype=object)
    u = t.column("u").to_numpy(zero_copy_only=False)
    src = np.array([s if s is not None else "" for s in t.column("source").to_pylist()], dtype=object)
    keys = src[rows] if per_source else np.full(len(rows), "", dtype=object)
    for key in sorted(set(keys)):
        part = rows[keys == key]
        nbrs = _neighbours(mat, part, thr, ann)
        out.groups += _greedy_groups(nbrs, sids[part], u[part], key if per_source else None)
    out.groups.sort(key=lambda g: (-g["size"], g["representative"]))
    for k, g in enumerate(out.groups):
        g["group"] = k
    return out


def _neighbours(mat: np.ndarray, part: np.ndarray, thr: float, ann) -> tuple[list, list]:
    """(distances, indices into ``part``) of every row of ``part`` within ``thr`` of each one."""
    x = mat[part].astype(np.float64)
    if ann is None or len(part) <= EXACT_NEIGHBOURS:
        return NearestNeighbors(radius=thr).fit(x).radius_neighbors(x, radius=thr, sort_results=True)
    local = np.full(len(mat), -1, np.int64)
    local[part] = np.arange(len(part))
    found = ann.search(np.ascontiguousarray(mat[part], dtype=np.float32), min(ANN_CANDIDATES, len(mat)))
    dists, idxs = [], []
    for i, keys in enumerate(np.asarray(found.keys, dtype=np.int64)):
        cand = local[keys[keys >= 0]]
        cand = np.unique(cand[cand >= 0])
        d = np.sqrt(((x[cand] - x[i]) ** 2).sum(1))
        keep = np.argsort(d[d <= thr], kind="stable")
        dists.append(d[d <= thr][keep])
        idxs.append(cand[d <= thr][keep])
    return dists, idxs


def _greedy_groups(nbrs_dist: tuple[list, list], sids: np.ndarray, u: np.ndarray, source: str | None) -> list[dict]:
    if len(sids) < 2:
        return []
    dist, nbrs = nbrs_dist
    order = np.lexsort((sids, -u))  # descending U, ties by scenario id
    taken = np.zeros(len(sids), bool)
    groups = []
    for i in order:
        if taken[i]:
            continue
        taken[i] = True
        members = [j for j in nbrs[i] if not taken[j]]
        if not members:
            continue
        taken[members] = True
        d = {int(j): float(x) for j, x in zip(nbrs[i], dist[i])}
        ids = [str(sids[i])] + sorted(str(sids[j]) for j in members)
        groups.append({"representative": str(sids[i]), "source": source, "size": len(ids), "scenario_ids": ids,
                       "max_distance": max(d[int(j)] for j in members)})
    return groups
