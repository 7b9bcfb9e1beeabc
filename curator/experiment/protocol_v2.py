"""Protocol v2's full runs (docs/protocol-v2.md): the data of each data set, prepared once, and the
configuration of each (data set, scenario), so that ``curator experiment run --protocol v2`` runs
exactly what the protocol wrote down.

- ``pedestrian``: pool = ETH/UCY zara1 leave-one-out ``train`` recordings + TrajNet Stanford Drone
  videos, windows at **stride 20** (8 + 12 = 20 frames: no two windows of a recording share a
  frame); validation = ``zara1/val`` at stride 20; test = ``zara1/test`` at stride 1 plus one
  held-out video per Stanford scene at stride 1 (never in the pool). The reference pedestrian
  recipe (HiVT-64, K = 20, evidential).
- ``driving``: the synthetic corpus of the reference driving recipe (AV2 horizons, HiVT-32), pool,
  validation and test generated with separate seeds (one scenario = one independent scene).

Both: seed split 30 % of the pool; budgets +10 / +25 / +50 %; 5 seeds; every strategy; Full from
scratch and from the Base; the reference recipes' plateau schedule and early stopping with the same
epoch cap for every row (driving: with longer plateau and early-stopping patience, protocol change 8).
"""

from __future__ import annotations

import os
from pathlib import Path

from storage.errors import DataError, NotFoundError
from storage.shards import MANIFEST_NAME

DATASETS = ("pedestrian", "driving")
WINDOW_STRIDE = 20  # pool, seed split and validation; the test keeps stride 1
# the shift scenario: the locations the seed split may come from (the pool and test hold all)
SHIFT_LOCATIONS = {"pedestrian": ["eth", "hotel", "zara", "univ", "bookstore", "coupa", "gates", "hyang"],
                   "driving": ["straight", "three_way"]}
STRATEGIES = ["random", "error", "uncertainty", "uncertainty-diverse", "novelty", "uncertainty-novelty"]
# the reference recipes (curator/reference.py): model, training and features of each data set
_RECIPE_TRAIN = {"epochs": 300, "lr": 1e-3, "schedule": "plateau", "plateau_patience": 2, "patience": 6,
                 "min_delta": 5e-3}
RECIPES = {
    "pedestrian": {"model": {"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
                   "features": {}, "batch_size": 32},
    "driving": {"model": {"embed_dim": 32, "num_modes": 6, "num_temporal_layers": 2, "num_global_layers": 1,
                          "cv_prior": True, "cumulative": True},
                "features": {"lane_radius": 30.0, "max_lane_vectors": 256}, "batch_size": 16,
                # protocol change 8: with the reference schedule (halve after 2 flat epochs, stop after
                # 6) trainings of 450-825 scenes stopped on the plateau before the driving model's
                # knee (validation minFDE ~4.5 -> ~3 m); rerun with these they cross it
                "train": {"plateau_patience": 8, "patience": 20}},
}


def _ready(path: Path) -> bool:
    return (path / MANIFEST_NAME).exists()


def _linked(files: list[Path], folder: Path) -> Path:
    """A folder of symbolic links to ``files`` (one ingest over several sources' recordings)."""
    folder.mkdir(parents=True, exist_ok=True)
    for f in files:
        link = folder / f.name
        if not link.exists():
            os.symlink(f.resolve(), link)
    return folder


def stanford_test_videos(stanford: Path) -> list[Path]:
    """One held-out video per Stanford scene: the one of median size (bytes; the lower median for an
    even count, ties by name), so the test video is neither a scene's 8-row fragment nor its
    biggest recording. A scene with one video keeps it in the pool (coupa: see the protocol's
    "Changes after writing")."""
    by_scene: dict[str, list[Path]] = {}
    for f in sorted(stanford.glob("*.txt")):
        by_scene.setdefault(f.stem.rsplit("_", 1)[0], []).append(f)
    held = []
    for videos in by_scene.values():
        if len(videos) > 1:
            by_size = sorted(videos, key=lambda p: (p.stat().st_size, p.name))
            held.append(by_size[(len(by_size) - 1) // 2])
    return held


def prepare_pedestrian(shared: Path, work: Path) -> dict[str, Path]:
    """Ingest the pool, validation and test corpora under ``work`` (once; later calls find them)."""
    from curator.corpus import ingest_corpus

    eth_ucy, stanford = shared / "eth_ucy" / "zara1", shared / "trajnet" / "train" / "stanford"
    for p in (eth_ucy, stanford):
        if not p.exists():
            raise NotFoundError(p, "protocol v2's pedestrian data set needs ../shared/data (ETH/UCY, TrajNet)")
    held_out = stanford_test_videos(stanford)
    pool_files = sorted((eth_ucy / "train").glob("*.txt")) + [f for f in sorted(stanford.glob("*.txt"))
                                                             if f not in held_out]
    sources = {"pool": (_linked(pool_files, work / "src" / "pool"), WINDOW_STRIDE),
               "val": (eth_ucy / "val", WINDOW_STRIDE),
               "test": (_linked(sorted((eth_ucy / "test").glob("*.txt")) + held_out, work / "src" / "test"), 1)}
    out = {}
    for name, (src, stride) in sources.items():
        out[name] = work / name
        if not _ready(out[name]):
            ingest_corpus("eth-ucy", src, out[name], shard_size=2000, force=True, stride=stride)
    return out


def prepare_driving(work: Path) -> dict[str, Path]:
    """The reference driving recipe's corpora (seeded generator: pool, validation, test)."""
    from curator.reference import prepare_driving_data

    d = prepare_driving_data(work)
    return {"pool": d["train"][0], "val": d["val"][0], "test": d["test"][0]}


def v2_config(dataset: str, scenario: str, data: dict[str, Path], seeds: int = 5, workers: int = 1) -> dict:
    """The ExperimentConfig fields of protocol v2 for ``dataset`` and ``scenario``."""
    if dataset not in DATASETS:
        raise DataError(None, f"unknown data set {dataset!r}; one of {', '.join(DATASETS)}", "dataset")
    recipe = RECIPES[dataset]
    return {"data": [str(data["pool"])], "val_data": [str(data["val"])], "test_data": [str(data["test"])],
            "seeds": seeds, "seed_fraction": 0.3, "budgets": [0.1, 0.25, 0.5], "scenario": scenario,
            "seed_locations": SHIFT_LOCATIONS[dataset] if scenario == "shift" else None,
            "strategies": list(STRATEGIES), "full": ["scratch", "base"], **_RECIPE_TRAIN, **recipe.get("train", {}),
            "batch_size": recipe["batch_size"], "model": dict(recipe["model"]), "features": dict(recipe["features"]),
            "shard_size": 1000, "workers": workers, "progress": True}


def prepare(dataset: str, work: Path, shared: Path | None) -> dict[str, Path]:
    if dataset == "pedestrian":
        if shared is None:
            raise NotFoundError(None, "the pedestrian data set needs --shared (../shared/data)")
        return prepare_pedestrian(Path(shared), Path(work))
    return prepare_driving(Path(work))


__all__ = ["DATASETS", "SHIFT_LOCATIONS", "WINDOW_STRIDE", "prepare", "stanford_test_videos", "v2_config"]
