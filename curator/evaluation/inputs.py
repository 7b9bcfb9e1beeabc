"""What an evaluation reads before any heavy work: model specs, corpora, baseline names, and the errors
for arguments that cannot work together."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from model.checkpoint import REFERENCE_PREFIX, LoadedModel, load_model, resolve_checkpoint
from model.features import FeatureConfig
from model.hivt import count_parameters
from storage.errors import DataError, EmptyInputError, NotFoundError, ValueRangeError
from storage.scenario import Scenario
from storage.shards import iter_corpus

BASELINES = ("mc-dropout", "ensemble", "error-regression")


class EvaluationInputError(DataError):
    """Arguments of ``evaluate`` that cannot work together (a baseline without its models, ...)."""


class HorizonMismatchError(DataError):
    """A checkpoint trained for another observed / future horizon than the data."""


@dataclass
class ModelSpec:
    """One ``--model`` argument, loaded: a single checkpoint or the members of an ensemble run."""

    path: Path
    label: str
    kind: str  # "single" | "ensemble"
    members: list[LoadedModel]

    @property
    def first(self) -> LoadedModel:
        return self.members[0]

    @property
    def head(self) -> str:
        return self.first.head

    @property
    def horizon(self) -> tuple[int, int]:
        c = self.first.model_config
        return c.num_observed, c.num_future

    @property
    def num_modes(self) -> int:
        return self.first.model_config.num_modes

    @property
    def feature_config(self) -> FeatureConfig:
        return self.first.feature_config

    @property
    def parameters(self) -> int:
        return sum(count_parameters(m.model) for m in self.members)


def model_label(path: Path) -> str:
    """The short name of a checkpoint or run directory in row names."""
    path = Path(path)
    if path.is_dir() or path.name == "model.pt":
        return (path if path.is_dir() else path.parent).name or str(path)
    return path.stem


def parse_baselines(baselines: Sequence[str] | str | None) -> list[str]:
    """``["mc-dropout,ensemble"]``, ``"mc-dropout, ensemble"`` or a list -> validated, unique names."""
    if baselines is None:
        return []
    items = [baselines] if isinstance(baselines, str) else list(baselines)
    names: list[str] = []
    for it in items:
        for name in str(it).split(","):
            name = name.strip().lower()
            if not name:
                continue
            if name not in BASELINES:
                raise EvaluationInputError(
                    None, f"unknown baseline {name!r}; choose from {', '.join(BASELINES)}", "baselines"
                )
            if name not in names:
                names.append(name)
    return names


def _load_ensemble(path: Path, label: str, ens_file: Path, device: str | None = None) -> ModelSpec:
    try:
        info = json.loads(ens_file.read_text())
        members = [path / m for m in info["members"]]
    except (ValueError, KeyError, TypeError) as exc:
        raise DataError(ens_file, f"not a readable ensemble description ({exc})") from None
    if not members:
        raise EvaluationInputError(ens_file, "ensemble has no members")
    lms = []
    for m in members:
        if not m.exists():
            raise NotFoundError(m, f"ensemble member listed in {ens_file} does not exist")
        lms.append(load_model(m, device=device))
    first = lms[0]
    for m, lm in zip(members[1:], lms[1:]):
        mc, fc = lm.model_config, first.model_config
        if (mc.num_observed, mc.num_future, mc.num_modes) != (fc.num_observed, fc.num_future, fc.num_modes):
            raise EvaluationInputError(m, "ensemble members differ in horizon or number of modes")
        if asdict(lm.feature_config) != asdict(first.feature_config):
            raise EvaluationInputError(
                m, "ensemble members differ in feature configuration (agent frames would not agree)"
            )
    return ModelSpec(path=path, label=label, kind="ensemble", members=lms)


def load_spec(path: Path, device: str | None = None) -> ModelSpec:
    """A checkpoint, run directory or ``reference:`` name -> its loaded model(s), on ``device``."""
    label = model_label(path) if not str(path).startswith(REFERENCE_PREFIX) else str(path)
    path = resolve_checkpoint(path)
    if not path.exists():
        raise NotFoundError(path, "model checkpoint or run directory does not exist")
    ens_file = path / "ensemble.json" if path.is_dir() else None
    if ens_file is not None and ens_file.exists():
        return _load_ensemble(path, label, ens_file, device)
    return ModelSpec(path=path, label=label, kind="single", members=[load_model(path, device=device)])


def read_corpus(path: Path, what: str) -> list[Scenario]:
    """Every scenario of a corpus, which must be non-empty and of one horizon."""
    path = Path(path)
    if not path.exists():
        raise NotFoundError(path, f"{what} corpus does not exist")
    scenarios = list(iter_corpus(path))
    if not scenarios:
        raise EmptyInputError(path, f"{what} corpus holds no scenarios")
    h = (scenarios[0].num_observed, scenarios[0].num_future)
    for s in scenarios:
        if (s.num_observed, s.num_future) != h:
            raise ValueRangeError(
                path,
                f"scenarios differ in horizon: {s.scenario_id} has "
                f"{s.num_observed}+{s.num_future}, {scenarios[0].scenario_id} {h[0]}+{h[1]}",
            )
    return scenarios


def evaluable_mask(scn: Scenario) -> np.ndarray:
    """bool [N]: scored/focal agents present at the last observed step with a fully valid future."""
    obs = scn.num_observed
    return scn.scored_mask & scn.valid[:, obs - 1] & scn.valid[:, obs:].all(axis=1)


def check_corpus(path: Path, scenarios: list[Scenario], specs: list[ModelSpec], what: str) -> int:
    """The number of evaluable agents; the models' horizons must match the corpus's."""
    obs, fut = scenarios[0].num_observed, scenarios[0].num_future
    for sp in specs:
        if sp.horizon != (obs, fut):
            raise HorizonMismatchError(
                sp.path,
                f"checkpoint horizon {sp.horizon[0]}+{sp.horizon[1]} steps does not "
                f"match the {what} corpus {path} ({obs}+{fut})",
            )
    n = int(sum(evaluable_mask(s).sum() for s in scenarios))
    if n == 0:
        raise EmptyInputError(
            path, f"{what} corpus has no scored agents with a full valid future to evaluate"
        )
    return n
