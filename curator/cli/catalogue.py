"""Catalogue commands: register and list ``shards``, ``score`` them, ``select`` under a budget,
``report`` on a scoring run. Each goes over HTTP when ``--server`` is given (report excepted)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer

from curator.cli import wiring
from curator.cli.app import app, command_group, settings_of
from curator.cli.output import print_json
from curator.cli.remote import api_call, remote

shards_app = command_group("shards", "Register and list shards in the catalogue.")
selections_app = command_group("selections", "Selections: export one as a training manifest.")

RUN_KEYS = ("id", "model_id", "status", "shard_count", "shards_done", "shards_failed", "rows", "error")


@shards_app.command("add")
def shards_add(ctx: typer.Context,
               path: Path = typer.Argument(..., help="A shard file or a corpus directory.")) -> None:
    """Register a shard or every shard of a corpus (idempotent)."""
    if (c := remote(ctx)) is not None:  # a path on the server, under its data roots
        with c:
            print_json(api_call(c.register_shards, str(path)))
        return
    from storage.catalogue import catalogue_register

    s = settings_of(ctx)
    print_json(catalogue_register(path, s.catalogue_url, list(s.data_roots) if s.data_roots else None))


@shards_app.command("list")
def shards_list(ctx: typer.Context, limit: int = typer.Option(100, "--limit"),
                after: Optional[int] = typer.Option(None, "--after")) -> None:
    """List registered shards (paginated by id)."""
    if (c := remote(ctx)) is not None:
        with c:
            print_json(api_call(c.list_shards, limit=min(limit, 1000)))
        return
    from storage.catalogue import catalogue_list_shards

    print_json(catalogue_list_shards(settings_of(ctx).catalogue_url, limit=limit, after_id=after))


@app.command()
def score(
    ctx: typer.Context,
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
    device: str = typer.Option("cpu", "--device", help="--engine local: cpu, cuda, cuda:N or auto."),
) -> None:
    """Score shards by U_agent into the score store; prints the scoring run id as the last line."""
    if (c := remote(ctx)) is not None:
        if model_id is None:
            raise typer.BadParameter("--server needs --model-id (a model registered on the server)")
        with c:
            res = api_call(c.create_scoring_run, model_id, shards or None, batch_size)
            job = api_call(c.wait_for_job, res["job"]["id"], timeout=None) if wait else res["job"]
            d = api_call(c.get_scoring_run, res["scoring_run_id"])
        _warn_u_quality(d.get("u_quality") or {})
        print_json({"job": {k: job[k] for k in ("id", "status", "progress", "message", "error")}} |
                   {k: d[k] for k in RUN_KEYS} | {"u_quality": d.get("u_quality")})
        typer.echo(d["id"])
        if job["status"] in ("failed", "cancelled") or d["status"] == "failed":
            raise typer.Exit(1)
        return
    from curator.score import score as run_score

    s = settings_of(ctx)
    executor = wiring.scoring_executor(engine, address, actors, device)  # checked before the catalogue opens
    with wiring.catalogue(s) as cat:
        rec = run_score(cat, model_path=model, shard_ids=shards or None, run_id=run,
                        scores_root=s.scores_root, batch_size=batch_size, executor=executor)
    d = rec.to_dict()
    quality = None
    if rec.shards_done:
        from curator.signal_report import run_u_quality

        with wiring.score_store(s) as store:
            quality = run_u_quality(store, rec.id)
        _warn_u_quality(quality)
    print_json({k: d[k] for k in RUN_KEYS} | {"failed": [x for x in d["shards"] if x["status"] == "failed"],
                                             "u_quality": quality})
    typer.echo(rec.id)
    if rec.status == "failed":
        raise typer.Exit(1)


@app.command()
def select(
    ctx: typer.Context,
    run: int = typer.Option(..., "--run", help="Scoring run id."),
    strategy: str = typer.Option(..., "--strategy", help="uncertainty, random, error, uncertainty-diverse, "
                                                         "novelty or uncertainty-novelty."),
    budget: str = typer.Option(..., "--budget", help="Count (500), fraction of the pool (0.25), bytes (200MB) or scored agents to label ('1500 agents')."),
    seed: int = typer.Option(0, "--seed"),
    agg: str = typer.Option("max", "--agg", help="Per-scenario aggregation: max, mean or focal."),
    source: Optional[str] = typer.Option(None, "--source", help="Only scenarios from this source."),
    shard: Optional[list[int]] = typer.Option(None, "--shard", help="Only these shard ids."),
    behaviour: Optional[str] = typer.Option(None, "--behaviour", help="Only agents with this behaviour label."),
    out: Optional[Path] = typer.Option(None, "--out", help="Write the manifest JSON here."),
    ids_out: Optional[Path] = typer.Option(None, "--ids-out", help="Write the id list for train --subset: "
                                                                   ".parquet, .txt (one a line) or .json."),
    export: Optional[Path] = typer.Option(None, "--export", help="Write the training manifest (shard URI, "
                                                                 "scenario id, scores, behaviour) here."),
    fmt: Optional[str] = typer.Option(None, "--format", help="--export format: parquet, jsonl or csv "
                                                             "(default: by the file's extension)."),
) -> None:
    """Select scenarios under a budget; prints the manifest JSON including its SHA-256."""
    from curator.select import Manifest
    from curator.selection_export import export_format
    from curator.selection_manifest import check_ids_path

    export_fmt = export_format(export, fmt) if export is not None else None  # refused before selecting
    if ids_out is not None:
        check_ids_path(ids_out)
    if (c := remote(ctx)) is not None:
        filt = {k: v for k, v in (("source", [source] if source else None), ("shard", shard),
                                  ("behaviour", [behaviour] if behaviour else None)) if v}
        with c:
            man = api_call(c.create_selection, run, strategy, budget, seed, filt or None, agg, include_ids=True)
            if ids_out is not None:
                Manifest(man["inputs"], man["scenario_ids"], {}, {}, man["content_sha256"]).write_ids(ids_out)
            if export is not None:
                _write_bytes(export, api_call(c._get, f"/v1/selections/{int(man['id'])}/export",
                                              {"format": export_fmt}, raw=True))
        if out is not None:
            Path(out).write_text(json.dumps(man, indent=2, sort_keys=True) + "\n")
        typer.echo(f"selection {man['id']}: {_picked(man['count'], man.get('counts') or {})}, "
                   f"sha256 {man['content_sha256']}", err=True)
        print_json(man)
        return
    from curator.select import run_select

    s = settings_of(ctx)
    filters = {k: v for k, v in (("source", source), ("shard", shard), ("behaviour", behaviour)) if v}
    res, man = run_select(s.scores_root, run, strategy, budget, seed, filters or None, agg, s.catalogue_url,
                          out=out, return_manifest=True)
    if ids_out is not None:
        man.write_ids(ids_out)
    if export is not None:
        _export_local(s, man.selection_id, export, export_fmt)
    typer.echo(f"selection {res['selection_id']}: {_picked(len(man.scenario_ids), man.counts)}, "
               f"sha256 {man.content_sha256}", err=True)
    typer.echo(man.to_json(), nl=False)


def _picked(scenarios: int, counts: dict) -> str:
    """``N scenarios`` (and their scored agents under an agent budget), for the stderr summary line."""
    agents = counts.get("agents_selected")
    return f"{scenarios} scenarios" + (f" ({agents} scored agents)" if agents is not None else "")


def _write_bytes(path: Path, data: bytes) -> None:
    from storage.uri import atomic_write_bytes

    atomic_write_bytes(path, data)


def _export_local(s, selection_id: int, path: Path, fmt: str | None) -> dict:
    from curator.selection_export import selection_table, write_export

    with wiring.score_store(s) as store, wiring.catalogue(s) as cat:
        table = selection_table(store, cat, selection_id)
    return write_export(table, path, fmt)


@selections_app.command("export")
def selections_export(
    ctx: typer.Context,
    selection_id: int = typer.Argument(..., help="Selection id (curator select prints it)."),
    out: Path = typer.Option(..., "--out", help="File to write: .parquet, .jsonl or .csv."),
    fmt: Optional[str] = typer.Option(None, "--format", help="parquet, jsonl or csv (default: by extension)."),
) -> None:
    """Export a selection as a training manifest: rank, shard URI, scenario id, scores, behaviour."""
    from curator.selection_export import export_format

    fmt = export_format(out, fmt)
    if (c := remote(ctx)) is not None:
        with c:
            _write_bytes(out, api_call(c._get, f"/v1/selections/{selection_id}/export", {"format": fmt}, raw=True))
        print_json({"path": str(out), "format": fmt, "selection_id": selection_id})
        return
    print_json(_export_local(settings_of(ctx), selection_id, out, fmt) | {"selection_id": selection_id})


@app.command()
def report(
    ctx: typer.Context,
    run: int = typer.Option(..., "--run", help="Scoring run id."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for PNG plots."),
    top_fraction: float = typer.Option(0.1, "--top-fraction"),
) -> None:
    """Score distribution, behaviour enrichment in the top fraction, and U-vs-error correlation."""
    from curator.report import run_report

    with wiring.score_store(settings_of(ctx)) as store:
        res = run_report(store, run, out, top_fraction)
    _warn_u_quality(res["u_quality"])
    print_json(res)


def _warn_u_quality(q: dict) -> None:
    """The run's U quality on stderr, one line; the warning in plain words when U does not rank errors."""
    if not q.get("labelled_agents"):
        return
    rho, gap = q.get("spearman_minADE"), q.get("gap_closure_minADE")
    typer.echo(f"U quality ({q['signal']}, {q['labelled_agents']} labelled agents): Spearman(U, minADE) = "
               f"{'n/a' if rho is None else f'{rho:.3f}'}, R-AUC gap closure = {'n/a' if gap is None else f'{gap:.3f}'}",
               err=True)
    if q.get("warning"):
        typer.echo(f"WARNING: {q['warning']}", err=True)
