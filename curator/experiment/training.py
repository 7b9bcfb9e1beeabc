"""The experiment's trainings: one task dict per model (JSON-able, so it can go to a worker process),
run in this process or in a pool of spawned worker processes.

A task: ``{"config", "seed", "name", "out", "train_ids", "init", "parent"}``; ``init`` is the Base
checkpoint a continuation starts from (None: from scratch). Every training resumes from the
``last.pt`` in its ``out`` (``resume=True``), so an interrupted experiment loses at most an epoch.
"""

from __future__ import annotations

import hashlib
import json
import multiprocessing as mp
import os
import threading
import time
import traceback
from collections.abc import Callable
from pathlib import Path

import torch

from curator.experiment.config import ExperimentConfig
from curator.experiment.progress import Progress
from curator.steps import utc_now
from curator.train import TrainConfig, load_scene_features, stopped_by, train
from model.checkpoint import read_checkpoint
from model.device import flush_denormals
from storage.errors import DataError
from storage.uri import atomic_write_bytes, atomic_write_json


def training_task(cfg: ExperimentConfig, out: Path, seed: int, name: str, train_ids: list[str],
                  init: Path | None, parent: str | None) -> dict:
    return {"config": cfg.to_dict(), "seed": seed, "name": name, "out": str(out), "train_ids": sorted(train_ids),
            "init": str(init) if init else None, "parent": parent}


def task_epochs(cfg: ExperimentConfig, task: dict) -> int:
    """The epoch budget of ``task``: continuations get ``finetune_epochs``."""
    return cfg.ft_epochs if task["init"] else cfg.epochs


def longest_first(jobs: list[tuple[str, dict]]) -> list[tuple[str, dict]]:
    """``(step, task)`` jobs by decreasing training-set size (stable). The pool hands jobs out in
    order, so the largest (Full, +50 %) start first and the seed ends on a small one instead of
    leaving a core idle while one large training finishes alone. The order changes no training:
    each is seeded on its own."""
    return sorted(jobs, key=lambda job: -len(job[1]["train_ids"]))


def train_config(cfg: ExperimentConfig, seed: int, finetune: bool, novelty: bool) -> TrainConfig:
    """The TrainConfig of one of the experiment's trainings (``finetune``: it starts from the Base)."""
    return TrainConfig(epochs=cfg.ft_epochs if finetune else cfg.epochs, batch_size=cfg.batch_size,
                       lr=(cfg.finetune_lr or cfg.lr) if finetune else cfg.lr, patience=cfg.patience, seed=seed,
                       threads=cfg.threads, eval_batch_size=cfg.eval_batch_size, schedule=cfg.schedule,
                       plateau_patience=cfg.plateau_patience, min_delta=cfg.min_delta,
                       novelty=novelty,  # the density fit costs time: only the Base whose scores rank by it
                       mode_calibration="nll")  # fixed by docs/protocol-v2.md before its runs (wADE/wFDE use pi)


def run_training(task: dict, train_items, val_items, on_epoch: Callable[[dict], None] | None = None):
    cfg = ExperimentConfig.from_dict(task["config"])
    novelty = task["name"] == "base" and cfg.needs_novelty
    return train([Path(p) for p in cfg.data], Path(task["out"]), head=cfg.head,
                 config=train_config(cfg, task["seed"], task["init"] is not None, novelty),
                 model_overrides=cfg.model or None, feature_config=cfg.feature_config(),
                 init=Path(task["init"]) if task["init"] else None, resume=True, progress=cfg.progress,
                 on_epoch=on_epoch, train_items=train_items, val_items=val_items, parent=task.get("parent"))


SCHEDULE_END = "schedule end"


def stop_reason(history: list[dict], task: dict) -> str:
    """What ended a finished training: early stopping, the epoch cap, or (cosine schedule) the
    schedule's end, where the rate has annealed to 0: the budget was spent, nothing cut it short."""
    cfg = ExperimentConfig.from_dict(task["config"])
    # when neither rule says so (an old history), patience ended it
    stop = stopped_by(history, task_epochs(cfg, task), cfg.patience) or "early stopping"
    return SCHEDULE_END if stop == "epoch cap" and cfg.schedule == "cosine" else stop


def training_result(task: dict) -> dict:
    """What the experiment's state records of a finished training, with what stopped it."""
    run = Path(task["out"])
    hist = json.loads((run / "history.json").read_text())
    return {"model": str(run / "model.pt"), "epochs_run": len(hist["history"]), "best": hist["best"],
            "num_train": len(task["train_ids"]), "stopped_by": stop_reason(hist["history"], task),
            # fitted on validation after training; wADE / wFDE weight the modes by softmax(logit / T)
            "mode_temperature": read_checkpoint(run / "model.pt")["model_config"].get("mode_temperature")}


# Fingerprint fields (the config minus its RUNTIME_FIELDS) a from-scratch training on the whole pool
# does not read (the scenario, the selection, the budgets, the test set): two runs equal in everything
# else, and in the training and validation ids and the seed, train the same Full-from-scratch model.
_NOT_READ_FROM_SCRATCH = frozenset({
    "scenario", "seed_locations", "seed_fraction", "add_fraction", "budgets", "strategies", "full", "agg",
    "score_batch_size", "eval_plots", "shard_size", "finetune_epochs", "finetune_lr", "test_data",
    "test_fraction"})


def scratch_identity(config: dict, seed: int, train_ids: list[str], val_ids: list[str]) -> str:
    """SHA-256 of everything a from-scratch training's result depends on."""
    keep = {k: v for k, v in config.items() if k not in _NOT_READ_FROM_SCRATCH}
    blob = json.dumps({"config": keep, "seed": seed, "train": sorted(train_ids), "val": sorted(val_ids)},
                      sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()


def shared_scratch(donor: Path, task: dict, val_ids: list[str]) -> Path | None:
    """The run directory of a finished Full-from-scratch training in another experiment ``donor`` (its
    ``--out``) that trained exactly ``task``'s model (same identity), or None. The i.i.d. and shift
    scenarios of one data set share it: Full from scratch depends on neither the seed split nor a Base."""
    step = f"seed{task['seed']}/train/{task['name']}"
    try:
        state = json.loads((donor / "state.json").read_text())
        result = state["steps"][step]
        split = json.loads((donor / f"seed-{task['seed']}" / "split.json").read_text())
        splits = json.loads((donor / "splits.json").read_text())
    except (OSError, ValueError, KeyError, TypeError):
        return None
    # both sides by the configuration fingerprint the step logs hold (runtime fields left out)
    mine = scratch_identity(ExperimentConfig.from_dict(task["config"]).fingerprint(), task["seed"],
                            task["train_ids"], val_ids)
    theirs = scratch_identity(state.get("config") or {}, task["seed"], split["seed_split"] + split["unlabelled"],
                              splits["val"])
    if not result.get("model"):  # carried from another machine without its weights (.carry)
        return None
    run = Path(result["model"]).parent
    return run if mine == theirs and (run / "model.pt").exists() and (run / "history.json").exists() else None


def copy_training(src: Path, out: Path, note: dict) -> None:
    """A finished training's kept model, history and config into ``out`` (``shared.json`` says whence)."""
    out.mkdir(parents=True, exist_ok=True)
    for name in ("model.pt", "history.json", "config.json"):
        if (src / name).exists():
            atomic_write_bytes(out / name, (src / name).read_bytes())
    (out / "last.pt").unlink(missing_ok=True)
    atomic_write_json(out / "shared.json", note)


def history_len(run_dir: Path) -> int:
    """Epochs a training in ``run_dir`` has finished so far (0 before its first)."""
    try:
        return len(json.loads((run_dir / "history.json").read_text())["history"])
    except (OSError, ValueError, KeyError):
        return 0


# ---------------------------------------------------------------------------------------------
# worker processes
# ---------------------------------------------------------------------------------------------
_WORKER_FEATURES: dict = {}  # per worker process: the features of the last training pool it loaded


def _worker_init(threads: int) -> None:  # pragma: no cover - runs in a child process
    flush_denormals()  # before the intra-op threads exist (they inherit it)
    torch.set_num_threads(threads)
    parent = os.getppid()

    def watchdog() -> None:  # the experiment process was killed: do not train on as an orphan
        while True:
            time.sleep(2.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watchdog, daemon=True, name="orphan-watchdog").start()


def _worker_features(cfg: ExperimentConfig, features_from: dict) -> dict:  # pragma: no cover - child process
    """The features of the training pool and validation set by scenario id, built once per process."""
    key = json.dumps([features_from, cfg.features], sort_keys=True)
    if key not in _WORKER_FEATURES:
        _WORKER_FEATURES.clear()
        want = set(features_from["pool_ids"]) | set(features_from["val_ids"])
        items = load_scene_features([Path(p) for p in features_from["paths"]], cfg.feature_config(), want)
        _WORKER_FEATURES[key] = {it.scenario_id: it for it in items}
    return _WORKER_FEATURES[key]


def _worker_main(task: dict, features_from: dict) -> str:  # pragma: no cover - runs in a child process
    """Pool worker: train, leave ``done.json`` (or ``error.txt``) in the run directory."""
    out = Path(task["out"])
    try:
        by_id = _worker_features(ExperimentConfig.from_dict(task["config"]), features_from)
        train_items = [by_id[i] for i in sorted(task["train_ids"])]
        val_items = [by_id[i] for i in sorted(features_from["val_ids"])]
        run_training(task, train_items, val_items)
        atomic_write_json(out / "done.json", {"finished_at": utc_now()})
        return task["name"]
    except BaseException as e:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "error.txt", (f"{type(e).__name__}: {e}\n" + traceback.format_exc()).encode())
        raise RuntimeError(f"{type(e).__name__}: {e}") from None


class TrainingPool:
    """A persistent pool of ``workers`` spawned processes (``threads`` torch threads each; features
    cached per process), for the independent trainings after the Base."""

    def __init__(self, workers: int, threads: int):
        self.workers, self.threads = workers, threads
        self._pool = None

    def start(self, jobs: list[tuple[str, dict]], features_from: dict) -> list:
        """Submit ``jobs`` without waiting; pass the result to a later :meth:`run` as ``started``."""
        return [(self._submit(task, features_from), step, task) for step, task in jobs]

    def run(self, jobs: list[tuple[str, dict]], features_from: dict, cfg: ExperimentConfig, progress: Progress,
            finished: Callable[[str, dict], None], started: list | None = None,
            on_epoch: Callable[[str, dict], None] | None = None, beside: list | None = None) -> None:
        """Train every ``(step, task)`` of ``jobs`` and wait for them and the ``started`` ones; progress is
        polled from their history files, ``on_epoch(step, task)`` is called when one has finished
        another epoch and ``finished(step, task)`` as each ends. ``beside``: trainings started earlier
        that this call does not wait for; it only calls ``on_epoch`` for their epochs too (their progress
        is counted by the later call that waits for them). Cancelled or failed: the others are
        stopped (their ``last.pt`` lets them resume)."""
        running = list(started or []) + self.start(jobs, features_from)
        seen: dict[str, int] = {}
        watched = {step: history_len(Path(task["out"])) for _, step, task in beside or []}
        try:
            while running:
                time.sleep(0.5)
                for _, step, task in beside or []:
                    if self._new_epochs(step, task, watched) and on_epoch is not None:
                        on_epoch(step, task)
                for item in list(running):
                    res, step, task = item
                    if self._report_epochs(step, task, seen, progress) and on_epoch is not None:
                        on_epoch(step, task)
                    if not res.ready():
                        continue
                    running.remove(item)
                    try:
                        res.get()
                    except Exception as e:
                        raise DataError(task["out"], f"training {task['name']} (seed {task['seed']}) failed: {e}") \
                            from None
                    progress.advance(max(task_epochs(cfg, task) - seen.get(step, 0), 0),
                                     f"seed {task['seed']}: {task['name']} done")
                    finished(step, task)
                if running:
                    progress.check_cancel("while training")
        except BaseException:
            self.close(terminate=True)
            raise

    def _submit(self, task: dict, features_from: dict):
        out = Path(task["out"])
        out.mkdir(parents=True, exist_ok=True)
        for f in ("done.json", "error.txt"):
            (out / f).unlink(missing_ok=True)
        return self._ensure().apply_async(_worker_main, (task, features_from))

    def _ensure(self):
        if self._pool is None:
            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=_worker_init,
                                                      initargs=(self.threads,))
        return self._pool

    def call(self, fn: Callable, arglist: list[tuple], progress: Progress) -> list:
        """``fn(*args)`` for every ``args`` of ``arglist`` in the pool's processes (``fn`` importable at
        module level); the results in order. Cancelled or failed: the pool is stopped."""
        pending = [self._ensure().apply_async(fn, args) for args in arglist]
        try:
            while not all(r.ready() for r in pending):
                time.sleep(0.5)
                progress.check_cancel("while evaluating")
            return [r.get() for r in pending]
        except BaseException:
            self.close(terminate=True)
            raise

    @staticmethod
    def _new_epochs(step: str, task: dict, seen: dict[str, int]) -> int:
        """Epochs the training has finished since the last look (``seen`` is updated)."""
        n = history_len(Path(task["out"]))
        new = n - seen.get(step, 0)
        if new <= 0:
            return 0
        seen[step] = n
        return new

    @classmethod
    def _report_epochs(cls, step: str, task: dict, seen: dict[str, int], progress: Progress) -> bool:
        """Whether the training has finished another epoch since the last look (progress advanced)."""
        new = cls._new_epochs(step, task, seen)
        if new:
            progress.advance(new, f"seed {task['seed']}: {task['name']} epoch {seen[step]}")
        return bool(new)

    def close(self, terminate: bool = False) -> None:
        if self._pool is not None:
            if terminate:
                self._pool.terminate()
            else:
                self._pool.close()
            self._pool.join()
            self._pool = None
