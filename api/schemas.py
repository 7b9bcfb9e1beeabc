"""Request and response bodies of the REST API (pydantic 2), with examples for the OpenAPI docs.

The bodies that queue a job derive from that job's payload model (:mod:`jobs.payloads`), and the bodies
that show a stored record are made from the record's dataclass (:func:`record_schema`), so a field and
its limits are written once.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Collection
from typing import Annotated, Any, Literal, get_type_hints

from pydantic import BaseModel, ConfigDict, Field, create_model

from jobs.payloads import BatchSize, Epochs, EvaluatePayload, Id, LearningRate, ScoreRequest, Seed32, TrainOptions
from curator.selection_manifest import BudgetValue
from jobs.queue import JobRecord
from storage.catalogue import ModelRecord, RunRecord, RunShardRecord, SelectionRecord, ShardRecord
from storage.keys import ApiKeyRecord
from storage.registry import ModelEvent as ModelEventRecord
from storage.registry import PolicyRecord, RoundRecord

PageToken = Annotated[str | None, Field(description="Opaque cursor: pass the previous page's next_page_token.")]

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
OPEN = ConfigDict(extra="allow")


def record_schema(name: str, record: type, *, exclude: Collection[str] = (), examples: list[dict] | None = None,
                  **fields: Any) -> type[BaseModel]:
    """The response body of a storage record: the fields of the dataclass ``record`` (names, types and
    order; every one required) less ``exclude``; ``fields`` (``name=(type, default)``) replace or add."""
    hints = get_type_hints(record)
    spec: dict[str, Any] = {f.name: (hints[f.name], ...) for f in dataclasses.fields(record) if f.name not in exclude}
    spec.update(fields)
    config = ConfigDict(json_schema_extra={"examples": examples}) if examples else None
    return create_model(name, __config__=config, __module__=__name__, **spec)


class Problem(BaseModel):
    """An error (RFC 9457 ``application/problem+json``)."""

    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "type": "https://curator.dev/problems/not-found", "title": "Not found", "status": 404,
        "detail": "shard 7 does not exist", "instance": "/v1/shards/7",
        "field": "shard_id"}]})
    type: str
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    field: str | None = None
    errors: list[dict] | None = None


class Health(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "status": "ok", "database": "ok", "revision": "0002", "worker": {"threads": 1, "running_jobs": [3]}}]})
    status: Literal["ok", "unavailable"]
    database: str
    revision: str | None = None
    worker: dict | None = None


# -- shards ------------------------------------------------------------------------------------------
class ShardRegister(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"path": "/data/corpus"}, {"path": "/data/corpus/shard-00000.tracks.parquet"}]})
    path: str = Field(min_length=1, max_length=2000,
                      description="A shard (*.tracks.parquet) or a corpus directory, under a configured data root.")


Shard = record_schema("Shard", ShardRecord, exclude={"state"}, examples=[{
        "id": 1, "uri": "file:///data/corpus/shard-00000.tracks.parquet", "name": "shard-00000", "format":
        "curator-shard-v1", "source": "synthetic", "scenario_count": 1000, "agent_count": 23817,
        "scored_agent_count": 4120, "bytes": 5012345, "checksum": "9b0c...", "num_observed": 50, "num_future": 60,
        "sample_rate_hz": 10.0, "registered_at": "2025-01-01T12:00:00+00:00"}])


class ShardsRegistered(BaseModel):
    shards: list[Shard]
    scenarios: int
    bytes: int


class ShardPage(BaseModel):
    items: list[Shard]
    next_page_token: str | None = None


# -- models ------------------------------------------------------------------------------------------
Model = record_schema("Model", ModelRecord, examples=[{
        "id": 2, "uri": "/srv/runs/jobs/job-4/run/model.pt", "head": "evidential",
        "config": {"model": {"embed_dim": 64, "num_modes": 6}, "train": {"epochs": 8}}, "metrics": {"best": {
            "minFDE": 1.8}}, "parent_id": 1, "training_selection_id": 3, "stage": "candidate",
        "created_at": "2025-01-01T12:00:00+00:00"}])


LineageStep = record_schema("LineageStep", ModelRecord, exclude={"uri", "config", "metrics"})


class ModelDetail(Model):
    lineage: list[LineageStep] = Field(description="Parent chain: this model's parent first, the root last.")
    training_selection: dict | None = Field(None, description="The selection it was trained on (no id list).")


class ModelPage(BaseModel):
    items: list[Model]
    next_page_token: str | None = None


# -- jobs --------------------------------------------------------------------------------------------
Job = record_schema("Job", JobRecord, exclude={"worker_id", "checkpoint", "idempotency_key"},
                    status=(Literal["queued", "running", "succeeded", "failed", "cancelled"], ...),
                    lane=(Literal["short", "long"] | None, Field(None, description=(
                        "short: scoring; long: training, evaluation, experiments, rounds. Each lane has its "
                        "own worker threads: a scoring job never waits behind a training."))),
                    queue_position=(int | None, Field(None, description=(
                        "While queued: 1 = the next job of its lane to start."))),
                    eta_s=(float | None, Field(None, description=(
                        "Estimated seconds until it finishes (queued or running), from the durations of "
                        "recent jobs of its kind and its progress; null when unknown."))),
                    examples=[{
        "id": 7, "kind": "score", "status": "running", "progress": 0.42, "message": "run 3: 2/5 shards",
        "payload": {"run_id": 3}, "result": None, "error": None, "log_tail": "attempt 1/3 on host:123\n",
        "attempts": 1, "max_attempts": 3, "cancel_requested": False, "created_at": "2025-01-01T12:00:00+00:00",
        "started_at": "2025-01-01T12:00:01+00:00", "finished_at": None,
        "heartbeat_at": "2025-01-01T12:00:09+00:00", "lane": "short", "queue_position": None, "eta_s": 12.5}])


class JobPage(BaseModel):
    items: list[Job]
    next_page_token: str | None = None


class JobAccepted(BaseModel):
    """A queued job (follow ``Location`` / ``GET /v1/jobs/{id}``)."""

    job: Job


# -- scoring -----------------------------------------------------------------------------------------
class ScoringRunCreate(ScoreRequest):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"model_id": 2}, {"model_id": 2, "shard_ids": [1, 2, 3], "batch_size": 32},
        {"model_id": 2, "engine": "ray", "ray_address": "ray://head:10001"}, {}]})


RunShard = record_schema("RunShard", RunShardRecord)


class UQuality(BaseModel):
    """Does the run's U rank errors? Over its scored agents with ground truth (none: numbers null)."""

    model_config = ConfigDict(extra="allow")
    signal: str = Field(description="The score the uncertainty strategy ranks by (u_top, else u_agent).")
    labelled_agents: int
    spearman_minADE: float | None = None
    spearman_minFDE: float | None = None
    gap_closure_minADE: float | None = Field(None, description="R-AUC gap closure: 0 random, 1 oracle.")
    spearman_minADE_scenario: float | None = None
    gap_closure_minADE_scenario: float | None = None
    ranks_errors: bool | None = Field(None, description="false: selecting by U is close to random here.")
    warning: str | None = Field(None, description="A plain sentence when U does not rank errors.")


ScoringRun = record_schema("ScoringRun", RunRecord, shards=(list[RunShard], []),
                           u_quality=(UQuality | None, None), examples=[{
        "id": 3, "model_id": 2, "status": "succeeded", "shard_count": 2, "shards_done": 2, "shards_failed": 0,
        "rows": 912, "error": None, "created_at": "2025-01-01T12:00:00+00:00",
        "started_at": "2025-01-01T12:00:01+00:00", "finished_at": "2025-01-01T12:00:09+00:00", "shards": [],
        "u_quality": {"signal": "u_top", "labelled_agents": 912, "spearman_minADE": -0.16,
                      "gap_closure_minADE": -0.2, "ranks_errors": False,
                      "warning": "U does not rank errors on these labels (Spearman(U, minADE) = -0.16 < 0.1): "
                                 "selecting by U here is close to selecting at random"}}])


class ScoringRunAccepted(JobAccepted):
    scoring_run_id: int


class ScoringRunPage(BaseModel):
    items: list[ScoringRun]
    next_page_token: str | None = None


# -- scores ------------------------------------------------------------------------------------------
class AgentScore(BaseModel):
    model_config = ConfigDict(extra="allow", json_schema_extra={"examples": [{
        "scenario_id": "syn-000042", "track_id": "a3", "agent_index": 3, "shard_id": 1, "scored": True,
        "focal": False, "behaviour": "u_turn", "u_agent": 4.2, "u_agent_prob": 3.9, "aleatoric": 1.2,
        "epistemic": 0.8, "u_cls": 0.7, "minADE": 2.1, "minFDE": 4.4, "wADE": 2.6, "wFDE": 5.0}]})
    scenario_id: str
    track_id: str
    agent_index: int
    shard_id: int
    scored: bool
    focal: bool
    behaviour: str | None
    u_agent: float
    u_agent_prob: float
    aleatoric: float
    epistemic: float
    u_cls: float
    minADE: float | None
    minFDE: float | None
    wADE: float | None
    wFDE: float | None


class ScorePage(BaseModel):
    run: int
    order: Literal["desc", "asc"]
    field: str
    items: list[AgentScore]
    next_page_token: str | None = None


class ScenarioScores(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "scenario_id": "syn-000042", "run": 3, "model_id": 2, "shard_id": 1, "score_max": 4.2, "agents": []}]})
    scenario_id: str
    run: int
    model_id: int
    shard_id: int
    score_max: float | None = Field(description="max u_agent over the scenario's scored agents")
    agents: list[AgentScore]


# -- selections --------------------------------------------------------------------------------------
class SelectionFilters(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    source: list[Annotated[str, Field(max_length=255)]] | None = Field(None, min_length=1, max_length=1000)
    shard: list[Id] | None = Field(None, min_length=1, max_length=100_000)
    behaviour: list[Annotated[str, Field(max_length=255)]] | None = Field(None, min_length=1, max_length=1000)
    scored_only: bool = True
    focal_only: bool = False


class SelectionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"run_id": 3, "strategy": "uncertainty", "budget": "25%", "seed": 0},
        {"run_id": 3, "strategy": "uncertainty-diverse", "budget": 500, "filters": {"behaviour": ["u_turn"]}},
        {"run_id": 3, "strategy": "random", "budget": "200MB", "seed": 7},
        {"run_id": 3, "strategy": "uncertainty", "budget": "1500 agents"},
        {"run_id": 3, "strategy": "uncertainty", "budget": 0.1},
        {"run_id": 3, "strategy": "uncertainty", "budget": {"kind": "fraction", "value": 1}}]})
    run_id: Id = Field(description="Scoring run to select from.")
    strategy: Literal["uncertainty", "random", "error", "uncertainty-diverse", "novelty", "uncertainty-novelty"]
    budget: BudgetValue
    seed: int = Field(0, ge=0, le=2**63 - 1)
    agg: Literal["max", "mean", "focal"] = "max"
    filters: SelectionFilters | None = None
    include_ids: bool = Field(False, description="Return the id list inline (else: GET .../ids).")


Selection = record_schema("Selection", SelectionRecord, exclude={"scenario_ids", "created"},
                          ids_url=(str, ...), examples=[{
        "id": 4, "strategy": "uncertainty", "budget": {"kind": "fraction", "value": "0.25"}, "seed": 0,
        "inputs": {"scoring_run": 3, "strategy": "uncertainty"}, "scoring_run_id": 3, "model_id": 2, "count": 250,
        "bytes": 123456, "content_sha256": "5d41402abc4b2a76b9719d911017c592" * 2, "manifest_uri": None,
        "created_at": "2025-01-01T12:00:00+00:00", "ids_url": "/v1/selections/4/ids"}])


class SelectionManifest(Selection):
    """The manifest of a new selection: the request, counts, bytes and the content hash."""

    version: int
    counts: dict
    bytes_detail: dict = Field(description="selected / pool bytes (null when sizes are unknown)")
    created: bool = Field(description="false when an identical selection already existed")
    scenario_ids: list[str] | None = None


class SelectionPage(BaseModel):
    items: list[Selection]
    next_page_token: str | None = None


class SelectionIds(BaseModel):
    selection_id: int
    count: int
    items: list[str]
    next_page_token: str | None = None


# -- training / evaluation / experiments -------------------------------------------------------------
class TrainingJobCreate(TrainOptions):
    """The training knobs of :class:`jobs.payloads.TrainOptions` with the API's defaults, plus where to start."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"epochs": 8, "model": {"embed_dim": 64}},
        {"init_model": 2, "selection": 4, "epochs": 4, "lr": 2e-4}]})
    init_model: Id | None = Field(None, description="Start from this model's weights.")
    selection: Id | None = Field(None, description="Train only on this selection's scenarios.")
    selections: list[Id] | None = Field(None, min_length=1, max_length=100,
                                        description="Several selections (their union).")
    epochs: Epochs = 8
    batch_size: BatchSize = 32
    lr: LearningRate = 5e-4
    seed: Seed32 = 0


class EvaluationCreate(EvaluatePayload):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"data": "/data/test_corpus", "model_ids": [2, 5], "baselines": ["mc-dropout"], "mc_passes": 5}]})


class ExperimentAccepted(JobAccepted):
    pass


# -- keys --------------------------------------------------------------------------------------------
class KeyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"scope": "read", "name": "dashboards"}]})
    scope: Literal["read", "write", "admin"]
    name: str = Field("", max_length=255)


ApiKey = record_schema("ApiKey", ApiKeyRecord)


class ApiKeyCreated(ApiKey):
    key: str = Field(description="The secret: shown once, stored only as its SHA-256.")


class ApiKeyList(BaseModel):
    items: list[ApiKey]


# -- curation: policies, rounds, registry events, retention plans -------------------------------------
from curator.policy import PolicySpec  # noqa: E402  (the one definition of a policy spec)


class PolicyCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")
    name: str = Field(min_length=1, max_length=255, examples=["nightly"])
    spec: PolicySpec
    enabled: bool = True


Policy = record_schema("Policy", PolicyRecord)


class PolicyList(BaseModel):
    items: list[Policy]


Round = record_schema("Round", RoundRecord, status=(Literal["queued", "running", "succeeded", "failed"], ...),
                      report=(dict | None, Field(None, description="arrived, selection (behaviour mix), "
                                                               "metrics, decision")))


class RoundList(BaseModel):
    items: list[Round]


class RoundStarted(BaseModel):
    round: Round
    job: Job


class StageChange(BaseModel):
    model_config = ConfigDict(extra="forbid")
    reason: str = Field(min_length=1, max_length=4000, examples=["minADE 0.81 vs 0.86 on the fixed val set"])


ModelEvent = record_schema("ModelEvent", ModelEventRecord)


class ModelEventList(BaseModel):
    items: list[ModelEvent]


class RetentionPlanCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "budget": "200MB", "strategy": "uncertainty", "run_id": 3, "protected_selections": [5]}]})
    budget: str | int = Field(description="bytes to keep: an integer or a size like '200MB', '1.5GiB'")
    strategy: Literal["uncertainty", "random"] = "uncertainty"
    run_id: int | None = Field(None, ge=1, description="scoring run whose U ranks scenarios (uncertainty)")
    agg: Literal["max", "mean", "focal"] = "max"
    seed: int = Field(0, ge=0, le=2**63 - 1)
    protected_selections: list[int] = Field(default_factory=list, max_length=1000)
    protected_shards: list[int] = Field(default_factory=list, max_length=100000)
    protected_sources: list[str] = Field(default_factory=list, max_length=100)


class RetentionPlan(BaseModel):
    plan_id: int
    status: Literal["planned", "applied", "reverted"]
    budget_bytes: int
    kept_bytes: int
    dropped_bytes: int
    keep_count: int
    drop_count: int
    protected_count: int | None = None
    total_bytes: int | None = None
    kept_value_fraction: float | None = None
    curve: dict | None = Field(None, description="cumulative bytes and value in rank order")
    plot_url: str | None = None
    moves: list | None = None
    archive_dir: str | None = None
    keep: list[str] | None = None
    drop: list[str] | None = None
