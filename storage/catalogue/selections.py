"""Selections: the scenario ids a strategy picked, stored once per manifest content (its SHA-256)."""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from sqlalchemy.orm import Session

from storage.catalogue.checks import json_value, record_id
from storage.catalogue.core import CatalogueCore
from storage.catalogue.records import SelectionRecord, pack_json, utc_now
from storage.catalogue.tables import ScoringRunORM, SelectionORM
from storage.errors import ValueRangeError


def _by_digest(s: Session, content_sha256: str) -> SelectionORM | None:
    return s.scalars(sa.select(SelectionORM).where(SelectionORM.content_sha256 == content_sha256)).one_or_none()


class SelectionsMixin(CatalogueCore):
    """Storing and reading selections."""

    def create_selection(self, strategy: str, budget: dict, seed: int | None, inputs: dict,
                         scenario_ids: Sequence[str], content_sha256: str, scoring_run_id: int | None = None,
                         model_id: int | None = None, bytes: int | None = None,
                         manifest_uri: str | None = None) -> SelectionRecord:
        """Store a selection. Idempotent on ``content_sha256``: the same manifest content returns the
        existing row (``created=False``), so repeating a request never duplicates it."""
        if len(content_sha256) != 64 or any(c not in "0123456789abcdef" for c in content_sha256):
            raise ValueRangeError(self._where(), "content_sha256 must be 64 lowercase hex digits",
                                  "content_sha256")
        ids = list(scenario_ids)
        blob = pack_json(ids)
        b, inp = json_value(budget, "budget"), json_value(inputs, "inputs")

        def fn(s: Session) -> SelectionRecord:
            old = _by_digest(s, content_sha256)
            if old is not None:
                return SelectionRecord.of(old, with_ids=False, created=False)
            if scoring_run_id is not None:
                self._require(s, ScoringRunORM, scoring_run_id, f"scoring run {scoring_run_id}", "scoring_run_id")
            row = SelectionORM(strategy=strategy, budget=b, seed=seed, inputs=inp, scoring_run_id=scoring_run_id,
                               model_id=model_id, count=len(ids), bytes=bytes, ids_blob=blob,
                               content_sha256=content_sha256, manifest_uri=manifest_uri, created_at=utc_now())
            s.add(row)
            s.flush()
            return SelectionRecord.of(row, with_ids=False, created=True)

        return self.transaction(fn, retry_integrity=True)

    def get_selection(self, selection_id: int, include_ids: bool = True) -> SelectionRecord:
        selection_id = record_id(selection_id, 'selection_id')

        def fn(s: Session) -> SelectionRecord:
            row = self._require(s, SelectionORM, selection_id, f"selection {selection_id}", "selection_id")
            return SelectionRecord.of(row, with_ids=include_ids)

        return self.transaction(fn, readonly=True)

    def find_selection(self, content_sha256: str, include_ids: bool = False) -> SelectionRecord | None:
        def fn(s: Session) -> SelectionRecord | None:
            row = _by_digest(s, content_sha256)
            return None if row is None else SelectionRecord.of(row, with_ids=include_ids)

        return self.transaction(fn, readonly=True)

    def list_selections(self, scoring_run_id: int | None = None, limit: int = 100,
                        after_id: int | None = None) -> list[SelectionRecord]:
        return self._list(SelectionORM, lambda r: SelectionRecord.of(r, with_ids=False), limit, after_id,
                          None if scoring_run_id is None else SelectionORM.scoring_run_id == scoring_run_id)
