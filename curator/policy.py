"""Curation policies and rounds: discover -> register -> score -> select -> retrain -> evaluate -> promote.

A policy (a named :class:`PolicySpec`, stored in the catalogue) watches a directory for new shards.
Each round (:func:`run_round`), run as one ``curation-round`` job whose checkpoint records every finished
step, so a round interrupted by a crash resumes at the step it was in:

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

import json
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Literal

import pyarrow.parquet as pq
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from curator.score import Cancelled, register_model, score
from curator.select import select
from curator.train import TrainConfig, train
from storage.catalogue import Catalogue
from storage.errors import DataError, ValueRangeError
from storage.registry import PolicyRecord, get_round, production_model, record_metrics, set_stage, update_round
from storage.scores import ScoreStore
from storage.shards import TRACKS_SUFFIX, ShardReader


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
    budget: str = Field("0.25", description="count, fraction of the arrivals, or bytes (see selection)")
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


def run_round(cat: Catalogue, policy: PolicyRecord, round_id: int, scores_root: Path, work_dir: Path,
              state: dict | None = None, save_state: Callable[[dict], None] | None = None,
              on_progress: Callable[[float, str], None] | None = None,
              should_cancel: Callable[[], bool] | None = None) -> dict:
    """Run (or resume, given the ``state`` a previous attempt saved) one round; returns its report."""
    spec = PolicySpec.parse(policy.spec)
    st = dict(state or {})

    def step(name: str, frac: float, **saved) -> None:
        st.update(saved, step=name)
        if save_state is not None:
            save_state(dict(st))
        if on_progress is not None:
            on_progress(frac, f"round {round_id}: {name}")
        if should_cancel is not None and should_cancel():
            raise Cancelled(f"round {round_id} cancelled after {name}")

    update_round(cat, round_id, status="running")
    prod = production_model(cat)
    if prod is None:
        raise DataError(None, "no production model: promote one before running a policy "
                              "(curator models promote ID --reason ...)", "stage")
    source = Path(spec.source).expanduser().resolve()
    if not source.is_dir():
        raise DataError(spec.source, "policy source directory does not exist", "source")
    report: dict = {"round_id": round_id, "policy": policy.name, "production_model_id": prod.id}

    # 1. discover + register
    if "shard_ids" not in st:
        files = _new_shard_files(cat, source)
        ids = [cat.register_shard(f, cat.data_roots).id for f in files]
        step("registered", 0.1, shard_ids=ids, prod_id=prod.id)
    shard_ids = st["shard_ids"]
    prod = cat.get_model(st["prod_id"])
    arrived = [cat.get_shard(i) for i in shard_ids]
    report["arrived"] = {"shards": len(arrived), "scenarios": sum(s.scenario_count for s in arrived),
                         "bytes": sum(s.bytes for s in arrived), "names": [s.name for s in arrived]}
    if not arrived:
        report["decision"] = {"promoted": False, "reason": "nothing arrived: no retraining"}
        return report

    # 2. score with the production model
    if "run_id" not in st:
        run = cat.create_scoring_run(prod.id, shard_ids)
        st["run_id"] = run.id
        if save_state is not None:
            save_state(dict(st))
    if st.get("step") in (None, "registered"):
        rec = score(cat, run_id=st["run_id"], scores_root=scores_root, progress=False, should_cancel=should_cancel)
        if rec.status == "running":
            raise Cancelled(f"round {round_id} cancelled while scoring")
        if rec.status != "succeeded":
            raise DataError(None, f"scoring run {rec.id} {rec.status}: {rec.error}")
        step("scored", 0.3)
    run_id = st["run_id"]

    # 3. select
    with ScoreStore(scores_root) as store:
        if "selection_id" not in st:
            man = select(store, cat, run_id, spec.strategy, spec.budget, seed=spec.seed, agg=spec.agg)
            step("selected", 0.4, selection_id=man.selection_id)
        sel = cat.get_selection(st["selection_id"], include_ids=True)
        report["selection"] = {"id": sel.id, "strategy": sel.strategy, "count": sel.count,
                               "content_sha256": sel.content_sha256,
                               "behaviour_mix": _behaviour_mix(store, run_id, set(sel.scenario_ids or []))}

    # 4. retrain on the policy's training set so far + this selection
    if "model_id" not in st:
        data: list[Path] = []
        train_ids: set[str] = set(sel.scenario_ids or [])
        if spec.base_data:
            base = Path(spec.base_data)
            data.append(base)
            from storage.shards import shard_paths

            for p in shard_paths(base):
                train_ids.update(ShardReader(p).scenario_ids)
        for sid in _promoted_selections(cat, policy.id):
            train_ids.update(cat.get_selection(sid, include_ids=True).scenario_ids or [])
        data.extend(sorted({Path(s.path) for s in cat.iter_shards(state="active")} - set(data)))
        r = spec.retrain
        init = Path(prod.uri) if r.init == "current" else None
        out = work_dir / "train"
        res = train(data, out, head=r.head, init=init, subset=sorted(train_ids), resume=(out / "last.pt").exists(),
                    config=TrainConfig(epochs=r.epochs, patience=r.patience, batch_size=r.batch_size, lr=r.lr,
                                       seed=r.seed), model_overrides=(r.model or None) if init is None else None,
                    progress=False, on_epoch=lambda row: on_progress and on_progress(
                        0.4 + 0.4 * (row["epoch"] + 1) / r.epochs, f"round {round_id}: epoch {row['epoch'] + 1}"))
        model = register_model(cat, res.model_path, parent_id=prod.id, training_selection_id=sel.id)
        step("trained", 0.8, model_id=model.id, train_scenarios=len(train_ids))
    new_id = st["model_id"]
    report["candidate_model_id"] = new_id
    report["train_scenarios"] = st.get("train_scenarios")

    # 5. evaluate both on the fixed validation set
    if "metrics" not in st:
        from curator.evaluate import evaluate

        val = Path(spec.gate.validation)
        rep = evaluate(val, [Path(cat.get_model(new_id).uri), Path(prod.uri)], [], None, work_dir / "gate",
                       plots=False)
        names = [r["name"] for r in rep["rows"]]
        step("evaluated", 0.9, metrics={"candidate": _metrics(rep, names[0]), "production": _metrics(rep, names[1])})
    metrics = st["metrics"]
    gate_key = f"validation:{Path(spec.gate.validation).name}"
    record_metrics(cat, new_id, gate_key, metrics["candidate"])  # the registry keeps both models' gate scores
    record_metrics(cat, prod.id, gate_key, metrics["production"])
    report["metrics"] = metrics

    # 6. promote or reject
    ok, reason = _gate(metrics["candidate"], metrics["production"], spec.gate.tolerances)
    if st.get("step") != "decided":
        set_stage(cat, new_id, "production" if ok else "archived", f"round {round_id}: {reason}",
                  actor=f"policy:{policy.name}")
        step("decided", 1.0)
    report["decision"] = {"promoted": ok, "reason": reason}
    return report


def _promoted_selections(cat: Catalogue, policy_id: int) -> list[int]:
    from storage.registry import list_rounds

    return [r.report["selection"]["id"] for r in list_rounds(cat, policy_id)
            if r.status == "succeeded" and r.report and r.report.get("decision", {}).get("promoted")
            and r.report.get("selection")]


def round_job(cat: Catalogue, round_id: int, scores_root: Path, work_dir: Path, state: dict,
              save_state, on_progress, should_cancel) -> dict:
    """The ``curation-round`` job body: run the round, record its outcome on the round row."""
    from storage.registry import get_policy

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
