from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter, Response

from api.deps import IdempotencyKey, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, accepted, job_out, submit
from api.schemas import EvaluationCreate, JobAccepted
from storage.catalogue import inside_roots, resolve_roots

router = APIRouter(tags=["evaluation"])


def check_data_path(st, raw: str, field: str = "data") -> str:
    """``raw`` resolved, which must lie under the data roots (nothing outside them is even stat'ed)."""
    if "\x00" in raw:
        raise Problem(422, "path contains a NUL byte", field=field)
    if not Path(raw).is_absolute():  # a path on the server: no cwd-relative or ~user paths
        raise Problem(422, f"{raw!r}: give an absolute path on the server", field=field)
    roots = st.data_roots if st.data_roots is not None else resolve_roots(None)
    if not roots:
        raise Problem(403, "this server has no data roots configured (CURATOR_DATA_ROOTS)", slug="no-data-roots")
    try:
        real = Path(raw).resolve()
        if not inside_roots(real, list(roots)):
            raise Problem(422, f"{raw}: outside the data roots", field=field)
        if not real.exists():
            raise Problem(404, f"{raw}: no such corpus directory or shard", field=field)
    except OSError as e:  # e.g. a name too long for the file system
        raise Problem(422, f"{raw!r}: {e.strerror or e}", field=field) from None
    return str(real)


@router.post("/v1/evaluations", status_code=202, response_model=JobAccepted, responses=WRITE,
             summary="Evaluate models (and baselines) on a test corpus")
def create_evaluation(body: EvaluationCreate, st: State, who: Writer, response: Response,
                      idempotency_key: IdempotencyKey = None) -> JobAccepted:
    data = check_data_path(st, body.data)
    for mid in body.model_ids:
        st.catalogue.get_model(mid)
    rec = submit(st, who, "evaluate", {"data": data, "model_ids": list(body.model_ids),
                                       "baselines": list(body.baselines), "mc_passes": body.mc_passes,
                                       "seed": body.seed}, idempotency_key)
    accepted(response, rec)
    return JobAccepted(job=job_out(rec))
