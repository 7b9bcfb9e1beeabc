"""``curator evaluate``'s entry point with keyword arguments, kept for its callers (CLI, jobs,
experiment, policy, reference checks).

The evaluation itself lives in :mod:`curator.evaluation` (rows, baselines, metrics, outputs are
described there): :func:`evaluate` builds one :class:`~curator.evaluation.EvaluationRequest` and runs
it with :func:`~curator.evaluation.evaluate_request`.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from curator.evaluation import (
    BASELINES,
    EvaluationInputError,
    EvaluationRequest,
    HorizonMismatchError,
    evaluable_mask,
    evaluate_request,
    parse_baselines,
)
from curator.evaluation.figures import NUM_GALLERY
from curator.evaluation.report import TABLE_COLUMNS


def evaluate(
    data: Path,
    models: Sequence[Path] | None,
    baselines: Sequence[str] | str | None,
    train_data: Path | None,
    out: Path,
    mc_passes: int = 5,
    error_target: str = "minADE",
    seed: int = 0,
    batch_size: int = 32,
    threads: int | None = None,
    plots: bool = True,
    progress: bool = False,
    ood_data: Path | None = None,
    device: str | None = None,
) -> dict:
    """Evaluate ``models`` (+ ``baselines``) on corpus ``data``; write the report into ``out``.

    The arguments are the fields of :class:`~curator.evaluation.EvaluationRequest` (documented
    there). Returns the metrics.json content (plus ``"out"``).
    """
    return evaluate_request(
        EvaluationRequest(
            data=data,
            models=models,
            baselines=baselines,
            train_data=train_data,
            out=out,
            mc_passes=mc_passes,
            error_target=error_target,
            seed=seed,
            batch_size=batch_size,
            threads=threads,
            plots=plots,
            progress=progress,
            device=device,
            ood_data=ood_data,
        )
    )


__all__ = [
    "BASELINES",
    "NUM_GALLERY",
    "TABLE_COLUMNS",
    "EvaluationInputError",
    "EvaluationRequest",
    "HorizonMismatchError",
    "evaluable_mask",
    "evaluate",
    "evaluate_request",
    "parse_baselines",
]
