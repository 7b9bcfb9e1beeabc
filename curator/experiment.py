"""The importance-sampling experiment (the paper's Table II), end to end, resumable.

Protocol (REFERENCE 3, last bullets), for every seed ``s``:

1. **split**: the training pool (``data`` minus the held-out validation and test scenarios, which
   are fixed across seeds and never selected from) is permuted with ``s``; the first
   ``seed_fraction`` is the labelled *seed split*, the rest the *unlabelled pool*;
2. **base**: the evidential model is trained on the seed split (early stopping on validation);
3. **pool**: the unlabelled pool is written as shards and registered in the catalogue;
4. **score**: the Base scores the pool through the scoring pipeline (:func:`curator.score.score`)
   into the score store;
5. **select**: every strategy picks ``add_fraction`` x |training pool| scenarios through
   :func:`curator.select.select` (manifest stored in the catalogue and as JSON in ``out``);
6. **train**: the Base is trained further on seed split + selection (same epoch budget, early
   stopping), one model per strategy; **Full** trains on the whole training pool with the same
   budget, from scratch and from the Base (both rows are reported);
7. **eval**: every model on the held-out test set with :func:`curator.evaluate.evaluate`.

Then the report: mean +- std over seeds, a paired difference against Random with a 95 % t
confidence interval over the per-seed differences, learning curves, the behaviour mix of each
selection against the pool (when the data carry behaviour labels) and an investigation of why
uncertainty does (not) help (U-error rank correlation on the pool, near-duplicate picks,
redundancy of the corpus).

Every finished step is recorded in ``out/state.json`` (atomic writes); re-running with the same
``out`` and the same configuration skips the finished steps and resumes an interrupted training
from its ``last.pt``. ``should_cancel`` is polled between steps and epochs and raises
:class:`curator.score.Cancelled`.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, fields
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from curator.score import Cancelled
from storage.errors import DataError, EmptyInputError, ValueRangeError
from storage.shards import ShardReader, atomic_write_bytes, atomic_write_json, iter_corpus, shard_paths, write_corpus

STATE_NAME = "state.json"
STATE_VERSION = 1
STRATEGY_NAMES = {"random": "Random", "error": "Error", "uncertainty": "Uncertainty",
                  "uncertainty-diverse": "Uncertainty-diverse"}
DEFAULT_STRATEGIES = ("random", "error", "uncertainty", "uncertainty-diverse")
METRICS = ("minADE", "wADE", "minFDE", "wFDE", "MR", "minADE_RAUC", "wADE_RAUC", "ECE")
TABLE_METRICS = ("minADE", "wADE", "minFDE", "wFDE", "MR", "minADE_RAUC", "wADE_RAUC")
METRIC_LABELS = {"minADE_RAUC": "minADE R-AUC", "wADE_RAUC": "wADE R-AUC"}
FULL_MODES = ("scratch", "base")
# knobs that may differ between a run and its resumption: speed only, or which seeds are reported
# (every step of a seed is keyed by the seed, so ``seeds=5`` on a finished 3-seed run adds seeds 3, 4)
RUNTIME_FIELDS = ("workers", "threads", "progress", "seeds", "first_seed")


# ---------------------------------------------------------------------------------------------
# configuration
# ---------------------------------------------------------------------------------------------
@dataclass
class ExperimentConfig:
    """Every knob of the experiment. JSON-able through :meth:`to_dict` / :meth:`from_dict`.

    ``data``: corpus directories forming the training pool. ``val_data`` / ``test_data``: held-out
    corpora; when None, ``val_fraction`` / ``test_fraction`` of ``data`` are held out (a
    permutation with ``split_seed``, the same for every seed). ``max_pool`` caps the training pool
    (a seeded subsample, the same for every seed); ``max_val`` caps the validation set.
    """

    data: list[str] = field(default_factory=list)
    val_data: list[str] | None = None
    test_data: list[str] | None = None
    val_fraction: float = 0.1
    test_fraction: float = 0.2
    max_pool: int | None = None
    max_val: int | None = None
    split_seed: int = 0
    seeds: int = 3
    first_seed: int = 0
    seed_fraction: float = 0.5
    add_fraction: float = 0.25
    strategies: list[str] = field(default_factory=lambda: list(DEFAULT_STRATEGIES))
    full: list[str] = field(default_factory=lambda: list(FULL_MODES))  # Full rows: from scratch / from Base
    head: str = "evidential"
    epochs: int = 8
    finetune_epochs: int | None = None  # None: the same budget as the Base
    patience: int = 10
    batch_size: int = 32
    lr: float = 5e-4
    finetune_lr: float | None = None  # None: lr
    model: dict = field(default_factory=dict)  # ModelConfig overrides (embed_dim, num_modes, ...)
    features: dict = field(default_factory=dict)  # FeatureConfig overrides (max_lane_vectors, ...)
    agg: str = "max"  # per-scenario aggregation of U for selection
    score_batch_size: int = 32
    eval_batch_size: int = 32
    eval_plots: bool = False  # curator.evaluate's galleries / t-SNE per seed (slow)
    shard_size: int = 500  # scenarios per pool shard
    threads: int = 1  # torch intra-op threads per process
    workers: int = 1  # processes for the independent trainings after the Base
    progress: bool = False  # tqdm bars on stderr

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> "ExperimentConfig":
        """Validate and build; a bad value raises ValueRangeError naming the field."""
        if not isinstance(d, dict):
            raise ValueRangeError("experiment config", "must be a JSON object", "config")
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueRangeError("experiment config", f"unknown field(s) {', '.join(unknown)}", unknown[0])
        cfg = cls(**{k: v for k, v in d.items()})
        cfg.validate()
        return cfg

    # -- validation -----------------------------------------------------------------------------
    def validate(self) -> "ExperimentConfig":
        def bad(name: str, problem: str):
            raise ValueRangeError("experiment config", f"{name}={getattr(self, name)!r}: {problem}", name)

        def paths(name: str, required: bool) -> None:
            v = getattr(self, name)
            if v is None and not required:
                return
            if isinstance(v, (str, Path)):
                v = [v]
            if not isinstance(v, (list, tuple)) or not all(isinstance(p, (str, Path)) for p in v):
                bad(name, "must be a list of corpus paths")
            if required and not v:
                bad(name, "needs at least one corpus directory")
            setattr(self, name, [str(p) for p in v])

        def integer(name: str, lo: int, none_ok: bool = False) -> None:
            v = getattr(self, name)
            if v is None and none_ok:
                return
            if isinstance(v, bool) or not isinstance(v, int) or v < lo:
                bad(name, f"must be an integer >= {lo}")

        def number(name: str, lo: float, hi: float, lo_open: bool = True, none_ok: bool = False) -> None:
            v = getattr(self, name)
            if v is None and none_ok:
                return
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a number")
            if (v <= lo if lo_open else v < lo) or v > hi:
                bad(name, f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]")
            setattr(self, name, float(v))

        paths("data", True)
        paths("val_data", False)
        paths("test_data", False)
        number("val_fraction", 0.0, 0.9, lo_open=False)
        number("test_fraction", 0.0, 0.9, lo_open=False)
        if self.val_data is None and self.val_fraction <= 0:
            bad("val_fraction", "must be > 0 without val_data (early stopping needs a validation set)")
        if self.test_data is None and self.test_fraction <= 0:
            bad("test_fraction", "must be > 0 without test_data")
        if self.val_data is None and self.test_data is None and self.val_fraction + self.test_fraction >= 0.9:
            bad("test_fraction", "val_fraction + test_fraction must leave at least 10 % for training")
        integer("max_pool", 2, none_ok=True)
        integer("max_val", 1, none_ok=True)
        integer("split_seed", 0)
        integer("seeds", 1)
        integer("first_seed", 0)
        number("seed_fraction", 0.0, 1.0)
        number("add_fraction", 0.0, 1.0)
        if self.seed_fraction >= 1.0:
            bad("seed_fraction", "must be < 1 (the rest is the unlabelled pool)")
        if self.seed_fraction + self.add_fraction > 1.0 + 1e-12:
            bad("add_fraction", f"seed_fraction + add_fraction = {self.seed_fraction + self.add_fraction:g} > 1: "
                                "the unlabelled pool is smaller than the requested fraction")
        from curator.select import STRATEGIES

        if isinstance(self.strategies, str):
            self.strategies = [s.strip() for s in self.strategies.split(",") if s.strip()]
        if not isinstance(self.strategies, (list, tuple)) or not self.strategies:
            bad("strategies", "needs at least one strategy")
        for s in self.strategies:
            if s not in STRATEGIES:
                bad("strategies", f"unknown strategy {s!r} (one of {', '.join(STRATEGIES)})")
        if len(set(self.strategies)) != len(self.strategies):
            bad("strategies", "lists a strategy twice")
        self.strategies = list(self.strategies)
        if isinstance(self.full, str):
            self.full = [s.strip() for s in self.full.split(",") if s.strip()]
        if not isinstance(self.full, (list, tuple)) or any(m not in FULL_MODES for m in self.full):
            bad("full", f"must be a subset of {list(FULL_MODES)}")
        self.full = [m for m in FULL_MODES if m in self.full]
        from model.decoder import HEADS

        if self.head not in HEADS:
            bad("head", f"one of {', '.join(HEADS)}")
        integer("epochs", 1)
        integer("finetune_epochs", 1, none_ok=True)
        integer("patience", 1)
        integer("batch_size", 1)
        number("lr", 0.0, 1.0)
        number("finetune_lr", 0.0, 1.0, none_ok=True)
        for name, cls_path in (("model", "model.hivt:ModelConfig"), ("features", "model.features:FeatureConfig")):
            v = getattr(self, name)
            if not isinstance(v, dict):
                bad(name, "must be an object of overrides")
            mod, cname = cls_path.split(":")
            klass = getattr(__import__(mod, fromlist=[cname]), cname)
            allowed = {f.name for f in fields(klass)} - ({"num_observed", "num_future", "head"} if name == "model"
                                                         else set())
            extra = sorted(set(v) - allowed)
            if extra:
                bad(name, f"unknown key(s) {', '.join(extra)} (allowed: {', '.join(sorted(allowed))})")
        if self.agg not in ("max", "mean", "focal"):
            bad("agg", "one of max, mean, focal")
        integer("score_batch_size", 1)
        integer("eval_batch_size", 1)
        integer("shard_size", 1)
        integer("threads", 1)
        integer("workers", 1)
        if not isinstance(self.eval_plots, bool):
            bad("eval_plots", "must be true or false")
        if not isinstance(self.progress, bool):
            bad("progress", "must be true or false")
        return self

    # -- derived --------------------------------------------------------------------------------
    @property
    def seed_values(self) -> list[int]:
        return [self.first_seed + i for i in range(self.seeds)]

    @property
    def ft_epochs(self) -> int:
        return self.finetune_epochs or self.epochs

    def fingerprint(self) -> dict:
        d = self.to_dict()
        for k in RUNTIME_FIELDS:
            d.pop(k, None)
        return d


# ---------------------------------------------------------------------------------------------
# statistics
# ---------------------------------------------------------------------------------------------
def mean_std(values) -> dict:
    v = np.asarray([x for x in values if x is not None], np.float64)
    if v.size == 0:
        return {"mean": None, "std": None, "n": 0, "values": []}
    return {"mean": float(v.mean()), "std": float(v.std(ddof=1)) if v.size > 1 else 0.0, "n": int(v.size),
            "values": [float(x) for x in v]}


def paired_ci(x, y, level: float = 0.95) -> dict:
    """Paired difference ``x - y`` over seeds: mean, sample std, and the ``level`` t interval
    ``mean +- t_{(1+level)/2, n-1} * sd / sqrt(n)`` (None bounds for fewer than 2 pairs)."""
    from scipy import stats

    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    if x.shape != y.shape:
        raise ValueError(f"paired samples differ in length: {x.shape} vs {y.shape}")
    d = x - y
    n = int(d.size)
    if n == 0:
        return {"mean": None, "sd": None, "n": 0, "ci_low": None, "ci_high": None, "t_crit": None, "p": None}
    mean = float(d.mean())
    if n < 2:
        return {"mean": mean, "sd": None, "n": n, "ci_low": None, "ci_high": None, "t_crit": None, "p": None}
    sd = float(d.std(ddof=1))
    t = float(stats.t.ppf(0.5 + level / 2.0, n - 1))
    half = t * sd / math.sqrt(n)
    if sd > 0:
        p = float(2 * stats.t.sf(abs(mean) / (sd / math.sqrt(n)), n - 1))
    else:
        p = 0.0 if mean != 0 else 1.0
    return {"mean": mean, "sd": sd, "n": n, "ci_low": mean - half, "ci_high": mean + half, "t_crit": t, "p": p,
            "level": level}


# ---------------------------------------------------------------------------------------------
# state (resumption)
# ---------------------------------------------------------------------------------------------
class _State:
    def __init__(self, out: Path, cfg: ExperimentConfig):
        self.path = out / STATE_NAME
        fp = cfg.fingerprint()
        if self.path.exists():
            try:
                d = json.loads(self.path.read_text())
            except ValueError as e:
                raise DataError(self.path, f"experiment state does not parse ({e}); remove it to start over") from None
            if d.get("version") != STATE_VERSION:
                raise DataError(self.path, f"experiment state version {d.get('version')} != {STATE_VERSION}")
            if d.get("config") != fp:
                old = d.get("config") or {}
                diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
                raise DataError(self.path, f"{out} holds an experiment with a different configuration "
                                           f"({', '.join(diff)} differ); use another --out or remove it", "config")
            self.d = d
        else:
            self.d = {"version": STATE_VERSION, "config": fp, "steps": {}, "created_at": _now()}
            self._write()

    def _write(self) -> None:
        atomic_write_json(self.path, self.d)

    def done(self, step: str) -> bool:
        return step in self.d["steps"]

    def get(self, step: str) -> dict:
        return self.d["steps"][step]

    def finish(self, step: str, info: dict | None = None) -> dict:
        self.d["steps"][step] = {**(info or {}), "finished_at": _now()}
        self.d.get("partial", {}).pop(step, None)
        self._write()
        return self.d["steps"][step]

    def partial(self, key: str, value: Any = None):
        p = self.d.setdefault("partial", {})
        if value is None:
            return p.get(key)
        p[key] = value
        self._write()
        return value


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


# ---------------------------------------------------------------------------------------------
# helpers
# ---------------------------------------------------------------------------------------------
def _scenario_ids(paths: list[str]) -> list[str]:
    ids: list[str] = []
    for p in paths:
        if not Path(p).exists():
            raise DataError(p, "corpus does not exist", "data")
        for sp in shard_paths(Path(p)):
            ids.extend(ShardReader(sp).scenario_ids)
    if len(set(ids)) != len(ids):
        seen, dup = set(), None
        for i in ids:
            if i in seen:
                dup = i
                break
            seen.add(i)
        raise DataError(paths[0], f"scenario id {dup!r} occurs twice in {paths}; ids must be unique", "scenario_id")
    return ids


def _perm(ids: list[str], *seed: int) -> list[str]:
    s = sorted(ids)
    return [s[i] for i in np.random.default_rng(list(seed)).permutation(len(s))]


def _write_subset_corpus(paths: list[str], ids: set[str], out: Path, source: str, shard_size: int) -> dict:
    """Scenarios ``ids`` of ``paths`` -> a corpus at ``out`` (staging dir + rename: all or nothing)."""
    staging = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        def it():
            for p in paths:
                for scn in iter_corpus(Path(p)):
                    if scn.scenario_id in ids:
                        yield scn

        man = write_corpus(staging, it(), source=source, shard_size=shard_size,
                           extra={"experiment_subset_of": [str(Path(p).resolve()) for p in paths]})
        if out.exists():
            shutil.rmtree(out)
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    if man.scenarios != len(ids):
        raise DataError(out, f"wrote {man.scenarios} scenarios, expected {len(ids)}")
    return {"path": str(out), "scenarios": man.scenarios, "shards": len(man.shards)}


def _git_commit() -> str | None:
    try:
        r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=Path(__file__).resolve().parents[1],
                           capture_output=True, text=True, timeout=10)
        return r.stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        return None


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def _supervised(items) -> int:
    """Scored agents with a fully valid future (what the Base can learn from)."""
    return int(sum(int((it.scored & it.y_valid.all(-1)).sum()) for it in items))


# ---------------------------------------------------------------------------------------------
# trainings (in process, or in spawned worker processes)
# ---------------------------------------------------------------------------------------------
def _train_config(cfg: ExperimentConfig, seed: int, finetune: bool):
    from curator.train import TrainConfig

    return TrainConfig(epochs=cfg.ft_epochs if finetune else cfg.epochs, batch_size=cfg.batch_size,
                       lr=(cfg.finetune_lr or cfg.lr) if finetune else cfg.lr, patience=cfg.patience, seed=seed,
                       threads=cfg.threads, eval_batch_size=cfg.eval_batch_size)


def _feature_config(cfg: ExperimentConfig):
    from model.features import FeatureConfig

    return FeatureConfig(**cfg.features)


def _run_training(task: dict, train_items, val_items, on_epoch=None):
    from curator.train import train

    cfg = ExperimentConfig.from_dict(task["config"])
    return train([Path(p) for p in cfg.data], Path(task["out"]), head=cfg.head,
                 config=_train_config(cfg, task["seed"], task["init"] is not None),
                 model_overrides=cfg.model or None, feature_config=_feature_config(cfg),
                 init=Path(task["init"]) if task["init"] else None, resume=True, progress=cfg.progress,
                 on_epoch=on_epoch, train_items=train_items, val_items=val_items, parent=task.get("parent"))


_WORKER_FEATURES: dict = {}


def _worker_init(threads: int) -> None:  # pragma: no cover - runs in a child process
    import threading

    import torch

    torch.set_num_threads(threads)
    parent = os.getppid()

    def watchdog() -> None:  # the experiment process was killed: do not train on as an orphan
        while True:
            time.sleep(2.0)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watchdog, daemon=True, name="orphan-watchdog").start()


def _worker_main(task: dict, features_from: dict) -> str:  # pragma: no cover - runs in a child process
    """Pool worker: build (once per process) the features of the training pool and validation set,
    train, leave ``done.json`` (or ``error.txt``) in the run directory."""
    out = Path(task["out"])
    try:
        cfg = ExperimentConfig.from_dict(task["config"])
        from curator.train import load_scene_features

        key = json.dumps([features_from, cfg.features], sort_keys=True)
        if key not in _WORKER_FEATURES:
            _WORKER_FEATURES.clear()
            fcfg = _feature_config(cfg)
            want = set(features_from["pool_ids"]) | set(features_from["val_ids"])
            items = load_scene_features([Path(p) for p in features_from["paths"]], fcfg, want)
            _WORKER_FEATURES[key] = {it.scenario_id: it for it in items}
        by_id = _WORKER_FEATURES[key]
        train_items = [by_id[i] for i in sorted(task["train_ids"])]
        val_items = [by_id[i] for i in sorted(features_from["val_ids"])]
        _run_training(task, train_items, val_items)
        atomic_write_json(out / "done.json", {"finished_at": _now()})
        return task["name"]
    except BaseException as e:
        out.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out / "error.txt", (f"{type(e).__name__}: {e}\n" + traceback.format_exc()).encode())
        raise RuntimeError(f"{type(e).__name__}: {e}") from None


def _history_len(run_dir: Path) -> int:
    try:
        return len(json.loads((run_dir / "history.json").read_text())["history"])
    except (OSError, ValueError, KeyError):
        return 0


# ---------------------------------------------------------------------------------------------
# the experiment
# ---------------------------------------------------------------------------------------------
class _Runner:
    def __init__(self, cfg: ExperimentConfig, out: Path, catalogue_url: str | None, scores_root: Path | None,
                 on_progress, should_cancel):
        self.cfg, self.out = cfg, out
        self.catalogue_url = catalogue_url or f"sqlite:///{(out / 'catalogue.db').resolve()}"
        self.scores_root = Path(scores_root) if scores_root is not None else out / "scores"
        self.on_progress, self.should_cancel = on_progress, should_cancel
        self.state = _State(out, cfg)
        self.t0 = time.perf_counter()
        n_full = len(cfg.full)
        per_seed = cfg.epochs + 1 + 2 + 0.2 * len(cfg.strategies) + cfg.ft_epochs * len(cfg.strategies) \
            + n_full * cfg.epochs + 2
        self.total_units = 2 + cfg.seeds * per_seed + 1
        self.units = 0.0
        self._features: dict[str, Any] | None = None
        self._cat = None

    # -- plumbing ---------------------------------------------------------------------------------
    def log(self, msg: str) -> None:
        if self.cfg.progress:
            print(f"[experiment {time.perf_counter() - self.t0:7.1f}s] {msg}", file=sys.stderr, flush=True)

    def advance(self, units: float, msg: str) -> None:
        self.units = min(self.units + units, self.total_units)
        if self.on_progress is not None:
            self.on_progress(min(self.units / self.total_units, 1.0), msg)

    def check_cancel(self, where: str) -> None:
        if self.should_cancel is not None and self.should_cancel():
            raise Cancelled(f"experiment cancelled {where}")

    def catalogue(self):
        if self._cat is None:
            from curator.settings import data_roots
            from storage.catalogue import Catalogue

            # the experiment registers shards it wrote itself under `out`: allow that next to the
            # configured data roots (a server restricts registration to those)
            roots = data_roots()
            self._cat = Catalogue(self.catalogue_url, data_roots=None if roots is None else [*roots, self.out])
        return self._cat

    def close(self) -> None:
        self._close_pool()
        if self._cat is not None:
            self._cat.close()
            self._cat = None

    def seed_dir(self, seed: int) -> Path:
        return self.out / f"seed-{seed}"

    # -- step: splits -----------------------------------------------------------------------------
    def splits(self) -> dict:
        cfg = self.cfg
        f = self.out / "splits.json"
        if self.state.done("splits") and f.exists():
            return json.loads(f.read_text())
        ids = _scenario_ids(cfg.data)
        if not ids:
            raise EmptyInputError(cfg.data[0], "the training data hold no scenarios")
        perm = _perm(ids, cfg.split_seed, 0xE1)
        test, val = [], []
        if cfg.test_data is None:
            n_test = max(1, int(round(cfg.test_fraction * len(perm))))
            test, perm = perm[:n_test], perm[n_test:]
        if cfg.val_data is None:
            n_val = max(1, int(round(cfg.val_fraction * len(perm))))
            val, perm = perm[:n_val], perm[n_val:]
        else:
            val = _scenario_ids(cfg.val_data)
            if set(val) & set(ids):
                raise DataError(cfg.val_data[0], "validation scenarios also occur in the training data", "val_data")
        if cfg.test_data is not None:
            t_ids = _scenario_ids(cfg.test_data)
            if set(t_ids) & set(ids):
                raise DataError(cfg.test_data[0], "test scenarios also occur in the training data", "test_data")
        if cfg.max_val is not None and len(val) > cfg.max_val:
            val = _perm(val, cfg.split_seed, 0xE2)[: cfg.max_val]
        pool = perm
        if cfg.max_pool is not None and len(pool) > cfg.max_pool:
            pool = _perm(pool, cfg.split_seed, 0xE3)[: cfg.max_pool]
        n_pool = len(pool)
        n_seed = int(round(cfg.seed_fraction * n_pool))
        n_add = int(round(cfg.add_fraction * n_pool))
        if n_seed < 1:
            raise DataError(cfg.data[0], f"the training pool ({n_pool} scenarios) x seed_fraction "
                                         f"{cfg.seed_fraction:g} leaves an empty seed split", "seed_fraction")
        if n_add < 1:
            raise DataError(cfg.data[0], f"add_fraction {cfg.add_fraction:g} of the training pool ({n_pool} "
                                         f"scenarios) selects no scenario", "add_fraction")
        if n_add > n_pool - n_seed:
            raise DataError(cfg.data[0], f"the unlabelled pool has {n_pool - n_seed} scenarios, fewer than the "
                                         f"{n_add} requested (add_fraction {cfg.add_fraction:g} of a training pool of "
                                         f"{n_pool})", "add_fraction")
        test_path = None
        if cfg.test_data is None:
            test_path = str(self.out / "test")
            _write_subset_corpus(cfg.data, set(test), self.out / "test", "experiment-test", cfg.shard_size)
        d = {"pool": sorted(pool), "val": sorted(val), "test": sorted(test), "test_paths": cfg.test_data or [test_path],
             "val_paths": cfg.val_data or cfg.data, "n_pool": n_pool, "n_seed": n_seed, "n_add": n_add}
        atomic_write_json(f, d)
        self.state.finish("splits", {"n_pool": n_pool, "n_seed": n_seed, "n_add": n_add, "n_val": len(val),
                                     "n_test": len(test) if test else None})
        return d

    def seed_split(self, sp: dict, seed: int) -> tuple[list[str], list[str]]:
        perm = _perm(sp["pool"], seed, 0x5EED)
        return sorted(perm[: sp["n_seed"]]), sorted(perm[sp["n_seed"]:])

    # -- features (built once, shared by every seed) ------------------------------------------------
    def features(self, sp: dict) -> dict:
        if self._features is None:
            from curator.train import load_scene_features

            fcfg = _feature_config(self.cfg)
            pool_items = load_scene_features([Path(p) for p in self.cfg.data], fcfg, set(sp["pool"]))
            val_items = load_scene_features([Path(p) for p in sp["val_paths"]], fcfg, set(sp["val"]))
            by_id = {it.scenario_id: it for it in pool_items}
            val_items = sorted(val_items, key=lambda it: it.scenario_id)
            if not val_items:
                raise EmptyInputError(sp["val_paths"][0], "the validation set holds no scenarios")
            self._features = {"pool": by_id, "val": val_items}
        return self._features

    # -- trainings ------------------------------------------------------------------------------------
    def _task(self, seed: int, name: str, train_ids: list[str], init: Path | None, parent: str | None) -> dict:
        return {"config": self.cfg.to_dict(), "seed": seed, "name": name,
                "out": str(self.seed_dir(seed) / "models" / name), "train_ids": sorted(train_ids),
                "init": str(init) if init else None, "parent": parent}

    def _finish_training(self, step: str, task: dict) -> dict:
        run = Path(task["out"])
        hist = json.loads((run / "history.json").read_text())
        info = {"model": str(run / "model.pt"), "epochs_run": len(hist["history"]), "best": hist["best"],
                "num_train": len(task["train_ids"])}
        return self.state.finish(step, info)

    def train_inprocess(self, step: str, task: dict, sp: dict) -> dict:
        feats = self.features(sp)
        train_items = [feats["pool"][i] for i in task["train_ids"]]
        epochs = self.cfg.ft_epochs if task["init"] else self.cfg.epochs
        done_before = _history_len(Path(task["out"]))

        def on_epoch(row: dict) -> None:
            self.advance(1, f"seed {task['seed']}: {task['name']} epoch {row['epoch'] + 1}/{epochs} "
                            f"(val minFDE {row.get('val_minFDE', float('nan')):.3f})")
            self.check_cancel(f"after epoch {row['epoch'] + 1} of {task['name']} (seed {task['seed']})")

        self.advance(min(done_before, epochs), f"seed {task['seed']}: {task['name']} resumed")
        res = _run_training(task, train_items, feats["val"], on_epoch)
        self.advance(max(epochs - len(res.history), 0), f"seed {task['seed']}: {task['name']} stopped early")
        return self._finish_training(step, task)

    def _pool(self, sp: dict):
        """A persistent pool of ``workers`` spawned processes (1 torch thread each; features cached)."""
        if getattr(self, "_mp_pool", None) is None:
            self._mp_pool = mp.get_context("spawn").Pool(self.cfg.workers, initializer=_worker_init,
                                                         initargs=(self.cfg.threads,))
        return self._mp_pool

    def train_parallel(self, jobs: list[tuple[str, dict]], sp: dict) -> None:
        """Run independent trainings in the worker pool; poll progress from their history files."""
        paths = list(dict.fromkeys(list(self.cfg.data) + list(sp["val_paths"])))
        features_from = {"paths": paths, "pool_ids": sp["pool"], "val_ids": sp["val"]}
        pool = self._pool(sp)
        running = []
        for step, task in jobs:
            out = Path(task["out"])
            out.mkdir(parents=True, exist_ok=True)
            for f in ("done.json", "error.txt"):
                (out / f).unlink(missing_ok=True)
            running.append((pool.apply_async(_worker_main, (task, features_from)), step, task))
        seen: dict[str, int] = {}
        try:
            while running:
                time.sleep(0.5)
                for item in list(running):
                    res, step, task = item
                    n = _history_len(Path(task["out"]))
                    if n > seen.get(step, 0):
                        self.advance(n - seen.get(step, 0), f"seed {task['seed']}: {task['name']} epoch {n}")
                        seen[step] = n
                    if not res.ready():
                        continue
                    running.remove(item)
                    try:
                        res.get()
                    except Exception as e:
                        raise DataError(task["out"], f"training {task['name']} (seed {task['seed']}) failed: {e}") from None
                    epochs = self.cfg.ft_epochs if task["init"] else self.cfg.epochs
                    self.advance(max(epochs - seen.get(step, 0), 0), f"seed {task['seed']}: {task['name']} done")
                    self._finish_training(step, task)
                if running:
                    self.check_cancel("while training")
        except BaseException:
            self._close_pool(terminate=True)  # cancelled or failed: stop the others (last.pt lets them resume)
            raise

    def _close_pool(self, terminate: bool = False) -> None:
        p = getattr(self, "_mp_pool", None)
        if p is not None:
            if terminate:
                p.terminate()
            else:
                p.close()
            p.join()
            self._mp_pool = None

    # -- one seed -------------------------------------------------------------------------------------
    def run_seed(self, sp: dict, seed: int) -> dict:
        cfg = self.cfg
        sd = self.seed_dir(seed)
        seed_ids, unl_ids = self.seed_split(sp, seed)
        pfx = f"seed{seed}"
        # split
        if not self.state.done(f"{pfx}/split"):
            sd.mkdir(parents=True, exist_ok=True)
            atomic_write_json(sd / "split.json", {"seed": seed, "seed_split": seed_ids, "unlabelled": unl_ids})
            self.state.finish(f"{pfx}/split", {"seed_split": len(seed_ids), "unlabelled": len(unl_ids)})
        # base
        base_step = f"{pfx}/train/base"
        if not self.state.done(base_step):
            feats = self.features(sp)
            n_sup = _supervised([feats["pool"][i] for i in seed_ids])
            if n_sup == 0:
                raise DataError(cfg.data[0], f"the seed split of seed {seed} ({len(seed_ids)} scenarios) has no "
                                             f"scored agent with a full future: nothing to train the Base on",
                                "seed_split")
            self.train_inprocess(base_step, self._task(seed, "base", seed_ids, None, None), sp)
        else:
            self.advance(cfg.epochs, f"seed {seed}: base (done)")
        base_model = Path(self.state.get(base_step)["model"])
        self.check_cancel(f"after the Base of seed {seed}")
        # pool shards -> catalogue
        pool_step = f"{pfx}/pool"
        if not self.state.done(pool_step):
            info = _write_subset_corpus(cfg.data, set(unl_ids), sd / "pool", "experiment-pool", cfg.shard_size)
            recs = self.catalogue().register_corpus(sd / "pool", data_roots=None)
            info["shard_ids"] = [r.id for r in recs]
            self.state.finish(pool_step, info)
        shard_ids = self.state.get(pool_step)["shard_ids"]
        self.advance(1, f"seed {seed}: pool registered ({len(shard_ids)} shards)")
        self.check_cancel(f"after writing the pool of seed {seed}")
        # score
        score_step = f"{pfx}/score"
        if not self.state.done(score_step):
            from curator.score import register_model, score

            cat = self.catalogue()
            run_id = self.state.partial(score_step)
            if run_id is None:
                model_id = register_model(cat, base_model, stage="candidate").id
                run = cat.create_scoring_run(model_id, shard_ids)
                run_id = self.state.partial(score_step, run.id)
            run = score(cat, run_id=run_id, scores_root=self.scores_root, batch_size=cfg.score_batch_size,
                        progress=cfg.progress, should_cancel=self.should_cancel)
            if run.status == "running":
                raise Cancelled(f"experiment cancelled while scoring the pool of seed {seed} (run {run.id})")
            if run.status != "succeeded":
                raise DataError(sd / "pool", f"scoring run {run.id} {run.status}: {run.error}")
            self.state.finish(score_step, {"run_id": run.id, "rows": run.rows, "model_id": run.model_id})
        run_id = self.state.get(score_step)["run_id"]
        self.advance(2, f"seed {seed}: pool scored (run {run_id})")
        self.check_cancel(f"after scoring seed {seed}")
        # selections
        from curator.select import Manifest, select
        from storage.scores import ScoreStore

        manifests: dict[str, Manifest] = {}
        for strat in cfg.strategies:
            step = f"{pfx}/select/{strat}"
            mpath = sd / "selections" / f"{strat}.json"
            if self.state.done(step) and mpath.exists():
                manifests[strat] = Manifest.read_json(mpath)
                continue
            with ScoreStore(self.scores_root) as store:
                try:
                    man = select(store, self.catalogue(), run_id, strat, str(sp["n_add"]), seed=seed, agg=cfg.agg,
                                 manifest_uri=str(mpath.resolve()))
                except DataError as e:
                    raise type(e)(e.path, f"selecting {sp['n_add']} scenarios ({strat}, seed {seed}) from the "
                                          f"scored pool: {e.problem}", e.field) from None
            man.write_json(mpath)
            man.write_parquet_ids(mpath.with_suffix(".parquet"))
            manifests[strat] = man
            self.state.finish(step, {"manifest": str(mpath), "content_sha256": man.content_sha256,
                                     "selection_id": man.selection_id, "selected": len(man.scenario_ids)})
            self.advance(0.2, f"seed {seed}: selected {len(man.scenario_ids)} by {strat}")
        self.check_cancel(f"after selecting for seed {seed}")
        # continued trainings + full
        jobs: list[tuple[str, dict]] = []
        for strat in cfg.strategies:
            jobs.append((f"{pfx}/train/{strat}",
                         self._task(seed, strat, seed_ids + manifests[strat].scenario_ids, base_model,
                                    f"selection {manifests[strat].content_sha256[:12]}")))
        all_ids = seed_ids + unl_ids
        for mode in cfg.full:
            jobs.append((f"{pfx}/train/full-{mode}",
                         self._task(seed, f"full-{mode}", all_ids, base_model if mode == "base" else None, None)))
        todo = []
        for step, task in jobs:
            if self.state.done(step):
                self.advance(self.cfg.ft_epochs if task["init"] else self.cfg.epochs, f"{step} (done)")
            else:
                todo.append((step, task))
        if cfg.workers > 1 and len(todo) > 1:
            self.train_parallel(todo, sp)
        else:
            for step, task in todo:
                self.train_inprocess(step, task, sp)
                self.check_cancel(f"after {step}")
        # evaluate
        eval_step = f"{pfx}/eval"
        names = ["base"] + list(cfg.strategies) + [f"full-{m}" for m in cfg.full]
        if not self.state.done(eval_step):
            from curator.evaluate import evaluate

            models = [Path(self.state.get(f"{pfx}/train/{n}")["model"]) for n in names]
            test = sp["test_paths"]
            if len(test) != 1:
                raise DataError(test[0], "evaluation needs a single test corpus directory", "test_data")
            rep = evaluate(Path(test[0]), models, None, None, sd / "eval", batch_size=cfg.eval_batch_size,
                           threads=cfg.threads, plots=cfg.eval_plots and seed == cfg.first_seed, seed=seed)
            metrics = {}
            for n, row in zip(names, rep["rows"]):
                metrics[n] = {k: row.get(k) for k in METRICS + ("agents",)}
            self.state.finish(eval_step, {"metrics": _json_safe(metrics), "agents": rep["num_agents"],
                                          "scenarios": rep["num_scenarios"]})
        self.advance(2, f"seed {seed}: evaluated")
        return {"seed": seed, "metrics": self.state.get(eval_step)["metrics"], "run_id": run_id,
                "manifests": {s: m for s, m in manifests.items()}, "seed_ids": seed_ids, "unlabelled": unl_ids,
                "histories": {n: json.loads((sd / "models" / n / "history.json").read_text())["history"]
                              for n in names}}

    # -- the whole thing --------------------------------------------------------------------------------
    def run(self) -> dict:
        cfg = self.cfg
        import torch

        prev = torch.get_num_threads()
        torch.set_num_threads(cfg.threads)
        try:
            self.check_cancel("before it started")
            sp = self.splits()
            self.advance(2, f"splits: pool {sp['n_pool']}, seed split {sp['n_seed']}, add {sp['n_add']}, "
                            f"val {len(sp['val'])}")
            per_seed = []
            for seed in cfg.seed_values:
                self.check_cancel(f"before seed {seed}")
                per_seed.append(self.run_seed(sp, seed))
            self.check_cancel("before the report")
            results = build_results(self, sp, per_seed)
            write_report(self.out, results)
            self.state.finish("report", {"results": str(self.out / "results.json")})
            self.advance(1, "report written")
            return results
        finally:
            torch.set_num_threads(prev)
            self.close()


# ---------------------------------------------------------------------------------------------
# results, investigation, report
# ---------------------------------------------------------------------------------------------
def _row_labels(cfg: ExperimentConfig) -> list[tuple[str, str]]:
    """(model name, table label) in table order."""
    pct = lambda f: f"{100 * f:g}%"  # noqa: E731
    rows = [("base", f"Base ({pct(cfg.seed_fraction)})")]
    for s in cfg.strategies:
        rows.append((s, f"{STRATEGY_NAMES[s]} {pct(cfg.seed_fraction + cfg.add_fraction)}"))
    for m in cfg.full:
        rows.append((f"full-{m}", f"Full 100% ({'scratch' if m == 'scratch' else 'from Base'})"))
    return rows


def _score_table(store, run_id: int):
    import pyarrow.parquet as pq

    snap = store.snapshot(run_id)
    cols = ["scenario_id", "scored", "behaviour", "u_agent", "minADE"]
    t = pq.read_table(list(snap.files))
    t = t.select([c for c in cols + ["rarity"] if c in t.column_names])
    return snap, t


def _behaviour_mix(t, selections: dict[str, list[str]]) -> dict | None:
    """Behaviour shares among the scored agents of each selection vs the whole unlabelled pool."""
    if "behaviour" not in t.column_names:
        return None
    scored = np.asarray(t.column("scored").to_numpy(zero_copy_only=False), bool)
    beh = np.asarray([b or "" for b in t.column("behaviour").to_pylist()], dtype=object)[scored]
    sid = np.asarray(t.column("scenario_id").to_pylist(), dtype=object)[scored]
    if not (beh != "").any():
        return None
    names = sorted(set(beh) - {""})
    pool_counts = {b: int((beh == b).sum()) for b in names}
    n_pool = int((beh != "").sum())
    out = {"pool": {"agents": n_pool, "share": {b: pool_counts[b] / n_pool for b in names}}}
    rar = None
    if "rarity" in t.column_names:
        r = np.asarray([x or "" for x in t.column("rarity").to_pylist()], dtype=object)[scored]
        scen_rare = {s: v == "rare" for s, v in zip(sid, r)}
        rar = scen_rare
        out["pool"]["rare_scenario_share"] = float(np.mean(list(scen_rare.values()))) if scen_rare else None
    for strat, ids in selections.items():
        m = np.isin(sid, np.asarray(ids, dtype=object)) & (beh != "")
        n = int(m.sum())
        share = {b: (int((beh[m] == b).sum()) / n if n else 0.0) for b in names}
        lift = {b: (share[b] / out["pool"]["share"][b] if out["pool"]["share"][b] else None) for b in names}
        rare_pool = 1.0 - out["pool"]["share"].get("lane_keeping", 0.0)
        rare_sel = 1.0 - share.get("lane_keeping", 0.0)
        out[strat] = {"agents": n, "share": share, "lift": lift, "non_lane_keeping_share": rare_sel,
                      "non_lane_keeping_lift": rare_sel / rare_pool if rare_pool else None}
        if rar is not None:
            out[strat]["rare_scenario_share"] = float(np.mean([rar.get(s, False) for s in ids])) if ids else None
    return out


def _nn_dist(x: np.ndarray) -> np.ndarray:
    """Distance of every row to its nearest other row (Euclidean)."""
    x = x.astype(np.float64)
    sq = (x * x).sum(1)
    d2 = sq[:, None] + sq[None, :] - 2 * x @ x.T
    np.fill_diagonal(d2, np.inf)
    return np.sqrt(np.maximum(d2.min(1), 0.0))


def _investigate(runner: _Runner, sp: dict, seed_res: dict) -> dict:
    """Per seed: U-error rank correlation on the pool, what each selection picked (error of the
    picks, overlap with the error oracle), near-duplicates among the picks (latent NN distances)."""
    from storage.scores import ScoreStore

    cfg = runner.cfg
    run_id = seed_res["run_id"]
    sel = {s: m.scenario_ids for s, m in seed_res["manifests"].items()}
    out: dict[str, Any] = {}
    with ScoreStore(runner.scores_root) as store:
        snap, t = _score_table(store, run_id)
        out["spearman_agent"] = store.correlation(run_id, "u_agent", ("minADE", "minFDE"), level="agent")["spearman"]
        out["spearman_scenario"] = store.correlation(run_id, "u_agent", ("minADE", "minFDE"), level="scenario",
                                                     agg=cfg.agg)["spearman"]
        # per-scenario pool error (max over scored agents, like the error strategy) and U
        scored = np.asarray(t.column("scored").to_numpy(zero_copy_only=False), bool)
        sid = np.asarray(t.column("scenario_id").to_pylist(), dtype=object)[scored]
        err = np.asarray(t.column("minADE").to_numpy(zero_copy_only=False), np.float64)[scored]
        uu = np.asarray(t.column("u_agent").to_numpy(zero_copy_only=False), np.float64)[scored]
        scen_err: dict[str, float] = {}
        for s, e in zip(sid, err):
            if np.isfinite(e):
                scen_err[s] = max(scen_err.get(s, -np.inf), e)
        pool_mean_err = float(np.mean(list(scen_err.values()))) if scen_err else None
        out["pool_scenario_minADE_mean"] = pool_mean_err
        out["pool_agents"] = int(scored.sum())
        out["u_agent_pool"] = {"median": float(np.median(uu)), "p90": float(np.quantile(uu, 0.9))} if uu.size else None
        err_sel = set(sel.get("error", []))
        n_unl = len(seed_res["unlabelled"])
        picks: dict[str, Any] = {}
        lat_ids = sorted({i for ids in sel.values() for i in ids})
        latent = None
        try:
            with store.scenario_pool(snap, agg=cfg.agg, latent=True) as pool:
                latent = dict(zip(lat_ids, pool.latent(lat_ids)))
        except DataError:
            latent = None
        nn_random = None
        if latent is not None and "random" in sel:
            nn_random = _nn_dist(np.stack([latent[i] for i in sel["random"]]))
        for s, ids in sel.items():
            e = [scen_err[i] for i in ids if i in scen_err]
            d: dict[str, Any] = {"selected": len(ids),
                                 "pool_minADE_of_picks": float(np.mean(e)) if e else None,
                                 "pool_minADE_ratio": (float(np.mean(e)) / pool_mean_err) if e and pool_mean_err else None}
            if err_sel:
                d["overlap_with_error_picks"] = len(set(ids) & err_sel) / max(len(ids), 1)
            if latent is not None and len(ids) > 1:
                nn = _nn_dist(np.stack([latent[i] for i in ids]))
                d["latent_nn_dist_mean"] = float(nn.mean())
                if nn_random is not None:
                    d["latent_nn_dist_vs_random"] = float(nn.mean() / max(nn_random.mean(), 1e-12))
                    thr = 0.5 * float(np.median(nn_random))
                    d["near_duplicate_share"] = float((nn < thr).mean())
            picks[s] = d
        out["picks"] = picks
        out["random_overlap_expectation"] = sp["n_add"] / max(n_unl, 1)
        out["behaviour_mix"] = _behaviour_mix(t, sel)
    return out


def build_results(runner: _Runner, sp: dict, per_seed: list[dict]) -> dict:
    cfg = runner.cfg
    labels = _row_labels(cfg)
    seeds = [r["seed"] for r in per_seed]
    rows = {}
    for name, label in labels:
        rows[label] = {"model": name, "metrics": {m: mean_std([r["metrics"][name].get(m) for r in per_seed])
                                                  for m in METRICS}}
    paired: dict[str, dict] = {}
    for ref_name, ref_label in (("random", "Random"), ("base", "Base")):
        if ref_name not in cfg.strategies and ref_name != "base":
            continue
        block = {}
        for name, label in labels:
            if name == ref_name:
                continue
            block[label] = {m: paired_ci([r["metrics"][name][m] for r in per_seed],
                                         [r["metrics"][ref_name][m] for r in per_seed]) for m in METRICS}
        paired[f"vs {ref_label}"] = block
    inv = [_investigate(runner, sp, r) for r in per_seed]

    def avg(path: Callable[[dict], Any]) -> dict:
        vals = []
        for i in inv:
            try:
                v = path(i)
            except (KeyError, TypeError):
                v = None
            if v is not None:
                vals.append(v)
        return mean_std(vals)

    summary: dict[str, Any] = {
        "spearman_u_minADE_agent": avg(lambda i: i["spearman_agent"]["minADE"]),
        "spearman_u_minADE_scenario": avg(lambda i: i["spearman_scenario"]["minADE"]),
        "spearman_u_minFDE_agent": avg(lambda i: i["spearman_agent"]["minFDE"]),
        "picks": {s: {k: avg(lambda i, s=s, k=k: i["picks"][s][k])
                      for k in ("pool_minADE_ratio", "overlap_with_error_picks", "latent_nn_dist_vs_random",
                                "near_duplicate_share")} for s in cfg.strategies},
        "random_overlap_expectation": avg(lambda i: i["random_overlap_expectation"]),
    }
    mixes = [i["behaviour_mix"] for i in inv if i["behaviour_mix"]]
    behaviour = None
    if mixes:
        names = sorted(mixes[0]["pool"]["share"])
        behaviour = {"pool": {b: mean_std([m["pool"]["share"].get(b, 0.0) for m in mixes])["mean"] for b in names},
                     "pool_rare_scenario_share": mean_std([m["pool"].get("rare_scenario_share") for m in mixes])["mean"],
                     "selections": {}}
        for s in cfg.strategies:
            behaviour["selections"][s] = {
                "share": {b: mean_std([m[s]["share"].get(b, 0.0) for m in mixes])["mean"] for b in names},
                "lift": {b: mean_std([m[s]["lift"].get(b) for m in mixes])["mean"] for b in names},
                "non_lane_keeping_lift": mean_std([m[s]["non_lane_keeping_lift"] for m in mixes])["mean"],
                "rare_scenario_share": mean_std([m[s].get("rare_scenario_share") for m in mixes])["mean"]}
    st = runner.state.d["steps"]
    res = {
        "experiment": "importance-sampling",
        "date": datetime.now(timezone.utc).strftime("%Y-%m-%d"),
        "git_commit": _git_commit(),
        "config": cfg.to_dict(),
        "splits": {k: sp[k] for k in ("n_pool", "n_seed", "n_add")} | {"n_val": len(sp["val"]),
                                                                        "n_test": len(sp["test"]) or None,
                                                                        "test": sp["test_paths"]},
        "test_agents": st[f"seed{seeds[0]}/eval"]["agents"],
        "seeds": seeds,
        "row_order": [label for _, label in labels],
        "rows": rows,
        "paired": paired,
        "per_seed": {str(r["seed"]): {"metrics": r["metrics"], "scoring_run": r["run_id"],
                                      "selections": {s: {"content_sha256": m.content_sha256,
                                                         "selection_id": m.selection_id,
                                                         "count": len(m.scenario_ids)}
                                                     for s, m in r["manifests"].items()},
                                      "epochs_run": {n: len(h) for n, h in r["histories"].items()},
                                      "investigation": inv[k]}
                     for k, r in enumerate(per_seed)},
        "investigation": summary,
        "behaviour_mix": behaviour,
        "catalogue": runner.catalogue_url,
        "scores": str(runner.scores_root),
        "elapsed_s_this_invocation": round(time.perf_counter() - runner.t0, 1),
        "table_note": "Full 100% is reported twice: trained from scratch and continued from the Base, both with "
                      "the same epoch budget as the other rows.",
    }
    res = _json_safe(res)
    res["_histories"] = {str(r["seed"]): r["histories"] for r in per_seed}  # for the plots; dropped from the file
    return res


def _fmt(ms: dict, digits: int = 3) -> str:
    if ms.get("mean") is None:
        return "n/a"
    return f"{ms['mean']:.{digits}f} ± {ms['std']:.{digits}f}"


def _fmt_ci(c: dict, digits: int = 3) -> str:
    if c.get("mean") is None:
        return "n/a"
    if c.get("ci_low") is None:
        return f"{c['mean']:+.{digits}f}"
    return f"{c['mean']:+.{digits}f} [{c['ci_low']:+.{digits}f}, {c['ci_high']:+.{digits}f}]"


def table_markdown(results: dict) -> str:
    cols = TABLE_METRICS
    head = "| row | " + " | ".join(METRIC_LABELS.get(c, c) for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for label in results["row_order"]:
        ms = results["rows"][label]["metrics"]
        lines.append(f"| {label} | " + " | ".join(_fmt(ms[c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def paired_markdown(results: dict, ref: str = "vs Random") -> str:
    block = results["paired"].get(ref)
    if not block:
        return ""
    cols = TABLE_METRICS
    lines = [f"| row − {ref[3:]} | " + " | ".join(METRIC_LABELS.get(c, c) for c in cols) + " |",
             "|" + "---|" * (len(cols) + 1)]
    for label in results["row_order"]:
        if label in block:
            lines.append(f"| {label} | " + " | ".join(_fmt_ci(block[label][c]) for c in cols) + " |")
    return "\n".join(lines) + "\n"


def _verdict(c: dict) -> str:
    if c.get("ci_low") is None:
        return "one seed: no interval"
    if c["ci_high"] < 0:
        return "lower (better), the 95 % CI excludes 0"
    if c["ci_low"] > 0:
        return "higher (worse), the 95 % CI excludes 0"
    return "not distinguishable (the 95 % CI contains 0)"


def findings(results: dict) -> list[str]:
    """Plain-language findings computed from the numbers (no hand-written claims)."""
    cfg = results["config"]
    out = []
    vr = results["paired"].get("vs Random", {})
    vb = results["paired"].get("vs Base", {})
    for label in results["row_order"]:
        if label in vr and not label.startswith("Base"):
            c = vr[label]["minADE"]
            out.append(f"{label} vs Random, minADE: {_fmt_ci(c)} m — {_verdict(c)}; minFDE: "
                       f"{_fmt_ci(vr[label]['minFDE'])} m — {_verdict(vr[label]['minFDE'])}.")
    full_labels = [lb for lb in results["row_order"] if lb.startswith("Full")]
    unc = next((lb for lb in results["row_order"] if lb.startswith("Uncertainty ")), None)
    if unc and full_labels:
        for fl in full_labels:
            a = results["rows"][unc]["metrics"]["minADE"]["values"]
            b = results["rows"][fl]["metrics"]["minADE"]["values"]
            c = paired_ci(a, b)
            out.append(f"{unc} vs {fl}, minADE: {_fmt_ci(c)} m — {_verdict(c)}.")
    for fl in full_labels:
        if fl in vb:
            c = vb[fl]["minADE"]
            if c.get("ci_high") is None:
                tail = ""
            elif c["ci_high"] < 0:
                tail = " More labelled data helps, so which scenarios are added can matter."
            else:
                tail = (" With these seeds even doubling the labelled data is not resolved, so a difference between "
                        "two choices of the added 25 % (a smaller effect) cannot be resolved either.")
            out.append(f"Value of data: {fl} vs Base (twice the labelled data), minADE {_fmt_ci(c)} m — "
                       f"{_verdict(c)}." + tail)
    inv = results["investigation"]
    rho = inv["spearman_u_minADE_agent"]["mean"]
    rho_s = inv["spearman_u_minADE_scenario"]["mean"]
    if rho is not None:
        strength = "strong" if rho >= 0.6 else "moderate" if rho >= 0.35 else "weak"
        out.append(f"U vs error on the pool (Base model): Spearman {rho:.2f} per agent, "
                   f"{rho_s:.2f} per scenario ({cfg['agg']}) — a {strength} rank correlation.")
    picks = inv["picks"]
    for s in cfg["strategies"]:
        p = picks.get(s, {})
        bits = []
        if p.get("pool_minADE_ratio", {}).get("mean") is not None:
            bits.append(f"pool error of its picks x{p['pool_minADE_ratio']['mean']:.2f} the pool mean")
        if s != "error" and p.get("overlap_with_error_picks", {}).get("mean") is not None:
            bits.append(f"{100 * p['overlap_with_error_picks']['mean']:.0f} % shared with the error picks "
                        f"(random: {100 * inv['random_overlap_expectation']['mean']:.0f} %)")
        if s != "random" and p.get("latent_nn_dist_vs_random", {}).get("mean") is not None:
            bits.append(f"latent nearest-neighbour distance x{p['latent_nn_dist_vs_random']['mean']:.2f} of random's, "
                        f"{100 * p['near_duplicate_share']['mean']:.0f} % near-duplicates (NN < half random's median)")
        if bits:
            out.append(f"{STRATEGY_NAMES[s]} picks: " + "; ".join(bits) + ".")
    bm = results.get("behaviour_mix")
    if bm:
        for s, d in bm["selections"].items():
            if d.get("non_lane_keeping_lift") is not None:
                out.append(f"{STRATEGY_NAMES[s]}: non-lane-keeping agents x{d['non_lane_keeping_lift']:.2f} their pool "
                           f"share; rare scenes {100 * (d['rare_scenario_share'] or 0):.0f} % "
                           f"(pool {100 * (bm['pool_rare_scenario_share'] or 0):.0f} %).")
    return out


def _plot_learning_curves(results: dict, path: Path) -> Path:
    from curator.plots import _plt

    plt = _plt()
    hist = results["_histories"]
    order = [(n, lb) for n, lb in ((results["rows"][lb]["model"], lb) for lb in results["row_order"])]
    colours = plt.get_cmap("tab10")
    fig, axes = plt.subplots(1, 2, figsize=(13, 4.6))
    ax = axes[0]
    for k, (name, label) in enumerate(order):
        for j, (seed, h) in enumerate(sorted(hist.items())):
            rows = h[name]
            offset = 0 if name in ("base", "full-scratch") else len(h["base"])
            ep = [offset + r["epoch"] + 1 for r in rows]
            v = [r.get("val_minFDE", np.nan) for r in rows]
            ax.plot(ep, v, color=colours(k % 10), alpha=0.8, lw=1.6 if j == 0 else 0.8, marker="o",
                    ms=3 if j == 0 else 2, label=label if j == 0 else None)
    ax.set_xlabel("epoch (continuations start after the Base)")
    ax.set_ylabel("validation minFDE (m)")
    ax.set_title("Learning curves (every seed; thick: first seed)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    ax = axes[1]
    cfg = results["config"]
    for k, (name, label) in enumerate(order):
        ms = results["rows"][label]["metrics"]["minADE"]
        frac = cfg["seed_fraction"] if name == "base" else 1.0 if name.startswith("full") else \
            cfg["seed_fraction"] + cfg["add_fraction"]
        jitter = 0.004 * (k - len(order) / 2)
        ax.errorbar([100 * (frac + jitter)], [ms["mean"]], yerr=[ms["std"]], fmt="o", capsize=4,
                    color=colours(k % 10), label=label)
    ax.set_xlabel("labelled share of the training pool (%)")
    ax.set_ylabel("test minADE (m), mean ± std over seeds")
    ax.set_title("Test error vs labelled data")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _plot_behaviour_mix(results: dict, path: Path) -> Path | None:
    bm = results.get("behaviour_mix")
    if not bm:
        return None
    from curator.plots import _plt

    plt = _plt()
    names = sorted(bm["pool"], key=lambda b: -bm["pool"][b])
    strats = list(bm["selections"])
    fig, ax = plt.subplots(figsize=(12, 4.6))
    w = 0.8 / max(len(strats), 1)
    x = np.arange(len(names))
    colours = plt.get_cmap("tab10")
    for k, s in enumerate(strats):
        lift = [bm["selections"][s]["lift"].get(b) or 0.0 for b in names]
        ax.bar(x + (k - (len(strats) - 1) / 2) * w, lift, w, label=STRATEGY_NAMES[s], color=colours((k + 1) % 10))
    ax.axhline(1.0, color="k", lw=1, ls="--")
    ax.set_xticks(x)
    ax.set_xticklabels([f"{b}\n(pool {100 * bm['pool'][b]:.1f}%)" for b in names], fontsize=8)
    ax.set_ylabel("share in selection / share in pool")
    ax.set_title("Behaviour mix of each selection against the unlabelled pool (scored agents, mean over seeds)")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_report(out: Path, results: dict) -> dict:
    """results.json, table.md, report.md and the PNGs into ``out``."""
    out = Path(out)
    plots = [_plot_learning_curves(results, out / "learning_curves.png").name]
    bp = _plot_behaviour_mix(results, out / "behaviour_mix.png")
    if bp is not None:
        plots.append(bp.name)
    results.pop("_histories", None)
    results["plots"] = plots
    results["findings"] = findings(results)
    atomic_write_json(out / "results.json", results)
    table = table_markdown(results)
    atomic_write_bytes(out / "table.md", table.encode())
    cfg = results["config"]
    sp = results["splits"]
    lines = [
        "# Importance-sampling experiment",
        "",
        f"Produced {results['date']} from commit `{results['git_commit']}`; seeds {results['seeds']}; "
        f"training pool {sp['n_pool']} scenarios (seed split {sp['n_seed']}, "
        f"{sp['n_add']} added per strategy = {100 * cfg['add_fraction']:g}% of the pool), validation {sp['n_val']}, "
        f"test {results['test_agents']} agents ({', '.join(map(str, sp['test']))}).",
        f"Model: {cfg['head']} HiVT {json.dumps(cfg['model'])}, {cfg['epochs']} epochs (continuations "
        f"{cfg['finetune_epochs'] or cfg['epochs']}), patience {cfg['patience']}, batch {cfg['batch_size']}, "
        f"lr {cfg['lr']:g}; features {json.dumps(cfg['features'])}; selection by per-scenario {cfg['agg']} U.",
        "",
        "## Table II (test set, mean ± std over seeds)",
        "",
        table,
        results["table_note"],
        "R-AUC: area under the Shifts rejection curve of the row's own U_agent (lower is better).",
        "",
        "## Paired difference against Random (mean over seeds [95 % t interval]; negative = better)",
        "",
        paired_markdown(results, "vs Random"),
        "## Paired difference against the Base",
        "",
        paired_markdown(results, "vs Base"),
        "## Findings",
        "",
        *[f"- {f}" for f in results["findings"]],
        "",
    ]
    bm = results.get("behaviour_mix")
    if bm:
        names = sorted(bm["pool"], key=lambda b: -bm["pool"][b])
        lines += ["## Behaviour mix of the selections (scored agents; lift = share in selection / share in pool)",
                  "", "| behaviour | pool share | " + " | ".join(STRATEGY_NAMES[s] for s in bm["selections"]) + " |",
                  "|" + "---|" * (len(bm["selections"]) + 2)]
        for b in names:
            cells = []
            for s in bm["selections"]:
                sh = bm["selections"][s]["share"][b]
                lf = bm["selections"][s]["lift"][b]
                cells.append(f"{100 * sh:.1f}% (x{lf:.2f})" if lf is not None else f"{100 * sh:.1f}%")
            lines.append(f"| {b} | {100 * bm['pool'][b]:.1f}% | " + " | ".join(cells) + " |")
        lines += ["", "![behaviour mix](behaviour_mix.png)", ""]
    inv = results["investigation"]
    lines += ["## Investigation (pool scored by each seed's Base)", "",
              "| strategy | pool error of picks / pool mean | shared with error picks | latent NN distance / random's "
              "| near-duplicate share |", "|---|---|---|---|---|"]
    for s in cfg["strategies"]:
        p = inv["picks"][s]
        lines.append(f"| {STRATEGY_NAMES[s]} | {_fmt(p['pool_minADE_ratio'], 2)} | "
                     f"{_fmt(p['overlap_with_error_picks'], 2)} | {_fmt(p['latent_nn_dist_vs_random'], 2)} | "
                     f"{_fmt(p['near_duplicate_share'], 2)} |")
    lines += ["", f"Spearman(U_agent, minADE) over pool agents: {_fmt(inv['spearman_u_minADE_agent'], 2)}; per scenario: "
                  f"{_fmt(inv['spearman_u_minADE_scenario'], 2)}; Spearman(U_agent, minFDE) per agent: "
                  f"{_fmt(inv['spearman_u_minFDE_agent'], 2)}. Random overlap expectation with the error picks: "
                  f"{_fmt(inv['random_overlap_expectation'], 2)}.",
              "", "![learning curves](learning_curves.png)", "",
              "## Files", "",
              "- `results.json`: every number above, per seed (metrics, scoring run, selection hashes, epochs run).",
              "- `seed-<s>/selections/<strategy>.json`: the selection manifests (also in the catalogue).",
              "- `seed-<s>/models/<row>/`: checkpoints and histories; `seed-<s>/eval/`: the evaluation suite's report.",
              f"- catalogue `{results['catalogue']}`, score store `{results['scores']}`.", ""]
    atomic_write_bytes(out / "report.md", "\n".join(lines).encode())
    return results


def run_importance_sampling(cfg: ExperimentConfig, out: Path, catalogue_url: str | None = None,
                            scores_root: Path | None = None,
                            on_progress: Callable[[float, str], None] | None = None,
                            should_cancel: Callable[[], bool] | None = None) -> dict:
    """Run (or resume) the experiment into ``out``; returns the results.json content.

    The catalogue defaults to ``sqlite:///<out>/catalogue.db`` and the score store to
    ``<out>/scores``. ``on_progress(fraction, message)`` is called after every step and epoch;
    ``should_cancel()`` is polled between them and raises :class:`curator.score.Cancelled`
    (finished steps stay recorded: running again with the same ``out`` resumes).
    """
    if isinstance(cfg, dict):
        cfg = ExperimentConfig.from_dict(cfg)
    cfg.validate()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "config.json", cfg.to_dict())
    return _Runner(cfg, out, catalogue_url, scores_root, on_progress, should_cancel).run()


__all__ = ["ExperimentConfig", "run_importance_sampling", "paired_ci", "mean_std", "Cancelled"]
