"""Training: AdamW with HiVT's weight-decay groups, cosine schedule, early stopping, checkpoints,
resume, warm start from another checkpoint, subsets by scenario id. Ensembles and several processes:
:mod:`curator.train_distributed` (its entry points are re-exported here); the data (features,
validation split, batches): :mod:`curator.training_data`.

A run directory holds ``model.pt`` (best weights + full config + history; what everything else
loads), ``last.pt`` (weights + optimizer/scheduler/RNG state, for ``--resume``), ``config.json``
and ``history.json`` (human-readable; with what ended the training, :func:`stopped_by`).
"""

from __future__ import annotations

import math
import random
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from model.augment import mirror_draw, mirror_scenes
from model.checkpoint import attach_novelty, load_model, read_checkpoint, save_checkpoint, set_mode_temperature
from model.decoder import HEADS
from model.device import (autocast, cpu_has_native_bf16, encode_decode, float32, flushed_denormals, model_device,
                          resolve_device)
from model.features import Batch, FeatureConfig, SceneFeatures, collate
from model.hivt import HiVT, ModelConfig
from model.losses import LossConfig, TrajectoryLoss
from model.metrics import agent_metrics
from model.mode_calibration import RULES as MODE_CALIBRATION_RULES
from model.mode_calibration import fit_model_temperature
from model.novelty import ESTIMATORS as NOVELTY_ESTIMATORS, fit_model_novelty
from storage.errors import DataError
from storage.shards import atomic_write_json

# re-exported: callers import these from here
from curator.training_data import (VAL_SOURCES, _split_items, batches, data_hash,  # noqa: F401
                                   load_scene_features, split_train_val)
from curator.train_distributed import (_all_reduce_mean, _dist_rank_world, _free_port,  # noqa: F401
                                        _result_from_run_dir, init_from_launcher_env, train_distributed,
                                        train_ensemble)


@dataclass
class TrainConfig:
    epochs: int = 64
    batch_size: int = 32
    lr: float = 5e-4
    weight_decay: float = 1e-4
    patience: int = 10  # early stopping: epochs without improvement ...
    min_delta: float = 1e-3  # ... of at least this much in the monitored metric
    monitor: str = "minFDE"  # validation metric (lower is better)
    grad_clip: float = 10.0  # safety net for the evidential losses; HiVT itself does not clip (0 = off)
    # "cosine" (HiVT: over `epochs`), "constant", or "plateau": halve the rate after
    # `plateau_patience` epochs without improvement, so that early stopping (not the epoch cap)
    # ends a long training once the rate has decayed and validation stops improving.
    schedule: str = "cosine"
    plateau_patience: int = 3
    seed: int = 0
    val_fraction: float = 0.1
    threads: int | None = None  # torch intra-op threads; None leaves torch's setting
    eval_batch_size: int = 64
    novelty: bool = True  # fit the latent density (model.novelty) on the training set into model.pt
    novelty_estimator: str = "gmm"  # model.novelty.ESTIMATORS (docs/results/novelty-ablation.md)
    calibrate_modes: bool = True  # evidential: fit the mode-probability temperature on validation data
    # its rule (model.mode_calibration.RULES): "nll", or "ece"; on held-out validation recordings the two tie
    # (docs/results/u-quality.md), so the proper scoring rule stays the default
    mode_calibration: str = "nll"
    device: str = "cpu"  # cpu, cuda, cuda:N or auto (model.device.resolve_device)
    mixed_precision: bool = False  # bf16 autocast of the forward, CUDA or CPU (losses stay float32)
    mirror: float = 0.0  # probability that a training scene is seen as its mirror image (model.augment)

    def __post_init__(self) -> None:  # before hours of training, not at the fit after them
        if self.novelty_estimator not in NOVELTY_ESTIMATORS:
            raise ValueError(f"novelty_estimator {self.novelty_estimator!r}: known {', '.join(NOVELTY_ESTIMATORS)}")

    def to_dict(self) -> dict:
        return asdict(self)


@dataclass
class TrainResult:
    run_dir: Path
    model_path: Path
    history: list[dict]
    best: dict
    num_train: int
    num_val: int
    parameters: int
    members: list[Path] = field(default_factory=list)
    stopped_by: str | None = None  # see stopped_by()


# settings a resumed run may change: the cap and the stopping rule, runtime, the steps after training
RESUMABLE_CHANGES = frozenset({"epochs", "patience", "min_delta", "plateau_patience", "threads", "eval_batch_size",
                               "novelty", "calibrate_modes", "mode_calibration", "device", "mixed_precision"})


def _changed(saved: dict, now: dict, allowed: frozenset | set = frozenset()) -> list[str]:
    """``"key: saved -> now"`` for the keys both hold that differ (keys one side lacks predate it)."""
    return [f"{k}: {saved[k]!r} -> {now[k]!r}" for k in sorted(saved.keys() & now.keys())
            if k not in allowed and saved[k] != now[k]]


def stopped_by(history: list[dict], epochs: int, patience: int) -> str | None:
    """What ended a training whose epochs are ``history`` (history.json's rows) under cap ``epochs``:
    ``"early stopping"`` (``patience`` epochs without a gain; it wins when both hold), ``"epoch cap"``,
    or None (neither: still running or interrupted; it resumes)."""
    if not history:
        return None
    last = history[-1]
    if last.get("epochs_since_gain", last["epoch"] - last.get("best_epoch", last["epoch"])) >= patience:
        return "early stopping"
    return "epoch cap" if len(history) >= epochs else None


# ---------------------------------------------------------------------------------------------
# optimisation
# ---------------------------------------------------------------------------------------------
def param_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """HiVT's grouping: decay Linear/attention/conv weights; no decay on biases, norms, embeddings
    and free tokens (nn.Parameters owned directly by a module, e.g. BOS/CLS/padding tokens)."""
    decay, no_decay = [], []
    whitelist = (nn.Linear, nn.MultiheadAttention, nn.Conv1d, nn.GRU, nn.LSTM)
    for mod in model.modules():
        for name, p in mod.named_parameters(recurse=False):
            if not p.requires_grad:
                continue
            if "bias" in name:
                no_decay.append(p)
            elif isinstance(mod, whitelist) and "weight" in name:
                decay.append(p)
            else:
                no_decay.append(p)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)


@torch.no_grad()
def evaluate_features(model: HiVT, items: list[SceneFeatures], batch_size: int = 64,
                      scored_only: bool = True) -> dict[str, float]:
    """minADE/minFDE/MR/wADE of the scored agents (or all agents with a full future)."""
    model.eval()
    acc: dict[str, list[np.ndarray]] = {}
    by_size = sorted(items, key=lambda it: it.num_agents)  # less padding; the means do not depend on order
    for chunk in batches(by_size, batch_size):
        b = collate(chunk)
        out = encode_decode(model, b)[2]
        mask = b.y_valid.all(-1) & (b.scored if scored_only else torch.ones_like(b.scored))
        if not mask.any():
            continue
        m = agent_metrics(out.loc[mask], b.y[mask], b.y_valid[mask], out.pi[mask])
        for k in ("minADE", "minFDE", "wADE", "wFDE", "miss"):
            acc.setdefault(k, []).append(m[k])
    if not acc:
        return {}
    res = {k: float(np.concatenate(v).mean()) for k, v in acc.items()}
    res["MR"] = res.pop("miss")
    res["agents"] = int(sum(len(v) for v in acc["minADE"]))
    return res


# ---------------------------------------------------------------------------------------------
# the training loop
# ---------------------------------------------------------------------------------------------
def _rng_state() -> dict:
    return {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}


def _set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    np.random.set_state(s["numpy"])
    random.setstate(s["python"])


def _build_model(head: str, horizon: tuple[int, int], init: Path | None, init_payload: dict | None,
                 model_overrides: dict | None) -> tuple[ModelConfig, HiVT]:
    """A fresh model for ``horizon`` (observed, future steps), or the warm start ``init``'s weights."""
    if init_payload:
        mcfg = ModelConfig.from_dict(init_payload["model_config"])
        if (mcfg.num_observed, mcfg.num_future) != horizon:
            raise DataError(init, f"checkpoint horizon {mcfg.num_observed}+{mcfg.num_future} does not match the data "
                                  f"({horizon[0]}+{horizon[1]})")
        if mcfg.head != head:
            raise DataError(init, f"checkpoint head {mcfg.head!r} differs from --head {head!r}")
    else:
        mcfg = ModelConfig(head=head, num_observed=horizon[0], num_future=horizon[1], **(model_overrides or {}))
    model = HiVT(mcfg)
    if init_payload:
        model.load_state_dict(init_payload["state_dict"])
    return mcfg, model


def make_optimizer(params, lr: float, weight_decay: float = 0.0) -> torch.optim.AdamW:
    """AdamW, fused into one kernel per parameter where the parameters' device has one. The
    per-parameter loop of the default CPU implementation (~10 small ops per tensor, 199 tensors in
    HiVT-32) cost 12-13 ms per step, ~4 % of a driving-sized step; fused: ~3 ms. Same update rule."""
    params = list(params)
    tensors = [p for g in params for p in (g["params"] if isinstance(g, dict) else [g])]
    fused = bool(tensors) and all(p.device.type in ("cpu", "cuda") and p.is_floating_point() for p in tensors)
    return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=fused or None)


def _make_optimizer(model: nn.Module, cfg: TrainConfig):
    """AdamW over HiVT's weight-decay groups and the schedule ``cfg.schedule`` names."""
    opt = make_optimizer(param_groups(model, cfg.weight_decay), lr=cfg.lr)
    if cfg.schedule == "cosine":
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.epochs, 1), eta_min=0.0)
    elif cfg.schedule == "constant":
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda _: 1.0)
    elif cfg.schedule == "plateau":
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(opt, mode="min", factor=0.5,
                                                           patience=cfg.plateau_patience, threshold=cfg.min_delta,
                                                           threshold_mode="abs")
    else:
        raise DataError(None, f"unknown schedule {cfg.schedule!r} (cosine, constant or plateau)", "schedule")
    return opt, sched


class _TrainingRun:
    """The state of one training: model, optimiser, schedule, batch generator, history, early stopping."""

    def __init__(self, cfg: TrainConfig, head: str, out: Path, model: HiVT, mcfg: ModelConfig,
                 fcfg: FeatureConfig, loss_config: LossConfig | None, train_items: list[SceneFeatures],
                 val_items: list[SceneFeatures], sources: list[str], lineage: dict):
        self.cfg, self.head, self.out = cfg, head, out
        self.device = model_device(model)
        self.model, self.mcfg, self.fcfg = model, mcfg, fcfg
        self.train_items, self.val_items = train_items, val_items
        # Distributed data parallel when this process is one rank of a process group (train_distributed):
        # every rank draws the same batches (same generator seed) and trains on its slice of each; DDP
        # averages the gradients, so all ranks hold the same weights and rank 0 alone writes files.
        self.rank, self.world = _dist_rank_world()
        # find_unused_parameters: some embeddings (e.g. agent types absent from a batch) get no gradient
        self.forward = (nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
                        if self.world > 1 else model)
        self.writer = self.rank == 0
        self.loss_fn = TrajectoryLoss(head, loss_config or LossConfig())
        self.opt, self.sched = _make_optimizer(model, cfg)
        self.history: list[dict] = []
        self.best = {"epoch": -1, cfg.monitor: math.inf}
        self.patience_ref = math.inf  # the score of the last min_delta gain (what patience counts from)
        self.bad_epochs = 0
        self.start_epoch = 0
        self.on_batch: Callable[[int, int], None] | None = None
        self.batches_done = 0
        self.gen = torch.Generator().manual_seed(cfg.seed)
        self.last_path, self.model_path = out / "last.pt", out / "model.pt"
        self.meta_base = {"train_config": cfg.to_dict(), "loss_config": asdict(self.loss_fn.config),
                          "data": sources, "data_hash": data_hash(train_items), "num_train": len(train_items),
                          "num_val": len(val_items), **lineage}

    @property
    def plateau(self) -> bool:
        return isinstance(self.sched, torch.optim.lr_scheduler.ReduceLROnPlateau)

    def resume(self) -> None:
        """Continue the interrupted run in ``last.pt`` (when there is one) where it stopped."""
        if not self.last_path.exists():
            return
        st = read_checkpoint(self.last_path)
        ts = st["training_state"]
        if ts.get("data_hash") != self.meta_base["data_hash"]:
            raise DataError(self.last_path,
                            "cannot resume: the training data differ from the interrupted run")
        meta = st.get("meta") or {}
        diffs = (_changed(meta.get("train_config", {}), self.cfg.to_dict(), RESUMABLE_CHANGES)
                 + _changed(meta.get("loss_config", {}), self.meta_base["loss_config"])
                 + _changed(st.get("model_config", {}), self.mcfg.to_dict(), {"mode_temperature", "chunk_edges"}))
        if diffs:
            raise DataError(self.last_path, "cannot resume: the interrupted run was trained with other settings ("
                            + "; ".join(diffs) + "); restore them, or train into a new directory")
        self.model.load_state_dict(st["state_dict"])
        self.opt.load_state_dict(ts["optimizer"])
        self.sched.load_state_dict(ts["scheduler"])
        if self.plateau:  # the config in force wins
            self.sched.patience, self.sched.threshold = self.cfg.plateau_patience, self.cfg.min_delta
        self.gen.set_state(ts["generator"])
        _set_rng_state(ts["rng"])
        self.history, self.best, self.bad_epochs = ts["history"], ts["best"], ts["bad_epochs"]
        self.patience_ref = ts.get("patience_ref", self.best.get(self.cfg.monitor, math.inf))
        self.start_epoch = ts["epoch"] + 1

    def write_config(self) -> None:
        if self.writer:
            atomic_write_json(self.out / "config.json", {"model": self.mcfg.to_dict(),
                                                         "features": asdict(self.fcfg), **self.meta_base,
                                                         "world_size": self.world})

    def train_epoch(self, epoch: int, bar) -> dict:
        """One pass over the training scenes; the epoch's history row (losses, rate, timing)."""
        cfg, rank, world = self.cfg, self.rank, self.world
        self.model.train()
        t0 = time.perf_counter()
        sums: dict[str, float] = {}
        n_batches = 0
        for chunk in batches(self.train_items, cfg.batch_size, self.gen):
            # drawn for the whole chunk before the ranks slice it: every rank's generator stays in step
            mirror = mirror_draw(len(chunk), cfg.mirror, self.gen)
            if world > 1:
                if len(chunk) < world:  # every rank sees the same chunk, so all skip it together
                    continue
                chunk = chunk[rank::world]
                mirror = None if mirror is None else mirror[rank::world]
            b: Batch = collate(chunk)
            if mirror is not None:
                b = mirror_scenes(b, mirror)
            if self.device.type != "cpu":
                b = b.to(self.device)
            with autocast(self.device, cfg.mixed_precision):
                out = self.forward(b)
            losses = self.loss_fn(float32(out), b.y, b.y_valid, epoch=epoch)
            loss = losses["loss"]
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at epoch {epoch}: {({k: float(v) for k, v in losses.items()})}")
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            if cfg.grad_clip:
                nn.utils.clip_grad_norm_(self.model.parameters(), cfg.grad_clip)
            self.opt.step()
            for k in ("loss", "reg", "cls"):
                sums[k] = sums.get(k, 0.0) + float(losses[k].detach())
            n_batches += 1
            self.batches_done += 1
            if self.on_batch is not None:
                self.on_batch(self.batches_done, self.batches_total)
            if bar is not None:
                bar.update(1)
                bar.set_postfix(epoch=epoch, loss=f"{float(loss.detach()):.3f}")
        if world > 1:  # log the mean over ranks, as one process would see it
            sums = _all_reduce_mean(sums)
        train_time = time.perf_counter() - t0
        return {"epoch": epoch, **{f"train_{k}": v / max(n_batches, 1) for k, v in sums.items()},
                "lr": self.opt.param_groups[0]["lr"], "seconds": round(train_time, 3),
                "train_scenes_per_s": round(len(self.train_items) / max(train_time, 1e-9), 2)}

    def validate(self, row: dict) -> bool:
        """Validation metrics into ``row``, the schedule's step, early-stopping bookkeeping; improved?"""
        cfg = self.cfg
        val_metrics = (evaluate_features(self.model, self.val_items, cfg.eval_batch_size)
                       if self.val_items else {})
        row.update({f"val_{k}": v for k, v in val_metrics.items()})
        score = val_metrics.get(cfg.monitor, row["train_loss"])
        if self.plateau:
            self.sched.step(score)
        else:
            self.sched.step()
        # model.pt is the best epoch seen (any gain), while only a gain of min_delta restarts the
        # patience (as Keras' EarlyStopping): small late gains are kept, they just do not extend
        # training. Keeping only min_delta gains lost them, and with them most of U's ranking
        # quality, which goes on improving after minFDE flattens (docs/results/u-ablation-training.md).
        improved = score < self.best[cfg.monitor]
        if improved:
            self.best = {"epoch": row["epoch"], cfg.monitor: score,
                         **{f"val_{k}": v for k, v in val_metrics.items()}}
        if score < self.patience_ref - cfg.min_delta:
            self.patience_ref, self.bad_epochs = score, 0
        else:
            self.bad_epochs += 1
        row["best_epoch"], row["epochs_since_gain"] = self.best["epoch"], self.bad_epochs
        self.history.append(row)
        return improved

    def write_checkpoints(self, epoch: int, improved: bool) -> None:
        """model.pt (when improved), last.pt (with the state to resume from) and history.json."""
        if not self.writer:
            return
        meta = {**self.meta_base, "history": self.history, "best": self.best}
        if improved:
            save_checkpoint(self.model_path, self.model, self.mcfg, self.fcfg, meta)
        save_checkpoint(self.last_path, self.model, self.mcfg, self.fcfg, meta, training_state={
            "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
            "generator": self.gen.get_state(), "rng": _rng_state(), "history": self.history,
            "best": self.best, "bad_epochs": self.bad_epochs, "patience_ref": self.patience_ref, "epoch": epoch, "data_hash": self.meta_base["data_hash"]})
        atomic_write_json(self.out / "history.json", {"history": self.history, "best": self.best,
                                                      "stopped_by": self.stop_reason})

    @property
    def stop_reason(self) -> str | None:
        return stopped_by(self.history, self.cfg.epochs, self.cfg.patience)

    @property
    def batches_total(self) -> int:
        """Optimiser steps until the epoch cap (an estimate: size buckets may cut a few more batches)."""
        return self.cfg.epochs * math.ceil(len(self.train_items) / self.cfg.batch_size)

    def run(self, progress: bool, on_epoch: Callable[[dict], None] | None) -> None:
        """The epochs from ``start_epoch`` until the epoch cap or early stopping."""
        bar = None
        self.batches_done = self.start_epoch * math.ceil(len(self.train_items) / self.cfg.batch_size)
        if progress and self.writer:
            from tqdm import tqdm

            steps_per_epoch = math.ceil(len(self.train_items) / self.cfg.batch_size)
            bar = tqdm(total=(self.cfg.epochs - self.start_epoch) * steps_per_epoch, desc=f"train {self.head}",
                       unit="batch", file=sys.stderr, dynamic_ncols=True)
        for epoch in range(self.start_epoch, self.cfg.epochs):
            if self.bad_epochs >= self.cfg.patience:
                break
            row = self.train_epoch(epoch, bar)
            improved = self.validate(row)
            if bar is not None:  # one line per epoch above the bar: what a person watching wants to see
                bar.write(_epoch_line(row, self.cfg.monitor, improved), file=sys.stderr)
            self.write_checkpoints(epoch, improved)
            if on_epoch is not None and self.writer:
                on_epoch(row)
        if bar is not None:
            bar.close()

    def finish(self) -> None:
        """model.pt when no epoch wrote one, then its training-set novelty density."""
        if self.writer and not self.model_path.exists():  # no epoch ran (e.g. epochs=0): the initial weights
            save_checkpoint(self.model_path, self.model, self.mcfg, self.fcfg,
                            {**self.meta_base, "history": self.history, "best": self.best})
        if self.writer and self.cfg.calibrate_modes and self.head == "evidential" and self.val_items:
            calibrate_modes_into(self.model_path, self.val_items, self.cfg.mode_calibration)
        if self.writer and self.cfg.novelty:  # after the temperature: the latent pools with pi
            fit_novelty_into(self.model_path, self.train_items, self.cfg.seed, self.cfg.novelty_estimator)


def train(
    data: Path | list[Path], out: Path, head: str = "evidential", config: TrainConfig | None = None,
    model_overrides: dict | None = None, loss_config: LossConfig | None = None,
    feature_config: FeatureConfig | None = None, init: Path | None = None, subset: list[str] | None = None,
    val: Path | list[Path] | None = None, resume: bool = False, progress: bool = True,
    on_epoch: Callable[[dict], None] | None = None, train_items: list[SceneFeatures] | None = None,
    val_items: list[SceneFeatures] | None = None, parent: str | None = None,
    on_batch: Callable[[int, int], None] | None = None,
) -> TrainResult:
    """Train one model into run directory ``out``; see the module docstring for what it writes.

    ``train_items``/``val_items`` let callers that already hold features (the experiment) skip
    re-reading the corpus. ``on_epoch`` receives each epoch's history row (job progress, cancel),
    ``on_batch`` ``(batches done, batches at the epoch cap)`` after every optimiser step.
    """
    cfg = config or TrainConfig()
    if head not in HEADS:
        raise DataError(None, f"unknown head {head!r}; choose one of {', '.join(HEADS)}", "head")
    if cfg.mode_calibration not in MODE_CALIBRATION_RULES:
        raise DataError(None, f"unknown mode-calibration rule {cfg.mode_calibration!r}; choose one of "
                        f"{', '.join(MODE_CALIBRATION_RULES)}", "mode_calibration")
    device = resolve_device(cfg.device)  # before any data is read
    if cfg.mixed_precision and device.type == "cpu" and not cpu_has_native_bf16():
        print("train: --mixed-precision on a CPU without native bf16 (AVX512-BF16/AMX) is emulated and "
              "slower than float32", file=sys.stderr)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    init_payload = read_checkpoint(init) if init else None
    fcfg = feature_config or (FeatureConfig(**init_payload["feature_config"]) if init_payload else FeatureConfig())
    parent_val_ids = (init_payload.get("meta") or {}).get("val_ids") if init_payload else None
    train_items, val_items, val_source = _split_items(data, fcfg, cfg, subset, val, train_items, val_items,
                                                      progress, parent_val_ids)
    if progress:
        print(f"train: {len(train_items)} training scenes, {len(val_items)} validation scenes "
              f"({VAL_SOURCES[val_source]}), up to {cfg.epochs} epochs (early stopping: patience {cfg.patience})",
              file=sys.stderr)
    seed_everything(cfg.seed)
    horizon = (train_items[0].num_observed, train_items[0].num_future)
    mcfg, model = _build_model(head, horizon, init, init_payload, model_overrides)
    model.to(device)
    n_params = sum(p.numel() for p in model.parameters())
    sources = [str(p) for p in ([data] if isinstance(data, (str, Path)) else (data or []))]
    lineage = {"parent": parent or (str(init) if init else None),
               "subset_size": len(subset) if subset is not None else None, "parameters": n_params,
               "val_ids": sorted(it.scenario_id for it in val_items), "val_source": val_source}
    run = _TrainingRun(cfg, head, out, model, mcfg, fcfg, loss_config, train_items, val_items, sources,
                       lineage)
    if resume:
        run.resume()
    run.write_config()
    run.on_batch = on_batch
    with flushed_denormals():  # the loop only: the rest of a library caller's process keeps IEEE floats
        run.run(progress, on_epoch)
    run.finish()
    return TrainResult(run_dir=out, model_path=run.model_path, history=run.history, best=run.best,
                       num_train=len(train_items), num_val=len(val_items), parameters=n_params,
                       stopped_by=run.stop_reason)


def _epoch_line(row: dict, monitor: str, improved: bool) -> str:
    val = " ".join(f"{k[4:]} {row[k]:.3f}" for k in ("val_minADE", "val_minFDE", "val_MR") if k in row)
    mark = "*" if improved else " "
    return (f"epoch {row['epoch']:3d}{mark} loss {row['train_loss']:.3f}  val {val or '-'}  lr {row['lr']:.2e}  "
            f"{row['seconds']:.0f}s (best {monitor} at epoch {row['best_epoch']})")


def calibrate_modes_into(model_path: Path, val_items: list[SceneFeatures], rule: str = "nll") -> float | None:
    """Fit the evidential checkpoint's mode-probability temperature on ``val_items`` by ``rule`` and
    store it."""
    lm = load_model(model_path)
    lm.model.decoder.mode_temperature = None  # fit on the raw evidence logits
    temperature = fit_model_temperature(lm.model, val_items, rule)
    set_mode_temperature(model_path, temperature, rule)
    return temperature


def fit_novelty_into(model_path: Path, items: list[SceneFeatures], seed: int = 0, estimator: str = "gmm") -> None:
    """Fit the best checkpoint's training-set novelty ``estimator`` and store it in that checkpoint."""
    lm = load_model(model_path)
    attach_novelty(model_path, fit_model_novelty(lm.model, items, seed=seed, estimator=estimator))


__all__ = ["TrainConfig", "TrainResult", "train", "train_distributed", "train_ensemble", "load_model",
           "load_scene_features", "evaluate_features"]
