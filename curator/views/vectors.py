"""A scoring run's latent vectors at agent or scenario level, with the attributes views colour by.

Scenario level: one vector per scenario, the mean of its scored agents' latent vectors (a scene's
content, not one agent's; overlapping windows of one scene share most agents, so their means are
close). Its attributes: ``u`` and ``error`` (minADE) the max over those agents, ``novelty`` the max,
``behaviour`` that of the agent with the highest U (ties: the smaller track id)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from storage.scores import ScoreStore, Snapshot
from storage.scores.vectors import agent_vectors

LEVELS = ("scenario", "agent")
ATTRIBUTES = ("scenario_id", "track_id", "shard_id", "source", "behaviour", "u", "novelty", "error")


@dataclass
class Vectors:
    """``table`` (one row per point: :data:`ATTRIBUTES`) and ``matrix`` (float32 [rows, D]) in the same order."""

    level: str
    table: pa.Table
    matrix: np.ndarray
    snapshot: Snapshot

    def __len__(self) -> int:
        return self.table.num_rows


def _matrix(col: pa.ChunkedArray) -> np.ndarray:
    col = col.combine_chunks()
    # DuckDB hands fixed-size lists back as variable lists; score files hold one size per run
    dim = col.type.list_size if pa.types.is_fixed_size_list(col.type) else int(pc.list_value_length(col)[0].as_py())
    return col.flatten().to_numpy(zero_copy_only=False).astype(np.float32, copy=False).reshape(len(col), dim)


def load_vectors(store: ScoreStore, snap: Snapshot, level: str = "scenario", filters=None, meta=None,
                 shard_sources: Mapping[int, str] | None = None) -> Vectors:
    """The run's vectors at ``level`` (agent rows passing ``filters``, default: scored agents).
    ``shard_sources`` fills ``source`` where the score files have none (from the catalogue's shards)."""
    if level not in LEVELS:
        raise ValueError(f"level must be one of {LEVELS}")
    t = agent_vectors(store, snap, filters, meta)
    mat = _matrix(t.column("latent")) if t.num_rows else np.zeros((0, 1), np.float32)
    source = t.column("source").to_pylist()
    if shard_sources:
        source = [s if s is not None else shard_sources.get(int(h)) for s, h in
                  zip(source, t.column("shard_id").to_pylist())]
    attrs = {"scenario_id": t.column("scenario_id"), "track_id": t.column("track_id"),
             "shard_id": t.column("shard_id"), "source": pa.array(source, pa.string()),
             "behaviour": t.column("behaviour"), "u": t.column("u_agent"), "novelty": t.column("novelty"),
             "error": t.column("minADE")}
    if level == "agent":
        return Vectors(level, pa.table(attrs), mat, snap)
    return _by_scenario(pa.table(attrs), mat, snap)


def _by_scenario(t: pa.Table, mat: np.ndarray, snap: Snapshot) -> Vectors:
    """Agent rows (sorted by scenario id) -> one row per scenario (see the module docstring)."""
    n = t.num_rows
    if n == 0:
        empty = t.slice(0, 0).set_column(1, "track_id", pa.array([], pa.string()))
        return Vectors("scenario", empty, mat[:0], snap)
    sid = t.column("scenario_id").to_numpy(zero_copy_only=False)
    starts = np.flatnonzero(np.r_[True, sid[1:] != sid[:-1]])
    counts = np.diff(np.r_[starts, n])
    means = (np.add.reduceat(mat.astype(np.float64), starts, axis=0) / counts[:, None]).astype(np.float32)
    u = t.column("u").to_numpy(zero_copy_only=False).astype(np.float64)
    # the representative agent: highest U in its scenario (rows are in track order: argmax keeps the first)
    rep = np.array([s + int(np.argmax(u[s:s + c])) for s, c in zip(starts, counts)], dtype=np.int64)

    def group_max(name: str) -> pa.Array:
        v = t.column(name).to_numpy(zero_copy_only=False).astype(np.float64)  # nulls -> NaN
        v = np.where(np.isnan(v), -np.inf, v)
        m = np.maximum.reduceat(v, starts)
        return pa.array(np.where(np.isinf(m), np.nan, m), pa.float64(), from_pandas=True)

    out = pa.table({
        "scenario_id": pc.take(t.column("scenario_id"), pa.array(starts)),
        "track_id": pa.nulls(len(starts), pa.string()),
        "shard_id": pc.take(t.column("shard_id"), pa.array(starts)),
        "source": pc.take(t.column("source"), pa.array(starts)),
        "behaviour": pc.take(t.column("behaviour"), pa.array(rep)),
        "u": pa.array(np.maximum.reduceat(u, starts)),
        "novelty": group_max("novelty"),
        "error": group_max("error"),
    })
    return Vectors("scenario", out, means, snap)


SPACES = ("latent", "whitened")
WHITEN_DIMS = 32


def whiten(mat: np.ndarray, dims: int = WHITEN_DIMS) -> np.ndarray:
    """The rows of ``mat`` in PCA-whitened coordinates (the top ``dims`` principal axes, each scaled to
    unit variance over these rows): Euclidean distance there is the Mahalanobis distance of the
    vectors' own covariance, so no dominant direction (overall speed, say) swamps the fine ones.
    Deterministic (SVD; each axis' sign fixed by its largest loading)."""
    n, d = mat.shape
    k = max(1, min(dims, d, n - 1))
    if n < 2:
        return np.zeros((n, k), np.float32)
    x = mat.astype(np.float64) - mat.mean(0, dtype=np.float64)
    _, s, vt = np.linalg.svd(x, full_matrices=False)
    vt = vt[:k] * np.sign(vt[:k][np.arange(k), np.abs(vt[:k]).argmax(1)])[:, None]
    scale = s[:k] / np.sqrt(n - 1)
    return (x @ vt.T / np.where(scale > 1e-12, scale, 1.0)).astype(np.float32)


def in_space(vec: "Vectors", space: str) -> "Vectors":
    """``vec`` with its matrix in ``space``: latent (as stored) or whitened (:func:`whiten`)."""
    if space not in SPACES:
        raise ValueError(f"space must be one of {SPACES}")
    if space == "latent":
        return vec
    return Vectors(vec.level, vec.table, whiten(vec.matrix), vec.snapshot)
