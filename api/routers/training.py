from __future__ import annotations

from dataclasses import fields

from fastapi import APIRouter, Response

from api.deps import IdempotencyKey, State, Writer
from api.problems import Problem
from api.routers.common import WRITE, accepted, job_out, job_schedule, submit
from api.schemas import JobAccepted, TrainingJobCreate
from jobs.payloads import TrainOptions, TrainPayload
from storage.catalogue.runs import one_horizon

router = APIRouter(prefix="/v1/training-jobs", tags=["training"])


def _model_fields() -> set[str]:
    from model.hivt import ModelConfig

    return {f.name for f in fields(ModelConfig)} - {"head"}


def _shards_read(cat, selections: list) -> list:
    """The shards a job without ``shard_ids`` trains on: those of its selections' scoring runs (where
    their scenarios are), else every active shard."""
    runs = {sel.scoring_run_id for sel in selections}
    if selections and None not in runs:
        ids = sorted({rs.shard_id for rid in runs for rs in cat.get_run(rid).shards})
        return [cat.get_shard(i) for i in ids]
    return list(cat.iter_shards(state="active"))


@router.post("", status_code=202, response_model=JobAccepted, responses=WRITE,
             summary="Train a model from scratch, or retrain one on a selection")
def create_training_job(body: TrainingJobCreate, st: State, who: Writer, response: Response,
                        idempotency_key: IdempotencyKey = None) -> JobAccepted:
    """From scratch (``train`` job), or from ``init_model``'s weights on the scenarios of ``selection`` /
    ``selections`` (``retrain`` job). The new model is registered in the catalogue with its parent and
    training selection (its lineage); the job's ``result.model_id`` names it. Checked before the job is
    queued: the ids exist, the shards it reads share one horizon and ``init_model`` predicts that horizon
    (422 naming ``shard_ids`` / ``init_model``)."""
    cat = st.catalogue
    bad = sorted(set(body.model) - _model_fields())
    if bad:
        raise Problem(422, f"unknown model option(s) {bad} (ModelConfig fields: {sorted(_model_fields())})",
                      field="model")
    sel_ids = list(dict.fromkeys(([body.selection] if body.selection else []) + list(body.selections or [])))
    init = cat.get_model(body.init_model) if body.init_model is not None else None
    selections = [cat.get_selection(sid, include_ids=False) for sid in sel_ids]
    shards = [cat.get_shard(shid) for shid in body.shard_ids or []]
    if body.shard_ids is None:
        shards = _shards_read(cat, selections)
        if not shards:
            raise Problem(409, "no shards registered: register data first (POST /v1/shards)", field="shard_ids")
    # like a scoring run, checked here rather than failing in the worker: one horizon, the model's
    one_horizon(shards, init)
    kind = "retrain" if body.init_model is not None and sel_ids else "train"
    payload = TrainPayload(**body.model_dump(include=set(TrainOptions.model_fields)), init_model_id=body.init_model,
                           selection_ids=sel_ids or None)
    rec = submit(st, who, kind, payload, idempotency_key)
    accepted(response, rec)
    return JobAccepted(job=job_out(rec, job_schedule(st)))
