"""Experiment commands: ``experiment importance-sampling`` (the paper's Table II) and ``demo``."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Optional

import typer

from curator.cli.app import app, command_group, settings_of

experiment_app = command_group("experiment", "Experiments (the paper's importance-sampling table; protocol v2).")


@experiment_app.command("importance-sampling")
def experiment_importance_sampling(
    ctx: typer.Context,
    data: list[Path] = typer.Option(..., "--data", help="Corpus directory of the training pool (repeatable)."),
    out: Path = typer.Option(..., "--out", help="Experiment directory (re-running with the same --out resumes)."),
    val_data: Optional[list[Path]] = typer.Option(None, "--val-data", help="Validation corpus (default: held out of --data)."),
    test_data: Optional[Path] = typer.Option(None, "--test-data", help="Test corpus (default: held out of --data)."),
    seeds: int = typer.Option(3, "--seeds", help="Seeds (each: its own seed split, Base, selections, models)."),
    first_seed: int = typer.Option(0, "--first-seed"),
    seed_fraction: float = typer.Option(0.5, "--seed-fraction", help="Labelled share of the training pool."),
    add_fraction: float = typer.Option(0.25, "--add-fraction", help="Share of the pool each strategy adds."),
    strategies: str = typer.Option("random,error,uncertainty,uncertainty-diverse", "--strategies"),
    full: str = typer.Option("scratch,base", "--full", help="Full-data rows: from scratch and/or from the Base."),
    epochs: int = typer.Option(8, "--epochs", help="Epoch budget of every training."),
    finetune_epochs: Optional[int] = typer.Option(None, "--finetune-epochs", help="Default: --epochs."),
    patience: int = typer.Option(10, "--patience"),
    batch_size: int = typer.Option(32, "--batch-size"),
    lr: float = typer.Option(5e-4, "--lr"),
    embed_dim: Optional[int] = typer.Option(None, "--embed-dim"),
    modes: Optional[int] = typer.Option(None, "--modes"),
    max_pool: Optional[int] = typer.Option(None, "--max-pool", help="Cap the training pool (seeded subsample)."),
    max_val: Optional[int] = typer.Option(None, "--max-val", help="Cap the validation set (seeded subsample)."),
    test_fraction: float = typer.Option(0.2, "--test-fraction"),
    val_fraction: float = typer.Option(0.1, "--val-fraction"),
    config: Optional[Path] = typer.Option(None, "--config", help="JSON ExperimentConfig; options given here override it."),
    workers: int = typer.Option(1, "--workers", help="Processes for the trainings after the Base (1 thread each)."),
) -> None:
    """Table II: Base / Random / Error / Uncertainty / Uncertainty-diverse / Full, mean +- std and paired CIs."""
    from curator.experiment import ExperimentConfig, run_importance_sampling, table_markdown

    d = json.loads(config.read_text()) if config else {}
    model = dict(d.get("model", {}))
    if embed_dim is not None:
        model["embed_dim"] = embed_dim
    if modes is not None:
        model["num_modes"] = modes
    d.update(data=[str(p) for p in data], val_data=[str(p) for p in val_data] if val_data else None,
             test_data=[str(test_data)] if test_data else None, seeds=seeds, first_seed=first_seed,
             seed_fraction=seed_fraction, add_fraction=add_fraction, strategies=strategies, full=full,
             epochs=epochs, finetune_epochs=finetune_epochs, patience=patience, batch_size=batch_size, lr=lr,
             model=model, max_pool=max_pool, max_val=max_val, test_fraction=test_fraction,
             val_fraction=val_fraction, workers=workers, progress=True)
    cfg = ExperimentConfig.from_dict(d)
    s = settings_of(ctx)
    t0 = time.perf_counter()
    # a catalogue / score store named by --catalogue / --scores (or their variables) points the
    # experiment at a service's stores; without one it keeps its own inside --out
    res = run_importance_sampling(cfg, out, catalogue_url=s.given("catalogue_url"),
                                  scores_root=s.given("scores_root"), data_roots=list(s.data_roots) if s.data_roots else None)
    typer.echo(table_markdown(res))
    typer.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment_app.command("run")
def experiment_run(
    ctx: typer.Context,
    protocol: str = typer.Option("v2", "--protocol", help="The written-down protocol to run (docs/protocol-v2.md)."),
    dataset: str = typer.Option(..., "--dataset", help="pedestrian (ETH/UCY + Stanford Drone) or driving (synthetic)."),
    scenario: str = typer.Option("iid", "--scenario", help="iid (random seed split) or shift (seed split from some locations)."),
    out: Path = typer.Option(..., "--out", help="Experiment directory (re-running with the same --out resumes)."),
    data_dir: Optional[Path] = typer.Option(None, "--data-dir", help="Where the prepared corpora go (default: OUT/../v2-data-DATASET)."),
    shared: Path = typer.Option(Path("../shared/data"), "--shared", help="The real data (pedestrian)."),
    seeds: int = typer.Option(5, "--seeds", help="Seeds (the protocol: 5; more adds seeds to a finished run)."),
    workers: int = typer.Option(1, "--workers", help="Processes for the trainings after the Base (1 thread each)."),
    records: Optional[Path] = typer.Option(None, "--records", help="Keep every finished seed's record here (seed-<s>.json) and a seed in progress's finished trainings (seed-<s>.partial/), and use the ones found: commit it to carry a long run to another machine."),
    report_only: bool = typer.Option(False, "--report-only", help="Only write the report of the seeds that have a record (interim when some are missing); train nothing."),
    share_scratch_from: Optional[Path] = typer.Option(None, "--share-scratch-from", help="Another run's --out or its --records directory (the other scenario of the same data set): its Full-from-scratch models are taken where they are the same training, instead of training them again."),
) -> None:
    """A full protocol-v2 run: the data set's pool / validation / test prepared once, then every row at
    +10 / +25 / +50 % with the reference recipe until early stopping, paired 95 % intervals vs Random."""
    from curator.experiment import ExperimentConfig, run_importance_sampling, summary_markdown
    from curator.experiment.protocol_v2 import DATASETS, prepare, v2_config
    from storage.errors import ValueRangeError

    if protocol != "v2":
        raise ValueRangeError("--protocol", f"unknown protocol {protocol!r} (v2; v1 is `experiment importance-sampling`)",
                              "protocol")
    if dataset not in DATASETS:
        raise ValueRangeError("--dataset", f"one of {', '.join(DATASETS)}, got {dataset!r}", "dataset")
    work = data_dir or Path(out).resolve().parent / f"v2-data-{dataset}"
    data = prepare(dataset, work, shared)
    cfg = ExperimentConfig.from_dict(v2_config(dataset, scenario, data, seeds=seeds, workers=workers))
    s = settings_of(ctx)
    t0 = time.perf_counter()
    res = run_importance_sampling(cfg, out, catalogue_url=s.given("catalogue_url"),
                                  scores_root=s.given("scores_root"), data_roots=list(s.data_roots) if s.data_roots else None,
                                  records=records, report_only=report_only, share_scratch_from=share_scratch_from)
    if res.get("interim"):
        typer.echo(f"interim: seeds {res['seeds']} have a record, {res['interim']['seeds_missing']} do not")
    typer.echo(summary_markdown(res))
    typer.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@experiment_app.command("status")
def experiment_status(
    out: Path = typer.Option(..., "--out", help="The run's experiment directory (its --out)."),
    records: Optional[Path] = typer.Option(None, "--records",
                                           help="The run's --records directory (trainings carried from "
                                                "another machine)."),
    seeds: int = typer.Option(5, "--seeds", help="Seeds the run is for (the protocol: 5)."),
    workers: int = typer.Option(1, "--workers", min=1,
                                help="The run's --workers, to turn the training-hours left into wall hours."),
    as_json: bool = typer.Option(False, "--json", help="JSON instead of tables."),
    plot: Optional[Path] = typer.Option(None, "--plot",
                                        help="Also draw every started row's validation curve into this PNG."),
) -> None:
    """Where a run stands, without touching it: per seed and row done / in flight / waiting, epochs,
    kept epoch and validation minFDE (test figures only in the report)."""
    from curator.cli.output import print_json
    from curator.experiment.status import drop_histories, plot_status, run_status, status_markdown

    status = run_status(out, seeds=seeds, records=records, histories=plot is not None, workers=workers)
    if plot is not None:
        typer.echo(f"validation curves: {plot_status(status, plot)}", err=True)
        drop_histories(status["seeds"])
    if as_json:
        print_json(status)
    else:
        typer.echo(status_markdown(status))


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Where the demo writes its corpus, catalogue and report."),
    paper_scale: bool = typer.Option(False, "--paper-scale", help="A larger run (HiVT-64, AV2 horizons; hours)."),
    fresh: bool = typer.Option(False, "--fresh", help="Delete --out first (default: resume a finished/partial run)."),
    seeds: Optional[int] = typer.Option(None, "--seeds", help="Default: 3 (paper scale: 3)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Training processes (default: 2 when two cores are free, else 1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the generated corpus."),
) -> None:
    """The main job: importance-sampling protocol v2 at demo scale on freshly generated synthetic corpora."""
    from curator.demo import run_demo

    run_demo(out, paper_scale=paper_scale, fresh=fresh, seeds=seeds, workers=workers, corpus_seed=seed)
