"""The experiment's configuration: every knob, its validation, and the names of rows and metrics."""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import NoReturn

from curator.select import STRATEGIES
from model.decoder import HEADS
from model.features import FeatureConfig
from model.hivt import ModelConfig
from storage.errors import ValueRangeError

STRATEGY_NAMES = {"random": "Random", "error": "Error", "uncertainty": "Uncertainty",
                  "uncertainty-diverse": "Uncertainty-diverse", "novelty": "Novelty",
                  "uncertainty-novelty": "U+novelty"}
DEFAULT_STRATEGIES = ("random", "error", "uncertainty", "uncertainty-diverse")
# strategies that rank by the Base's latent density: the Base's training fits it (model.novelty)
NOVELTY_STRATEGIES = ("novelty", "uncertainty-novelty")
SCENARIOS = ("iid", "shift")
SCHEDULES = ("cosine", "constant", "plateau")
METRICS = ("minADE", "wADE", "minFDE", "wFDE", "MR", "minADE_RAUC", "wADE_RAUC", "ECE")
TABLE_METRICS = ("minADE", "wADE", "minFDE", "wFDE", "MR", "minADE_RAUC", "wADE_RAUC")
METRIC_LABELS = {"minADE_RAUC": "minADE R-AUC", "wADE_RAUC": "wADE R-AUC"}
FULL_MODES = ("scratch", "base")
AGGREGATIONS = ("max", "mean", "focal")
# knobs that may differ between a run and its resumption: speed only, or which seeds are reported
# (every step of a seed is keyed by the seed, so ``seeds=5`` on a finished 3-seed run adds seeds 3, 4)
RUNTIME_FIELDS = ("workers", "threads", "progress", "seeds", "first_seed")
# ModelConfig fields the experiment sets itself (from the data and ``head``), not overridable
_FIXED_MODEL_FIELDS = {"num_observed", "num_future", "head"}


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
    # the learning curve: every strategy adds each of these fractions of the pool (None: [add_fraction])
    budgets: list[float] | None = None
    # "iid": the seed split is a seeded random draw of the pool; "shift": it is drawn only from the
    # scenarios whose location (curator.experiment.locations) is in seed_locations
    scenario: str = "iid"
    seed_locations: list[str] | None = None
    strategies: list[str] = field(default_factory=lambda: list(DEFAULT_STRATEGIES))
    full: list[str] = field(default_factory=lambda: list(FULL_MODES))  # Full rows: from scratch / from Base
    head: str = "evidential"
    epochs: int = 8
    finetune_epochs: int | None = None  # None: the same budget as the Base
    patience: int = 10
    batch_size: int = 32
    lr: float = 5e-4
    finetune_lr: float | None = None  # None: lr
    # the learning-rate schedule and early stopping of every training (curator.train.TrainConfig);
    # protocol v2 uses the reference recipes' plateau schedule, so early stopping ends each row
    schedule: str = "cosine"
    plateau_patience: int = 3
    min_delta: float = 1e-3
    model: dict = field(default_factory=dict)  # ModelConfig overrides (embed_dim, num_modes, ...)
    features: dict = field(default_factory=dict)  # FeatureConfig overrides (max_lane_vectors, ...)
    agg: str = "max"  # per-scenario aggregation of U for selection
    score_batch_size: int = 32
    eval_batch_size: int = 32
    eval_plots: bool = False  # curator.evaluate's galleries / t-SNE per seed (slow)
    shard_size: int = 500  # scenarios per pool shard
    threads: int = 1  # torch intra-op threads per process
    workers: int = 1  # processes for the independent trainings (Full-scratch beside the Base) and the evaluation
    progress: bool = False  # tqdm bars on stderr

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))

    @classmethod
    def from_dict(cls, d: dict) -> ExperimentConfig:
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

    # -- validation (normalises in place: paths to str lists, numbers to float, lists from "a,b") ----
    def validate(self) -> ExperimentConfig:
        self._validate_data()
        self._validate_fractions()
        self._validate_rows()
        self._validate_training()
        self._validate_overrides()
        self._validate_runtime()
        return self

    def _bad(self, name: str, problem: str) -> NoReturn:
        raise ValueRangeError("experiment config", f"{name}={getattr(self, name)!r}: {problem}", name)

    def _paths(self, name: str, required: bool) -> None:
        v = getattr(self, name)
        if v is None and not required:
            return
        if isinstance(v, (str, Path)):
            v = [v]
        if not isinstance(v, (list, tuple)) or not all(isinstance(p, (str, Path)) for p in v):
            self._bad(name, "must be a list of corpus paths")
        if required and not v:
            self._bad(name, "needs at least one corpus directory")
        setattr(self, name, [str(p) for p in v])

    def _integer(self, name: str, lo: int, none_ok: bool = False) -> None:
        v = getattr(self, name)
        if v is None and none_ok:
            return
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            self._bad(name, f"must be an integer >= {lo}")

    def _number(self, name: str, lo: float, hi: float, lo_open: bool = True, none_ok: bool = False) -> None:
        v = getattr(self, name)
        if v is None and none_ok:
            return
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self._bad(name, "must be a number")
        if (v <= lo if lo_open else v < lo) or v > hi:
            self._bad(name, f"must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]")
        setattr(self, name, float(v))

    def _flag(self, name: str) -> None:
        if not isinstance(getattr(self, name), bool):
            self._bad(name, "must be true or false")

    def _names(self, name: str) -> None:
        """A comma-separated string (the CLI's form) -> a list."""
        v = getattr(self, name)
        if isinstance(v, str):
            setattr(self, name, [s.strip() for s in v.split(",") if s.strip()])

    def _validate_data(self) -> None:
        self._paths("data", True)
        self._paths("val_data", False)
        self._paths("test_data", False)
        self._number("val_fraction", 0.0, 0.9, lo_open=False)
        self._number("test_fraction", 0.0, 0.9, lo_open=False)
        if self.val_data is None and self.val_fraction <= 0:
            self._bad("val_fraction", "must be > 0 without val_data (early stopping needs a validation set)")
        if self.test_data is None and self.test_fraction <= 0:
            self._bad("test_fraction", "must be > 0 without test_data")
        if self.val_data is None and self.test_data is None and self.val_fraction + self.test_fraction >= 0.9:
            self._bad("test_fraction", "val_fraction + test_fraction must leave at least 10 % for training")
        self._integer("max_pool", 2, none_ok=True)
        self._integer("max_val", 1, none_ok=True)
        self._integer("split_seed", 0)

    def _validate_fractions(self) -> None:
        self._integer("seeds", 1)
        self._integer("first_seed", 0)
        self._number("seed_fraction", 0.0, 1.0)
        self._number("add_fraction", 0.0, 1.0)
        if self.seed_fraction >= 1.0:
            self._bad("seed_fraction", "must be < 1 (the rest is the unlabelled pool)")
        if self.seed_fraction + self.add_fraction > 1.0 + 1e-12:
            self._bad("add_fraction", f"seed_fraction + add_fraction = {self.seed_fraction + self.add_fraction:g} "
                                      "> 1: the unlabelled pool is smaller than the requested fraction")
        self._validate_budgets()
        self._validate_scenario()

    def _validate_budgets(self) -> None:
        if self.budgets is None:
            return
        self._names("budgets")
        v = self.budgets
        if not isinstance(v, (list, tuple)) or not v:
            self._bad("budgets", "must be a non-empty list of pool fractions")
        try:
            v = [float(x) for x in v]
        except (TypeError, ValueError):
            self._bad("budgets", "must be numbers (fractions of the pool)")
        if any(not math.isfinite(x) or x <= 0 or x > 1 for x in v) or len(set(v)) != len(v):
            self._bad("budgets", "must be distinct fractions in (0, 1]")
        if self.seed_fraction + max(v) > 1.0 + 1e-12:
            self._bad("budgets", f"seed_fraction + {max(v):g} > 1: the unlabelled pool is smaller than the budget")
        self.budgets = sorted(v)

    def _validate_scenario(self) -> None:
        if self.scenario not in SCENARIOS:
            self._bad("scenario", f"one of {', '.join(SCENARIOS)}")
        self._names("seed_locations")
        locs = self.seed_locations
        if self.scenario == "shift":
            if not isinstance(locs, (list, tuple)) or not locs or not all(isinstance(x, str) for x in locs):
                self._bad("seed_locations", "the shift scenario needs the locations its seed split may come from")
            self.seed_locations = sorted(set(locs))
        elif locs is not None:
            self._bad("seed_locations", "only the shift scenario draws its seed split from some locations")

    def _validate_rows(self) -> None:
        self._names("strategies")
        if not isinstance(self.strategies, (list, tuple)) or not self.strategies:
            self._bad("strategies", "needs at least one strategy")
        for s in self.strategies:
            if s not in STRATEGIES:
                self._bad("strategies", f"unknown strategy {s!r} (one of {', '.join(STRATEGIES)})")
        if len(set(self.strategies)) != len(self.strategies):
            self._bad("strategies", "lists a strategy twice")
        self.strategies = list(self.strategies)
        self._names("full")
        if not isinstance(self.full, (list, tuple)) or any(m not in FULL_MODES for m in self.full):
            self._bad("full", f"must be a subset of {list(FULL_MODES)}")
        self.full = [m for m in FULL_MODES if m in self.full]

    def _validate_training(self) -> None:
        if self.head not in HEADS:
            self._bad("head", f"one of {', '.join(HEADS)}")
        self._integer("epochs", 1)
        self._integer("finetune_epochs", 1, none_ok=True)
        self._integer("patience", 1)
        self._integer("batch_size", 1)
        self._number("lr", 0.0, 1.0)
        self._number("finetune_lr", 0.0, 1.0, none_ok=True)
        if self.schedule not in SCHEDULES:
            self._bad("schedule", f"one of {', '.join(SCHEDULES)}")
        self._integer("plateau_patience", 1)
        self._number("min_delta", 0.0, 1e3, lo_open=False)

    def _validate_overrides(self) -> None:
        for name, klass, fixed in (("model", ModelConfig, _FIXED_MODEL_FIELDS), ("features", FeatureConfig, set())):
            v = getattr(self, name)
            if not isinstance(v, dict):
                self._bad(name, "must be an object of overrides")
            allowed = {f.name for f in fields(klass)} - fixed
            extra = sorted(set(v) - allowed)
            if extra:
                self._bad(name, f"unknown key(s) {', '.join(extra)} (allowed: {', '.join(sorted(allowed))})")

    def _validate_runtime(self) -> None:
        if self.agg not in AGGREGATIONS:
            self._bad("agg", f"one of {', '.join(AGGREGATIONS)}")
        for name in ("score_batch_size", "eval_batch_size", "shard_size", "threads", "workers"):
            self._integer(name, 1)
        self._flag("eval_plots")
        self._flag("progress")

    # -- derived ----------------------------------------------------------------------------------
    @property
    def seed_values(self) -> list[int]:
        return [self.first_seed + i for i in range(self.seeds)]

    @property
    def ft_epochs(self) -> int:
        return self.finetune_epochs or self.epochs

    @property
    def budget_fractions(self) -> list[float]:
        """The added fractions of the pool, ascending (one point without ``budgets``)."""
        return list(self.budgets) if self.budgets else [self.add_fraction]

    @property
    def headline_budget(self) -> float:
        """The budget Base and Full rows are paired with Random at: +25 % when run, else the largest."""
        b = self.budget_fractions
        return min(b, key=lambda x: (abs(x - 0.25) > 1e-9, -x))

    def row_name(self, strategy: str, budget: float) -> str:
        """The model / step name of ``strategy`` at ``budget`` (a v1 run with one budget: the strategy)."""
        if self.budgets is None:
            return strategy
        return f"{strategy}+{100 * budget:g}"

    @property
    def needs_novelty(self) -> bool:
        return any(s in NOVELTY_STRATEGIES for s in self.strategies)

    def fingerprint(self) -> dict:
        """The configuration minus :data:`RUNTIME_FIELDS`: what a resumed run must match."""
        d = self.to_dict()
        for k in RUNTIME_FIELDS:
            d.pop(k, None)
        return d

    def feature_config(self) -> FeatureConfig:
        return FeatureConfig(**self.features)
