"""The ``curator`` command line. Thin: parse arguments, call the pipeline, print.

Bad input never produces a traceback: a :class:`storage.errors.DataError` is printed as one line
on stderr and the command exits with code 2.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Optional

import typer

from storage.errors import DataError

app = typer.Typer(
    name="curator",
    help="Uncertainty-driven data curation for trajectory prediction (evidential HiVT).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


@app.callback()
def _global(
    catalogue: Optional[str] = typer.Option(None, "--catalogue", envvar="CURATOR_CATALOGUE",
                                            help="Catalogue SQLAlchemy URL (default sqlite:///./curator.db)."),
    scores: Optional[Path] = typer.Option(None, "--scores", envvar="CURATOR_SCORES",
                                          help="Score store root directory (default ./scores)."),
    server: Optional[str] = typer.Option(None, "--server", envvar="CURATOR_SERVER",
                                         help="A curator API server (http://host:8000): shards add/list, score, "
                                              "select, train and jobs then go over HTTP."),
    api_key: Optional[str] = typer.Option(None, "--api-key", envvar="CURATOR_API_KEY",
                                          help="API key for --server (default $CURATOR_API_KEY)."),
) -> None:
    """Global options are exported to the environment so every layer reads the same settings."""
    import os

    if catalogue:
        os.environ["CURATOR_CATALOGUE"] = catalogue
    if scores:
        os.environ["CURATOR_SCORES"] = str(scores)
    if server:
        os.environ["CURATOR_SERVER"] = server
    if api_key:
        os.environ["CURATOR_API_KEY"] = api_key


def _remote():
    """A :class:`curator.client.CuratorClient` when ``--server`` / ``$CURATOR_SERVER`` is set, else None."""
    import os

    url = os.environ.get("CURATOR_SERVER")
    if not url:
        return None
    from curator.client import CuratorClient

    return CuratorClient(url, api_key=os.environ.get("CURATOR_API_KEY"))


def _api_call(fn, *args, **kw):
    """Run a client call; an API error prints its problem detail and exits 2 (like a DataError)."""
    from curator.client import CuratorAPIError

    try:
        return fn(*args, **kw)
    except CuratorAPIError as e:
        typer.echo(f"error: {e}", err=True)
        raise typer.Exit(2) from None


shards_app = typer.Typer(help="Register and list shards in the catalogue.", no_args_is_help=True)
app.add_typer(shards_app, name="shards")


@shards_app.command("add")
def shards_add(path: Path = typer.Argument(..., help="A shard file or a corpus directory.")) -> None:
    """Register a shard or every shard of a corpus (idempotent)."""
    if (c := _remote()) is not None:  # a path on the server, under its data roots
        with c:
            _print_json(_api_call(c.register_shards, str(path)))
        return
    from curator.settings import catalogue_url, data_roots
    from storage.catalogue import catalogue_register

    _print_json(catalogue_register(path, catalogue_url(), data_roots()))


@shards_app.command("list")
def shards_list(limit: int = typer.Option(100, "--limit"), after: Optional[int] = typer.Option(None, "--after")) -> None:
    """List registered shards (paginated by id)."""
    if (c := _remote()) is not None:
        with c:
            _print_json(_api_call(c.list_shards, limit=min(limit, 1000)))
        return
    from curator.settings import catalogue_url
    from storage.catalogue import catalogue_list_shards

    _print_json(catalogue_list_shards(catalogue_url(), limit=limit, after_id=after))


def _progress_bar(total: int, desc: str):
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="scn", file=sys.stderr, dynamic_ncols=True)

    def update(done: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def _print_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, sort_keys=False, default=str))


@app.command()
def generate(
    out: Path = typer.Option(..., "--out", help="Corpus directory to write."),
    scenarios: int = typer.Option(2000, "--scenarios", help="Number of scenarios."),
    shards: int = typer.Option(4, "--shards", help="Number of shards."),
    seed: int = typer.Option(0, "--seed", help="Seed; same seed and sizes give byte-identical shards."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Processes (default: min(2, shards))."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output directory."),
) -> None:
    """Generate the synthetic long-tail driving corpus (Argoverse-2 style, 50+60 steps at 10 Hz)."""
    from curator.corpus import generate_corpus

    t0 = time.perf_counter()
    bar, update = _progress_bar(scenarios, "generate")
    with bar:
        man = generate_corpus(out, scenarios, shards, seed, workers=workers, force=force, progress=update)
    summary = man.to_dict()["totals"]
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["out"] = str(out)
    _print_json(summary)


@app.command()
def ingest(
    fmt: str = typer.Option(..., "--format", help="Source format: av2 or eth-ucy."),
    src: Path = typer.Option(..., "--src", help="Argoverse 2 split folder, or ETH/UCY folder/file."),
    out: Path = typer.Option(..., "--out", help="Corpus directory to write."),
    shard_size: int = typer.Option(1000, "--shard-size", help="Scenarios per shard."),
    workers: int = typer.Option(2, "--workers", help="Parser processes (av2)."),
    min_agents: int = typer.Option(1, "--min-agents",
                                   help="ETH/UCY: drop windows with fewer fully present agents (2 = Social-GAN)."),
    force: bool = typer.Option(False, "--force", help="Replace an existing output directory."),
) -> None:
    """Convert real data (Argoverse 2 or ETH/UCY) to curator shards."""
    from curator.corpus import ingest_corpus

    t0 = time.perf_counter()
    bar, update = _progress_bar(0, f"ingest {fmt}")
    with bar:
        man = ingest_corpus(fmt, src, out, shard_size=shard_size, workers=workers, min_agents=min_agents,
                            force=force, progress=update)
    summary = man.to_dict()["totals"]
    summary["seconds"] = round(time.perf_counter() - t0, 2)
    summary["out"] = str(out)
    _print_json(summary)


@app.command()
def inspect(path: Path = typer.Argument(..., help="A shard (*.tracks.parquet) or a corpus directory.")) -> None:
    """Print a JSON summary of a shard or corpus (scenarios, agents, steps, bytes, behaviour mix)."""
    from curator.corpus import inspect_path

    _print_json(inspect_path(path))


@app.command()
def train(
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
    if (c := _remote()) is not None:
        with c:
            res = _api_call(c.create_training_job, epochs=epochs, init_model=init_model_id, selections=selection,
                            shard_ids=shard_ids, head=head, batch_size=batch_size, lr=lr, seed=seed,
                            patience=patience, model={"embed_dim": embed_dim, "num_modes": modes})
            job = _api_call(c.wait_for_job, res["job"]["id"], timeout=None) if wait else res["job"]
        _print_json(job)
        if job["status"] in ("failed", "cancelled"):
            raise typer.Exit(1)
        return
    if not data or out is None:
        raise typer.BadParameter("--data and --out are required (unless --server is given)")
    from curator.select import read_subset_ids
    from curator.train import LossConfig, TrainConfig, train as run_train, train_distributed, train_ensemble

    cfg = TrainConfig(epochs=epochs, batch_size=batch_size, lr=lr, seed=seed, patience=patience)
    loss_kw = {k: v for k, v in (("lambda1", lambda1), ("lambda3", lambda3)) if v is not None}
    kw = dict(head=head, config=cfg, model_overrides={"embed_dim": embed_dim, "num_modes": modes},
              loss_config=LossConfig(**loss_kw), init=init, subset=read_subset_ids(subset) if subset else None,
              val=val or None)
    data_arg = data[0] if len(data) == 1 else data
    from curator.train import init_from_launcher_env

    init_from_launcher_env()  # under torchrun: this process is one DDP rank
    if ensemble > 0:
        res = train_ensemble(ensemble, data_arg, out, **kw)
    elif nproc > 1:
        res = train_distributed(nproc, data_arg, out, resume=resume, progress=True, **kw)
    else:
        res = run_train(data_arg, out, resume=resume, **kw)
    typer.echo(f"parameters: {res.parameters}", err=True)
    _print_json({"run_dir": str(res.run_dir), "model": str(res.model_path), "parameters": res.parameters,
                 "num_train": res.num_train, "num_val": res.num_val, "best": res.best,
                 "epochs_run": len(res.history), "members": [str(m) for m in res.members]})


@app.command()
def predict(
    model: Path = typer.Option(..., "--model", help="Checkpoint (model.pt) or run directory."),
    data: Path = typer.Option(..., "--data", help="Corpus directory or shard."),
    out: Path = typer.Option(..., "--out", help="Parquet file to write."),
    batch_size: int = typer.Option(32, "--batch-size"),
) -> None:
    """Write per-agent predictions (K world-frame modes, probabilities) and uncertainties to Parquet."""
    from curator.predict import predict as run_predict

    _print_json(run_predict(model, data, out, batch_size=batch_size))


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
) -> None:
    """The paper's table: every model (and baseline) is a row; writes the report folder."""
    from curator.evaluate import evaluate as run_evaluate

    res = run_evaluate(data, list(model), baselines, train_data, out, mc_passes=mc_passes, error_target=error_target,
                       seed=seed, batch_size=batch_size, progress=True)
    table = Path(out) / "table.md"
    if table.exists():
        typer.echo(table.read_text())
    else:
        _print_json(res)


@app.command()
def score(
    model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint to score with."),
    shards: Optional[list[int]] = typer.Option(None, "--shards", help="Shard ids (default: every registered shard)."),
    run: Optional[int] = typer.Option(None, "--run", help="Resume this scoring run (scores only missing shards)."),
    batch_size: int = typer.Option(32, "--batch-size"),
    engine: str = typer.Option("local", "--engine", help="local (this process) or ray (a Ray cluster)."),
    address: Optional[str] = typer.Option(None, "--address", help="Ray cluster address (ray://host:10001, "
                                                                   "auto); default: a local Ray instance."),
    actors: Optional[int] = typer.Option(None, "--actors", help="Ray actor-pool size (default: one per CPU/GPU)."),
    model_id: Optional[int] = typer.Option(None, "--model-id", help="--server: the catalogue id of the model."),
    wait: bool = typer.Option(True, "--wait/--no-wait", help="--server: wait for the scoring job to finish."),
) -> None:
    """Score shards by U_agent into the score store; prints the scoring run id as the last line."""
    if (c := _remote()) is not None:
        if model_id is None:
            raise typer.BadParameter("--server needs --model-id (a model registered on the server)")
        with c:
            res = _api_call(c.create_scoring_run, model_id, shards or None, batch_size)
            job = _api_call(c.wait_for_job, res["job"]["id"], timeout=None) if wait else res["job"]
            d = _api_call(c.get_scoring_run, res["scoring_run_id"])
        _print_json({"job": {k: job[k] for k in ("id", "status", "progress", "message", "error")}} |
                    {k: d[k] for k in ("id", "model_id", "status", "shard_count", "shards_done", "shards_failed",
                                       "rows", "error")})
        typer.echo(d["id"])
        if job["status"] in ("failed", "cancelled") or d["status"] == "failed":
            raise typer.Exit(1)
        return
    from curator.score import score as run_score
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue

    if engine not in ("local", "ray"):
        raise DataError(None, f"unknown engine {engine!r} (local or ray)", "engine")
    executor = None
    if engine == "ray":
        from jobs.ray_engine import RayExecutor  # composition root: see `serve`

        executor = RayExecutor(address=address, num_actors=actors)
    with Catalogue(catalogue_url()) as cat:
        rec = run_score(cat, model_path=model, shard_ids=shards or None, run_id=run, batch_size=batch_size,
                        executor=executor)
    d = rec.to_dict()
    _print_json({k: d[k] for k in ("id", "model_id", "status", "shard_count", "shards_done", "shards_failed", "rows",
                                   "error")} | {"failed": [s for s in d["shards"] if s["status"] == "failed"]})
    typer.echo(rec.id)
    if rec.status == "failed":
        raise typer.Exit(1)


@app.command()
def select(
    run: int = typer.Option(..., "--run", help="Scoring run id."),
    strategy: str = typer.Option(..., "--strategy", help="uncertainty, random, error or uncertainty-diverse."),
    budget: str = typer.Option(..., "--budget", help="Count (500), fraction of the pool (0.25) or bytes (200MB)."),
    seed: int = typer.Option(0, "--seed"),
    agg: str = typer.Option("max", "--agg", help="Per-scenario aggregation: max, mean or focal."),
    source: Optional[str] = typer.Option(None, "--source", help="Only scenarios from this source."),
    shard: Optional[list[int]] = typer.Option(None, "--shard", help="Only these shard ids."),
    behaviour: Optional[str] = typer.Option(None, "--behaviour", help="Only agents with this behaviour label."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the manifest JSON here."),
    ids_out: Optional[Path] = typer.Option(None, "--ids-out", help="Write the Parquet id list (for train --subset)."),
) -> None:
    """Select scenarios under a budget; prints the manifest JSON including its SHA-256."""
    if (c := _remote()) is not None:
        filt = {k: v for k, v in (("source", [source] if source else None), ("shard", shard),
                                  ("behaviour", [behaviour] if behaviour else None)) if v}
        with c:
            man = _api_call(c.create_selection, run, strategy, budget, seed, filt or None, agg, include_ids=True)
            if ids_out is not None:
                Path(ids_out).write_bytes(_api_call(c.selection_parquet, man["id"]))
        if out is not None:
            Path(out).write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
        typer.echo(f"selection {man['id']}: {man['count']} scenarios, sha256 {man['content_sha256']}", err=True)
        _print_json(man)
        return
    from curator.select import run_select
    from curator.settings import catalogue_url, scores_root

    filters = {k: v for k, v in (("source", source), ("shard", shard), ("behaviour", behaviour)) if v}
    res, man = run_select(scores_root(), run, strategy, budget, seed, filters or None, agg, catalogue_url(),
                          out=out, ids_out=ids_out, return_manifest=True)
    typer.echo(f"selection {res['selection_id']}: {len(man.scenario_ids)} scenarios, sha256 {man.content_sha256}",
               err=True)
    typer.echo(man.to_json(), nl=False)


@app.command()
def report(
    run: int = typer.Option(..., "--run", help="Scoring run id."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for PNG plots."),
    top_fraction: float = typer.Option(0.1, "--top-fraction"),
) -> None:
    """Score distribution, behaviour enrichment in the top fraction, and U-vs-error correlation."""
    from curator.report import run_report
    from curator.settings import scores_root
    from storage.scores import ScoreStore

    with ScoreStore(scores_root()) as store:
        _print_json(run_report(store, run, out, top_fraction))


# -- experiments ------------------------------------------------------------------------------------
experiment_app = typer.Typer(help="Experiments (the paper's importance-sampling table).", no_args_is_help=True)
app.add_typer(experiment_app, name="experiment")


@experiment_app.command("importance-sampling")
def experiment_importance_sampling(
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
    import os

    t0 = time.perf_counter()
    # --catalogue / --scores (or their variables) point it at a service's stores; default: inside --out
    res = run_importance_sampling(cfg, out, catalogue_url=os.environ.get("CURATOR_CATALOGUE") or None,
                                  scores_root=Path(os.environ["CURATOR_SCORES"]) if os.environ.get("CURATOR_SCORES")
                                  else None)
    typer.echo(table_markdown(res))
    typer.echo(f"report: {Path(out) / 'report.md'} ({time.perf_counter() - t0:.0f} s)")


@app.command()
def demo(
    out: Path = typer.Option(Path("demo_out"), "--out", help="Where the demo writes its corpus, catalogue and report."),
    paper_scale: bool = typer.Option(False, "--paper-scale", help="A larger run (HiVT-64, AV2 horizons; hours)."),
    fresh: bool = typer.Option(False, "--fresh", help="Delete --out first (default: resume a finished/partial run)."),
    seeds: Optional[int] = typer.Option(None, "--seeds", help="Default: 3 (paper scale: 3)."),
    workers: Optional[int] = typer.Option(None, "--workers", help="Training processes (default: 2 when two cores are free, else 1)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the generated corpus."),
) -> None:
    """The main job: the importance-sampling experiment on a freshly generated synthetic corpus."""
    from curator.demo import run_demo

    run_demo(out, paper_scale=paper_scale, fresh=fresh, seeds=seeds, workers=workers, corpus_seed=seed)


# -- service: the API server, job workers, API keys ------------------------------------------------
# The CLI is the composition root: these commands import jobs/ and api/ lazily; nothing else in
# curator/ does (imports flow api -> jobs -> curator).
@app.command()
def serve(
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address (loopback by default)."),
    port: int = typer.Option(8000, "--port"),
    workers: int = typer.Option(1, "--workers", help="Embedded job-worker threads (0: run `curator worker` "
                                                     "processes instead)."),
    log_level: str = typer.Option("info", "--log-level"),
) -> None:
    """Run the REST API (uvicorn) with an embedded job worker, on the catalogue of CURATOR_CATALOGUE."""
    import uvicorn

    from api.app import create_app
    from curator.settings import catalogue_url, data_roots, runs_root, scores_root

    application = create_app(catalogue_url=catalogue_url(), scores_root=scores_root(), data_roots=data_roots(),
                             runs_root=runs_root(), workers=workers)
    uvicorn.run(application, host=host, port=port, log_level=log_level)


@app.command()
def worker(
    concurrency: int = typer.Option(1, "--concurrency", help="Jobs run at once by this process."),
    poll: float = typer.Option(0.5, "--poll", help="Seconds between queue polls when idle."),
) -> None:
    """Run queued jobs (train, score, retrain, evaluate, experiments) until interrupted."""
    import logging
    import signal

    from curator.settings import catalogue_url, data_roots, runs_root, scores_root
    from jobs.worker import Worker
    from storage.catalogue import Catalogue

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cat = Catalogue(catalogue_url(), data_roots=data_roots())
    w = Worker(cat, scores_root(), runs_root(), concurrency=concurrency, poll_s=poll)
    signal.signal(signal.SIGTERM, lambda *_: w._stop.set())
    typer.echo(f"worker {w.id} on {cat!r}", err=True)
    try:
        w.run_forever()
    finally:
        cat.close()


jobs_app = typer.Typer(help="Background jobs: list, show, cancel (over --server, or the local catalogue).",
                       no_args_is_help=True)
app.add_typer(jobs_app, name="jobs")


def _local_queue():
    from curator.settings import catalogue_url
    from jobs.queue import JobQueue
    from storage.catalogue import Catalogue

    cat = Catalogue(catalogue_url())
    return cat, JobQueue(cat)


@jobs_app.command("list")
def jobs_list(
    status: Optional[str] = typer.Option(None, "--status", help="queued, running, succeeded, failed, cancelled."),
    kind: Optional[str] = typer.Option(None, "--kind", help="train, score, retrain, evaluate, importance-sampling."),
    limit: int = typer.Option(50, "--limit"),
) -> None:
    """Jobs, newest first (id, kind, status, progress, message)."""
    keep = ("id", "kind", "status", "progress", "message", "created_at", "finished_at")
    if (c := _remote()) is not None:
        with c:
            items = _api_call(c.list_jobs, status=status, kind=kind, limit=min(limit, 1000))["items"]
    else:
        cat, q = _local_queue()
        with cat:
            items = [j.to_dict() for j in q.list(status=status, kind=kind, limit=min(limit, 1000))]
    _print_json([{k: j.get(k) for k in keep} for j in items])


@jobs_app.command("show")
def jobs_show(job_id: int = typer.Argument(..., help="Job id.")) -> None:
    """One job: status, progress, message, log tail, result."""
    if (c := _remote()) is not None:
        with c:
            _print_json(_api_call(c.get_job, job_id))
        return
    cat, q = _local_queue()
    with cat:
        d = q.get(job_id).to_dict()
    _print_json({k: v for k, v in d.items() if k != "idempotency_key"})


@jobs_app.command("cancel")
def jobs_cancel(job_id: int = typer.Argument(..., help="Job id.")) -> None:
    """Cancel a job (queued: at once; running: at its next batch/epoch). Exit 2 if it already finished."""
    if (c := _remote()) is not None:
        with c:
            _print_json(_api_call(c.cancel_job, job_id))
        return
    cat, q = _local_queue()
    with cat:
        d = q.cancel(job_id).to_dict()
    _print_json({k: v for k, v in d.items() if k != "idempotency_key"})


policy_app = typer.Typer(help="Curation policies: scheduled score -> select -> retrain -> promote rounds.",
                         no_args_is_help=True)
app.add_typer(policy_app, name="policy")


@policy_app.command("create")
def policy_create(
    name: str = typer.Option(..., "--name"),
    spec: Path = typer.Option(..., "--spec", help="JSON file with the policy spec (see README: Curation policies)."),
    disabled: bool = typer.Option(False, "--disabled", help="Create it without scheduling it."),
) -> None:
    """Create a policy from a JSON spec (validated; errors name the field)."""
    from curator.policy import PolicySpec
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.registry import create_policy

    try:
        raw = json.loads(Path(spec).read_text())
    except (OSError, ValueError) as e:
        raise DataError(spec, f"cannot read the policy spec ({e})") from None
    with Catalogue(catalogue_url()) as cat:
        _print_json(create_policy(cat, name, PolicySpec.parse(raw).model_dump(), enabled=not disabled).to_dict())


@policy_app.command("list")
def policy_list() -> None:
    """Policies and their rounds (status, decision)."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.registry import list_policies, list_rounds

    with Catalogue(catalogue_url()) as cat:
        _print_json([{**p.to_dict(), "rounds": [
            {"id": r.id, "scheduled_for": r.scheduled_for, "status": r.status, "job_id": r.job_id,
             "decision": (r.report or {}).get("decision"), "error": r.error} for r in list_rounds(cat, p.id)]}
            for p in list_policies(cat)])


@policy_app.command("run")
def policy_run(policy_id: int = typer.Argument(...)) -> None:
    """Run one round of a policy now, in this process (outside the schedule); prints its report."""
    from datetime import datetime, timezone

    from curator.policy import run_round
    from curator.settings import catalogue_url, data_roots, runs_root, scores_root
    from storage.catalogue import Catalogue
    from storage.registry import claim_round, get_policy, update_round

    with Catalogue(catalogue_url(), data_roots=data_roots()) as cat:
        pol = get_policy(cat, policy_id)
        rnd = claim_round(cat, pol.id, datetime.now(timezone.utc))
        if rnd is None:
            raise DataError(None, "a round for this second exists already; retry", "scheduled_for")
        try:
            report = run_round(cat, pol, rnd.id, scores_root(), runs_root() / "rounds" / f"round-{rnd.id}",
                               on_progress=lambda f, m: typer.echo(f"[{f:4.0%}] {m}", err=True))
        except Exception as e:
            update_round(cat, rnd.id, status="failed", error=f"{type(e).__name__}: {e}")
            raise
        update_round(cat, rnd.id, status="succeeded", report=json.loads(json.dumps(report, default=str)))
    _print_json(report)


@app.command()
def scheduler(
    workers: int = typer.Option(1, "--workers", help="Job-worker threads in this process (0: none)."),
) -> None:
    """Run the policy scheduler (and a worker) in the foreground; `curator serve` embeds the same."""
    import logging
    import signal
    import threading

    from curator.settings import catalogue_url, data_roots, runs_root, scores_root
    from jobs.scheduler import PolicyScheduler
    from jobs.worker import Worker
    from storage.catalogue import Catalogue

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    cat = Catalogue(catalogue_url(), data_roots=data_roots())
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sched = PolicyScheduler(cat).start()
    w = Worker(cat, scores_root(), runs_root(), concurrency=workers).start() if workers else None
    typer.echo(f"scheduler on {cat!r}", err=True)
    try:
        while not stop.wait(1.0):
            pass
    except KeyboardInterrupt:
        pass
    finally:
        sched.stop()
        if w is not None:
            w.stop()
        cat.close()


models_app = typer.Typer(help="The model registry: stages, promotion, rollback.", no_args_is_help=True)
app.add_typer(models_app, name="models")


@models_app.command("list")
def models_list(stage: Optional[str] = typer.Option(None, "--stage", help="candidate | production | archived")) -> None:
    """Models with their stage and lineage."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue

    with Catalogue(catalogue_url()) as cat:
        _print_json([{k: v for k, v in m.to_dict().items() if k != "config"} for m in cat.list_models(stage=stage)])


@models_app.command("promote")
def models_promote(model_id: int = typer.Argument(...), reason: str = typer.Option(..., "--reason")) -> None:
    """Make a model the production model (the previous one is archived); the reason is recorded."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.registry import set_stage

    with Catalogue(catalogue_url()) as cat:
        _print_json(set_stage(cat, model_id, "production", reason, actor="cli").to_dict())


@models_app.command("rollback")
def models_rollback(reason: str = typer.Option(..., "--reason")) -> None:
    """Re-promote the model that was in production before the current one."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.registry import rollback

    with Catalogue(catalogue_url()) as cat:
        _print_json(rollback(cat, reason, actor="cli").to_dict())


retention_app = typer.Typer(help="Storage-budget retention plans (plan, apply, revert).", no_args_is_help=True)
app.add_typer(retention_app, name="retention")


@retention_app.command("plan")
def retention_plan(
    budget: str = typer.Option(..., "--budget", help="Bytes to keep, e.g. 200MB or 1.5GiB."),
    run: Optional[int] = typer.Option(None, "--run", help="Scoring run whose U ranks scenarios."),
    strategy: str = typer.Option("uncertainty", "--strategy", help="uncertainty or random."),
    protect_selection: Optional[list[int]] = typer.Option(None, "--protect-selection"),
    protect_shard: Optional[list[int]] = typer.Option(None, "--protect-shard"),
    protect_source: Optional[list[str]] = typer.Option(None, "--protect-source"),
    seed: int = typer.Option(0, "--seed"),
    out: Path = typer.Option(Path("retention"), "--out", help="Where the plan JSON and PNG go."),
) -> None:
    """Rank every stored scenario by value and list keep / drop under the budget (deletes nothing)."""
    from curator.retention import RetentionSpec, plan_retention
    from curator.select import parse_budget
    from curator.settings import catalogue_url, scores_root
    from storage.catalogue import Catalogue

    b = parse_budget(budget)
    if b.kind != "bytes":
        raise DataError(None, f"--budget {budget!r} must be a byte size (e.g. 200MB)", "budget")
    spec = RetentionSpec(budget_bytes=int(b.value), strategy=strategy, run_id=run, seed=seed,
                         protected_selections=protect_selection or [], protected_shards=protect_shard or [],
                         protected_sources=protect_source or [])
    with Catalogue(catalogue_url()) as cat:
        s = plan_retention(cat, scores_root(), spec, out_dir=out)
    s.pop("curve")
    _print_json(s)


@retention_app.command("apply")
def retention_apply(plan_id: int = typer.Argument(...),
                    archive: Path = typer.Option(..., "--archive", help="Where dropped shards are moved.")) -> None:
    """Apply a plan: move / rewrite shards that lose scenarios (reversible with `revert`)."""
    from curator.retention import apply_plan
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue

    with Catalogue(catalogue_url()) as cat:
        _print_json(apply_plan(cat, plan_id, archive).to_dict())


@retention_app.command("revert")
def retention_revert(plan_id: int = typer.Argument(...)) -> None:
    """Undo an applied plan: every shard back byte for byte."""
    from curator.retention import revert_plan
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue

    with Catalogue(catalogue_url()) as cat:
        _print_json(revert_plan(cat, plan_id).to_dict())


keys_app = typer.Typer(help="Manage API keys (stored hashed; the secret is printed once).", no_args_is_help=True)
app.add_typer(keys_app, name="keys")


@keys_app.command("create")
def keys_create(
    scope: str = typer.Option(..., "--scope", help="read | write | admin"),
    name: str = typer.Option("", "--name", help="Who or what the key is for."),
) -> None:
    """Create a key and print it (the only time it is shown)."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.keys import create_key

    with Catalogue(catalogue_url()) as cat:
        rec, key = create_key(cat, scope, name)
    _print_json({**rec.to_dict(), "key": key})


@keys_app.command("list")
def keys_list(all_keys: bool = typer.Option(False, "--all", help="Include revoked keys.")) -> None:
    """List keys (ids, names, scopes, prefixes; never the secrets)."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.keys import list_keys

    with Catalogue(catalogue_url()) as cat:
        _print_json([k.to_dict() for k in list_keys(cat, include_revoked=all_keys)])


@keys_app.command("revoke")
def keys_revoke(key_id: int = typer.Argument(..., help="The key's id (from `keys list`).")) -> None:
    """Revoke a key; requests with it get 401 from then on."""
    from curator.settings import catalogue_url
    from storage.catalogue import Catalogue
    from storage.keys import revoke_key

    with Catalogue(catalogue_url()) as cat:
        _print_json(revoke_key(cat, key_id).to_dict())


def main() -> None:
    try:
        app()
    except DataError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
