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

from curator.signal_report import fmt3
from model.checkpoint import REFERENCE_DIR, load_model, shipped_references
from storage.errors import DataError, NotFoundError
from storage.shards import MANIFEST_NAME, CorpusManifest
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
    # real-data recipes: the stride of the training windows (evaluation sets keep the protocol's 1)
    train_stride: int = 1

    def train_config(self, **overrides):
        """The recipe's :class:`curator.train.TrainConfig` (checked), with ``overrides`` applied."""
        from curator.train import TrainConfig

        return TrainConfig(**{**self.train, **overrides})


# Early stopping ends these runs: the rate halves after 2 epochs without a 5 mm gain in validation
# minFDE and training stops after 6 such epochs; the epoch cap is a safety net only.
_TRAIN = {"epochs": 300, "batch_size": 32, "lr": 1e-3, "schedule": "plateau", "plateau_patience": 2,
          "patience": 6, "min_delta": 5e-3, "monitor": "minFDE", "seed": 0, "threads": 1}

# Training windows at stride 1 (every window; 8,615 against 2,295 at stride 4): it won on validation
# (docs/results/u-ablation-training.md, 2026-12-24) and both pedestrian models ship from it (the
# Laplace baseline since 2026-12-24 16:15, so that ECE and U quality compare on the same windows).
PEDESTRIAN_TRAIN_STRIDE = 1
PEDESTRIAN_LAPLACE_TRAIN_STRIDE = 1

RECIPES: dict[str, Recipe] = {
    "pedestrian": Recipe(
        name="pedestrian", head="evidential",
        model={"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
        train=dict(_TRAIN),
        description="ETH/UCY zara1 leave-one-out train + TrajNet Stanford Drone (6 scenes, 31 videos), val = zara1/val",
        train_stride=PEDESTRIAN_TRAIN_STRIDE,
    ),
    # the same recipe with HiVT's Laplace head: the baseline the evidential calibration (ECE) and
    # U quality are compared with on the same data
    "pedestrian-laplace": Recipe(
        name="pedestrian-laplace", head="laplace",
        model={"embed_dim": 64, "num_modes": 20, "cv_prior": True, "cumulative": True},
        train=dict(_TRAIN),
        description="the pedestrian recipe with the Laplace head (calibration and U-quality baseline)",
        train_stride=PEDESTRIAN_LAPLACE_TRAIN_STRIDE,
    ),
    "driving": Recipe(
        name="driving", head="evidential",
        # HiVT-32 with 2 temporal / 1 global layers (124K parameters): 2.4x the training
        # throughput of HiVT-64 at 50 + 60 steps, what lets it converge on one CPU core
        model={"embed_dim": 32, "num_modes": 6, "num_temporal_layers": 2, "num_global_layers": 1,
               "cv_prior": True, "cumulative": True},
        # the reference schedule stopped it on a plateau (validation minFDE 2.53 after 53 epochs); with
        # protocol v2 change 8's patience the same 1,500 scenes reach ~1.5 (docs/protocol-v2.md)
        # novelty stays the mixture: k-NN on unit global features won the driving validation pair (unseen
        # map layouts) but missed the real AV2 scene, a shift the local features carry
        # (docs/results/novelty-ablation.md, 2026-12-25)
        train={**_TRAIN, "batch_size": 16, "plateau_patience": 8, "patience": 20},
        features={"lane_radius": 30.0, "max_lane_vectors": 256},
        description="synthetic long-tail driving corpus at Argoverse 2 horizons (50 + 60 steps, 10 Hz)",
    ),
}

# synthetic corpus of the driving recipe: scenes for training, a separate seed for validation
DRIVING_CORPUS = {"train": {"scenarios": 1500, "seed": 11}, "val": {"scenarios": 200, "seed": 12},
                  "test": {"scenarios": 300, "seed": 13},
                  "synthetic": {"min_agents": 6, "max_agents": 12}}


def ingest_stride(corpus: Path) -> int:
    """The window stride a corpus was ingested at (its manifest; 1 for generated corpora)."""
    return int(CorpusManifest.load(corpus).extra.get("ingest", {}).get("stride", 1))


def _corpus_ready(path: Path, stride: int | None = None) -> bool:
    """The corpus is there (and, with ``stride``, was ingested at that window stride: a work directory
    made by an older recipe is ingested again rather than trained on at the wrong stride)."""
    if not (path / MANIFEST_NAME).exists():
        return False
    return stride is None or ingest_stride(path) == stride


def prepare_pedestrian_data(shared: Path, work: Path, train_stride: int = PEDESTRIAN_TRAIN_STRIDE,
                            keep_training_sets: bool = False) -> dict[str, list[Path]]:
    """Ingest zara1 train/val/test, Stanford Drone and PETS (an unseen scene type, for novelty); the
    training recordings' windows at ``train_stride``, the evaluation sets' at 1. Training sets of
    another stride are ingested again, unless ``keep_training_sets`` (shipping a run: its windows
    are the ones it was trained on, whatever the recipe says now)."""
    from curator.corpus import ingest_corpus

    sources = {"zara1-train": shared / "eth_ucy/zara1/train", "zara1-val": shared / "eth_ucy/zara1/val",
               "zara1-test": shared / "eth_ucy/zara1/test", "stanford": shared / "trajnet/train/stanford",
               "pets": shared / "trajnet/train/mot"}
    for key, src in sources.items():
        training = key in ("zara1-train", "stanford")
        stride = train_stride if training else 1
        if not _corpus_ready(work / key, None if training and keep_training_sets else stride):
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


def prepare_data(name: str, out: Path, shared: Path | None, keep_training_sets: bool = False
                 ) -> dict[str, list[Path]]:
    """The recipe's corpora under ``out/data`` (made once; later calls only find them)."""
    if name.startswith("pedestrian"):
        if shared is None or not Path(shared).exists():
            raise NotFoundError(shared, "the pedestrian recipe needs ../shared/data (ETH/UCY, TrajNet)")
        return prepare_pedestrian_data(Path(shared), Path(out) / "data", RECIPES[name].train_stride,
                                       keep_training_sets)
    return prepare_driving_data(Path(out) / "data", Path(shared) if shared else None)


def run_dir(out: Path, seed: int | None = None) -> Path:
    """Where one seed of a recipe trains: ``run`` for the recipe's own seed, ``run-seed<N>`` otherwise."""
    return Path(out) / ("run" if seed is None or seed == _TRAIN["seed"] else f"run-seed{seed}")


def train_reference(name: str, out: Path, shared: Path | None = None,
                    on_epoch: Callable[[dict], None] | None = None, epochs: int | None = None,
                    seed: int | None = None):
    """Prepare the recipe's data under ``out/data`` and train (resuming) seed ``seed`` (default: the
    recipe's) into :func:`run_dir`."""
    from curator.train import train
    from model.features import FeatureConfig
    from model.losses import LossConfig

    if name not in RECIPES:
        raise DataError(None, f"unknown reference model {name!r}; choose one of {', '.join(RECIPES)}", "name")
    recipe = RECIPES[name]
    out = Path(out)
    data = prepare_data(name, out, shared)
    train_cfg = recipe.train_config(**({"epochs": epochs} if epochs else {}),
                                    **({"seed": seed} if seed is not None else {}))
    atomic_write_json(out / "recipe.json", json_safe({"recipe": recipe.__dict__, "data": data}))
    return train(data["train"], run_dir(out, seed), head=recipe.head, config=train_cfg, model_overrides=recipe.model,
                 loss_config=LossConfig(**recipe.loss), feature_config=FeatureConfig(**recipe.features),
                 val=data["val"], resume=True, progress=True, on_epoch=on_epoch)


@dataclass(frozen=True)
class SeedRun:
    """One finished training of a recipe in a work directory."""

    seed: int
    path: Path
    history: dict  # history.json: {"history": [...], "best": {...}}

    @property
    def val_minFDE(self) -> float:
        return float(self.history["best"].get("val_minFDE", float("inf")))


def _finished(path: Path, history: list[dict], train_cfg: dict) -> bool:
    """Early stopping or the epoch cap ended the run (an interrupted one resumes instead). A directory
    without ``last.pt`` holds a kept checkpoint only (nothing to resume): it counts as finished."""
    from curator.train import stopped_by

    if not history:
        return False
    return not (path / "last.pt").exists() or stopped_by(history, train_cfg["epochs"], train_cfg["patience"]) is not None


def seed_runs(out: Path) -> list[SeedRun]:
    """The finished runs (``run``, ``run-seed<N>``) under work directory ``out``, by seed; each is
    judged finished by its own training config (config.json)."""
    runs = []
    for path in sorted(Path(out).glob("run*")):
        if not ((path / "model.pt").exists() and (path / "history.json").exists()
                and (path / "config.json").exists()):
            continue
        history = json.loads((path / "history.json").read_text())
        train_cfg = json.loads((path / "config.json").read_text())["train_config"]
        if _finished(path, history["history"], train_cfg):
            runs.append(SeedRun(int(train_cfg["seed"]), path, history))
    return sorted(runs, key=lambda r: r.seed)


def pick_seed_run(runs: list[SeedRun], seed: int | None = None) -> SeedRun:
    """The run to ship: seed ``seed`` when given, else the lowest validation minFDE (ties: lower seed)."""
    if not runs:
        raise NotFoundError(None, "no finished training run (run/ or run-seed<N>/ whose early stopping or "
                                  "epoch cap ended it): train the recipe first")
    if seed is not None:
        chosen = [r for r in runs if r.seed == seed]
        if not chosen:
            raise NotFoundError(None, f"seed {seed} has no finished run (finished: "
                                      f"{', '.join(str(r.seed) for r in runs)})")
        return chosen[0]
    return min(runs, key=lambda r: (r.val_minFDE, r.seed))


def _stopped_by(history: list[dict], train_cfg: dict) -> str:
    """The card's line on what ended the training."""
    from curator.train import stopped_by

    reason = stopped_by(history, train_cfg["epochs"], train_cfg["patience"])
    if reason == "early stopping":
        return (f"early stopping ({train_cfg['patience']} epochs without a {train_cfg['min_delta']} gain; "
                f"best epoch {history[-1]['best_epoch']})")
    if reason == "epoch cap":
        return f"the epoch cap ({train_cfg['epochs']})"
    return "no epoch ran" if not history else "nothing yet (interrupted; it resumes)"


def ship_reference(name: str, out: Path, shared: Path | None = None, commit: str = "",
                   refit_novelty: bool = False, recalibrate: bool = False, seed: int | None = None) -> Path:
    """Evaluate a recipe's finished runs on its test (and new-source) data and ship one: the checkpoint
    into ``model/reference_models/<name>/`` with ``card.md``, ``metrics.json`` and the curve PNG.

    With several seeds (``run``, ``run-seed<N>``) the lowest validation minFDE ships (``seed``: that
    one); every finished seed is evaluated and reported. ``recalibrate`` fits the mode temperature
    again by the recipe's rule (then the novelty density)."""
    recipe_info = json.loads((Path(out) / "recipe.json").read_text())
    if shared is not None:  # the new-source sets may postdate the training run
        recipe_info["data"] = {k: [str(p) for p in v] for k, v in prepare_data(name, out, shared, keep_training_sets=True).items()}
    data = {k: [Path(p) for p in v] for k, v in recipe_info["data"].items()}
    runs = seed_runs(out)
    chosen = pick_seed_run(runs, seed)
    reports = {r.seed: _evaluate_run(name, r.path, data, Path(out), recalibrate, refit_novelty) for r in runs}
    report = reports[chosen.seed]
    target = REFERENCE_DIR / name
    target.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(chosen.path / "model.pt", target / "model.pt")
    _plot_curve(chosen.history["history"], target / "curve.png", name)
    report["constant_velocity"] = constant_velocity_metrics(data["test"][0])
    seeds = seed_summary(runs, reports, chosen.seed, picked_by="given" if seed is not None else "val_minFDE")
    lm = load_model(chosen.path / "model.pt")
    card = model_card(name, recipe_info, chosen.history, report, commit,
                      lm.meta.get("train_config") or RECIPES[name].train,
                      lm.meta.get("checkpoint_note", ""), lm.meta.get("loss_config") or {},
                      lm.model_config.mode_temperature, lm.meta.get("mode_calibration", "nll"), seeds)
    atomic_write_bytes(target / "card.md", card.encode())
    atomic_write_json(target / "metrics.json", json_safe({**_card_metrics(chosen.history, report), "seeds": seeds}))
    return target


def _evaluate_run(name: str, run: Path, data: dict[str, list[Path]], out: Path, recalibrate: bool,
                  refit_novelty: bool) -> dict:
    """Calibrate / fit the novelty density where the run lacks them, then evaluate it on the test set."""
    from curator.evaluate import evaluate
    from curator.train import calibrate_modes_into, fit_novelty_into, load_scene_features
    from curator.training_data import training_items

    lm = load_model(run / "model.pt")
    uncalibrated = (lm.head == "evidential" and (recalibrate or lm.model_config.mode_temperature is None)
                    and bool(data.get("val")))
    if uncalibrated:  # trained before (this rule of) mode calibration existed: fit it on its validation data
        rule = RECIPES[name].train_config().mode_calibration
        calibrate_modes_into(run / "model.pt", load_scene_features(data["val"], lm.feature_config), rule)
    if lm.novelty is None or uncalibrated or refit_novelty:  # (re)fit on the scenes it trained on, as training does
        items = training_items(load_scene_features(data["train"], lm.feature_config), lm.meta)
        fit_novelty_into(run / "model.pt", items, seed=0, estimator=RECIPES[name].train_config().novelty_estimator)
    return evaluate(data["test"][0], [run / "model.pt"], None, None, out / run.name.replace("run", "eval", 1),
                    batch_size=32, ood_data=data["ood"][0] if data.get("ood") else None, plots=False,
                    progress=True)


# the per-seed figures of the card's seed table: (label, where in an evaluation row)
SEED_FIGURES = (("minADE", ("minADE",)), ("minFDE", ("minFDE",)), ("ECE", ("ECE",)),
                ("u_top Spearman", ("u_quality", "u_top", "spearman_minADE")),
                ("u_top gap", ("u_quality", "u_top", "gap_closure_minADE")),
                ("u_agent_prob Spearman", ("u_quality", "u_agent_prob", "spearman_minADE")),
                ("u_agent_prob gap", ("u_quality", "u_agent_prob", "gap_closure_minADE")),
                ("new-source AUROC u_agent", ("new_source", "auroc", "u_agent")),
                ("new-source AUROC novelty", ("new_source", "auroc", "novelty")))


def lookup_figure(row: dict, keys: tuple[str, ...]) -> float | None:
    for k in keys:
        row = row.get(k) if isinstance(row, dict) else None
    return float(row) if isinstance(row, (int, float)) else None


def seed_summary(runs: list[SeedRun], reports: dict[int, dict], chosen: int, picked_by: str) -> dict:
    """Every seed's validation and test figures, their mean and sample sd, and which seed ships."""
    import numpy as np

    per_seed = []
    for r in runs:
        row = reports[r.seed]["rows"][0]
        per_seed.append({"seed": r.seed, "epochs": len(r.history["history"]), "best_epoch": r.history["best"]["epoch"],
                         "val_minFDE": r.val_minFDE,
                         "test": {label: lookup_figure(row, keys) for label, keys in SEED_FIGURES}})
    spread = {}
    for label, _ in SEED_FIGURES:
        vals = np.array([s["test"][label] for s in per_seed if s["test"][label] is not None], float)
        if len(vals):
            spread[label] = {"mean": float(vals.mean()), "sd": float(vals.std(ddof=1)) if len(vals) > 1 else None,
                             "min": float(vals.min()), "max": float(vals.max()), "n": int(len(vals))}
    return {"shipped_seed": chosen, "picked_by": picked_by, "runs": per_seed, "test_spread": spread}


def seeds_markdown(seeds: dict) -> list[str]:
    """The card's ``## Seeds`` section (empty for a single seed)."""
    if len(seeds["runs"]) < 2:
        return []
    rule = ("the lowest validation minFDE at the kept epoch (test figures take no part)"
            if seeds["picked_by"] == "val_minFDE" else "given (--seed)")
    labels = [label for label, _ in SEED_FIGURES]
    lines = ["", "## Seeds", "", f"{len(seeds['runs'])} finished seeds of the recipe; seed "
             f"{seeds['shipped_seed']} ships, chosen by {rule}. Test figures of every seed, then their mean "
             "+- sample sd [min, max]:", "",
             "| seed | epochs (kept) | val minFDE | " + " | ".join(labels) + " |",
             "|---" * (3 + len(labels)) + "|"]
    for s in seeds["runs"]:
        mark = " (shipped)" if s["seed"] == seeds["shipped_seed"] else ""
        cells = [fmt3(s["test"][label]) for label in labels]
        lines.append(f"| {s['seed']}{mark} | {s['epochs']} ({s['best_epoch']}) | {s['val_minFDE']:.3f} | "
                     + " | ".join(cells) + " |")
    agg = []
    for label in labels:
        d = seeds["test_spread"].get(label)
        agg.append("-" if d is None else f"{d['mean']:.3f} +- {fmt3(d['sd'])} [{d['min']:.3f}, {d['max']:.3f}]")
    lines.append("| mean +- sd | | | " + " | ".join(agg) + " |")
    return lines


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
    # minADE_RAUC* rank by the row's paper U; spearman / gap_closure by the signal curator ranks by
    return {"best": history["best"], "epochs_run": len(history["history"]),
            "test": {k: row.get(k) for k in keep}, "rauc_signal": row.get("uncertainty"),
            "ranking_signal": row.get("ranking_signal"), "u_quality": row.get("u_quality"),
            "new_source": row.get("new_source"), "test_data": report["data"], "ood_data": report.get("ood_data"),
            "constant_velocity_test": report.get("constant_velocity")}


def model_card(name: str, recipe_info: dict, history: dict, report: dict, commit: str, train_cfg: dict,
               checkpoint_note: str = "", loss_config: dict | None = None, temperature: float | None = None,
               mode_rule: str = "nll", seeds: dict | None = None) -> str:
    from curator.signal_report import quality_markdown

    recipe = RECIPES[name]
    hist, best = history["history"], history["best"]
    row = report["rows"][0]
    test = " / ".join(f"{k} {row[k]:.3f}" for k in ("minADE", "minFDE", "MR", "ECE"))
    val = " / ".join(f"{k} {best.get('val_' + k, float('nan')):.3f}" for k in ("minADE", "minFDE", "MR"))
    lines = [f"# Reference model `{name}` (`reference:{name}`)", "", recipe.description, "",
             f"- head: {recipe.head}; model: `{json.dumps(recipe.model)}`; features: `{json.dumps(recipe.features)}`",
             f"- training (as trained): `{json.dumps(_as_trained(recipe, train_cfg))}`"
             + _recipe_difference(recipe, train_cfg),
             *([f"- loss (as trained): `{json.dumps(loss_config)}`"] if loss_config else []),
             f"- data: " + "; ".join(f"{k}: {', '.join(Path(p).name for p in v)}"
                                     for k, v in recipe_info["data"].items())
             + (f" (training windows at stride {ingest_stride(Path(recipe_info['data']['train'][0]))}, "
                "evaluation sets at 1)" if name.startswith("pedestrian") else ""),
             f"- command: `curator reference train {name} --out runs/reference-{name}{_seed_flag(train_cfg)}` then "
             f"`curator reference ship {name} --out runs/reference-{name}`",
             f"- commit: {commit or 'n/a'}",
             f"- stopped by: {_stopped_by(hist, train_cfg)}; {len(hist)} epochs, best epoch {best['epoch']}",
             f"- validation (best epoch): {val}",
             *([f"- checkpoint: {checkpoint_note}"] if checkpoint_note else []),
             *([f"- mode probabilities: softmax(logit / T), T = {temperature:.3f} fitted on the validation data "
                f"by the '{mode_rule}' rule (model.mode_calibration)"] if temperature else []),
             f"- test ({Path(report['data']).name}, {row['agents']} agents): {test}",
             "- constant velocity on the same test agents: "
             + " / ".join(f"{k} {v:.3f}" for k, v in (report.get("constant_velocity") or {}).items()),
             f"- R-AUC minADE ranked by `{row.get('uncertainty', 'u_agent')}` {row['minADE_RAUC']:.3f} "
             f"(random {row['minADE_RAUC_random']:.3f}, oracle {row['minADE_RAUC_oracle']:.3f}); curator ranks "
             f"by `{row.get('ranking_signal', 'u_top')}` (its row in the table below)",
             "", "![validation curve](curve.png)"]
    lines += quality_markdown([row])
    lines += seeds_markdown(seeds) if seeds else []
    return "\n".join(lines) + "\n"


def _as_trained(recipe: Recipe, train_cfg: dict) -> dict:
    """The recipe's training fields with the values the checkpoint was trained with."""
    return {k: train_cfg.get(k, v) for k, v in recipe.train.items()}


def _recipe_difference(recipe: Recipe, train_cfg: dict) -> str:
    """Where the run's training config differs from the recipe (e.g. a benchmark's lower epoch cap)."""
    diff = [f"{k} {train_cfg[k]} (recipe {v})" for k, v in recipe.train.items()
            if k != "seed" and k in train_cfg and train_cfg[k] != v]
    return f"; differs from the recipe in {', '.join(diff)}" if diff else ""


def _seed_flag(train_cfg: dict) -> str:
    seed = train_cfg.get("seed", _TRAIN["seed"])
    return "" if seed == _TRAIN["seed"] else f" --seed {seed}"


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


def _shipped_metrics(name: str) -> dict:
    """The shipped model's card figures (``metrics.json``; empty when it is not shipped)."""
    path = REFERENCE_DIR / name / "metrics.json"
    return json.loads(path.read_text()) if path.exists() else {}


def shipped_seed(name: str) -> dict:
    """Which seed of its recipe the shipped model is, and how many finished seeds it was chosen from
    (its card's metrics.json; empty for a model shipped before seeds were recorded)."""
    seeds = _shipped_metrics(name).get("seeds")
    if not seeds:
        return {}
    return {"seed": seeds["shipped_seed"], "seeds_trained": len(seeds["runs"]), "picked_by": seeds["picked_by"]}


def shipped_test_figures(name: str) -> dict:
    """The shipped model's headline test figures (its card's metrics.json), for ``reference list``."""
    m = _shipped_metrics(name)
    test = m.get("test") or {}
    out = {k: test[k] for k in ("minADE", "minFDE", "ECE") if isinstance(test.get(k), (int, float))}
    if test.get("agents"):
        out["agents"] = test["agents"]
    if m.get("test_data"):
        out["data"] = Path(m["test_data"]).name
    return {"test": out} if out else {}


def shipped() -> list[str]:
    return shipped_references()
