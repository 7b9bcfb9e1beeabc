"""Model registry, curation policies and retention plans: the catalogue rows behind them.

* **Stages**: ``candidate`` -> ``production`` (one at a time) -> ``archived``. Every change is a
  ``model_events`` row with its reason and actor; :func:`rollback` re-promotes the model that was in
  production before the current one.
* **Policies**: a name and a JSON spec (validated by :mod:`curator.policy`); **rounds** are unique per
  (policy, scheduled time), so a scheduler that restarts cannot run the same round twice.
* **Retention plans**: keep/drop scenario lists under a byte budget plus the record of what applying
  them moved where (see :mod:`curator.retention`).
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime, timezone
from typing import Any

import sqlalchemy as sa
from sqlalchemy import exc
from sqlalchemy.orm import Session

from storage.catalogue import (
    MODEL_STAGES,
    Catalogue,
    ModelEventORM,
    ModelORM,
    ModelRecord,
    PolicyORM,
    PolicyRoundORM,
    Record,
    RetentionPlanORM,
    demote_production,
    iso_utc,
    pack_json,
    unpack_json,
    utc_now,
)
from storage.errors import ConflictError, NotFoundError, StateError, ValueRangeError


def _row(s: Session, table: type, key: int, what: str, field: str, lock: bool = False) -> Any:
    """The row of ``table`` with primary key ``key`` (``lock``: SELECT ... FOR UPDATE), or
    NotFoundError("<what> <key>: no such <what>")."""
    row = s.get(table, key, with_for_update=lock)
    if row is None:
        raise NotFoundError(f"{what} {key}", f"no such {what}", field)
    return row


# -- model stages --------------------------------------------------------------------------------
@dataclass(frozen=True)
class ModelEvent(Record):
    id: int
    model_id: int
    from_stage: str | None
    to_stage: str
    reason: str
    actor: str
    created_at: str


def _event(r: ModelEventORM) -> ModelEvent:
    return ModelEvent(r.id, r.model_id, r.from_stage, r.to_stage, r.reason, r.actor, iso_utc(r.created_at))


def set_stage(cat: Catalogue, model_id: int, stage: str, reason: str, actor: str = "") -> ModelRecord:
    """Move a model to ``stage`` recording why; promoting archives the current production model."""
    if stage not in MODEL_STAGES:
        raise ValueRangeError(None, f"unknown stage {stage!r} (one of {', '.join(MODEL_STAGES)})", "stage")
    if not reason or len(reason) > 4000:
        raise ValueRangeError(None, "a stage change needs a reason (1..4000 characters)", "reason")

    def fn(s) -> ModelRecord:
        row = _row(s, ModelORM, model_id, "model", "model_id")
        now = utc_now()
        if stage == "production" and row.stage != "production":
            for old in s.scalars(sa.select(ModelORM).where(ModelORM.stage == "production")):
                s.add(ModelEventORM(model_id=old.id, from_stage="production", to_stage="archived",
                                    reason=f"superseded by model {model_id}: {reason}", actor=actor, created_at=now))
            demote_production(s)
        if row.stage != stage:
            s.add(ModelEventORM(model_id=row.id, from_stage=row.stage, to_stage=stage, reason=reason, actor=actor,
                                created_at=now))
            row.stage = stage
        s.flush()
        return ModelRecord.of(row)

    return cat.transaction(fn)


def record_metrics(cat: Catalogue, model_id: int, name: str, metrics: dict) -> ModelRecord:
    """Merge ``{name: metrics}`` into a model's metrics (e.g. its scores on a policy's validation set)."""
    def fn(s) -> ModelRecord:
        row = _row(s, ModelORM, model_id, "model", "model_id")
        row.metrics = {**(row.metrics or {}), name: metrics}
        s.flush()
        return ModelRecord.of(row)

    return cat.transaction(fn)


def production_model(cat: Catalogue) -> ModelRecord | None:
    found = cat.list_models(stage="production", limit=1)
    return found[0] if found else None


def model_events(cat: Catalogue, model_id: int | None = None, limit: int = 100) -> list[ModelEvent]:
    def fn(s) -> list[ModelEvent]:
        q = sa.select(ModelEventORM).order_by(ModelEventORM.id.desc()).limit(limit)
        if model_id is not None:
            q = q.where(ModelEventORM.model_id == model_id)
        return [_event(r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def rollback(cat: Catalogue, reason: str, actor: str = "") -> ModelRecord:
    """Re-promote the model that production had before the current one (from the event history)."""
    def previous(s) -> int:
        current = s.scalar(sa.select(ModelORM).where(ModelORM.stage == "production"))
        if current is None:
            raise StateError("models", "no production model to roll back from", "stage")
        q = (sa.select(ModelEventORM).where(ModelEventORM.to_stage == "production",
                                            ModelEventORM.model_id != current.id)
             .order_by(ModelEventORM.id.desc()).limit(1))
        ev = s.scalar(q)
        if ev is None:
            raise StateError("models", f"model {current.id} has no earlier production model to roll back to",
                             "stage")
        return ev.model_id

    target = cat.transaction(previous, readonly=True)
    return set_stage(cat, target, "production", f"rollback: {reason}", actor)


# -- policies and rounds -------------------------------------------------------------------------
@dataclass(frozen=True)
class PolicyRecord(Record):
    id: int
    name: str
    spec: dict
    enabled: bool
    created_at: str
    updated_at: str


@dataclass(frozen=True)
class RoundRecord(Record):
    id: int
    policy_id: int
    scheduled_for: str
    status: str
    job_id: int | None
    report: dict | None
    error: str | None
    created_at: str
    finished_at: str | None


def _policy(r: PolicyORM) -> PolicyRecord:
    return PolicyRecord(r.id, r.name, dict(r.spec), bool(r.enabled), iso_utc(r.created_at), iso_utc(r.updated_at))


def _round(r: PolicyRoundORM) -> RoundRecord:
    return RoundRecord(r.id, r.policy_id, iso_utc(r.scheduled_for), r.status, r.job_id,
                       None if r.report is None else dict(r.report), r.error, iso_utc(r.created_at),
                       iso_utc(r.finished_at))


def create_policy(cat: Catalogue, name: str, spec: dict, enabled: bool = True) -> PolicyRecord:
    if not name or len(name) > 255:
        raise ValueRangeError(None, "a policy name has 1..255 characters", "name")

    def fn(s) -> PolicyRecord:
        if s.scalar(sa.select(PolicyORM).where(PolicyORM.name == name)) is not None:
            raise ConflictError(f"policy {name!r}", "a policy with this name exists", "name")
        now = utc_now()
        row = PolicyORM(name=name, spec=spec, enabled=enabled, created_at=now, updated_at=now)
        s.add(row)
        s.flush()
        return _policy(row)

    return cat.transaction(fn)


def get_policy(cat: Catalogue, policy_id: int) -> PolicyRecord:
    def fn(s) -> PolicyRecord:
        row = _row(s, PolicyORM, policy_id, "policy", "policy_id")
        return _policy(row)

    return cat.transaction(fn, readonly=True)


def list_policies(cat: Catalogue, enabled_only: bool = False) -> list[PolicyRecord]:
    def fn(s) -> list[PolicyRecord]:
        q = sa.select(PolicyORM).order_by(PolicyORM.id)
        if enabled_only:
            q = q.where(PolicyORM.enabled.is_(True))
        return [_policy(r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def update_policy(cat: Catalogue, policy_id: int, spec: dict) -> PolicyRecord:
    """Replace a policy's spec (the next round uses it; finished rounds keep their reports)."""
    def fn(s) -> PolicyRecord:
        row = _row(s, PolicyORM, policy_id, "policy", "policy_id")
        row.spec, row.updated_at = spec, utc_now()
        return _policy(row)

    return cat.transaction(fn)


def claim_round(cat: Catalogue, policy_id: int, scheduled_for: datetime) -> RoundRecord | None:
    """Create the round of ``policy_id`` due at ``scheduled_for``; None when it already exists (it ran,
    or another scheduler took it): the unique key is what makes a round happen at most once."""
    when = scheduled_for.astimezone(timezone.utc).replace(microsecond=0)

    def fn(s) -> RoundRecord:
        row = PolicyRoundORM(policy_id=policy_id, scheduled_for=when, status="queued", created_at=utc_now())
        s.add(row)
        s.flush()
        return _round(row)

    try:
        return cat.transaction(fn)
    except exc.IntegrityError:
        return None


def update_round(cat: Catalogue, round_id: int, **fields) -> RoundRecord:
    allowed = {"status", "job_id", "report", "error"}
    bad = set(fields) - allowed
    if bad:
        raise ValueRangeError(None, f"cannot set {sorted(bad)} on a round", "fields")

    def fn(s) -> RoundRecord:
        row = _row(s, PolicyRoundORM, round_id, "round", "round_id")
        for k, v in fields.items():
            setattr(row, k, v)
        if fields.get("status") in ("succeeded", "failed"):
            row.finished_at = utc_now()
        return _round(row)

    return cat.transaction(fn)


def get_round(cat: Catalogue, round_id: int) -> RoundRecord:
    def fn(s) -> RoundRecord:
        row = _row(s, PolicyRoundORM, round_id, "round", "round_id")
        return _round(row)

    return cat.transaction(fn, readonly=True)


def list_rounds(cat: Catalogue, policy_id: int | None = None) -> list[RoundRecord]:
    def fn(s) -> list[RoundRecord]:
        q = sa.select(PolicyRoundORM).order_by(PolicyRoundORM.scheduled_for, PolicyRoundORM.id)
        if policy_id is not None:
            q = q.where(PolicyRoundORM.policy_id == policy_id)
        return [_round(r) for r in s.scalars(q)]

    return cat.transaction(fn, readonly=True)


def last_round_time(cat: Catalogue, policy_id: int) -> datetime | None:
    def fn(s):
        return s.scalar(sa.select(sa.func.max(PolicyRoundORM.scheduled_for)).where(
            PolicyRoundORM.policy_id == policy_id))

    t = cat.transaction(fn, readonly=True)
    if t is not None and t.tzinfo is None:
        t = t.replace(tzinfo=timezone.utc)
    return t


# -- retention plans -----------------------------------------------------------------------------
@dataclass(frozen=True)
class PlanRecord(Record):
    id: int
    spec: dict
    status: str
    budget_bytes: int
    kept_bytes: int
    dropped_bytes: int
    keep_count: int
    drop_count: int
    moves: list | None
    archive_dir: str | None
    created_at: str
    applied_at: str | None
    reverted_at: str | None
    keep: list[str] | None = None
    drop: list[str] | None = None


def _plan(r: RetentionPlanORM, with_ids: bool) -> PlanRecord:
    ids = unpack_json(r.ids_blob) if with_ids else {}
    return PlanRecord(r.id, dict(r.spec), r.status, r.budget_bytes, r.kept_bytes, r.dropped_bytes, r.keep_count,
                      r.drop_count, None if r.moves is None else list(r.moves), r.archive_dir, iso_utc(r.created_at),
                      iso_utc(r.applied_at), iso_utc(r.reverted_at), ids.get("keep"), ids.get("drop"))


def create_plan(cat: Catalogue, spec: dict, budget_bytes: int, keep: list[str], drop: list[str], kept_bytes: int,
                dropped_bytes: int) -> PlanRecord:
    blob = pack_json({"keep": keep, "drop": drop})

    def fn(s) -> PlanRecord:
        row = RetentionPlanORM(spec=spec, status="planned", budget_bytes=int(budget_bytes), kept_bytes=int(kept_bytes),
                               dropped_bytes=int(dropped_bytes), keep_count=len(keep), drop_count=len(drop),
                               ids_blob=blob, created_at=utc_now())
        s.add(row)
        s.flush()
        return _plan(row, True)

    return cat.transaction(fn)


def get_plan(cat: Catalogue, plan_id: int, with_ids: bool = True) -> PlanRecord:
    def fn(s) -> PlanRecord:
        row = _row(s, RetentionPlanORM, plan_id, "retention plan", "plan_id")
        return _plan(row, with_ids)

    return cat.transaction(fn, readonly=True)


def set_plan_state(cat: Catalogue, plan_id: int, status: str, moves: list | None = None,
                   archive_dir: str | None = None, expect: str | None = None) -> PlanRecord:
    def fn(s) -> PlanRecord:
        row = _row(s, RetentionPlanORM, plan_id, "retention plan", "plan_id", lock=True)
        if expect is not None and row.status != expect:
            raise StateError(f"retention plan {plan_id}", f"plan is {row.status}, expected {expect}", "status")
        row.status = status
        if moves is not None:
            row.moves = moves
        if archive_dir is not None:
            row.archive_dir = archive_dir
        if status == "applied":
            row.applied_at = utc_now()
        elif status == "reverted":
            row.reverted_at = utc_now()
        return _plan(row, False)

    return cat.transaction(fn)
