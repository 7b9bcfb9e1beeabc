"""A seed's test evaluation: every trained model's metrics and its per-location / per-behaviour
means. One call evaluates a share of the models, so that the experiment's worker processes split a
seed's models between them (each model's figures do not depend on which others share its call)."""

from __future__ import annotations

from pathlib import Path

from curator.evaluate import evaluate
from curator.experiment.config import METRICS
from curator.experiment.groups import group_metrics
from storage.errors import DataError
from storage.uri import json_safe


def evaluate_models(test: str, models: dict[str, str], out: str, batch_size: int, threads: int | None,
                    plots: bool, seed: int) -> dict:
    """``models`` (name -> checkpoint) on corpus ``test``: ``{"metrics", "groups", "agents", "scenarios"}``."""
    names = list(models)
    rep = evaluate(Path(test), [Path(models[n]) for n in names], None, None, Path(out), batch_size=batch_size,
                   threads=threads, plots=plots, seed=seed)
    metrics = {n: {k: row.get(k) for k in METRICS + ("agents",)} for n, row in zip(names, rep["rows"])}
    groups = group_metrics({n: Path(models[n]) for n in names}, [test], batch_size=batch_size)
    return {"metrics": json_safe(metrics), "groups": json_safe(groups), "agents": rep["num_agents"],
            "scenarios": rep["num_scenarios"]}


def single_test_corpus(sp: dict) -> str:
    """The one test corpus directory of the splits ``sp`` (an evaluation reads one)."""
    test = sp["test_paths"]
    if len(test) != 1:
        raise DataError(test[0], "evaluation needs a single test corpus directory", "test_data")
    return test[0]


def shares(names: list[str], parts: int) -> list[list[str]]:
    """``names`` dealt round-robin into at most ``parts`` non-empty shares (order kept within each)."""
    return [s for s in (names[i::parts] for i in range(max(parts, 1))) if s]


def merge_shares(results: list[dict], names: list[str]) -> dict:
    """The shares' results as one, metrics and groups in ``names``' order."""
    agents = {r["agents"] for r in results}
    if len(agents) != 1:  # every share evaluates the same test set
        raise RuntimeError(f"evaluation shares disagree on the test set's agents: {sorted(agents)}")
    metrics = {k: v for r in results for k, v in r["metrics"].items()}
    groups = {k: v for r in results for k, v in r["groups"].items()}
    return {"metrics": {n: metrics[n] for n in names}, "groups": {n: groups[n] for n in names if n in groups},
            "agents": results[0]["agents"], "scenarios": results[0]["scenarios"]}


__all__ = ["evaluate_models", "merge_shares", "shares", "single_test_corpus"]
