"""``curator reference list|train|ship|refit-novelty``: the shipped reference models (:mod:`curator.reference`)."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from curator.cli.app import command_group
from curator.cli.output import print_json
from curator.steps import git_commit

reference_app = command_group("reference", "Reference models: recipes trained to early stopping, shipped as "
                                           "reference:<name>.")


@reference_app.command("list")
def reference_list() -> None:
    """The recipes, which of them are shipped in this checkout, which seed, and its test figures."""
    from curator.reference import RECIPES, shipped, shipped_seed, shipped_test_figures

    have = set(shipped())
    print_json([{"name": n, "model": f"reference:{n}", "shipped": n in have, "head": r.head,
                 "description": r.description, **({"train_stride": r.train_stride} if n.startswith("pedestrian") else {}),
                 **(shipped_seed(n) if n in have else {}), **(shipped_test_figures(n) if n in have else {})}
                for n, r in RECIPES.items()])


@reference_app.command("train")
def reference_train(
    name: str = typer.Argument(..., help="A recipe: pedestrian, pedestrian-laplace or driving."),
    out: Path = typer.Option(..., "--out", help="Work directory (data/, run/); running again resumes."),
    shared: Path = typer.Option(Path("../shared/data"), "--shared", help="The real data (pedestrian recipe)."),
    epochs: int = typer.Option(0, "--epochs", help="Override the epoch cap (0: the recipe's; for smoke runs)."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="Train this seed into run-seed<N>/ "
                                       "(default: the recipe's seed, into run/); `ship` picks among them."),
) -> None:
    """Prepare the recipe's data and train it until early stopping ends it (resumable: hours on a CPU)."""
    from curator.reference import train_reference

    res = train_reference(name, out, shared=shared, epochs=epochs or None, seed=seed)
    print_json({"model": str(res.model_path), "best": res.best, "epochs": len(res.history)})


@reference_app.command("ship")
def reference_ship(
    name: str = typer.Argument(..., help="A recipe: pedestrian, pedestrian-laplace or driving."),
    out: Path = typer.Option(..., "--out", help="The work directory `reference train` used."),
    shared: Path = typer.Option(Path("../shared/data"), "--shared", help="The real data (new-source sets)."),
    refit_novelty: bool = typer.Option(False, "--refit-novelty",
                                       help="Fit the novelty density again (after its estimator changed)."),
    recalibrate: bool = typer.Option(False, "--recalibrate", help="Fit the mode temperature again by the recipe's "
                                     "rule (after the rule changed), then the novelty density."),
    seed: Optional[int] = typer.Option(None, "--seed", min=0, help="Ship this seed (default: the finished seed "
                                       "with the lowest validation minFDE)."),
) -> None:
    """Evaluate the finished runs (test + new-source data; every seed) and copy the chosen one with its card
    into the package."""
    from curator.reference import ship_reference

    commit = git_commit() or ""
    print_json({"shipped": str(ship_reference(name, out, shared=shared if shared.exists() else None, commit=commit,
                                                      refit_novelty=refit_novelty, recalibrate=recalibrate,
                                                      seed=seed))})


@reference_app.command("refit-novelty")
def reference_refit_novelty(
    name: str = typer.Argument(..., help="A shipped recipe: pedestrian, pedestrian-laplace or driving."),
    work: Path = typer.Option(..., "--work", help="A directory for the recipe's data and the staged checkpoint."),
    shared: Path = typer.Option(Path("../shared/data"), "--shared", help="The real data (new-source sets)."),
) -> None:
    """Fit the shipped model's novelty estimator again by its recipe (after the estimator changed), without
    its training run; re-evaluate and rewrite its card's novelty figures. The weights stay as shipped."""
    from curator.reference_refit import refit_shipped_novelty

    print_json(refit_shipped_novelty(name, work, shared if shared.exists() else None, commit=git_commit() or ""))
