"""Scoring runs: one model over a list of shards, with per-shard progress.

A run is ``queued`` -> ``running`` -> ``succeeded`` / ``failed``; each of its shards is ``pending``
-> ``done`` (with the score file it wrote and its row count) or ``failed``. The run's counters
(``shards_done``, ``shards_failed``, ``rows``) move in the same transaction as the shard rows, so
:meth:`Catalogue.integrity_check` can compare them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.orm import Session

from storage import uri as _uri
from storage.catalogue.checks import record_id
from storage.catalogue.core import CatalogueCore
from storage.catalogue.records import RunRecord, utc_now
from storage.catalogue.tables import ModelORM, RunShardORM, ScoringRunORM, ShardORM
from storage.errors import ConflictError, DataError, NotFoundError, StateError, ValueRangeError


def model_horizon(config: dict) -> tuple[int | None, int | None]:
    """``(num_observed, num_future)`` from a model's config (top level, ``model`` or ``model_config``)."""
    for d in (config, config.get("model") or {}, config.get("model_config") or {}):
        if isinstance(d, dict) and ("num_observed" in d or "num_future" in d):
            return d.get("num_observed"), d.get("num_future")
    return None, None


def one_horizon(shards: Sequence, model=None, model_field: str = "init_model") -> tuple[int, int] | None:
    """The ``(num_observed, num_future)`` that every one of ``shards`` (ShardRecords) shares, checked
    against ``model``'s config when given; None when no shard records one. Shards of several horizons,
    or a model of another: ValueRangeError naming ``shard_ids`` / ``model_field`` and the horizons.
    (A training job over them would otherwise fail only in the worker, batching scenes of different
    lengths.)"""
    groups: dict[tuple[int, int], list[int]] = {}
    for sh in shards:
        if sh.num_observed is not None and sh.num_future is not None:
            groups.setdefault((int(sh.num_observed), int(sh.num_future)), []).append(sh.id)
    if len(groups) > 1:
        parts = "; ".join(f"{o}+{f} steps: shards {ids[:5]}{' ...' if len(ids) > 5 else ''}"
                          for (o, f), ids in sorted(groups.items()))
        raise ValueRangeError(None, f"the training shards have {len(groups)} different horizons "
                                    f"(observed+future) — {parts}; pass shard_ids of one horizon", "shard_ids")
    horizon = next(iter(groups), None)
    if model is not None and horizon is not None:
        want = model_horizon(model.config or {})
        if None not in want and tuple(int(x) for x in want) != horizon:
            raise ValueRangeError(None, f"model {model.id} predicts {want[0]}+{want[1]} steps but the training "
                                        f"shards have {horizon[0]}+{horizon[1]}", model_field)
    return horizon


def _mark_started(run: ScoringRunORM) -> None:
    if run.status == "queued":
        run.status, run.started_at = "running", utc_now()


class RunsMixin(CatalogueCore):
    """Creating scoring runs and recording their progress."""

    def create_scoring_run(self, model_id: int, shard_ids: Sequence[int]) -> RunRecord:
        """A queued run of ``model_id`` over ``shard_ids`` (each pending). Refuses unknown ids, an empty
        or duplicated shard list, and shards whose horizon differs from the model's config
        (``num_observed`` / ``num_future``, when both sides record them)."""
        ids = [int(i) for i in shard_ids]
        if not ids:
            raise ValueRangeError(self._where(), "a scoring run needs at least one shard", "shard_ids")
        if len(set(ids)) != len(ids):
            raise ValueRangeError(self._where(), "shard_ids lists a shard more than once", "shard_ids")

        def fn(s: Session) -> RunRecord:
            model = self._require(s, ModelORM, model_id, f"model {model_id}", "model_id")
            shards = {r.id: r for r in s.scalars(sa.select(ShardORM).where(ShardORM.id.in_(ids)))}
            missing = [i for i in ids if i not in shards]
            if missing:
                raise NotFoundError(self._where(), f"shards {missing} do not exist", "shard_ids")
            horizon = model_horizon(model.config or {})
            for i in ids:
                sh = shards[i]
                for key, want in zip(("num_observed", "num_future"), horizon):
                    have = getattr(sh, key)
                    if want is not None and have is not None and int(want) != int(have):
                        raise DataError(_uri.from_uri(sh.uri), f"shard {i} has {key}={have}, model {model_id} "
                                                               f"expects {want}", key)
            now = utc_now()
            run = ScoringRunORM(model_id=model_id, status="queued", shard_count=len(ids), shards_done=0,
                                shards_failed=0, rows=0, created_at=now)
            s.add(run)
            s.flush()
            rows = [RunShardORM(run_id=run.id, shard_id=i, status="pending", updated_at=now) for i in ids]
            s.add_all(rows)
            s.flush()
            return RunRecord.of(run, rows)

        return self.transaction(fn)

    def _locked_run(self, s: Session, run_id: int) -> ScoringRunORM:
        return self._require(s, ScoringRunORM, run_id, f"scoring run {run_id}", "run_id", lock=True)

    def _check_open(self, run: ScoringRunORM) -> None:
        if run.status not in ("queued", "running"):
            raise StateError(self._where(), f"scoring run {run.id} is {run.status}", "status")

    def _run_shard(self, s: Session, run_id: int, shard_id: int) -> tuple[ScoringRunORM, RunShardORM]:
        run = self._locked_run(s, run_id)
        rs = s.get(RunShardORM, (run_id, shard_id))
        if rs is None:
            raise NotFoundError(self._where(), f"shard {shard_id} is not part of scoring run {run_id}",
                                "shard_id")
        return run, rs

    def _run_record(self, s: Session, run: ScoringRunORM) -> RunRecord:
        shards = s.scalars(sa.select(RunShardORM).where(RunShardORM.run_id == run.id)
                           .order_by(RunShardORM.shard_id)).all()
        return RunRecord.of(run, shards)

    def start_run(self, run_id: int) -> RunRecord:
        def fn(s: Session) -> RunRecord:
            run = self._locked_run(s, run_id)
            self._check_open(run)
            _mark_started(run)
            return self._run_record(s, run)

        return self.transaction(fn)

    def mark_shard_done(self, run_id: int, shard_id: int, rows: int, uri: str | Path) -> RunRecord:
        """Record that ``shard_id`` of ``run_id`` wrote ``rows`` score rows to ``uri``. A repeat with the
        same rows and uri is a no-op; a failed shard may be marked done after a retry."""
        if rows < 0:
            raise ValueRangeError(self._where(), f"rows={rows} must be >= 0", "rows")
        uri = str(uri)

        def fn(s: Session) -> RunRecord:
            run, rs = self._run_shard(s, run_id, shard_id)
            if rs.status == "done":
                if rs.rows == rows and rs.score_uri == uri:
                    return self._run_record(s, run)
                raise ConflictError(self._where(), f"shard {shard_id} of run {run_id} is already done "
                                                   f"({rs.rows} rows at {rs.score_uri})", "shard_id")
            self._check_open(run)
            if rs.status == "failed":
                run.shards_failed -= 1
            rs.status, rs.rows, rs.score_uri, rs.error, rs.updated_at = "done", int(rows), uri, None, utc_now()
            run.shards_done += 1
            run.rows += int(rows)
            _mark_started(run)
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def mark_shard_failed(self, run_id: int, shard_id: int, error: str) -> RunRecord:
        def fn(s: Session) -> RunRecord:
            run, rs = self._run_shard(s, run_id, shard_id)
            self._check_open(run)
            if rs.status == "done":
                raise StateError(self._where(), f"shard {shard_id} of run {run_id} is already done", "shard_id")
            if rs.status == "pending":
                run.shards_failed += 1
            rs.status, rs.error, rs.updated_at = "failed", str(error)[:10_000], utc_now()
            _mark_started(run)
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def finish_run(self, run_id: int, error: str | None = None) -> RunRecord:
        """Close a run: ``succeeded`` when every shard is done, ``failed`` when one failed or ``error`` is
        given. Without ``error``, pending shards are a StateError (finish them or pass an error)."""

        def fn(s: Session) -> RunRecord:
            run = self._locked_run(s, run_id)
            if run.status in ("succeeded", "failed"):
                return self._run_record(s, run)  # idempotent
            pending = run.shard_count - run.shards_done - run.shards_failed
            if error is None and pending:
                raise StateError(self._where(), f"scoring run {run_id} still has {pending} pending shards",
                                 "status")
            failed = error is not None or run.shards_failed > 0
            run.status = "failed" if failed else "succeeded"
            run.error = error if error is not None else (
                f"{run.shards_failed} shards failed" if run.shards_failed else None)
            run.finished_at = utc_now()
            run.started_at = run.started_at or run.finished_at
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def reopen_run(self, run_id: int) -> RunRecord:
        """Resume a finished or interrupted run: failed shards go back to pending and the run to running.
        Done shards stay done, so a resumed run only scores what is missing."""

        def fn(s: Session) -> RunRecord:
            run = self._locked_run(s, run_id)
            if run.status == "succeeded":
                return self._run_record(s, run)
            for rs in s.scalars(sa.select(RunShardORM).where(RunShardORM.run_id == run_id,
                                                             RunShardORM.status == "failed")):
                rs.status, rs.updated_at = "pending", utc_now()
            run.shards_failed = 0
            run.status, run.error, run.finished_at = "running", None, None
            run.started_at = run.started_at or utc_now()
            s.flush()
            return self._run_record(s, run)

        return self.transaction(fn)

    def get_run(self, run_id: int) -> RunRecord:
        run_id = record_id(run_id, 'run_id')

        def fn(s: Session) -> RunRecord:
            run = self._require(s, ScoringRunORM, run_id, f"scoring run {run_id}", "run_id")
            return self._run_record(s, run)

        return self.transaction(fn, readonly=True)

    def list_runs(self, model_id: int | None = None, limit: int = 100,
                  after_id: int | None = None) -> list[RunRecord]:
        return self._list(ScoringRunORM, RunRecord.of, limit, after_id,
                          None if model_id is None else ScoringRunORM.model_id == model_id)
