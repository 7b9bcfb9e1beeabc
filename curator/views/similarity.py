"""Similar scenes: nearest neighbours of a scenario among a run's scenario vectors
(:mod:`curator.views.vectors`), by Euclidean distance.

Up to :data:`EXACT_MAX` scenarios the search is exact (numpy: one pass over the vectors per query, well
under 0.1 s there; building an index would cost a minute). Above it an HNSW index (usearch) per run, space and
score snapshot is built on first use and cached beside the score files (``ann-scenario-<space>-<digest>
.usearch``; the row attributes and vectors as Parquet either way). The index proposes candidates; their
distances are then computed exactly from the vectors, so every distance returned is the true one (only a
candidate could be missed). Without usearch the search is always exact."""

from __future__ import annotations

import os
import threading
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from curator.views.derived import derived_path, write_atomic
from curator.views.vectors import SPACES, Vectors, in_space, load_vectors
from storage.errors import EmptyInputError, NotFoundError, ValueRangeError
from storage.scores import ScoreStore, Snapshot

MAX_K = 1000
EXACT_MAX = 50_000  # scenarios searched exactly (brute force) rather than through an HNSW index
_CACHE: "OrderedDict[str, SceneIndex]" = OrderedDict()  # loaded indexes by cache path (a few per process)
_CACHE_SIZE = 4
_LOCK = threading.Lock()


def _usearch():
    try:
        from usearch.index import Index
    except ImportError:  # optional: exact search instead
        return None
    return Index


@dataclass
class SceneIndex:
    """A run's scenario vectors and (when usearch is installed) an HNSW index over them."""

    vectors: Vectors
    ann: object | None  # usearch.index.Index keyed by row number
    positions: dict[str, int]

    @property
    def kind(self) -> str:
        return "usearch" if self.ann is not None else "exact"

    def neighbours(self, scenario_id: str, k: int = 10) -> list[dict]:
        """The ``k`` nearest other scenarios: their attributes plus ``distance``, nearest first (ties by
        scenario id). NotFoundError naming ``scenario_id`` when the run has no such scenario."""
        if isinstance(k, bool) or not isinstance(k, int) or not 1 <= k <= MAX_K:
            raise ValueRangeError("similar", f"k={k!r} must be an integer in 1..{MAX_K}", "k")
        row = self.positions.get(scenario_id)
        if row is None:
            raise NotFoundError(f"scoring run {self.vectors.snapshot.run_id}",
                                f"scenario {scenario_id!r} has no latent vectors in this run", "scenario_id")
        mat = self.vectors.matrix
        n = len(mat)
        want = min(k + 1, n)
        if self.ann is not None:
            # a wider beam than k: candidates are re-ranked by exact distance below
            found = self.ann.search(mat[row], min(n, max(2 * want, want + 16)), exact=False)
            cand = np.asarray(found.keys, dtype=np.int64)
        else:
            cand = np.arange(n)
        cand = cand[cand != row]
        d = np.sqrt(((mat[cand].astype(np.float64) - mat[row].astype(np.float64)) ** 2).sum(1))
        ids = np.asarray(self.vectors.table.column("scenario_id").to_pylist(), dtype=object)[cand]
        order = np.lexsort((ids, d))[:k]
        out = self.vectors.table.take(pa.array(cand[order])).select(
            ["scenario_id", "shard_id", "source", "behaviour", "u", "novelty", "error"]).to_pylist()
        for r, dist in zip(out, d[order]):
            r["distance"] = float(dist)
        return out


def _build_ann(mat: np.ndarray):
    Index = _usearch()
    if Index is None or len(mat) <= EXACT_MAX:
        return None
    ix = Index(ndim=mat.shape[1], metric="l2sq", dtype="f32", connectivity=16, expansion_add=64,
               expansion_search=128)
    ix.add(np.arange(len(mat), dtype=np.int64), np.ascontiguousarray(mat, dtype=np.float32),
           threads=os.cpu_count() or 1)
    return ix


def scene_index(store: ScoreStore, snap: Snapshot, scores_root: str | Path,
                shard_sources: Mapping[int, str] | Callable[[], Mapping[int, str]] | None = None,
                space: str = "latent") -> SceneIndex:
    """The run's scenario index for this snapshot in ``space`` (latent: the vectors as stored; whitened:
    :func:`curator.views.vectors.whiten`): from the process cache, the cache files, or built (and saved)
    now. ``shard_sources`` (or a function giving it) fills sources the score files lack."""
    if space not in SPACES:
        raise ValueRangeError("similar", f"space {space!r} is not one of {', '.join(SPACES)}", "space")
    path = derived_path(scores_root, snap, f"ann-scenario-{space}", "usearch")
    key = str(path) if path is not None else f"{scores_root}|{snap.run_id}|{snap.digest}|{space}"
    with _LOCK:
        hit = _CACHE.get(key)
        if hit is not None:
            _CACHE.move_to_end(key)
            return hit
        idx = _load(path, snap) if path is not None else None
        if idx is None:
            idx = _build(store, snap, path, shard_sources, space)
        _CACHE[key] = idx
        while len(_CACHE) > _CACHE_SIZE:
            _CACHE.popitem(last=False)
        return idx


def _build(store: ScoreStore, snap: Snapshot, path: Path | None, shard_sources, space: str) -> SceneIndex:
    if callable(shard_sources):  # looked up only when an index is built
        shard_sources = shard_sources()
    vec = in_space(load_vectors(store, snap, "scenario", shard_sources=shard_sources), space)
    if len(vec) == 0:
        raise EmptyInputError(f"scoring run {snap.run_id}", "no scored agents with latent vectors")
    ann = _build_ann(vec.matrix)
    if path is not None:
        table = vec.table.append_column("latent", pa.FixedSizeListArray.from_arrays(
            pa.array(vec.matrix.ravel()), vec.matrix.shape[1]))
        write_atomic(path.with_suffix(".parquet"), lambda tmp: pq.write_table(table, tmp))
        if ann is not None:
            write_atomic(path, lambda tmp: ann.save(str(tmp)))
    return _index(vec, ann)


def _load(path: Path, snap: Snapshot) -> SceneIndex | None:
    rows = path.with_suffix(".parquet")
    if not rows.exists():
        return None
    t = pq.read_table(rows)
    Index = _usearch()
    wants_index = Index is not None and t.num_rows > EXACT_MAX
    if wants_index and not path.exists():
        return None
    col = t.column("latent").combine_chunks()
    mat = col.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(col), col.type.list_size)
    ann = Index.restore(str(path)) if wants_index else None
    return _index(Vectors("scenario", t.drop_columns(["latent"]), mat, snap), ann)


def _index(vec: Vectors, ann) -> SceneIndex:
    return SceneIndex(vec, ann, {s: i for i, s in enumerate(vec.table.column("scenario_id").to_pylist())})
