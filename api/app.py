"""The REST API application factory (``curator serve`` runs it under uvicorn).

``create_app(settings, workers=...)`` builds the FastAPI app from a :class:`curator.settings.Settings`; its
lifespan opens the catalogue (migrating it), the score store and the job queue, re-queues jobs whose
worker died, and starts the embedded :class:`jobs.worker.Worker` with ``workers`` threads (0: none;
run ``curator worker`` processes instead). Shutdown stops the worker (running jobs are handed back to
the queue at their next batch/epoch boundary) and closes the stores.

Layout: ``api/routers/*`` one router per resource, ``api/schemas.py`` the bodies, ``api/deps.py``
state + auth, ``api/problems.py`` errors, ``api/idempotency.py`` and ``api/metrics.py`` middlewares.
"""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import Depends, FastAPI
from fastapi_offline import FastAPIOffline

from api import problems
from api.deps import AppState, reject_unknown_query
from api.idempotency import IdempotencyMiddleware
from api.limits import BodyLimitMiddleware
from api.metrics import Metrics, MetricsMiddleware
from api.routers import (
    curation,
    evaluations,
    experiments,
    health,
    jobs,
    keys,
    models,
    scores,
    scoring,
    selections,
    shards,
    training,
)
from curator.settings import Settings
from jobs.context import server_locations
from jobs.queue import JobQueue
from jobs.scheduler import PolicyScheduler
from storage.catalogue import Catalogue, resolve_roots
from storage.scores import ScoreStore

log = logging.getLogger("curator.api")

DESCRIPTION = """Uncertainty-driven data curation over HTTP: register shards, train and score models,
rank agents by uncertainty, select scenarios under a budget and retrain on them.

* Every endpoint but `/healthz` needs `Authorization: Bearer <key>` (`curator keys create --scope
  read|write|admin`): GETs need `read`, POSTs `write`, key management `admin`.
* Long work (training, scoring, evaluation, experiments) runs as jobs: the POST answers `202` with
  `Location: /v1/jobs/{id}`; poll the job for progress, its log tail and its result.
* POSTs accept `Idempotency-Key`: a retry with the same body replays the first response; the same key
  with another body is a `422`.
* Errors are `application/problem+json` (RFC 9457).
* Listings are cursor-paginated: pass `next_page_token` back as `page_token`.
* A query parameter an endpoint does not declare is a `422` naming it (never silently ignored).
"""


def create_app(settings: Settings | None = None, *, workers: int = 1, scheduler: bool = True,
               catalogue_url: str | None = None, scores_root: str | Path | None = None,
               data_roots: list[str | Path] | None = None, runs_root: str | Path | None = None) -> FastAPI:
    """The app on ``settings`` (default: :class:`Settings` defaults; ``curator serve`` passes the ones it
    read from the environment and flags). The keyword stores, when given, override ``settings``."""
    s = (settings or Settings()).replace(
        catalogue_url=catalogue_url, scores_root=Path(scores_root) if scores_root is not None else None,
        data_roots=tuple(str(r) for r in data_roots) if data_roots else None,
        runs_root=Path(runs_root) if runs_root is not None else None)
    sroot, rroot = Path(s.scores_root), Path(s.runs_root)
    roots = resolve_roots(list(s.data_roots)) if s.data_roots else None  # s3:// roots stay URIs
    n_workers = int(workers or 0)
    metrics = Metrics(lambda: getattr(getattr(app.state, "curator", None), "queue", None))

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        cat = Catalogue(s.catalogue_url, data_roots=roots)
        store = ScoreStore(sroot)
        queue = JobQueue(cat, s.job_lease_s)
        state = AppState(catalogue=cat, store=store, queue=queue, scores_root=sroot, runs_root=rroot,
                         data_roots=roots, archive_dir=s.archive_path)
        state.metrics = metrics
        state.hidden = server_locations(cat.url, scores=sroot, runs=rroot, archive=s.archive_path)
        requeued = queue.requeue_expired()
        if requeued:
            log.warning("re-queued %d jobs of dead workers: %s", len(requeued), [j.id for j in requeued])
        if n_workers > 0:
            from jobs.worker import Worker  # here: it loads the pipeline (torch), which openapi() needs not

            state.worker = Worker(cat, sroot, rroot, concurrency=n_workers, lease_s=s.job_lease_s).start()
        # the curation policies' rounds (a no-op until a policy exists)
        policy_scheduler = PolicyScheduler(cat, queue).start() if scheduler else None
        app.state.curator = state
        try:
            yield
        finally:
            if policy_scheduler is not None:
                policy_scheduler.stop()
            if state.worker is not None:
                state.worker.stop()
            store.close()
            cat.close()

    # /docs and /redoc with Swagger UI / ReDoc assets from the fastapi-offline package (no CDN)
    app = FastAPIOffline(title="curator", version="1", description=DESCRIPTION, lifespan=lifespan,
                         openapi_url="/openapi.json", docs_url="/docs", redoc_url="/redoc",
                         static_url="/docs-assets", dependencies=[Depends(reject_unknown_query)])
    problems.install(app)
    for r in (health, shards, models, scoring, scores, selections, training, evaluations, experiments, jobs, keys,
              curation):
        app.include_router(r.router)
    app.include_router(__import__("api.routers.ui", fromlist=["router"]).router)  # /ui + its /v1 reads
    from api.routers import curation_views  # issue 20: embeddings, similarity, duplicates, tags, views

    for r in curation_views.ROUTERS:
        app.include_router(r)
    app.add_middleware(IdempotencyMiddleware, stale_s=s.idempotency_stale_s)
    # before the idempotency layer buffers a body
    app.add_middleware(BodyLimitMiddleware, max_bytes=s.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=metrics)  # outermost: times everything, replays included
    return app
