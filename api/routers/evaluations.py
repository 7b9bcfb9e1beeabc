from __future__ import annotations

from fastapi import APIRouter, Response

from api.deps import IdempotencyKey, State, Writer
from api.routers.common import WRITE, accepted, data_roots, job_out, submit
from api.schemas import EvaluationCreate, JobAccepted
from jobs.payloads import EvaluatePayload, check_data_path

router = APIRouter(tags=["evaluation"])


@router.post("/v1/evaluations", status_code=202, response_model=JobAccepted, responses=WRITE,
             summary="Evaluate models (and baselines) on a test corpus")
def create_evaluation(body: EvaluationCreate, st: State, who: Writer, response: Response,
                      idempotency_key: IdempotencyKey = None) -> JobAccepted:
    data = check_data_path(body.data, data_roots(st))  # outside the roots: 422; missing: 404
    for mid in body.model_ids:
        st.catalogue.get_model(mid)
    payload = EvaluatePayload(**body.model_dump(exclude={"data"}), data=str(data))
    rec = submit(st, who, "evaluate", payload, idempotency_key)
    accepted(response, rec)
    return JobAccepted(job=job_out(rec))
