"""2-D projections of a run's latent vectors (the embeddings view): PCA always; t-SNE (openTSNE) and
UMAP (umap-learn) when those packages are installed. A projection is computed once per score
snapshot and parameters (by the ``embedding`` job) and cached as Parquet beside the score files:
the point attributes of :mod:`curator.views.vectors` plus ``x``, ``y``."""

from __future__ import annotations

import importlib.util
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from curator.views.derived import derived_path, write_atomic
from curator.views.vectors import load_vectors
from storage.errors import EmptyInputError, NotFoundError, ValueRangeError
from storage.scores import ScoreStore, Snapshot

METHODS = ("pca", "tsne", "umap")
_PACKAGE = {"tsne": "openTSNE", "umap": "umap"}
META_KEY = b"curator.embedding"


def available_methods() -> list[str]:
    return [m for m in METHODS if m == "pca" or importlib.util.find_spec(_PACKAGE[m]) is not None]


def _check_method(method: str) -> None:
    if method not in METHODS:
        raise ValueRangeError("embedding", f"method {method!r} is not one of {', '.join(METHODS)}", "method")
    if method not in available_methods():
        raise ValueRangeError("embedding", f"method {method!r} needs the {_PACKAGE[method]} package, which is not "
                                           f"installed here (available: {', '.join(available_methods())})",
                              "method")


def project(x: np.ndarray, method: str = "pca", seed: int = 0) -> tuple[np.ndarray, dict]:
    """float64 [n, 2] coordinates of the rows of ``x`` and facts about the fit (PCA: explained variance)."""
    _check_method(method)
    n, d = x.shape
    if n == 0:
        return np.zeros((0, 2)), {}
    x = x.astype(np.float64)
    if n < 3 or method == "pca":
        from sklearn.decomposition import PCA

        k = min(2, n, d)
        pca = PCA(n_components=k, random_state=seed, svd_solver="full").fit(x)
        xy = np.zeros((n, 2))
        xy[:, :k] = pca.transform(x)
        return xy, {"explained_variance": [float(v) for v in pca.explained_variance_ratio_]}
    if method == "tsne":
        from openTSNE import TSNE

        perplexity = float(min(30.0, max(2.0, (n - 1) / 3.0)))
        emb = TSNE(n_components=2, perplexity=perplexity, random_state=seed, n_jobs=1, verbose=False).fit(x)
        return np.asarray(emb, dtype=np.float64), {"perplexity": perplexity}
    import umap  # noqa: PLC0415  (optional dependency)

    nn = int(min(15, n - 1))
    xy = umap.UMAP(n_components=2, n_neighbors=nn, random_state=seed, n_jobs=1).fit_transform(x)
    return np.asarray(xy, dtype=np.float64), {"n_neighbors": nn}


def _name(method: str, level: str, seed: int, max_points: int) -> str:
    return f"embedding-{level}-{method}-s{int(seed)}-n{int(max_points)}"


def embedding_path(scores_root: str | Path, snap: Snapshot, method: str, level: str, seed: int,
                   max_points: int) -> Path | None:
    return derived_path(scores_root, snap, _name(method, level, seed, max_points), "parquet")


def sample_rows(n: int, max_points: int, seed: int) -> np.ndarray:
    """Row indices to keep: all when ``n <= max_points``, else a seeded sample (in row order)."""
    if n <= max_points:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=max_points, replace=False))


def compute_embedding(store: ScoreStore, snap: Snapshot, scores_root: str | Path, method: str = "pca",
                      level: str = "scenario", seed: int = 0, max_points: int = 50_000,
                      shard_sources: Mapping[int, str] | None = None,
                      on_progress: Callable[[float, str], None] | None = None) -> dict:
    """Project the run's vectors and cache the points; ``{"path", "count", "total", ...}``. A cached
    projection of the same snapshot and parameters is reused."""
    _check_method(method)
    path = embedding_path(scores_root, snap, method, level, seed, max_points)
    if path is not None and path.exists():
        _, meta = read_embedding(path)
        return {**meta, "path": str(path), "cached": True}
    vec = load_vectors(store, snap, level, shard_sources=shard_sources)
    if len(vec) == 0:
        raise EmptyInputError(f"scoring run {snap.run_id}", "no scored agents with latent vectors to project")
    keep = sample_rows(len(vec), max_points, seed)
    if on_progress:
        on_progress(0.2, f"projecting {len(keep)} of {len(vec)} {level} vectors with {method}")
    xy, info = project(vec.matrix[keep], method, seed)
    table = vec.table.take(pa.array(keep)).append_column("x", pa.array(xy[:, 0])).append_column(
        "y", pa.array(xy[:, 1]))
    meta = {"run": snap.run_id, "method": method, "level": level, "seed": int(seed), "max_points": int(max_points),
            "count": int(len(keep)), "total": int(len(vec)), "snapshot": snap.digest, "dim": int(vec.matrix.shape[1]),
            **info}
    table = table.replace_schema_metadata({META_KEY: json.dumps(meta).encode()})
    if path is not None:
        write_atomic(path, lambda tmp: pq.write_table(table, tmp, compression="zstd"))
    return {**meta, "path": str(path) if path is not None else None, "cached": False}


def read_embedding(path: str | Path) -> tuple[pa.Table, dict[str, Any]]:
    """The cached points and their metadata; NotFoundError when the file is not there."""
    p = Path(path)
    if not p.exists():
        raise NotFoundError(p, "no such projection", "method")
    t = pq.read_table(p)
    meta = json.loads((t.schema.metadata or {}).get(META_KEY, b"{}"))
    return t, meta


def find_embedding(scores_root: str | Path, snap: Snapshot, method: str, level: str, seed: int,
                   max_points: int) -> tuple[pa.Table, dict] | None:
    """The cached projection for these parameters, or None when it has not been computed."""
    path = embedding_path(scores_root, snap, method, level, seed, max_points)
    if path is None or not path.exists():
        return None
    return read_embedding(path)
