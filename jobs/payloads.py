"""One pydantic model per job kind's payload: what the API stores, the queue checks and the handler reads.

The API's request bodies (:mod:`api.schemas`) derive from these models, a router builds the payload
model and stores its ``model_dump(mode="json")``, :meth:`jobs.queue.JobQueue.submit` validates every
payload against the model of its kind, and each handler parses the stored JSON back with
:func:`parse`. Stored payloads are read by later versions: field names never change, a new field
gets a default, and keys a model does not know are ignored (rows written by hand or by an older
version still parse).

=======================  ===================================  ==========================================
kind                     payload                              result
=======================  ===================================  ==========================================
``score``                :class:`ScorePayload`                ``scoring_run_id, rows, shards_done, ...``
``train`` / ``retrain``  :class:`TrainPayload`                ``model_id, run_dir, best, num_train``
``evaluate``             :class:`EvaluatePayload`             ``report_dir, rows``
``importance-sampling``  :class:`ImportanceSamplingPayload`   ``report_dir, summary``
``curation-round``       :class:`CurationRoundPayload`        the round report
=======================  ===================================  ==========================================
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Annotated, Any, Literal, TypeVar

from pydantic import BaseModel, ConfigDict, Field, RootModel, ValidationError, model_validator

from storage.catalogue import inside_roots
from storage.errors import NotFoundError, ValueRangeError

Id = Annotated[int, Field(ge=1, le=2**63 - 1)]
ShardIds = Annotated[list[Id], Field(min_length=1, max_length=100_000)]
Head = Literal["evidential", "evidential-reg", "laplace"]
Epochs = Annotated[int, Field(ge=1, le=10_000)]
BatchSize = Annotated[int, Field(ge=1, le=4096)]
LearningRate = Annotated[float, Field(gt=0, le=10)]
Seed32 = Annotated[int, Field(ge=0, le=2**32 - 1)]

P = TypeVar("P", bound=BaseModel)


class Payload(BaseModel):
    """A stored job payload: unknown keys ignored, no NaN / inf."""

    model_config = ConfigDict(extra="ignore", allow_inf_nan=False)


# -- score ---------------------------------------------------------------------------------------------
class ScoreRequest(Payload):
    """What to score and how (also the body of ``POST /v1/scoring-runs``)."""

    model_id: Id | None = Field(None, description="Default: the production model.")
    shard_ids: ShardIds | None = Field(None, description="Default: every registered shard.")
    batch_size: BatchSize = 32
    engine: Literal["local", "ray"] = Field("local", description="local: the worker's process; ray: a Ray "
                                                                 "cluster (actor pool, one shard per task)")
    ray_address: str | None = Field(None, max_length=500, pattern=r"^(auto|ray://[A-Za-z0-9.\-]+(:\d+)?)$",
                                    description="Ray cluster to join (default: a local Ray instance)")
    ray_actors: int | None = Field(None, ge=1, le=10_000, description="actor-pool size (default: one per CPU/GPU)")


class ScorePayload(ScoreRequest):
    """``run_id``: a queued scoring run (what the API creates); else ``model_id`` / ``shard_ids`` name one."""

    run_id: Id | None = None


# -- train / retrain -----------------------------------------------------------------------------------
class TrainOptions(Payload):
    """Training knobs shared by the payload and ``POST /v1/training-jobs``; None: TrainConfig's default."""

    head: Head = "evidential"
    shard_ids: ShardIds | None = Field(None, description="Training data (default: every registered shard).")
    epochs: Epochs | None = None
    batch_size: BatchSize | None = None
    lr: LearningRate | None = None
    weight_decay: float | None = Field(None, ge=0, le=10)
    patience: int | None = Field(None, ge=1, le=10_000)
    seed: Seed32 | None = None
    val_fraction: float | None = Field(None, gt=0, lt=1)
    threads: int | None = Field(None, ge=1, le=256, description="torch threads for this job")
    model: dict[str, Any] = Field(default_factory=dict, description="ModelConfig overrides, e.g. {\"embed_dim\": 32}.")

    def train_config_fields(self) -> dict:
        """The knobs given, as :class:`curator.train.TrainConfig` keyword arguments."""
        return self.model_dump(include={"epochs", "batch_size", "lr", "weight_decay", "patience", "seed",
                                        "val_fraction", "threads"}, exclude_none=True)


class TrainPayload(TrainOptions):
    """``train``: from scratch; ``retrain``: from ``init_model_id`` on the union of ``selection_ids``."""

    init_model_id: Id | None = None
    selection_ids: list[Id] | None = None


class RetrainPayload(TrainPayload):
    @model_validator(mode="after")
    def _needs_a_start(self) -> "RetrainPayload":
        if self.init_model_id is None or not self.selection_ids:
            raise ValueError("a retrain job needs init_model_id and selection_ids")
        return self


# -- evaluate ------------------------------------------------------------------------------------------
class EvaluatePayload(Payload):
    """Evaluate models (and baselines) on a test corpus (also the body of ``POST /v1/evaluations``)."""

    data: str = Field(min_length=1, max_length=2000, description="Test corpus under a data root.")
    model_ids: list[Id] = Field(min_length=1, max_length=100)
    baselines: list[Literal["mc-dropout", "ensemble", "error-regression"]] = Field(default_factory=list, max_length=3)
    mc_passes: int = Field(5, ge=1, le=1000)
    seed: Seed32 = 0


# -- importance-sampling -------------------------------------------------------------------------------
class ImportanceSamplingPayload(RootModel[dict[str, Any]]):
    """An :class:`curator.experiment.ExperimentConfig` as a dict, stored as given; ``from_dict`` checks it
    (a bad value raises ValueRangeError naming the field)."""

    @model_validator(mode="after")
    def _is_an_experiment_config(self) -> "ImportanceSamplingPayload":
        self.config()
        return self

    def config(self):
        from curator.experiment import ExperimentConfig  # the experiment's own (heavy) module

        return ExperimentConfig.from_dict(dict(self.root))

    def corpus_paths(self) -> list[tuple[str, str]]:
        """``(field, path)`` of every corpus the experiment reads."""
        cfg = self.config()
        return [(name, str(p)) for name in ("data", "val_data", "test_data") for p in (getattr(cfg, name) or [])]


# -- curation-round ------------------------------------------------------------------------------------
class CurationRoundPayload(Payload):
    """A round of a curation policy (made by the policy scheduler or ``POST /v1/policies/{id}/rounds``)."""

    round_id: Id


PAYLOADS: dict[str, type[BaseModel]] = {
    "train": TrainPayload,
    "score": ScorePayload,
    "retrain": RetrainPayload,
    "evaluate": EvaluatePayload,
    "importance-sampling": ImportanceSamplingPayload,
    "curation-round": CurationRoundPayload,
}


def parse(model: type[P], payload: Any) -> P:
    """``model.model_validate(payload)``; a bad payload raises ValueRangeError naming the first bad field."""
    try:
        return model.model_validate(payload)
    except ValidationError as e:
        first = e.errors()[0]
        field = ".".join(str(x) for x in first.get("loc", ())) or "payload"
        msg = str(first.get("msg", "invalid")).removeprefix("Value error, ")
        shown = first.get("loc") and first.get("type") != "missing"  # a missing field's input is the whole payload
        got = f" (got {repr(first.get('input'))[:80]})" if shown else ""
        raise ValueRangeError(None, f"{msg}{got}", field) from None


def payload_json(kind: str, payload: dict | BaseModel) -> dict:
    """The JSON to store for a ``kind`` job: ``payload`` checked against the kind's model, keeping the
    keys it sets (so the stored JSON, and the idempotency hash over it, are what the submitter gave)."""
    if isinstance(payload, BaseModel):
        payload = payload.model_dump(mode="json")
    if not isinstance(payload, dict):
        raise ValueRangeError(None, "a job payload is a JSON object", "payload")
    return parse(PAYLOADS[kind], payload).model_dump(mode="json", exclude_unset=True)


def check_data_path(raw: str, roots: Iterable[Path | str] | None, field: str = "data") -> Path:
    """The real path of ``raw`` (absolute, on this machine), which must lie under ``roots`` (None: no
    restriction) and exist. Nothing outside the roots is even stat'ed."""
    if "\x00" in raw:
        raise ValueRangeError(None, "path contains a NUL byte", field)
    if not Path(raw).is_absolute():  # a path on the server: no cwd-relative or ~user paths
        raise ValueRangeError(repr(raw), "give an absolute path on the server", field)
    try:
        real = Path(raw).resolve()
        if not inside_roots(real, None if roots is None else list(roots)):
            raise ValueRangeError(raw, "outside the data roots", field)
        if not real.exists():
            raise NotFoundError(raw, "no such corpus directory or shard", field)
    except OSError as e:  # e.g. a name too long for the file system
        raise ValueRangeError(repr(raw), e.strerror or str(e), field) from None
    return real


# -- embedding (issue 20: curation views) ----------------------------------------------------------------
class EmbeddingRequest(Payload):
    """A 2-D projection of a scoring run's latent vectors (also the body of
    ``POST /v1/scoring-runs/{id}/embeddings``); result ``{"path", "count", "method", "level", ...}``."""

    method: Literal["pca", "tsne", "umap"] = Field("pca", description="pca always; tsne (openTSNE) and umap "
                                                                      "(umap-learn) when installed")
    level: Literal["scenario", "agent"] = Field("scenario", description="scenario: one point per scenario "
                                                                        "(mean of its scored agents' vectors)")
    seed: Seed32 = 0
    max_points: int = Field(50_000, ge=10, le=500_000, description="a seeded sample of this many points "
                                                                   "when the run has more")


class EmbeddingPayload(EmbeddingRequest):
    run_id: Id


PAYLOADS["embedding"] = EmbeddingPayload
