"""Reference models: fixed, written-down recipes trained until early stopping ends them, shipped
in the package (``curator/reference_models/<name>/model.pt`` + ``card.md``) and addressable as
``reference:<name>`` wherever a checkpoint path is accepted.

- ``pedestrian``: ETH/UCY zara1 leave-one-out training split + TrajNet's Stanford Drone scenes,
  early-stopped on ``zara1/val``; never trained on ``zara1/test``. 8 + 12 steps at 2.5 Hz, K = 20.
- ``driving``: the synthetic corpus at Argoverse 2 horizons (50 + 60 steps at 10 Hz), K = 6.

A recipe prepares its data (ingest or generate, idempotent), then trains resumably: killing the
process and running the same command again continues from ``last.pt``.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from storage.errors import DataError, NotFoundError
from storage.shards import MANIFEST_NAME

REFERENCE_PREFIX = "reference:"
REFERENCE_DIR = Path(__file__).resolve().parent / "reference_models"


@dataclass(frozen=True)
class Recipe:
    """Everything that defines one reference model (the card prints it)."""

    name: str
    head: str
    model: dict
    train: dict
    features: dict = field(default_factory=dict)
    loss: dict = field(default_factory=dict)
    description: str = ""


# Early stopping ends these runs: the rate halves after 3 epochs without a 1 mm gain in validation
# minFDE and training stops after 10; the epoch cap is a safety net only.
_TRAIN = {"epochs": 300, "batch_size": 32, "lr": 1e-3, "schedule": "plateau", "plateau_patience": 3,
          "patience": 10, "min_delta": 1e-3, "monitor": "minFDE", "seed": 0, "threads": 1}

RECIPES: dict[str, Recipe] = {
    "pedestrian": Recipe(
        name="pedestrian", head="evidential",
        model={"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
        train=dict(_TRAIN),
        description="ETH/UCY zara1 leave-one-out train + TrajNet Stanford Drone (8 scenes), val = zara1/val",
    ),
    "driving": Recipe(
        name="driving", head="evidential",
        # HiVT-32 with 2 temporal / 1 global layers (124K parameters): 2.4x the training
        # throughput of HiVT-64 at 50 + 60 steps, what lets it converge on one CPU core
        model={"embed_dim": 32, "num_modes": 6, "num_temporal_layers": 2, "num_global_layers": 1,
               "cv_prior": True, "cumulative": True},
        train={**_TRAIN, "batch_size": 16},
        features={"lane_radius": 30.0, "max_lane_vectors": 256},
        description="synthetic long-tail driving corpus at Argoverse 2 horizons (50 + 60 steps, 10 Hz)",
    ),
}

# synthetic corpus of the driving recipe: scenes for training, a separate seed for validation
DRIVING_CORPUS = {"train": {"scenarios": 1500, "seed": 11}, "val": {"scenarios": 200, "seed": 12},
                  "test": {"scenarios": 300, "seed": 13},
                  "synthetic": {"min_agents": 6, "max_agents": 12}}


TRAIN_STRIDE = 4


def is_reference(name: str | Path) -> bool:
    return str(name).startswith(REFERENCE_PREFIX)


def resolve_model(name: str | Path) -> Path:
    """A checkpoint path for ``reference:<name>`` (the shipped model), else ``name`` itself."""
    if not is_reference(name):
        return Path(name)
    key = str(name)[len(REFERENCE_PREFIX):]
    if key not in RECIPES:
        raise DataError(None, f"unknown reference model {key!r}; choose one of {', '.join(RECIPES)}", "model")
    path = REFERENCE_DIR / key / "model.pt"
    if not path.exists():
        raise NotFoundError(path, f"reference model {key!r} is not shipped in this checkout")
    return path


def _corpus_ready(path: Path) -> bool:
    return (path / MANIFEST_NAME).exists()


def prepare_pedestrian_data(shared: Path, work: Path) -> dict[str, list[Path]]:
    """Ingest zara1 train/val/test, Stanford Drone and PETS (an unseen scene type, for novelty)."""
    from curator.corpus import ingest_corpus

    sources = {"zara1-train": shared / "eth_ucy/zara1/train", "zara1-val": shared / "eth_ucy/zara1/val",
               "zara1-test": shared / "eth_ucy/zara1/test", "stanford": shared / "trajnet/train/stanford",
               "pets": shared / "trajnet/train/mot"}
    for key, src in sources.items():
        # training windows at stride 4 (neighbours at stride 1 share 19 of 20 frames: a quarter of
        # the cost per epoch for little information); evaluation sets keep the protocol's stride 1
        stride = TRAIN_STRIDE if key in ("zara1-train", "stanford") else 1
        if not _corpus_ready(work / key):
            ingest_corpus("eth-ucy", src, work / key, shard_size=2000, force=True, stride=stride)
    return {"train": [work / "zara1-train", work / "stanford"], "val": [work / "zara1-val"],
            "test": [work / "zara1-test"], "ood": [work / "pets"]}


def prepare_driving_data(work: Path) -> dict[str, list[Path]]:
    """Generate the driving recipe's train / val / test corpora (seeded, byte-reproducible)."""
    from curator.corpus import generate_corpus
    from storage.synthetic import SyntheticConfig

    cfg = SyntheticConfig(**DRIVING_CORPUS["synthetic"])
    out = {}
    for split in ("train", "val", "test"):
        spec = DRIVING_CORPUS[split]
        path = work / f"syn-{split}"
        if not _corpus_ready(path):
            generate_corpus(path, scenarios=spec["scenarios"], shards=max(1, spec["scenarios"] // 1000),
                            seed=spec["seed"], config=cfg, force=True)
        out[split] = [path]
    return out


def train_reference(name: str, out: Path, shared: Path | None = None,
                    on_epoch: Callable[[dict], None] | None = None, epochs: int | None = None):
    """Prepare the recipe's data under ``out/data`` and train (resuming) into ``out/run``."""
    from curator.train import TrainConfig, train
    from model.features import FeatureConfig
    from model.losses import LossConfig

    if name not in RECIPES:
        raise DataError(None, f"unknown reference model {name!r}; choose one of {', '.join(RECIPES)}", "name")
    recipe = RECIPES[name]
    out = Path(out)
    if name == "pedestrian":
        if shared is None or not shared.exists():
            raise NotFoundError(shared, "the pedestrian recipe needs ../shared/data (ETH/UCY, TrajNet)")
        data = prepare_pedestrian_data(shared, out / "data")
    else:
        data = prepare_driving_data(out / "data")
    train_cfg = TrainConfig(**{**recipe.train, **({"epochs": epochs} if epochs else {})})
    (out / "recipe.json").write_text(json.dumps({"recipe": recipe.__dict__, "data": {
        k: [str(p) for p in v] for k, v in data.items()}}, indent=2, default=str))
    return train(data["train"], out / "run", head=recipe.head, config=train_cfg, model_overrides=recipe.model,
                 loss_config=LossConfig(**recipe.loss), feature_config=FeatureConfig(**recipe.features),
                 val=data["val"], resume=True, progress=True, on_epoch=on_epoch)
