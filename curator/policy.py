"""Curation policies and rounds: discover -> register -> score -> select -> retrain -> evaluate -> promote.

A policy (a named :class:`PolicySpec`, stored in the catalogue) watches a directory for new shards.
Each round (:func:`run_round`), run as one ``curation-round`` job whose checkpoint (a
:class:`curator.steps.StepLog`) records every finished step, so a round interrupted by a crash
resumes at the step it was in:

1. **discover + register** the shard files under ``source`` the catalogue does not know yet;
2. **score** them with the production model (a policy needs one: promote a model first);
3. **select** ``budget`` of them by ``strategy`` (a stored selection);
4. **retrain**: from the production weights (``retrain.init = "current"``) or from scratch, on the
   policy's training set so far (``base_data`` + every selection of a promoted round) plus this
   round's selection, with the policy's epochs and early stopping;
5. **evaluate** the new and the production model on the fixed ``gate.validation`` corpus;
6. **promote** when no gated metric got worse by more than its tolerance (``gate.tolerances``,
   e.g. ``{"minADE": 0.0, "ECE": 0.02}``), else archive the candidate; the reason is recorded.

The round's report says what arrived, what was selected (behaviour mix vs the arrivals), both
models' metrics, and the decision with its reason.
"""

from __future__ import annotations

import copy
import json
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from curator.evaluate import evaluate
from curator.score import Cancelled, register_model, score
from curator.select import select
from curator.selection_manifest import BudgetValue
from curator.steps import StepLog
from curator.train import TrainConfig, train
from storage.catalogue import Catalogue, ModelRecord
from storage.errors import DataError, ValueRangeError
from storage.registry import (PolicyRecord, get_policy, get_round, list_rounds, production_model, record_metrics,
                              set_stage, update_round)
from storage.scores import ScoreStore
from storage.shards import TRACKS_SUFFIX, ShardReader, shard_paths


class RetrainSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    init: Literal["current", "scratch"] = "current"
    head: str = "evidential"
    epochs: int = Field(5, ge=1, le=1000)
    patience: int = Field(10, ge=1, le=1000)
    batch_size: int = Field(32, ge=1, le=4096)
    lr: float = Field(5e-4, gt=0, le=1.0)
    seed: int = Field(0, ge=0)
    model: dict = Field(default_factory=dict, description="ModelConfig overrides when training from scratch")


class GateSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    validation: str = Field(..., description="corpus directory of the fixed validation set")
    tolerances: dict[str, float] = Field(default_factory=lambda: {"minADE": 0.0, "ECE": 0.02},
                                         description="allowed worsening per metric (lower is better)")


class ScheduleSpec(BaseModel):
    model_config = ConfigDict(extra="forbid")
    cron: str | None = Field(None, description="crontab expression, UTC (e.g. '0 2 * * *')")
    interval_s: float | None = Field(None, gt=0, description="or a fixed interval in seconds")

    @model_validator(mode="after")
    def _one(self) -> "ScheduleSpec":
        if (self.cron is None) == (self.interval_s is None):
            raise ValueError("give exactly one of cron or interval_s")
        if self.cron is not None:
            from apscheduler.triggers.cron import CronTrigger

            try:
                CronTrigger.from_crontab(self.cron, timezone="UTC")
            except ValueError as e:
                raise ValueError(f"cron {self.cron!r}: {e}") from None
        return self


class PolicySpec(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "source": "/data/incoming", "strategy": "uncertainty", "budget": "0.25", "seed": 0,
        "retrain": {"init": "current", "epochs": 5}, "gate": {"validation": "/data/val",
                                                              "tolerances": {"minADE": 0.0, "ECE": 0.02}},
        "schedule": {"cron": "0 2 * * *"}}]})
    source: str = Field(..., description="directory where new shard files appear")
    strategy: str = "uncertainty"
    budget: BudgetValue = "0.25"  # of the arrivals; the same rule as a selection's budget
    seed: int = Field(0, ge=0)
    agg: Literal["max", "mean", "focal"] = "max"
    base_data: str | None = Field(None, description="corpus the first production model was trained on")
    retrain: RetrainSpec = Field(default_factory=RetrainSpec)
    gate: GateSpec
    schedule: ScheduleSpec

    @staticmethod
    def parse(d: dict) -> "PolicySpec":
        """Validate a spec dict; errors name the field (``ValueRangeError``)."""
        try:
            return PolicySpec.model_validate(d)
        except ValidationError as e:
            err = e.errors()[0]
            loc = ".".join(str(x) for x in err["loc"]) or "spec"
            raise ValueRangeError(loc, f"policy spec: {loc}: {err['msg']}", loc) from None


# the steps of a round, in order: the word that reports one done (in progress messages, and in the
# ``step`` field of checkpoints written before the step log) and the progress fraction after it
ROUND_STEPS = {"register": ("registered", 0.1), "score": ("scored", 0.3), "select": ("selected", 0.4),
               "retrain": ("trained", 0.8), "evaluate": ("evaluated", 0.9), "promote": ("decided", 1.0)}
# what each step recorded in the flat checkpoints written before the step log
_FLAT_KEYS = {"register": ("shard_ids", "prod_id"), "score": ("run_id",), "select": ("selection_id",),
              "retrain": ("model_id", "train_scenarios"), "evaluate": ("metrics",), "promote": ()}


def round_state(state: dict | None) -> dict:
    """A round's checkpoint as its :class:`StepLog` records it. Checkpoints written before the step
    log were flat (``shard_ids``, ``run_id``, ... and ``step``, the last finished step): a round
    interrupted then resumes from the same step."""
    state = copy.deepcopy(state or {})
    if "steps" in state or not state:
        return state
    words = [word for word, _ in ROUND_STEPS.values()]
    last = words.index(state["step"]) if state.get("step") in words else -1
    steps = {name: {k: state.get(k) for k in _FLAT_KEYS[name]} for name in list(ROUND_STEPS)[: last + 1]}
    record: dict = {"steps": steps}
    if "run_id" in state and "score" not in steps:
        record["partial"] = {"score": state["run_id"]}
    return record


def _new_shard_files(cat: Catalogue, source: Path) -> list[Path]:
    known = {str(s.path) for s in cat.iter_shards()}
    return [p for p in sorted(source.glob(f"*{TRACKS_SUFFIX}")) if str(p.resolve()) not in known]


def _metrics(report: dict, name: str) -> dict:
    for r in report["rows"]:
        if r["name"] == name:
            return {k: r[k] for k in ("minADE", "minFDE", "wADE", "MR", "ECE") if k in r}
    raise DataError(None, f"evaluation has no row {name!r}")


def _gate(new: dict, old: dict, tolerances: dict[str, float]) -> tuple[bool, str]:
    worse = [f"{k} {new[k]:.4f} > {old[k]:.4f} + {tol:g}" for k, tol in sorted(tolerances.items())
             if k in new and k in old and new[k] > old[k] + tol]
    if worse:
        return False, "rejected: " + "; ".join(worse)
    return True, "promoted: " + ", ".join(f"{k} {new[k]:.4f} vs {old[k]:.4f}" for k in sorted(tolerances)
                                          if k in new and k in old)


def _behaviour_mix(store: ScoreStore, run_id: int, ids: set[str]) -> dict:
    pool, sel = Counter(), Counter()
    for f in store.snapshot(run_id).files:
        t = pq.read_table(f, columns=["scenario_id", "behaviour", "scored"])
        for sid, b, scored in zip(*[t.column(c).to_pylist() for c in ("scenario_id", "behaviour", "scored")]):
            if scored:
                pool[b or "none"] += 1
                if sid in ids:
                    sel[b or "none"] += 1
    n_pool, n_sel = sum(pool.values()), sum(sel.values())
    return {b: {"pool": pool[b], "selected": sel[b],
                "lift": round((sel[b] / max(n_sel, 1)) / (pool[b] / n_pool), 3) if pool[b] else None}
            for b in sorted(pool)}


def _promoted_selections(cat: Catalogue, policy_id: int) -> list[int]:
    return [r.report["selection"]["id"] for r in list_rounds(cat, policy_id)
            if r.status == "succeeded" and r.report and r.report.get("decision", {}).get("promoted")
            and r.report.get("selection")]


@dataclass
class _Round:
    """One round in progress: what its steps share, and the step log that makes it resumable."""

    cat: Catalogue
    policy: PolicyRecord
    spec: PolicySpec
    round_id: int
    scores_root: Path
    work_dir: Path
    log: StepLog
    on_progress: Callable[[float, str], None] | None
    should_cancel: Callable[[], bool] | None

    def progress(self, fraction: float, message: str) -> None:
        if self.on_progress is not None:
            self.on_progress(fraction, f"round {self.round_id}: {message}")

    def step(self, name: str, compute: Callable[[], dict]) -> dict:
        """The result of step ``name``, computed now unless a previous attempt finished it; a step
        finished now is checkpointed, reported, then the cancel check runs."""
        result, ran = self.log.run(name, compute)
        if ran:
            word, fraction = ROUND_STEPS[name]
            self.progress(fraction, word)
            if self.should_cancel is not None and self.should_cancel():
                raise Cancelled(f"round {self.round_id} cancelled after {word}")
        return result

    # -- the steps ------------------------------------------------------------------------------
    def register_arrivals(self, source: Path, prod: ModelRecord) -> dict:
        """Discover the shard files under ``source`` the catalogue does not know yet and register them."""
        files = _new_shard_files(self.cat, source)
        return {"shard_ids": [self.cat.register_shard(f, self.cat.data_roots).id for f in files], "prod_id": prod.id}

    def score_arrivals(self, prod: ModelRecord, shard_ids: list[int]) -> dict:
        """Score the arrivals with the production model (the run is created once: a resumed round
        continues it)."""
        run_id = self.log.partial("score")
        if run_id is None:
            run_id = self.log.keep_partial("score", self.cat.create_scoring_run(prod.id, shard_ids).id)
        rec = score(self.cat, run_id=run_id, scores_root=self.scores_root, progress=False,
                    should_cancel=self.should_cancel)
        Cancelled.if_still_running(rec, f"round {self.round_id} cancelled while scoring")
        if rec.status != "succeeded":
            raise DataError(None, f"scoring run {rec.id} {rec.status}: {rec.error}")
        return {"run_id": run_id}

    def select_scenarios(self, store: ScoreStore, run_id: int) -> dict:
        spec = self.spec
        man = select(store, self.cat, run_id, spec.strategy, spec.budget, seed=spec.seed, agg=spec.agg)
        return {"selection_id": man.selection_id}

    def _training_set(self, sel) -> tuple[list[Path], set[str]]:
        """(corpora, scenario ids): ``base_data``, every promoted round's selection, this selection."""
        data: list[Path] = []
        train_ids: set[str] = set(sel.scenario_ids or [])
        if self.spec.base_data:
            base = Path(self.spec.base_data)
            data.append(base)
            for p in shard_paths(base):
                train_ids.update(ShardReader(p).scenario_ids)
        for sid in _promoted_selections(self.cat, self.policy.id):
            train_ids.update(self.cat.get_selection(sid, include_ids=True).scenario_ids or [])
        data.extend(sorted({Path(s.path) for s in self.cat.iter_shards(state="active")} - set(data)))
        return data, train_ids

    def retrain(self, prod: ModelRecord, sel) -> dict:
        """Train from the production weights (or from scratch) on the training set so far; register the
        candidate."""
        data, train_ids = self._training_set(sel)
        r = self.spec.retrain
        init = Path(prod.uri) if r.init == "current" else None
        out = self.work_dir / "train"

        def on_epoch(row: dict) -> None:
            self.progress(0.4 + 0.4 * (row["epoch"] + 1) / r.epochs, f"epoch {row['epoch'] + 1}")

        res = train(data, out, head=r.head, init=init, subset=sorted(train_ids), resume=(out / "last.pt").exists(),
                    config=TrainConfig(epochs=r.epochs, patience=r.patience, batch_size=r.batch_size, lr=r.lr,
                                       seed=r.seed), model_overrides=(r.model or None) if init is None else None,
                    progress=False, on_epoch=on_epoch)
        model = register_model(self.cat, res.model_path, parent_id=prod.id, training_selection_id=sel.id)
        return {"model_id": model.id, "train_scenarios": len(train_ids)}

    def evaluate_both(self, new_id: int, prod: ModelRecord) -> dict:
        """The candidate and the production model on the fixed validation corpus."""
        val = Path(self.spec.gate.validation)
        rep = evaluate(val, [Path(self.cat.get_model(new_id).uri), Path(prod.uri)], [], None,
                       self.work_dir / "gate", plots=False)
        names = [r["name"] for r in rep["rows"]]
        return {"metrics": {"candidate": _metrics(rep, names[0]), "production": _metrics(rep, names[1])}}

    def promote_or_archive(self, new_id: int, ok: bool, reason: str) -> dict:
        set_stage(self.cat, new_id, "production" if ok else "archived", f"round {self.round_id}: {reason}",
                  actor=f"policy:{self.policy.name}")
        return {}


def _production_model(cat: Catalogue) -> ModelRecord:
    prod = production_model(cat)
    if prod is None:
        raise DataError(None, "no production model: promote one before running a policy "
                              "(curator models promote ID --reason ...)", "stage")
    return prod


def _source_dir(spec: PolicySpec) -> Path:
    source = Path(spec.source).expanduser().resolve()
    if not source.is_dir():
        raise DataError(spec.source, "policy source directory does not exist", "source")
    return source


def _arrivals(cat: Catalogue, shard_ids: list[int]) -> dict:
    arrived = [cat.get_shard(i) for i in shard_ids]
    return {"shards": len(arrived), "scenarios": sum(s.scenario_count for s in arrived),
            "bytes": sum(s.bytes for s in arrived), "names": [s.name for s in arrived]}


def _selection_report(rnd: _Round, prod: ModelRecord, shard_ids: list[int]):
    """Score and select (one score store for both); (the selection record, its report section)."""
    run_id = rnd.step("score", lambda: rnd.score_arrivals(prod, shard_ids))["run_id"]
    with ScoreStore(rnd.scores_root) as store:
        sel_id = rnd.step("select", lambda: rnd.select_scenarios(store, run_id))["selection_id"]
        sel = rnd.cat.get_selection(sel_id, include_ids=True)
        return sel, {"id": sel.id, "strategy": sel.strategy, "count": sel.count,
                     "content_sha256": sel.content_sha256,
                     "behaviour_mix": _behaviour_mix(store, run_id, set(sel.scenario_ids or []))}


def run_round(cat: Catalogue, policy: PolicyRecord, round_id: int, scores_root: Path, work_dir: Path,
              state: dict | None = None, save_state: Callable[[dict], None] | None = None,
              on_progress: Callable[[float, str], None] | None = None,
              should_cancel: Callable[[], bool] | None = None) -> dict:
    """Run (or resume, given the ``state`` a previous attempt saved) one round; returns its report.

    ``save_state(state)`` is called with the round's checkpoint after every finished step."""
    spec = PolicySpec.parse(policy.spec)
    rnd = _Round(cat, policy, spec, round_id, scores_root, work_dir, StepLog(round_state(state), save_state),
                 on_progress, should_cancel)
    update_round(cat, round_id, status="running")
    prod = _production_model(cat)
    source = _source_dir(spec)
    report: dict = {"round_id": round_id, "policy": policy.name, "production_model_id": prod.id}

    registered = rnd.step("register", lambda: rnd.register_arrivals(source, prod))
    shard_ids = registered["shard_ids"]
    prod = cat.get_model(registered["prod_id"])  # the production model when the round began
    report["arrived"] = _arrivals(cat, shard_ids)
    if not shard_ids:
        report["decision"] = {"promoted": False, "reason": "nothing arrived: no retraining"}
        return report

    sel, report["selection"] = _selection_report(rnd, prod, shard_ids)
    trained = rnd.step("retrain", lambda: rnd.retrain(prod, sel))
    new_id = trained["model_id"]
    report["candidate_model_id"] = new_id
    report["train_scenarios"] = trained.get("train_scenarios")

    metrics = rnd.step("evaluate", lambda: rnd.evaluate_both(new_id, prod))["metrics"]
    gate_key = f"validation:{Path(spec.gate.validation).name}"
    record_metrics(cat, new_id, gate_key, metrics["candidate"])  # the registry keeps both models' gate scores
    record_metrics(cat, prod.id, gate_key, metrics["production"])
    report["metrics"] = metrics

    ok, reason = _gate(metrics["candidate"], metrics["production"], spec.gate.tolerances)
    rnd.step("promote", lambda: rnd.promote_or_archive(new_id, ok, reason))
    report["decision"] = {"promoted": ok, "reason": reason}
    return report


def round_job(cat: Catalogue, round_id: int, scores_root: Path, work_dir: Path, state: dict,
              save_state, on_progress, should_cancel) -> dict:
    """The ``curation-round`` job body: run the round, record its outcome on the round row."""
    rnd = get_round(cat, round_id)
    policy = get_policy(cat, rnd.policy_id)
    try:
        report = run_round(cat, policy, round_id, scores_root, work_dir, state, save_state, on_progress,
                           should_cancel)
    except Cancelled:
        raise
    except Exception as e:
        update_round(cat, round_id, status="failed", error=f"{type(e).__name__}: {e}")
        raise
    update_round(cat, round_id, status="succeeded", report=json.loads(json.dumps(report, default=str)))
    return report
