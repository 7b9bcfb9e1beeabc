"""A scoring run made without a model for the curation-view tests: real shards (half the scenarios with a
map), a model row, score files with latent vectors, registered in a real catalogue. Scenarios 2j and
2j+1 (j < DUP_PAIRS) of each shard get nearly the same latent vectors (near-duplicates by design)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from storage.catalogue import Catalogue
from storage.scores import ScoreStore
from storage.shards import write_shard
from tests.helpers import make_scenario, synthetic_score_table

SCENARIOS_PER_SHARD = 30
AGENTS = 3
DIM = 8
DUP_PAIRS = 4


def scenario_id(shard: int, i: int) -> str:
    return f"test-{shard * 1000 + i:05d}"


def latent_for(shard: int) -> np.ndarray:
    """[scenarios * AGENTS, DIM]: a random base per scenario (+ small per-agent noise); duplicate pairs
    share their base up to 1e-3."""
    rng = np.random.default_rng([7, shard])
    base = rng.normal(size=(SCENARIOS_PER_SHARD, DIM)) * 3
    for j in range(DUP_PAIRS):
        base[2 * j + 1] = base[2 * j] + rng.normal(size=DIM) * 1e-3
    return (np.repeat(base, AGENTS, axis=0) + rng.normal(size=(SCENARIOS_PER_SHARD * AGENTS, DIM)) * 0.01
            ).astype(np.float32)


def score_table(shard_id: int, shard_no: int) -> pa.Table:
    t = synthetic_score_table(shard_id, SCENARIOS_PER_SHARD, agents_per_scenario=AGENTS, seed=shard_no)
    ids = np.repeat([scenario_id(shard_no, i) for i in range(SCENARIOS_PER_SHARD)], AGENTS).astype(object)
    t = t.set_column(t.schema.get_field_index("scenario_id"), "scenario_id", pa.array(ids, pa.string()))
    t = t.set_column(t.schema.get_field_index("source"), "source",
                     pa.array(np.full(t.num_rows, f"src{shard_no}", dtype=object), pa.string()))
    lat = latent_for(shard_no)
    t = t.append_column("latent", pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel()), DIM))
    t = t.append_column("agent_type", pa.array(np.tile(np.arange(AGENTS), SCENARIOS_PER_SHARD) % 2, pa.int8()))
    return t.append_column("novelty", pa.array(np.linspace(0, 3, t.num_rows)))


def seed_run(data: Path, catalogue_url: str, scores_root: Path, shards: int = 2) -> dict:
    """Write the shards under ``data``, register them, add a model and a finished scoring run."""
    with Catalogue(catalogue_url, data_roots=[data]) as cat:
        shard_ids = []
        for k in range(shards):
            scns = []
            for i in range(SCENARIOS_PER_SHARD):
                s = make_scenario(k * 1000 + i, n_agents=AGENTS, with_map=i % 2 == 0)
                scns.append(s)
            write_shard(data / f"views-{k}", scns)
            shard_ids.append(cat.register_shard(data / f"views-{k}.tracks.parquet").id)
        model = cat.add_model(data / "no-model.pt", "evidential")
        run = cat.create_scoring_run(model.id, shard_ids)
        cat.start_run(run.id)
        with ScoreStore(scores_root) as store:
            for k, sid in enumerate(shard_ids):
                info = store.write(run.id, sid, score_table(sid, k))
                cat.mark_shard_done(run.id, sid, info["rows"], info["path"])
        cat.finish_run(run.id)
    return {"run_id": run.id, "shard_ids": shard_ids, "model_id": model.id}
