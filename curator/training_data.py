"""Training data: features of every scenario, the seeded validation hold-out (or the parent's
validation scenes), size-bucketed batches. Used by :mod:`curator.train`."""

from __future__ import annotations

import hashlib
import sys
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import torch

from model.features import FeatureConfig, SceneFeatures, build_features
from storage.errors import DataError, EmptyInputError
from storage.shards import iter_corpus

if TYPE_CHECKING:
    from curator.train import TrainConfig

VAL_SOURCES = {"given": "the validation data given", "parent": "the parent checkpoint's validation scenes",
               "held out": "held out of the training data"}


def load_scene_features(data: Path | Iterable[Path], cfg: FeatureConfig, ids: set[str] | None = None,
                        progress: bool = False) -> list[SceneFeatures]:
    """Build features for every scenario of one or more corpora (optionally only ``ids``)."""
    paths = [data] if isinstance(data, (str, Path)) else list(data)
    out: list[SceneFeatures] = []
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(desc="features", unit="scn", file=sys.stderr, dynamic_ncols=True)
    for p in paths:
        for scn in iter_corpus(Path(p)):
            if ids is not None and scn.scenario_id not in ids:
                continue
            out.append(build_features(scn, cfg))
            if bar is not None:
                bar.update(1)
    if bar is not None:
        bar.close()
    return out


def split_train_val(items: list[SceneFeatures], fraction: float, seed: int) -> tuple[list, list]:
    """Seeded hold-out by scenario (a permutation of the sorted ids, so order of reading is irrelevant)."""
    order = sorted(range(len(items)), key=lambda i: items[i].scenario_id)
    rng = np.random.default_rng(seed)
    perm = [order[i] for i in rng.permutation(len(order))]
    n_val = max(1, int(round(fraction * len(items)))) if len(items) > 1 else 0
    val_idx = set(perm[:n_val])
    train = [items[i] for i in order if i not in val_idx]
    val = [items[i] for i in order if i in val_idx]
    return train, val


def data_hash(items: list[SceneFeatures]) -> str:
    h = hashlib.sha256()
    for sid in sorted(it.scenario_id for it in items):
        h.update(sid.encode() + b"\n")
    return h.hexdigest()


def training_items(items: list, checkpoint_meta: dict) -> list:
    """The scenes a model trained on: less a validation split held out of the same data (``val_ids``)
    and scenes without a supervised future, as ``_split_items`` leaves them out."""
    held_out = set(checkpoint_meta.get("val_ids") or ())
    return [it for it in items if it.scenario_id not in held_out and it.y_valid.any()]


def batches(items: list, batch_size: int, generator: torch.Generator | None = None,
            bucket_batches: int = 32, max_pairs: int = 65536) -> Iterable[list]:
    """Batches of ``items``; shuffled when a ``generator`` is given.

    Shuffled batches are size-bucketed: the model pads every scene of a batch to the batch's
    largest scene, so a random batch with one crowded scene (ETH/UCY has 13 agents at the median
    and 93 at most) costs as much as a batch of crowded scenes. Within random windows of
    ``bucket_batches`` batches, scenes are sorted by agent count before being cut into batches,
    and the batch order is shuffled again: training stays stochastic, padding mostly disappears.
    A batch is also cut early when scenes x (largest scene)^2 would pass ``max_pairs`` agent
    pairs, so a window of crowded scenes does not allocate gigabytes of edge features.
    """
    n = len(items)
    if generator is None:
        for i in range(0, n, batch_size):
            yield items[i : i + batch_size]
        return
    idx = torch.randperm(n, generator=generator).tolist()
    window = max(batch_size * bucket_batches, batch_size)
    chunks: list[list[int]] = []
    for w in range(0, n, window):
        part = sorted(idx[w : w + window], key=lambda j: (items[j].num_agents, j))
        cur: list[int] = []
        for j in part:
            n_max = items[j].num_agents  # sorted ascending: the newest scene is the largest
            if cur and (len(cur) == batch_size or (len(cur) + 1) * n_max * n_max > max_pairs):
                chunks.append(cur)
                cur = []
            cur.append(j)
        if cur:
            chunks.append(cur)
    for c in torch.randperm(len(chunks), generator=generator).tolist():
        yield [items[j] for j in chunks[c]]


def _source(data) -> Path | None:
    """The path an error about ``data`` names (one corpus), else None."""
    return data if isinstance(data, Path) else None


def _split_items(data, fcfg: FeatureConfig, cfg: "TrainConfig", subset: list[str] | None, val,
                 train_items: list[SceneFeatures] | None, val_items: list[SceneFeatures] | None,
                 progress: bool, parent_val_ids: list[str] | None = None
                 ) -> tuple[list[SceneFeatures], list[SceneFeatures], str]:
    """The training and validation scenes and where the validation set came from: given (``val``
    or ``val_items``), the parent checkpoint's (``parent_val_ids`` found in ``data``: a retrained
    model is validated on the scenes its parent was, so the two compare), or held out of ``data``."""
    ids = set(subset) if subset is not None else None
    source = "given"
    if train_items is None:
        want = ids | set(parent_val_ids) if ids is not None and parent_val_ids and val is None else ids
        items = load_scene_features(data, fcfg, want, progress=progress)
        if ids is not None:
            missing = ids - {it.scenario_id for it in items}
            if missing:
                raise DataError(_source(data),
                                f"{len(missing)} subset ids not found in the data, e.g. {sorted(missing)[:3]}")
        parent_val = set(parent_val_ids or ()) if val is None else set()
        if val is not None:
            train_items, val_items = items, load_scene_features(val, fcfg)
        elif parent_val and any(it.scenario_id in parent_val for it in items):
            val_items = [it for it in items if it.scenario_id in parent_val]
            train_items = [it for it in items if it.scenario_id not in parent_val]
            source = "parent"
        else:
            train_items, val_items = split_train_val(items, cfg.val_fraction, cfg.seed)
            source = "held out"
    elif val_items is None:
        train_items, val_items = split_train_val(train_items, cfg.val_fraction, cfg.seed)
        source = "held out"
    train_items = [it for it in train_items if it.y_valid.any()]
    if not train_items:
        raise EmptyInputError(_source(data), "no scenario with a supervised agent to train on")
    return train_items, val_items, source
