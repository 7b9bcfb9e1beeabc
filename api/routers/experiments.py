from __future__ import annotations

from pathlib import Path
from typing import Any

from fastapi import APIRouter, Body, Response

from api.deps import IdempotencyKey, Reader, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, PathId, accepted, data_roots, job_out, problems, submit
from api.schemas import ExperimentAccepted
from jobs.payloads import ImportanceSamplingPayload, check_data_path, parse
from storage.errors import DataError, InvalidStateError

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


@router.get("/{job_id}/status", responses=problems(401, 403, 404, 409, 422),
            summary="Where an importance-sampling job's run stands: per seed and row, done or not")
def experiment_status(job_id: PathId, st: State, who: Reader) -> dict[str, Any]:
    """What ``curator experiment status`` prints, as JSON, for the run of job ``job_id`` (epochs, kept
    epoch and validation minFDE per row; test figures only in the job's report). 409 when the job is of
    another kind or its run has not started yet."""
    from curator.experiment.runner import STATE_NAME
    from curator.experiment.status import run_status

    rec = st.queue.get(job_id)  # NotFoundError -> 404
    if rec.kind != "importance-sampling":
        raise InvalidStateError(f"job {job_id}", f"is a {rec.kind} job, not an importance-sampling one",
                                "job_id")
    out = Path(st.runs_root) / "jobs" / f"job-{int(job_id)}" / "experiment"
    if not (out / STATE_NAME).is_file():
        raise InvalidStateError(f"job {job_id}", f"its run has not started yet (status {rec.status})",
                                "status")
    cfg = parse(ImportanceSamplingPayload, rec.payload).config()
    status = run_status(out, seeds=cfg.seeds, workers=cfg.workers)
    return {"job_id": job_id, **{k: v for k, v in status.items() if k != "out"}}  # server paths stay there
