"""Model commands on local files: ``train`` (or queue a training job with ``--server``), ``predict``,
``evaluate``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from curator.cli.app import app
from curator.cli.output import print_json
from curator.cli.remote import api_call, remote


@app.command()
def train(
    ctx: typer.Context,
    data: Optional[list[Path]] = typer.Option(None, "--data", help="Corpus directory (repeatable; required locally)."),
    head: str = typer.Option("evidential", "--head", help="laplace, evidential-reg or evidential."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (model.pt, last.pt, config.json, "
                                                           "history.json; required locally)."),
    epochs: int = typer.Option(64, "--epochs"),
    batch_size: int = typer.Option(32, "--batch-size"),
    lr: float = typer.Option(5e-4, "--lr"),
    embed_dim: int = typer.Option(64, "--embed-dim"),
    modes: int = typer.Option(6, "--modes", help="K trajectories per agent."),
    seed: int = typer.Option(0, "--seed"),
    patience: int = typer.Option(10, "--patience", help="Early stopping patience (epochs)."),
    init: Optional[Path] = typer.Option(None, "--init", help="Start from this checkpoint's weights."),
    subset: Optional[Path] = typer.Option(None, "--subset", help="Scenario ids to train on (Parquet/JSON/text)."),
    val: Optional[list[Path]] = typer.Option(None, "--val", help="Validation corpus (default: seeded 10% of --data)."),
    ensemble: int = typer.Option(0, "--ensemble", help="Train N differently seeded members."),
    resume: bool = typer.Option(False, "--resume", help="Continue an interrupted run from last.pt."),
    lambda1: Optional[float] = typer.Option(None, "--lambda1", help="NIG evidence-regulariser weight."),
    lambda3: Optional[float] = typer.Option(None, "--lambda3", help="Dirichlet KL weight."),
    nproc: int = typer.Option(1, "--nproc", help="Data-parallel processes on this machine (PyTorch DDP, gloo)."),
    init_model_id: Optional[int] = typer.Option(None, "--init-model-id", help="--server: start from this model."),
    selection: Optional[list[int]] = typer.Option(None, "--selection", help="--server: train on these selections."),
    shard_ids: Optional[list[int]] = typer.Option(None, "--shards", help="--server: shard ids (default: all)."),
    wait: bool = typer.Option(True, "--wait/--no-wait", help="--server: wait for the job to finish."),
) -> None:
    """Train a predictor; prints the run summary as JSON (--server: queues a training job)."""
    model = {"embed_dim": embed_dim, "num_modes": modes}
    if (c := remote(ctx)) is not None:
        with c:
            res = api_call(c.create_training_job, epochs=epochs, init_model=init_model_id, selections=selection,
                           shard_ids=shard_ids, head=head, batch_size=batch_size, lr=lr, seed=seed,
                           patience=patience, model=model)
            job = api_call(c.wait_for_job, res["job"]["id"], timeout=None) if wait else res["job"]
        print_json(job)
        if job["status"] in ("failed", "cancelled"):
            raise typer.Exit(1)
        return
    if not data or out is None:
        raise typer.BadParameter("--data and --out are required (unless --server is given)")
    from curator.select import read_subset_ids
    from curator.train import LossConfig, TrainConfig

    loss_kw = {k: v for k, v in (("lambda1", lambda1), ("lambda3", lambda3)) if v is not None}
    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, patience=patience)
    kw = dict(head=head, config=cfg, model_overrides=model, loss_config=LossConfig(**loss_kw), init=init,
              subset=read_subset_ids(subset) if subset else None, val=val or None)
    res = _train_locally(data[0] if len(data) == 1 else data, out, ensemble, nproc, resume, kw)
    typer.echo(f"parameters: {res.parameters}", err=True)
    print_json({"run_dir": str(res.run_dir), "model": str(res.model_path), "parameters": res.parameters,
                "num_train": res.num_train, "num_val": res.num_val, "best": res.best,
                "epochs_run": len(res.history), "members": [str(m) for m in res.members]})


def _train_locally(data, out: Path, ensemble: int, nproc: int, resume: bool, kw: dict):
    """One model, an ensemble, or one model data-parallel over ``nproc`` processes."""
    from curator.train import init_from_launcher_env, train as run_train, train_distributed, train_ensemble

    init_from_launcher_env()  # under torchrun: this process is one DDP rank
    if ensemble > 0:
        return train_ensemble(ensemble, data, out, **kw)
    if nproc > 1:
        return train_distributed(nproc, data, out, resume=resume, progress=True, **kw)
    return run_train(data, out, resume=resume, **kw)


@app.command()
def predict(
    model: Path = typer.Option(..., "--model", help="Checkpoint (model.pt) or run directory."),
    data: Path = typer.Option(..., "--data", help="Corpus directory or shard."),
    out: Path = typer.Option(..., "--out", help="Parquet file to write."),
    batch_size: int = typer.Option(32, "--batch-size"),
) -> None:
    """Write per-agent predictions (K world-frame modes, probabilities) and uncertainties to Parquet."""
    from curator.predict import predict as run_predict

    print_json(run_predict(model, data, out, batch_size=batch_size))


@app.command()
def evaluate(
    data: Path = typer.Option(..., "--data", help="Test corpus."),
    model: list[Path] = typer.Option(..., "--model", help="Checkpoint or ensemble run dir (repeatable; one row each)."),
    baselines: str = typer.Option("", "--baselines", help="Comma list: mc-dropout, ensemble, error-regression."),
    train_data: Optional[Path] = typer.Option(None, "--train-data", help="Corpus to fit Error Regression on."),
    out: Path = typer.Option(..., "--out", help="Report folder (metrics.json, table.md, table.csv, PNGs)."),
    mc_passes: int = typer.Option(5, "--mc-passes"),
    error_target: str = typer.Option("minADE", "--error-target", help="Error Regression target: minADE or wADE."),
    seed: int = typer.Option(0, "--seed"),
    batch_size: int = typer.Option(32, "--batch-size"),
    ood_data: Optional[Path] = typer.Option(None, "--ood-data", help="A corpus from another source: AUROC of "
                                            "U, its parts and novelty for telling its agents from --data's."),
) -> None:
    """The paper's table plus U quality: every model (and baseline) is a row; writes the report folder.

    --model takes a checkpoint, a run directory or a shipped reference model (reference:pedestrian,
    reference:driving)."""
    from curator.evaluate import evaluate as run_evaluate

    res = run_evaluate(data, list(model), baselines, train_data, out, mc_passes=mc_passes, error_target=error_target,
                       seed=seed, batch_size=batch_size, progress=True, ood_data=ood_data)
    table = Path(out) / "table.md"
    if table.exists():
        typer.echo(table.read_text())
    else:
        print_json(res)
