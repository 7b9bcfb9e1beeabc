"""Model commands on local files: ``train`` (or queue a training job with ``--server``), ``predict``,
``evaluate``."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from curator.cli.app import app, settings_of
from curator.cli.output import print_json
from curator.cli.remote import api_call, remote


@app.command()
def train(
    ctx: typer.Context,
    data: Optional[list[Path]] = typer.Option(None, "--data", help="Corpus directory (repeatable; required locally)."),
    head: str = typer.Option("evidential", "--head", help="laplace, evidential-reg or evidential."),
    out: Optional[Path] = typer.Option(None, "--out", help="Run directory (model.pt, last.pt, config.json, "
                                                           "history.json; required locally)."),
    epochs: Optional[int] = typer.Option(None, "--epochs", help="Epoch cap (default 64; with --init the parent's "
                                         "cap). Early stopping on validation minFDE usually ends training first."),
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
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:N or auto."),
    mixed_precision: bool = typer.Option(False, "--mixed-precision", help="bf16 autocast of the forward (CUDA, or a CPU with native bf16: AVX512-BF16/AMX)."),
    mode_calibration: str = typer.Option("nll", "--mode-calibration", help="Evidential head: fit the mode-"
                                         "probability temperature on validation data by 'nll' (best-mode "
                                         "likelihood) or 'ece' (top-mode calibration, as evaluate reports it)."),
    mirror: float = typer.Option(0.0, "--mirror", min=0.0, max=1.0,
                                 help="Probability that a training scene is seen mirrored (0 = off)."),
    novelty_estimator: str = typer.Option("gmm", "--novelty-estimator", help="The novelty score fitted after "
                                          "training: 'gmm' (latent density, the default) or 'knn-l2-global' "
                                          "(nearest training agent, unit global features: unseen map layouts)."),
    register: Optional[bool] = typer.Option(None, "--register/--no-register", help="Add the model to the catalogue's "
                                            "registry with its lineage (default: when --catalogue or "
                                            "CURATOR_CATALOGUE names a catalogue)."),
) -> None:
    """Train a predictor; prints the run summary as JSON (--server: queues a training job)."""
    model = {"embed_dim": embed_dim, "num_modes": modes}
    if (c := remote(ctx)) is not None:
        with c:
            res = api_call(c.create_training_job, epochs=epochs or 64, init_model=init_model_id, selections=selection,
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
    epochs = _epoch_cap(epochs, init)
    try:  # TrainConfig refuses an unknown novelty estimator (its only check), before any training
        cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, patience=patience, device=device,
                          mixed_precision=mixed_precision, mode_calibration=mode_calibration, mirror=mirror,
                          novelty_estimator=novelty_estimator)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--novelty-estimator") from None
    kw = dict(head=head, config=cfg, model_overrides=model, loss_config=LossConfig(**loss_kw), init=init,
              subset=read_subset_ids(subset) if subset else None, val=val or None)
    res = _train_locally(data[0] if len(data) == 1 else data, out, ensemble, nproc, resume, kw)
    typer.echo(f"parameters: {res.parameters}", err=True)
    s = settings_of(ctx)
    model_id = _register(s, res.model_path, init) if (register or (register is None and
                                                                    s.given("catalogue_url"))) else None
    print_json({"run_dir": str(res.run_dir), "model": str(res.model_path), "parameters": res.parameters,
                "num_train": res.num_train, "num_val": res.num_val, "best": res.best,
                "epochs_run": len(res.history), "members": [str(m) for m in res.members],
                "model_id": model_id})


def _epoch_cap(epochs: int | None, init: Path | None) -> int:
    """``--epochs``, else the parent's cap for a retraining, else 64; says which on stderr."""
    if epochs is not None:
        return epochs
    if init is not None:
        from model.checkpoint import read_checkpoint

        cap = (read_checkpoint(init).get("meta") or {}).get("train_config", {}).get("epochs")
        if cap:
            typer.echo(f"epochs: {cap} (the parent's cap; early stopping usually ends training first)", err=True)
            return int(cap)
    typer.echo("epochs: 64 (the default cap; early stopping usually ends training first)", err=True)
    return 64


def _register(s, model_path: Path, init: Path | None) -> int:
    """Register the trained model (parent: the --init checkpoint when it is registered); its id."""
    from curator.cli import wiring
    from curator.score import register_model
    from model.checkpoint import read_checkpoint

    parent_uri = str(Path(read_checkpoint(init)["_path"]).resolve()) if init is not None else None
    with wiring.catalogue(s) as cat:
        parent = cat.find_model(parent_uri) if parent_uri else None
        rec = register_model(cat, model_path, parent_id=parent.id if parent else None)
    typer.echo(f"registered as model {rec.id}" + (f" (parent model {parent.id})" if parent else ""), err=True)
    return rec.id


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
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """Write per-agent predictions (K world-frame modes, probabilities) and uncertainties to Parquet."""
    from curator.predict import predict as run_predict

    print_json(run_predict(model, data, out, batch_size=batch_size, device=device))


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
    device: str = typer.Option("cpu", "--device", help="cpu, cuda, cuda:N or auto."),
) -> None:
    """The paper's table plus U quality: every model (and baseline) is a row; writes the report folder.

    --model takes a checkpoint, a run directory or a shipped reference model (reference:pedestrian,
    reference:driving)."""
    from curator.evaluate import evaluate as run_evaluate

    res = run_evaluate(data, list(model), baselines, train_data, out, mc_passes=mc_passes, error_target=error_target,
                       seed=seed, batch_size=batch_size, progress=True, ood_data=ood_data,
                       device=device)
    table = Path(out) / "table.md"
    if table.exists():
        typer.echo(table.read_text())
    else:
        print_json(res)
