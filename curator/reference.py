"""Reference models: fixed, written-down recipes trained until early stopping ends them, shipped
in the package (``model/reference_models/<name>/model.pt`` + ``card.md``) and addressable as
``reference:<name>`` wherever a checkpoint path is accepted (``model.checkpoint.resolve_checkpoint``).

- ``pedestrian``: ETH/UCY zara1 leave-one-out training split + TrajNet's Stanford Drone scenes,
  early-stopped on ``zara1/val``; never trained on ``zara1/test``. 8 + 12 steps at 2.5 Hz, K = 20.
- ``driving``: the synthetic corpus at Argoverse 2 horizons (50 + 60 steps at 10 Hz), K = 6.

A recipe prepares its data (ingest or generate, idempotent), then trains resumably: killing the
process and running the same command again continues from ``last.pt``.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from model.checkpoint import REFERENCE_DIR, shipped_references
from storage.errors import DataError, NotFoundError
from storage.shards import MANIFEST_NAME
from storage.uri import atomic_write_bytes, atomic_write_json, json_safe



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


# Early stopping ends these runs: the rate halves after 2 epochs without a 5 mm gain in validation
# minFDE and training stops after 6 such epochs; the epoch cap is a safety net only.
_TRAIN = {"epochs": 300, "batch_size": 32, "lr": 1e-3, "schedule": "plateau", "plateau_patience": 2,
          "patience": 6, "min_delta": 5e-3, "monitor": "minFDE", "seed": 0, "threads": 1}

RECIPES: dict[str, Recipe] = {
    "pedestrian": Recipe(
        name="pedestrian", head="evidential",
        model={"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
        train=dict(_TRAIN),
        description="ETH/UCY zara1 leave-one-out train + TrajNet Stanford Drone (8 scenes), val = zara1/val",
    ),
    # the same recipe with HiVT's Laplace head: the baseline the evidential calibration (ECE) and
    # U quality are compared with on the same data
    "pedestrian-laplace": Recipe(
        name="pedestrian-laplace", head="laplace",
        model={"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
        train=dict(_TRAIN),
        description="the pedestrian recipe with the Laplace head (calibration and U-quality baseline)",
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


def prepare_driving_data(work: Path, shared: Path | None = None) -> dict[str, list[Path]]:
    """Generate the driving recipe's train / val / test corpora (seeded, byte-reproducible); with
    ``shared``, the real Argoverse 2 scenario becomes the new-source set."""
    from curator.corpus import generate_corpus, ingest_corpus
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
    av2 = shared / "argoverse2/motion_forecasting/val" if shared is not None else None
    if av2 is not None and av2.exists():
        if not _corpus_ready(work / "av2"):
            ingest_corpus("av2", av2, work / "av2", force=True)
        out["ood"] = [work / "av2"]
    return out


def prepare_data(name: str, out: Path, shared: Path | None) -> dict[str, list[Path]]:
    """The recipe's corpora under ``out/data`` (made once; later calls only find them)."""
    if name.startswith("pedestrian"):
        if shared is None or not Path(shared).exists():
            raise NotFoundError(shared, "the pedestrian recipe needs ../shared/data (ETH/UCY, TrajNet)")
        return prepare_pedestrian_data(Path(shared), Path(out) / "data")
    return prepare_driving_data(Path(out) / "data", Path(shared) if shared else None)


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
    data = prepare_data(name, out, shared)
    train_cfg = TrainConfig(**{**recipe.train, **({"epochs": epochs} if epochs else {})})
    atomic_write_json(out / "recipe.json", json_safe({"recipe": recipe.__dict__, "data": data}))
    return train(data["train"], out / "run", head=recipe.head, config=train_cfg, model_overrides=recipe.model,
                 loss_config=LossConfig(**recipe.loss), feature_config=FeatureConfig(**recipe.features),
                 val=data["val"], resume=True, progress=True, on_epoch=on_epoch)


def _stopped_by(history: list[dict], train_cfg: dict) -> str:
    if not history:
        return "no epoch ran"
    last, best = history[-1]["epoch"], history[-1]["best_epoch"]
    if last + 1 >= train_cfg["epochs"]:
        return f"the epoch cap ({train_cfg['epochs']})"
    return (f"early stopping ({train_cfg['patience']} epochs without a {train_cfg['min_delta']} gain; "
            f"best epoch {best})")


def ship_reference(name: str, out: Path, shared: Path | None = None, commit: str = "",
                   refit_novelty: bool = False, recalibrate: bool = False) -> Path:
    """Evaluate a finished recipe run on its test (and new-source) data and ship it: the checkpoint
    into ``model/reference_models/<name>/`` with ``card.md``, ``metrics.json`` and the curve PNG.
    ``recalibrate`` fits the mode temperature again by the recipe's rule (then the novelty density)."""
    from curator.evaluate import evaluate
    from curator.train import TrainConfig, calibrate_modes_into, fit_novelty_into, load_scene_features
    from model.checkpoint import load_model

    recipe_info = json.loads((Path(out) / "recipe.json").read_text())
    if shared is not None:  # the new-source sets may postdate the training run
        recipe_info["data"] = {k: [str(p) for p in v] for k, v in prepare_data(name, out, shared).items()}
    data = {k: [Path(p) for p in v] for k, v in recipe_info["data"].items()}
    run = Path(out) / "run"
    lm = load_model(run / "model.pt")
    uncalibrated = (lm.head == "evidential" and (recalibrate or lm.model_config.mode_temperature is None)
                    and bool(data.get("val")))
    if uncalibrated:  # trained before (this rule of) mode calibration existed: fit it on its validation data
        rule = TrainConfig(**RECIPES[name].train).mode_calibration
        calibrate_modes_into(run / "model.pt", load_scene_features(data["val"], lm.feature_config), rule)
    if lm.novelty is None or uncalibrated or refit_novelty:  # (re)fit on the same data: the latent pools with pi
        fit_novelty_into(run / "model.pt", load_scene_features(data["train"], lm.feature_config), seed=0)
    lm = load_model(run / "model.pt")
    report = evaluate(data["test"][0], [run / "model.pt"], None, None, Path(out) / "eval", batch_size=32,
                      ood_data=data["ood"][0] if data.get("ood") else None, plots=False, progress=True)
    target = REFERENCE_DIR / name
    target.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(run / "model.pt", target / "model.pt")
    history = json.loads((run / "history.json").read_text())
    _plot_curve(history["history"], target / "curve.png", name)
    report["constant_velocity"] = constant_velocity_metrics(data["test"][0])
    card = model_card(name, recipe_info, history, report, commit, lm.meta.get("train_config") or RECIPES[name].train,
                      lm.meta.get("checkpoint_note", ""), lm.meta.get("loss_config") or {},
                      lm.model_config.mode_temperature, lm.meta.get("mode_calibration", "nll"))
    atomic_write_bytes(target / "card.md", card.encode())
    atomic_write_json(target / "metrics.json", json_safe(_card_metrics(history, report)))
    return target


def constant_velocity_metrics(corpus: Path) -> dict[str, float]:
    """Deterministic constant velocity on the evaluation agents of ``corpus`` (the floor to beat)."""
    import numpy as np

    from curator.evaluate import evaluable_mask
    from model.baselines import constant_velocity
    from model.metrics import agent_metrics
    from storage.shards import iter_corpus

    ade, fde = [], []
    for scn in iter_corpus(Path(corpus)):
        m = evaluable_mask(scn)
        if not m.any():
            continue
        obs = scn.num_observed
        pred = constant_velocity(scn)[m]
        am = agent_metrics(pred, scn.positions[m, obs:], scn.valid[m, obs:], np.ones((int(m.sum()), 1)))
        ade.append(am["minADE"])
        fde.append(am["minFDE"])
    return {"minADE": float(np.concatenate(ade).mean()), "minFDE": float(np.concatenate(fde).mean())}


def _card_metrics(history: dict, report: dict) -> dict:
    row = report["rows"][0]
    keep = ("minADE", "minFDE", "wADE", "wFDE", "MR", "ECE", "minADE_RAUC", "minADE_RAUC_random",
            "minADE_RAUC_oracle", "spearman_minADE", "gap_closure_minADE", "agents")
    return {"best": history["best"], "epochs_run": len(history["history"]),
            "test": {k: row.get(k) for k in keep}, "u_quality": row.get("u_quality"),
            "new_source": row.get("new_source"), "test_data": report["data"], "ood_data": report.get("ood_data"),
            "constant_velocity_test": report.get("constant_velocity")}


def model_card(name: str, recipe_info: dict, history: dict, report: dict, commit: str, train_cfg: dict,
               checkpoint_note: str = "", loss_config: dict | None = None, temperature: float | None = None,
               mode_rule: str = "nll") -> str:
    from curator.signal_report import quality_markdown

    recipe = RECIPES[name]
    hist, best = history["history"], history["best"]
    row = report["rows"][0]
    test = " / ".join(f"{k} {row[k]:.3f}" for k in ("minADE", "minFDE", "MR", "ECE"))
    val = " / ".join(f"{k} {best.get('val_' + k, float('nan')):.3f}" for k in ("minADE", "minFDE", "MR"))
    lines = [f"# Reference model `{name}` (`reference:{name}`)", "", recipe.description, "",
             f"- head: {recipe.head}; model: `{json.dumps(recipe.model)}`; features: `{json.dumps(recipe.features)}`",
             f"- training: `{json.dumps(recipe.train)}`",
             *([f"- loss (as trained): `{json.dumps(loss_config)}`"] if loss_config else []),
             f"- data: " + "; ".join(f"{k}: {', '.join(Path(p).name for p in v)}"
                                     for k, v in recipe_info["data"].items()),
             f"- command: `curator reference train {name} --out runs/reference-{name}` then "
             f"`curator reference ship {name} --out runs/reference-{name}`",
             f"- commit: {commit or 'n/a'}",
             f"- stopped by: {_stopped_by(hist, train_cfg)}; {len(hist)} epochs, best epoch {best['epoch']}",
             f"- validation (best epoch): {val}",
             *([f"- checkpoint: {checkpoint_note}"] if checkpoint_note else []),
             *([f"- mode probabilities: softmax(logit / T), T = {temperature:.3f} fitted on the validation data "
                f"by the '{mode_rule}' rule (model.mode_calibration)"] if temperature else []),
             f"- test ({report['data']}, {row['agents']} agents): {test}",
             "- constant velocity on the same test agents: "
             + " / ".join(f"{k} {v:.3f}" for k, v in (report.get("constant_velocity") or {}).items()),
             f"- R-AUC minADE {row['minADE_RAUC']:.3f} (random {row['minADE_RAUC_random']:.3f}, "
             f"oracle {row['minADE_RAUC_oracle']:.3f})",
             "", "![validation curve](curve.png)"]
    lines += quality_markdown([row])
    return "\n".join(lines) + "\n"


def _plot_curve(history: list[dict], path: Path, name: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(ep, [h.get("val_minFDE") for h in history], label="val minFDE")
    ax[0].plot(ep, [h.get("val_minADE") for h in history], label="val minADE")
    ax[0].set_xlabel("epoch")
    ax[0].set_ylabel("m")
    ax[0].legend()
    ax[1].semilogy(ep, [h["lr"] for h in history])
    ax[1].set_xlabel("epoch")
    ax[1].set_ylabel("learning rate")
    fig.suptitle(f"reference:{name}")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def shipped() -> list[str]:
    return shipped_references()
