from __future__ import annotations

from functools import partial
from typing import Annotated

from fastapi import APIRouter, Query, Response

from api.deps import IdempotencyKey, Reader, State, Writer, job_key
from api.problems import Problem
from api.routers.common import (READ, WRITE, Limit, PathId, Token, accepted, job_out, job_schedule, keyset_page,
                                problems)
from api.schemas import ScoringRun, ScoringRunAccepted, ScoringRunCreate, ScoringRunPage
from jobs.payloads import ScorePayload

router = APIRouter(prefix="/v1/scoring-runs", tags=["scoring"])


def all_shard_ids(cat) -> list[int]:
    return [s.id for s in cat.iter_shards(state="active")]


@router.post("", status_code=202, response_model=ScoringRunAccepted, responses=WRITE,
             summary="Score shards with a model (creates the run, queues a score job)")
def create_run(body: ScoringRunCreate, st: State, who: Writer, response: Response,
               idempotency_key: IdempotencyKey = None) -> ScoringRunAccepted:
    """Creates a queued scoring run in the catalogue and a ``score`` job for it: 202 with
    ``Location: /v1/jobs/{id}``; the run's rows appear under ``GET /v1/scores?run=`` shard by shard."""
    cat = st.catalogue
    key = job_key(who, idempotency_key)
    prior = st.queue.find_by_key(key)
    if prior is not None and prior.kind == "score" and "run_id" in prior.payload:
        accepted(response, prior)
        return ScoringRunAccepted(job=job_out(prior), scoring_run_id=int(prior.payload["run_id"]))
    shard_ids = list(body.shard_ids) if body.shard_ids else all_shard_ids(cat)
    model_id = body.model_id
    if model_id is None:
        prod = cat.list_models(stage="production", limit=1)
        if not prod:
            raise Problem(422, "no model_id given and no production model registered (promote one first)",
                          slug="no-production-model", field="model_id")
        model_id = prod[0].id
    run = cat.create_scoring_run(model_id, shard_ids)
    # the run names the model and shards: the payload carries only how to score it
    payload = ScorePayload(run_id=run.id, **body.model_dump(exclude={"model_id", "shard_ids"}))
    job, _ = st.queue.submit("score", payload.model_dump(mode="json"), idempotency_key=key)
    accepted(response, job)
    return ScoringRunAccepted(job=job_out(job, job_schedule(st)), scoring_run_id=int(job.payload["run_id"]))


@router.get("", response_model=ScoringRunPage, responses=READ, summary="List scoring runs (by id)")
def list_runs(st: State, who: Reader, limit: Limit = 100, page_token: Token = None,
              model_id: Annotated[int | None, Query(ge=1, le=2**63 - 1)] = None) -> ScoringRunPage:
    rows, nxt = keyset_page("scoring-runs", page_token, limit, partial(st.catalogue.list_runs, model_id=model_id))
    return ScoringRunPage(items=[ScoringRun(**r.to_dict()) for r in rows], next_page_token=nxt)


@router.get("/{run_id}", response_model=ScoringRun, responses=problems(401, 403, 404, 422),
            summary="One scoring run with its per-shard status")
def get_run(run_id: PathId, st: State, who: Reader) -> ScoringRun:
    """``u_quality``: does the run's U rank errors (Spearman, R-AUC gap closure, a plain ``warning`` when
    it does not), over its labelled agents; null before any shard is scored."""
    from curator.signal_report import run_u_quality

    rec = st.catalogue.get_run(run_id)
    quality = run_u_quality(st.store, rec.id) if rec.shards_done else None
    return ScoringRun(**rec.to_dict(), u_quality=quality)
