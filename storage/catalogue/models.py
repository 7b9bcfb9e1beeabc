"""Registered models (checkpoints) and their stage: at most one is in ``production`` at a time."""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from storage.catalogue.checks import check_choice, check_limit, json_value, record_id
from storage.catalogue.core import CatalogueCore
from storage.catalogue.engine import PG_PROMOTION_LOCK
from storage.catalogue.records import ModelRecord, utc_now
from storage.catalogue.tables import MODEL_STAGES, ModelORM, SelectionORM
from storage.errors import ValueRangeError


def demote_production(s: Session) -> None:
    """Archive the current production model (inside the transaction that promotes another one)."""
    if s.get_bind().dialect.name == "postgresql":  # serialise promotions (SQLite: BEGIN IMMEDIATE does)
        s.execute(sa.text("SELECT pg_advisory_xact_lock(:k)"), {"k": PG_PROMOTION_LOCK})
    for m in s.scalars(sa.select(ModelORM).where(ModelORM.stage == "production")):
        m.stage = "archived"
    s.flush()


class ModelsMixin(CatalogueCore):
    """Adding, finding and staging models."""

    def add_model(self, uri: str | Path, head: str, config: dict | None = None, metrics: dict | None = None,
                  parent_id: int | None = None, training_selection_id: int | None = None,
                  stage: str = "candidate") -> ModelRecord:
        check_choice(stage, MODEL_STAGES, "stage")
        if not head:
            raise ValueRangeError(self._where(), "model head must not be empty", "head")
        cfg, mets = json_value(config or {}, "config"), json_value(metrics or {}, "metrics")

        def fn(s: Session) -> ModelRecord:
            if parent_id is not None:
                self._require(s, ModelORM, parent_id, f"parent model {parent_id}", "parent_id")
            if training_selection_id is not None:
                self._require(s, SelectionORM, training_selection_id, f"selection {training_selection_id}",
                              "training_selection_id")
            if stage == "production":
                demote_production(s)
            row = ModelORM(uri=str(uri), head=head, config=cfg, metrics=mets, parent_id=parent_id,
                           training_selection_id=training_selection_id, stage=stage, created_at=utc_now())
            s.add(row)
            s.flush()
            return ModelRecord.of(row)

        return self.transaction(fn)

    def get_model(self, model_id: int) -> ModelRecord:
        model_id = record_id(model_id, 'model_id')

        def fn(s: Session) -> ModelRecord:
            return ModelRecord.of(self._require(s, ModelORM, model_id, f"model {model_id}", "model_id"))

        return self.transaction(fn, readonly=True)

    def find_model(self, uri: str | Path) -> ModelRecord | None:
        """The most recently registered model with this checkpoint uri, if any."""
        def fn(s: Session) -> ModelRecord | None:
            row = s.scalars(sa.select(ModelORM).where(ModelORM.uri == str(uri)).order_by(ModelORM.id.desc())
                            .limit(1)).first()
            return ModelRecord.of(row) if row is not None else None

        return self.transaction(fn, readonly=True)

    def list_models(self, stage: str | None = None, limit: int = 100,
                    after_id: int | None = None) -> list[ModelRecord]:
        check_limit(limit)
        if stage is not None:
            check_choice(stage, MODEL_STAGES, "stage")
        return self._list(ModelORM, ModelRecord.of, limit, after_id,
                          None if stage is None else ModelORM.stage == stage)

    def set_model_stage(self, model_id: int, stage: str) -> ModelRecord:
        """Move a model to ``stage``; promoting one to production archives the previous production model."""
        check_choice(stage, MODEL_STAGES, "stage")

        def fn(s: Session) -> ModelRecord:
            row = self._require(s, ModelORM, model_id, f"model {model_id}", "model_id")
            if stage == "production" and row.stage != "production":
                demote_production(s)
            row.stage = stage
            s.flush()
            return ModelRecord.of(row)

        return self.transaction(fn)
