from __future__ import annotations

import sqlalchemy as sa
from fastapi import APIRouter, Response

from api.deps import Reader, State
from api.routers.common import problems
from api.schemas import Health

router = APIRouter(tags=["service"])


@router.get("/healthz", response_model=Health, summary="Liveness + database check (no auth)",
            responses={503: {"model": Health, "description": "The database cannot be reached"}})
def healthz(st: State, response: Response) -> Health:
    worker = None
    if st.worker is not None:
        worker = {"threads": st.worker.threads, "lanes": {k: st.worker.concurrency for k in st.worker.lanes},
                  "running_jobs": st.worker.running_jobs}
    try:
        with st.catalogue.engine.connect() as c:
            c.execute(sa.text("SELECT 1")).scalar()
        rev = st.catalogue.current_revision()
    except Exception as e:  # the database is down or unreadable
        response.status_code = 503
        return Health(status="unavailable", database=f"error: {type(e).__name__}", worker=worker)
    return Health(status="ok", database="ok", revision=rev, worker=worker)


@router.get("/metrics", responses={**problems(401, 403), 200: {"content": {"text/plain": {}},
                                                                 "description": "Prometheus text format"}},
            summary="Prometheus metrics: requests by route and status, latency histograms, jobs by status")
def metrics(st: State, who: Reader, response: Response) -> Response:
    from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

    return Response(generate_latest(st.metrics.registry), media_type=CONTENT_TYPE_LATEST)
