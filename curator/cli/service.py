"""Service commands: ``serve`` the REST API, run a job ``worker`` or the policy ``scheduler``, and
``jobs`` list / show / cancel (over ``--server``, or on the local catalogue)."""

from __future__ import annotations

import logging
import signal
import threading
from typing import Optional

import typer

from curator.cli import wiring
from curator.cli.app import app, command_group, settings_of
from curator.cli.output import print_json
from curator.cli.remote import api_call, remote

LOG_FORMAT = "%(asctime)s %(name)s %(levelname)s %(message)s"


@app.command()
def serve(
    ctx: typer.Context,
    host: str = typer.Option("127.0.0.1", "--host", help="Bind address (loopback by default)."),
    port: int = typer.Option(8000, "--port"),
    workers: int = typer.Option(1, "--workers", help="Embedded job-worker threads per lane (short: scoring; "
                                                     "long: the rest; 0: run `curator worker` processes instead)."),
    log_level: str = typer.Option("info", "--log-level"),
) -> None:
    """Run the REST API (uvicorn) with an embedded job worker, on the catalogue of CURATOR_CATALOGUE."""
    import uvicorn

    if not settings_of(ctx).data_roots:  # say it now, not as a 403 on the first POST /v1/shards
        typer.echo("warning: CURATOR_DATA_ROOTS is not set: shard registration over the API (POST /v1/shards) "
                   "will be refused; set it to the ':'-separated folders the server may read shards from", err=True)
    uvicorn.run(wiring.api_app(settings_of(ctx), workers=workers), host=host, port=port, log_level=log_level)


@app.command()
def worker(
    ctx: typer.Context,
    concurrency: int = typer.Option(1, "--concurrency", help="Threads per lane (short: scoring; long: the rest)."),
    poll: float = typer.Option(0.5, "--poll", help="Seconds between queue polls when idle."),
) -> None:
    """Run queued jobs (train, score, retrain, evaluate, experiments) until interrupted."""
    s = settings_of(ctx)
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    cat = wiring.catalogue(s)
    w = wiring.worker(s, cat, concurrency=concurrency, poll_s=poll)
    signal.signal(signal.SIGTERM, lambda *_: w.request_stop())
    typer.echo(f"worker {w.id} on {cat!r}", err=True)
    try:
        w.run_forever()
    finally:
        cat.close()


@app.command()
def scheduler(
    ctx: typer.Context,
    workers: int = typer.Option(1, "--workers", help="Job-worker threads in this process (0: none)."),
) -> None:
    """Run the policy scheduler (and a worker) in the foreground; `curator serve` embeds the same."""
    s = settings_of(ctx)
    logging.basicConfig(level=logging.INFO, format=LOG_FORMAT)
    cat = wiring.catalogue(s)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    sched = wiring.policy_scheduler(s, cat).start()
    w = wiring.worker(s, cat, concurrency=workers).start() if workers else None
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


jobs_app = command_group("jobs",
                         "Background jobs: list, show, cancel (over --server, or the local catalogue).")

JOB_LIST_KEYS = ("id", "kind", "status", "progress", "message", "created_at", "finished_at")


def _local_queue(ctx: typer.Context):
    s = settings_of(ctx)
    cat = wiring.catalogue(s)
    return cat, wiring.job_queue(s, cat)


@jobs_app.command("list")
def jobs_list(
    ctx: typer.Context,
    status: Optional[str] = typer.Option(None, "--status", help="queued, running, succeeded, failed, cancelled."),
    kind: Optional[str] = typer.Option(None, "--kind", help="train, score, retrain, evaluate, importance-sampling."),
    limit: int = typer.Option(50, "--limit"),
) -> None:
    """Jobs, newest first (id, kind, status, progress, message)."""
    if (c := remote(ctx)) is not None:
        with c:
            items = api_call(c.list_jobs, status=status, kind=kind, limit=min(limit, 1000))["items"]
    else:
        cat, q = _local_queue(ctx)
        with cat:
            items = [j.to_dict() for j in q.list(status=status, kind=kind, limit=min(limit, 1000))]
    print_json([{k: j.get(k) for k in JOB_LIST_KEYS} for j in items])


@jobs_app.command("show")
def jobs_show(ctx: typer.Context, job_id: int = typer.Argument(..., help="Job id.")) -> None:
    """One job: status, progress, message, log tail, result."""
    _one_job(ctx, job_id, lambda c: c.get_job, lambda q: q.get)


@jobs_app.command("cancel")
def jobs_cancel(ctx: typer.Context, job_id: int = typer.Argument(..., help="Job id.")) -> None:
    """Cancel a job (queued: at once; running: at its next batch/epoch). Exit 2 if it already finished."""
    _one_job(ctx, job_id, lambda c: c.cancel_job, lambda q: q.cancel)


def _one_job(ctx: typer.Context, job_id: int, client_call, queue_call) -> None:
    """Print what ``client_call(client)(job_id)`` answers over --server, else ``queue_call(queue)(job_id)``."""
    if (c := remote(ctx)) is not None:
        with c:
            print_json(api_call(client_call(c), job_id))
        return
    cat, q = _local_queue(ctx)
    with cat:
        d = queue_call(q)(job_id).to_dict()
    print_json({k: v for k, v in d.items() if k != "idempotency_key"})
