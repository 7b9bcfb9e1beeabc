"""One evaluation request (what ``curator evaluate`` was asked) and its validation into a plan.

:meth:`EvaluationRequest.validate` performs every argument check before any feature building or
inference; it loads the models and reads the corpora because those checks need them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from curator.evaluation.inputs import (
    EvaluationInputError,
    ModelSpec,
    check_corpus,
    evaluable_mask,
    load_spec,
    parse_baselines,
    read_corpus,
)
from model.error_regression import TARGETS
from storage.errors import NotFoundError
from storage.scenario import Scenario


@dataclass
class EvaluationRequest:
    """Evaluate ``models`` (+ ``baselines``) on corpus ``data``; write the report into ``out``.

    Attributes:
        data: corpus directory (or shard) to evaluate on.
        models: checkpoints / run directories; an ensemble run directory is the Deep Ensemble row.
        baselines: names from ``BASELINES`` (a list, or comma-separated strings as the CLI passes).
        train_data: corpus to fit Error Regression on (None: 2-fold cross-fitting over ``data``).
        out: report directory (created; metrics.json, table.md, table.csv, PNGs).
        mc_passes: MC Dropout passes N (>= 2).
        error_target: Error Regression target, ``"minADE"`` or ``"wADE"``.
        seed: seeds MC Dropout masks, the Error Regression MLP / split and the t-SNE.
        batch_size: scenes per batch (the same batches for every row).
        threads: torch intra-op threads during the run (None: keep the current setting); recorded.
        plots: write the figures.
        progress: print one line per row to stderr.
        ood_data: a corpus from another source: every single model's signals (U and its parts,
            novelty) get the AUROC for telling its agents from the evaluation set's.
        device: where the models run (``model.device.resolve_device``: cpu, cuda, cuda:N, auto).
    """

    data: Path
    models: Sequence[Path] | None
    baselines: Sequence[str] | str | None
    train_data: Path | None
    out: Path | None
    mc_passes: int = 5
    error_target: str = "minADE"
    seed: int = 0
    batch_size: int = 32
    threads: int | None = None
    plots: bool = True
    progress: bool = False
    ood_data: Path | None = None
    device: str | None = None

    def validate(self) -> EvaluationPlan:
        """All argument checks, in order; raises :class:`storage.errors.DataError` subclasses."""
        names = self._check_options()
        models = self._check_paths()
        specs = [load_spec(p, self.device) for p in models]
        singles = [s for s in specs if s.kind == "single"]
        _check_baselines_have_models(names, specs, singles)
        train_data = self.train_data if "error-regression" in names else None  # not needed otherwise
        data = Path(self.data)
        scenarios = read_corpus(data, "evaluation")
        n_eval = check_corpus(data, scenarios, specs, "evaluation")
        train_scenarios = None
        if "error-regression" in names:
            if train_data is not None:
                train_scenarios = read_corpus(Path(train_data), "training")
                check_corpus(Path(train_data), train_scenarios, singles, "training")
            elif sum(1 for s in scenarios if evaluable_mask(s).any()) < 2:
                raise EvaluationInputError(
                    data,
                    "error-regression without --train-data cross-fits over the scenarios and "
                    "needs at least 2 scenarios with evaluated agents",
                )
        ood_scenarios = None
        if self.ood_data is not None:
            ood_scenarios = read_corpus(Path(self.ood_data), "new-source")
            check_corpus(Path(self.ood_data), ood_scenarios, singles, "new-source")
        return EvaluationPlan(
            request=self, names=names, specs=specs, data=data, out=Path(self.out), train_data=train_data,
            scenarios=scenarios, num_agents=n_eval, train_scenarios=train_scenarios,
            ood_scenarios=ood_scenarios,
        )

    def _check_options(self) -> list[str]:
        names = parse_baselines(self.baselines)
        if self.error_target not in TARGETS:
            raise EvaluationInputError(
                None,
                f"error target must be one of {', '.join(TARGETS)}, got {self.error_target!r}",
                "error_target",
            )
        if int(self.mc_passes) < 2:
            raise EvaluationInputError(
                None, f"MC Dropout needs at least 2 passes, got {self.mc_passes}", "mc_passes"
            )
        if int(self.batch_size) < 1:
            raise EvaluationInputError(None, f"batch size must be >= 1, got {self.batch_size}", "batch_size")
        if self.out is None:
            raise EvaluationInputError(None, "no output directory given", "out")
        return names

    def _check_paths(self) -> list[Path]:
        models = [Path(m) for m in (self.models or [])]
        if not models:
            raise EvaluationInputError(None, "no model to evaluate (give at least one --model)", "model")
        data = Path(self.data)
        if not data.exists():
            raise NotFoundError(data, "evaluation corpus does not exist")
        if self.train_data is not None and not Path(self.train_data).exists():
            raise NotFoundError(self.train_data, "training corpus for error-regression does not exist")
        if self.ood_data is not None and not Path(self.ood_data).exists():
            raise NotFoundError(self.ood_data, "new-source corpus (--ood-data) does not exist")
        return models


def _check_baselines_have_models(names: list[str], specs: list[ModelSpec], singles: list[ModelSpec]) -> None:
    if "ensemble" in names and not any(s.kind == "ensemble" for s in specs):
        raise EvaluationInputError(
            None,
            "the ensemble baseline needs an ensemble run directory among --model "
            "(one with ensemble.json, from `curator train --ensemble N`)",
            "baselines",
        )
    for b in ("mc-dropout", "error-regression"):
        if b in names and not singles:
            raise EvaluationInputError(
                None,
                f"the {b} baseline needs at least one single-model checkpoint among "
                f"--model (ensemble directories do not count)",
                "baselines",
            )
    if "mc-dropout" in names:
        for s in singles:
            if s.first.model_config.dropout <= 0:
                raise EvaluationInputError(
                    s.path, "model has dropout 0: MC Dropout passes would be identical"
                )


@dataclass
class EvaluationPlan:
    """A validated request: the baseline names, loaded models and corpora the run works on."""

    request: EvaluationRequest
    names: list[str]  # the baselines, parsed
    specs: list[ModelSpec]
    data: Path
    out: Path
    train_data: Path | None  # None unless error-regression uses it
    scenarios: list[Scenario]
    num_agents: int  # evaluated agents in ``scenarios``
    train_scenarios: list[Scenario] | None
    ood_scenarios: list[Scenario] | None
