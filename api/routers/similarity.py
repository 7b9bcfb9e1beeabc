"""Similar scenes: a scenario's nearest neighbours in a run by latent distance (an HNSW index per run
and score snapshot, built on first use and cached beside the score files)."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query

from api.deps import Reader, State
from api.problems import Problem
from api.routers.common import PathId, problems
from api.routers.scores import _snapshot
from api.schemas_views import Similar
from curator.views.similarity import MAX_K, scene_index

router = APIRouter(tags=["curation views"])


def shard_sources(st):
    return lambda: {s.id: s.source for s in st.catalogue.iter_shards()}


@router.get("/v1/scoring-runs/{run_id}/similar", response_model=Similar, responses=problems(401, 403, 404, 422),
            summary="Scenes like this one: nearest scenarios by latent distance, with distances")
def similar(run_id: PathId, st: State, who: Reader,
            scenario_id: Annotated[str, Query(min_length=1, max_length=255)],
            k: Annotated[int, Query(ge=1, le=MAX_K)] = 10,
            space: Annotated[Literal["latent", "whitened"], Query(
                description="latent: Euclidean distance between the stored vectors; whitened: after PCA "
                            "whitening of the run's scenario vectors (Mahalanobis distance).")] = "latent",
            ) -> Similar:
    """Scenario vectors are the mean of each scenario's scored agents' latent vectors; ``distance`` is the
    exact Euclidean distance between them. Up to 50k scenarios the search is exact; above, the first call
    on a run builds an HNSW index (about a minute per 1e5 scenarios) that later calls reuse until new score
    files arrive."""
    snap = _snapshot(st, run_id)
    if snap is None:
        raise Problem(404, f"scoring run {run_id} has no score files yet", field="run_id")
    idx = scene_index(st.store, snap, st.scores_root, shard_sources(st), space)
    return Similar(run=run_id, scenario_id=scenario_id, k=k, index=idx.kind, space=space,
                   neighbours=idx.neighbours(scenario_id, k))
