from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Body, Response

from api.deps import IdempotencyKey, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, accepted, data_roots, job_out, submit
from api.schemas import ExperimentAccepted
from jobs.payloads import ImportanceSamplingPayload, check_data_path, parse
from storage.errors import DataError

router = APIRouter(prefix="/v1/experiments", tags=["experiments"])

EXAMPLE = {"data": ["/data/corpus"], "seeds": 3, "epochs": 8, "seed_fraction": 0.5, "add_fraction": 0.25,
           "strategies": ["random", "uncertainty", "uncertainty-diverse"], "model": {"embed_dim": 32}}


@router.post("/importance-sampling", status_code=202, response_model=ExperimentAccepted, responses=WRITE,
             summary="Run the importance-sampling experiment (curator.experiment.ExperimentConfig)")
def create_experiment(st: State, who: Writer, response: Response,
                      config: dict[str, Any] = Body(..., examples=[EXAMPLE],
                                                    description="An ExperimentConfig as a JSON object."),
                      idempotency_key: IdempotencyKey = None) -> ExperimentAccepted:
    """The body is validated with ``ExperimentConfig.from_dict`` (422 naming the bad field) and queued as
    an ``importance-sampling`` job; its corpus paths must lie under the data roots."""
    try:
        payload = parse(ImportanceSamplingPayload, config)
    except DataError:
        raise
    except (TypeError, ValueError, KeyError, AttributeError, RuntimeError, OSError) as e:
        raise Problem(422, f"not a valid experiment config: {e}", field="config") from None
    roots = data_roots(st)
    for field, path in payload.corpus_paths():
        check_data_path(path, roots, field)
    rec = submit(st, who, "importance-sampling", payload, idempotency_key)
    accepted(response, rec)
    return ExperimentAccepted(job=job_out(rec))
