"""Bodies of the curation-view resources (issue 20): scenario-level scores, embeddings, similar scenes,
near-duplicate groups, tags and saved views."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from api.schemas import SelectionFilters
from jobs.payloads import EmbeddingRequest, Id

STRICT = ConfigDict(extra="forbid", allow_inf_nan=False)
ScenarioId = Annotated[str, Field(min_length=1, max_length=255)]
TagName = Annotated[str, Field(pattern=r"^[A-Za-z0-9][A-Za-z0-9_.:\-]{0,63}$")]


# -- scenario-level scores -----------------------------------------------------------------------
class ScenarioScore(BaseModel):
    model_config = ConfigDict(extra="allow")
    scenario_id: str
    score: float
    agents: int = Field(description="agents that count (scored, passing the filters)")
    shard_id: int


class ScenarioScorePage(BaseModel):
    model_config = ConfigDict(json_schema_extra={"examples": [{
        "run": 3, "level": "scenario", "agg": "max", "order": "desc", "field": "u_agent",
        "items": [{"scenario_id": "syn-000042", "score": 4.2, "agents": 5, "shard_id": 1}],
        "next_page_token": None}]})
    run: int
    level: Literal["scenario"]
    agg: Literal["max", "mean", "focal"]
    order: Literal["desc", "asc"]
    field: str
    items: list[ScenarioScore]
    next_page_token: str | None = None


# -- filters in bodies -----------------------------------------------------------------------------
class Bounds(BaseModel):
    model_config = STRICT
    min: float | None = None
    max: float | None = None


class ViewFilters(SelectionFilters):
    """A selection's filters plus range, agent-type and map filters."""

    shard: list[Annotated[int, Field(ge=0, le=2**63 - 1)]] | None = Field(None, min_length=1, max_length=100_000)
    ranges: dict[Annotated[str, Field(max_length=64)], Bounds] | None = Field(
        None, max_length=20, description="score field -> {min, max} (inclusive; either may be absent)")
    agent_type: list[Annotated[str, Field(min_length=1, max_length=32)]] | None = Field(None, min_length=1,
                                                                                         max_length=20)
    has_map: bool | None = None


# -- embeddings ------------------------------------------------------------------------------------
class EmbeddingCreate(EmbeddingRequest):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"method": "pca", "level": "scenario"}, {"method": "tsne", "level": "agent", "seed": 1}]})


class EmbeddingPoint(BaseModel):
    model_config = ConfigDict(extra="allow")
    x: float
    y: float
    scenario_id: str
    track_id: str | None = Field(description="the agent (level=agent); null for scenario points")
    shard_id: int
    source: str | None
    behaviour: str | None
    u: float = Field(description="u_agent (scenario level: max over the scenario's scored agents)")
    novelty: float | None
    error: float | None = Field(description="minADE (scenario level: max); null without ground truth")


class Embedding(BaseModel):
    run: int
    method: str
    level: Literal["scenario", "agent"]
    seed: int
    count: int
    total: int = Field(description="points before sampling down to max_points")
    snapshot: str = Field(description="digest of the score files the projection was computed from")
    explained_variance: list[float] | None = None
    points: list[EmbeddingPoint]
    next_page_token: str | None = None


class Lasso(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"scenario_ids": ["syn-000042", "syn-000043"], "tag": "odd-cluster"},
        {"scenario_ids": ["syn-000042"], "selection_name": "lasso-1"}]})
    scenario_ids: list[ScenarioId] = Field(min_length=1, max_length=100_000)
    tag: TagName | None = Field(None, description="add them to this tag (created when missing)")
    selection: bool = Field(False, description="store them as a selection (strategy 'manual') of the run")


class LassoResult(BaseModel):
    run: int
    count: int = Field(description="ids that are scenarios of the run")
    unknown: list[str] = Field(description="ids the run does not have (ignored; first 100)")
    tag: dict | None = None
    selection_id: int | None = None


# -- similarity ----------------------------------------------------------------------------------------
class Neighbour(BaseModel):
    model_config = ConfigDict(extra="allow")
    scenario_id: str
    distance: float = Field(description="Euclidean distance between the scenarios' latent vectors")
    shard_id: int
    source: str | None
    u: float


class Similar(BaseModel):
    run: int
    scenario_id: str
    k: int
    index: str = Field(description="the index that answered: usearch (HNSW) or exact")
    space: Literal["latent", "whitened"]
    neighbours: list[Neighbour]


# -- tags and saved views --------------------------------------------------------------------------
class TagCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{"name": "hard-turns"}]})
    name: TagName
    description: Annotated[str, Field(max_length=2000)] = ""


class Tag(BaseModel):
    id: int
    name: str
    description: str
    count: int
    created_at: str


class TagPage(BaseModel):
    items: list[Tag]
    next_page_token: str | None = None


class TagEdit(BaseModel):
    model_config = ConfigDict(extra="forbid")
    scenario_ids: list[ScenarioId] = Field(min_length=1, max_length=100_000)


class TagEditResult(BaseModel):
    tag_id: int
    added: int | None = None
    removed: int | None = None
    count: int


class TagScenarios(BaseModel):
    tag_id: int
    count: int
    items: list[str]
    next_page_token: str | None = None


class ViewCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"name": "uncertain-peds", "filters": {"agent_type": ["pedestrian"], "ranges": {"u_agent": {"min": 2}}}}]})
    name: TagName
    description: Annotated[str, Field(max_length=2000)] = ""
    filters: ViewFilters | None = None
    tag: TagName | None = Field(None, description="narrow the view to this tag's scenarios")


class View(BaseModel):
    id: int
    name: str
    description: str
    filters: dict
    tag: str | None
    created_at: str


class ViewPage(BaseModel):
    items: list[View]
    next_page_token: str | None = None


class ViewSelectionCreate(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"run_id": 3, "strategy": "uncertainty", "budget": 100}]})
    run_id: Id
    strategy: Literal["uncertainty", "random", "error", "uncertainty-diverse", "novelty", "uncertainty-novelty"]
    budget: Annotated[str, Field(min_length=1, max_length=64)] | Annotated[int, Field(ge=1, le=2**63 - 1)]
    seed: int = Field(0, ge=0, le=2**63 - 1)
    agg: Literal["max", "mean", "focal"] = "max"
    exclude_duplicates: bool = Field(False, description="drop near-duplicates (all but the best of each group) "
                                                        "from the pool first")
    duplicate_threshold: float | None = Field(None, gt=0, le=1e6, description="latent distance (default: the "
                                                                              "run's automatic threshold)")
    duplicate_space: Literal["latent", "whitened"] = "whitened"


# -- near-duplicate groups -------------------------------------------------------------------------
class DuplicateGroup(BaseModel):
    group: int
    representative: str = Field(description="the scenario kept by deduplication (highest U of the group)")
    source: str | None
    size: int
    scenario_ids: list[str] = Field(description="the representative first, then the others by id")
    max_distance: float = Field(description="largest latent distance from the representative")


class DuplicateGroupPage(BaseModel):
    run: int
    threshold: float
    auto_threshold: bool
    space: Literal["latent", "whitened"]
    per_source: bool
    scenarios: int
    groups: int
    grouped_scenarios: int
    duplicates: int = Field(description="scenarios deduplication drops (grouped less representatives)")
    items: list[DuplicateGroup]
    next_page_token: str | None = None


class DedupSelectionCreate(BaseModel):
    """A selection from a pool without near-duplicates, or a copy of a selection without them."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"selection_id": 4}, {"strategy": "uncertainty", "budget": 100, "threshold": 0.5}]})
    selection_id: Id | None = Field(None, description="deduplicate this selection (else: select from the pool)")
    strategy: Literal["uncertainty", "random", "error", "uncertainty-diverse", "novelty",
                      "uncertainty-novelty"] | None = None
    budget: Annotated[str, Field(min_length=1, max_length=64)] | Annotated[int, Field(ge=1, le=2**63 - 1)] | None = None
    seed: int = Field(0, ge=0, le=2**63 - 1)
    agg: Literal["max", "mean", "focal"] = "max"
    filters: ViewFilters | None = None
    threshold: float | None = Field(None, gt=0, le=1e6, description="latent distance (default: automatic)")
    per_source: bool = True
    space: Literal["latent", "whitened"] = "whitened"


class DedupSelection(BaseModel):
    selection_id: int
    created: bool
    count: int
    dropped: int
    duplicates: dict = Field(description="threshold, groups and counts, as recorded in the manifest's inputs")
