"""Curation policies and their rounds, model promotion / rollback, retention plans.

Policies and plans are created with ``write`` keys; promotion and rollback need ``write`` too (the
reason is recorded with the key's name); applying or reverting a retention plan moves stored files
and needs ``admin``. The archive location is the server's (``CURATOR_ARCHIVE``, default
``<runs root>/archive``), never the caller's.
"""

from __future__ import annotations

from datetime import datetime, timezone
from pathlib import Path

from fastapi import APIRouter, Response
from fastapi.responses import FileResponse

from api.deps import Admin, IdempotencyKey, Reader, State, Writer
from api.problems import Problem
from api.routers.common import READ, WRITE, PathId, accepted, job_out, problems, submit
from api.schemas import (
    Model,
    ModelEvent,
    ModelEventList,
    Policy,
    PolicyCreate,
    PolicyList,
    RetentionPlan,
    RetentionPlanCreate,
    Round,
    RoundList,
    RoundStarted,
    StageChange,
)
from jobs.payloads import CurationRoundPayload
from storage import registry

router = APIRouter(tags=["curation"])


def _actor(who) -> str:
    return f"key:{who.id}:{who.name}" if getattr(who, "name", "") else f"key:{who.id}"


# -- policies --------------------------------------------------------------------------------------
@router.post("/v1/policies", status_code=201, response_model=Policy, responses=WRITE,
             summary="Create a curation policy (scheduled rounds start on its schedule)")
def create_policy(body: PolicyCreate, st: State, who: Writer, response: Response) -> Policy:
    rec = registry.create_policy(st.catalogue, body.name, body.spec.model_dump(), body.enabled)
    response.headers["Location"] = f"/v1/policies/{rec.id}"
    return Policy(**rec.to_dict())


@router.get("/v1/policies", response_model=PolicyList, responses=READ, summary="List policies")
def list_policies(st: State, who: Reader) -> PolicyList:
    return PolicyList(items=[Policy(**p.to_dict()) for p in registry.list_policies(st.catalogue)])


@router.get("/v1/policies/{policy_id}", response_model=Policy, responses=problems(401, 403, 404, 422),
            summary="One policy")
def get_policy(policy_id: PathId, st: State, who: Reader) -> Policy:
    return Policy(**registry.get_policy(st.catalogue, policy_id).to_dict())


@router.get("/v1/policies/{policy_id}/rounds", response_model=RoundList, responses=problems(401, 403, 404, 422),
            summary="A policy's rounds with their reports (what arrived, selection, metrics, decision)")
def list_rounds(policy_id: PathId, st: State, who: Reader) -> RoundList:
    registry.get_policy(st.catalogue, policy_id)
    return RoundList(items=[Round(**r.to_dict()) for r in registry.list_rounds(st.catalogue, policy_id)])


@router.post("/v1/policies/{policy_id}/rounds", status_code=202, response_model=RoundStarted, responses=WRITE,
             summary="Run a round now (outside the schedule), as a curation-round job")
def run_round_now(policy_id: PathId, st: State, who: Writer, response: Response,
                  idempotency_key: IdempotencyKey = None) -> RoundStarted:
    pol = registry.get_policy(st.catalogue, policy_id)
    rnd = registry.claim_round(st.catalogue, pol.id, datetime.now(timezone.utc))
    if rnd is None:
        raise Problem(409, "a round of this policy was started this second; retry", slug="round-exists")
    job = submit(st, who, "curation-round", CurationRoundPayload(round_id=rnd.id), idempotency_key)
    rnd = registry.update_round(st.catalogue, rnd.id, job_id=job.id)
    accepted(response, job)
    return RoundStarted(round=Round(**rnd.to_dict()), job=job_out(job))


# -- registry ----------------------------------------------------------------------------------------
@router.post("/v1/models/{model_id}/promote", response_model=Model, responses=WRITE,
             summary="Make a model the production model (the previous one is archived); reason recorded")
def promote(model_id: PathId, body: StageChange, st: State, who: Writer) -> Model:
    return Model(**registry.set_stage(st.catalogue, model_id, "production", body.reason, _actor(who)).to_dict())


@router.post("/v1/models/{model_id}/archive", response_model=Model, responses=WRITE,
             summary="Archive a model (e.g. reject a candidate); reason recorded")
def archive(model_id: PathId, body: StageChange, st: State, who: Writer) -> Model:
    return Model(**registry.set_stage(st.catalogue, model_id, "archived", body.reason, _actor(who)).to_dict())


@router.post("/v1/models/rollback", response_model=Model, responses=WRITE,
             summary="Re-promote the model that was in production before the current one")
def rollback(body: StageChange, st: State, who: Writer) -> Model:
    return Model(**registry.rollback(st.catalogue, body.reason, _actor(who)).to_dict())


@router.get("/v1/models/{model_id}/events", response_model=ModelEventList, responses=problems(401, 403, 404, 422),
            summary="A model's stage history (promotions, rejections, rollbacks) with reasons")
def model_events(model_id: PathId, st: State, who: Reader) -> ModelEventList:
    st.catalogue.get_model(model_id)
    return ModelEventList(items=[ModelEvent(**e.to_dict()) for e in registry.model_events(st.catalogue, model_id)])


# -- retention plans ---------------------------------------------------------------------------------
def _plans_dir(st) -> Path:
    return Path(st.runs_root) / "retention"


def _archive_dir(st) -> Path:
    return Path(st.archive_dir)  # Settings.archive_path: $CURATOR_ARCHIVE, else <runs>/archive


def _plan_out(rec, with_ids: bool = False) -> RetentionPlan:
    d = rec.to_dict()
    return RetentionPlan(plan_id=d["id"], status=d["status"], budget_bytes=d["budget_bytes"],
                         kept_bytes=d["kept_bytes"], dropped_bytes=d["dropped_bytes"], keep_count=d["keep_count"],
                         drop_count=d["drop_count"], moves=d["moves"], archive_dir=d["archive_dir"],
                         plot_url=f"/v1/retention-plans/{d['id']}/plot.png",
                         keep=d["keep"] if with_ids else None, drop=d["drop"] if with_ids else None)


@router.post("/v1/retention-plans", status_code=201, response_model=RetentionPlan, responses=WRITE,
             summary="Plan what to keep under a byte budget (ranks every stored scenario; deletes nothing)")
def create_plan(body: RetentionPlanCreate, st: State, who: Writer, response: Response) -> RetentionPlan:
    from curator.retention import RetentionSpec, plan_retention
    from curator.select import parse_budget

    b = parse_budget(body.budget)
    if b.kind != "bytes" and not isinstance(body.budget, int):
        raise Problem(422, f"budget {body.budget!r} must be a byte size (e.g. 200MB)", slug="invalid-budget",
                      field="budget")
    nbytes = int(body.budget) if isinstance(body.budget, int) else int(b.value)
    spec = RetentionSpec(budget_bytes=nbytes, strategy=body.strategy, run_id=body.run_id, agg=body.agg,
                         seed=body.seed, protected_selections=body.protected_selections,
                         protected_shards=body.protected_shards, protected_sources=body.protected_sources)
    s = plan_retention(st.catalogue, st.scores_root, spec, out_dir=_plans_dir(st))
    response.headers["Location"] = f"/v1/retention-plans/{s['plan_id']}"
    return RetentionPlan(**{k: v for k, v in s.items() if k != "plot"},
                         plot_url=f"/v1/retention-plans/{s['plan_id']}/plot.png")


@router.get("/v1/retention-plans/{plan_id}", response_model=RetentionPlan, responses=problems(401, 403, 404, 422),
            summary="A retention plan (with include_ids=true: the keep and drop lists)")
def get_plan(plan_id: PathId, st: State, who: Reader, include_ids: bool = False) -> RetentionPlan:
    return _plan_out(registry.get_plan(st.catalogue, plan_id, with_ids=include_ids), include_ids)


@router.get("/v1/retention-plans/{plan_id}/plot.png", responses={200: {"content": {"image/png": {}}},
                                                                 **problems(401, 403, 404, 422)},
            response_class=FileResponse, summary="The plan's cumulative value-vs-bytes curve")
def plan_plot(plan_id: PathId, st: State, who: Reader):
    registry.get_plan(st.catalogue, plan_id, with_ids=False)
    path = _plans_dir(st) / f"plan-{plan_id}.png"
    if not path.exists():
        raise Problem(404, f"plan {plan_id} has no plot on this server", slug="not-found")
    return FileResponse(path, media_type="image/png")


@router.post("/v1/retention-plans/{plan_id}/apply", response_model=RetentionPlan, responses=WRITE,
             summary="Apply a plan (admin): move dropped shards to the archive; reversible")
def apply(plan_id: PathId, st: State, who: Admin) -> RetentionPlan:
    from curator.retention import apply_plan

    apply_plan(st.catalogue, plan_id, _archive_dir(st))
    return _plan_out(registry.get_plan(st.catalogue, plan_id, with_ids=False))


@router.post("/v1/retention-plans/{plan_id}/revert", response_model=RetentionPlan, responses=WRITE,
             summary="Revert an applied plan (admin): every shard back, byte for byte")
def revert(plan_id: PathId, st: State, who: Admin) -> RetentionPlan:
    from curator.retention import revert_plan

    revert_plan(st.catalogue, plan_id)
    return _plan_out(registry.get_plan(st.catalogue, plan_id, with_ids=False))
