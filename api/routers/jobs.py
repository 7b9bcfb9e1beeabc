from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Response

from api import pagination
from api.deps import IdempotencyKey, Reader, State, Writer
from api.routers.common import READ, Limit, PathId, Token, job_out, job_schedule, problems
from api.schemas import Job, JobPage
from jobs.queue import JOB_KINDS

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

Status = Literal["queued", "running", "succeeded", "failed", "cancelled"]
Kind = Literal[JOB_KINDS]  # type: ignore[valid-type]


@router.get("", response_model=JobPage, responses=READ, summary="List jobs (newest first, cursor-paginated)")
def list_jobs(st: State, who: Reader, status: Annotated[Status | None, Query()] = None,
              kind: Annotated[Kind | None, Query()] = None, limit: Limit = 100, page_token: Token = None) -> JobPage:
    before = pagination.decode("jobs", page_token)
    # the queue lists at most 1000: a full page of 1000 gets a token (the next page may be empty)
    rows = st.queue.list(status=status, kind=kind, limit=min(limit + 1, 1000), before_id=before)
    rows, nxt = pagination.page("jobs", rows, limit)
    if nxt is None and len(rows) == 1000:
        nxt = pagination.encode("jobs", rows[-1].id)
    sched = job_schedule(st)
    return JobPage(items=[job_out(r, sched) for r in rows], next_page_token=nxt)


@router.get("/{job_id}", response_model=Job, responses=problems(401, 403, 404, 422),
            summary="One job: status, progress, queue position and ETA, message, log tail, result")
def get_job(job_id: PathId, st: State, who: Reader) -> Job:
    return job_out(st.queue.get(job_id), job_schedule(st))


@router.post("/{job_id}/cancel", status_code=202, response_model=Job, responses=problems(401, 403, 404, 409, 422),
             summary="Cancel a job (queued: at once; running: at its next batch/epoch)")
def cancel_job(job_id: PathId, st: State, who: Writer, response: Response,
               idempotency_key: IdempotencyKey = None) -> Job:
    """202: the cancel is recorded (``status`` is ``cancelled`` for a queued job; a running one keeps
    running until its handler reaches a boundary). 409 when the job has already finished."""
    rec = st.queue.cancel(job_id)
    response.headers["Location"] = f"/v1/jobs/{rec.id}"
    return job_out(rec)
