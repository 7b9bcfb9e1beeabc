"""Test builders: small hand-built scenarios, synthetic score tables (neither involves a generator or a
model), and the tiny synthetic corpus + 1-epoch model that the pipeline, job and retention tests run on."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from curator.train import TrainConfig, train
from model.feature_geometry import _wrap
from storage.scenario import AGENT_TYPE_CODE, Scenario, TrackCategory, VectorMap
from storage.shards import write_corpus
from storage.synthetic import SyntheticConfig, generate_scenarios

# short horizons and few agents: a corpus of a few dozen scenarios trains one epoch in seconds
TINY_CORPUS_CONFIG = SyntheticConfig(num_observed=20, num_future=30, min_agents=6, max_agents=10)


def make_scenario(i: int, n_agents: int = 6, steps: int = 110, observed: int = 50, with_map: bool = True,
                  seed: int = 0) -> Scenario:
    rng = np.random.default_rng([seed, i])
    valid = np.ones((n_agents, steps), bool)
    valid[0, :7] = False  # a track that enters late
    if n_agents > 2:
        valid[-1, 60:] = False  # and one that leaves
    pos = rng.normal(size=(n_agents, steps, 2)).cumsum(1) + np.array([3000.0, -1200.0])
    pos[~valid] = 0
    head = rng.uniform(-np.pi, np.pi, size=(n_agents, steps)) * valid
    vel = rng.normal(size=(n_agents, steps, 2)) * valid[..., None]
    cat = np.full(n_agents, TrackCategory.UNSCORED, np.int8)
    cat[1] = TrackCategory.FOCAL
    cat[2 % n_agents] = max(cat[2 % n_agents], TrackCategory.SCORED)
    vmap = None
    if with_map:
        vmap = VectorMap.from_polylines(
            [rng.normal(size=(5, 2)) + 3000, rng.normal(size=(9, 2)) + 3000], [101, 102], [True, False], [0, 1],
            crossings=[rng.normal(size=(4, 2)) + 3000])
    types = np.full(n_agents, AGENT_TYPE_CODE["vehicle"], np.int8)
    types[0] = AGENT_TYPE_CODE["pedestrian"]
    beh = np.array(["lane_keeping"] * n_agents, dtype=object)
    beh[1] = "u_turn"
    return Scenario(
        scenario_id=f"test-{i:05d}", track_ids=np.array([f"trk{j}" for j in range(n_agents)], dtype=object),
        agent_type=types, category=cat, positions=pos, valid=valid, num_observed=observed, sample_rate_hz=10.0,
        headings=head, velocities=vel, map=vmap, source="test", city="testville", behaviour=beh,
        rarity="rare",
    )


def assert_same_scenario(a: Scenario, b: Scenario) -> None:
    assert a.scenario_id == b.scenario_id
    assert list(a.track_ids) == list(b.track_ids)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.positions[a.valid], b.positions[b.valid])
    for x, y in ((a.headings, b.headings), (a.velocities, b.velocities)):
        assert (x is None) == (y is None)
        if x is not None:
            np.testing.assert_array_equal(x[a.valid], y[b.valid])
    np.testing.assert_array_equal(a.category, b.category)
    np.testing.assert_array_equal(a.agent_type, b.agent_type)
    assert a.num_observed == b.num_observed and a.sample_rate_hz == b.sample_rate_hz
    assert (a.behaviour is None) == (b.behaviour is None)
    if a.behaviour is not None:
        assert list(a.behaviour) == list(b.behaviour)
    assert (a.map is None) == (b.map is None)
    if a.map is not None:
        for f in ("lane_ids", "lane_points", "lane_offsets", "is_intersection", "lane_type", "crossing_ids",
                  "crossing_points", "crossing_offsets"):
            np.testing.assert_array_equal(getattr(a.map, f), getattr(b.map, f), err_msg=f)


# synthetic score tables (score-store tests and benchmarks without a model)
def synthetic_score_table(shard_id: int, scenarios: int, agents_per_scenario: int = 4, seed: int = 0,
                          latent_dim: int = 0, ground_truth: bool = True, id_prefix: str | None = None,
                          num_modes: int = 6, behaviours: Sequence[str] = ("lane_keeping", "turn", "u_turn"),
                          source: str | None = "synthetic", size_bytes: bool = True) -> pa.Table:
    """A valid score table for one shard: ``scenarios`` x ``agents_per_scenario`` rows, the first agent
    of each scenario focal, every other agent scored with probability 0.7. Vectorised (1e7 rows in
    seconds). Scenario ids are ``<prefix><shard>-<i>`` unless ``id_prefix`` is given."""
    rng = np.random.default_rng([seed, shard_id])
    n = scenarios * agents_per_scenario
    scn = np.repeat(np.arange(scenarios), agents_per_scenario)
    agent = np.tile(np.arange(agents_per_scenario, dtype=np.int32), scenarios)
    prefix = f"s{shard_id:05d}-" if id_prefix is None else id_prefix
    sids = pa.array(np.char.add(prefix, np.char.zfill(scn.astype(str), 7)).astype(object), pa.string())
    tids = pa.array(np.char.add("t", agent.astype(str)).astype(object), pa.string())
    focal = agent == 0
    scored = focal | (rng.random(n) < 0.7)
    ale = rng.gamma(2.0, 0.5, n)
    epi = rng.gamma(1.5, 0.3, n)
    u_cls = rng.uniform(0.05, 1.0, n)
    u = u_cls * (ale + epi)
    probs = rng.dirichlet(np.ones(num_modes), n).astype(np.float32)
    beh = np.asarray(list(behaviours), dtype=object)[rng.integers(0, len(behaviours), n)]
    cols: dict[str, Any] = {
        "scenario_id": sids, "track_id": tids, "agent_index": pa.array(agent),
        "shard_id": pa.array(np.full(n, shard_id, np.int64)), "scored": pa.array(scored), "focal": pa.array(focal),
        "behaviour": pa.array(beh, pa.string()), "u_agent": pa.array(u), "u_agent_prob": pa.array(u * 0.9),
        "aleatoric": pa.array(ale), "epistemic": pa.array(epi), "u_cls": pa.array(u_cls),
        "mode_probs": pa.ListArray.from_arrays(pa.array(np.arange(n + 1, dtype=np.int32) * num_modes),
                                               pa.array(probs.ravel())),
    }
    for name, scale in (("minADE", 1.0), ("minFDE", 2.2), ("wADE", 1.4), ("wFDE", 3.0)):
        if ground_truth:
            err = scale * (0.5 * np.sqrt(u) + rng.gamma(2.0, 0.4, n))
            cols[name] = pa.array(err, mask=~scored)
        else:
            cols[name] = pa.nulls(n, pa.float64())
    if latent_dim:
        lat = rng.normal(size=(n, latent_dim)).astype(np.float32)
        cols["latent"] = pa.FixedSizeListArray.from_arrays(pa.array(lat.ravel()), latent_dim)
    if size_bytes:
        cols["size_bytes"] = pa.array(np.repeat(rng.integers(20_000, 200_000, scenarios), agents_per_scenario))
    if source is not None:
        cols["source"] = pa.array(np.full(n, source, dtype=object), pa.string())
    return pa.table(cols)


# the tiny corpus + model (scoring, selection, retention, jobs, crash recovery)
def tiny_corpus_and_model(root: Path, scenarios: int, seed: int, shard_size: int = 12) -> tuple[Path, Path]:
    """Write ``scenarios`` synthetic scenarios (``TINY_CORPUS_CONFIG``, ``seed``) to ``root/corpus`` in
    shards of ``shard_size`` and train a 1-epoch evidential model (embed_dim 16, batch 8, one thread) on
    them into ``root/run``. Returns (corpus directory, model checkpoint path). Nothing is registered:
    tests register the corpus in catalogues of their own."""
    corpus = root / "corpus"
    write_corpus(corpus, generate_scenarios(scenarios, seed=seed, config=TINY_CORPUS_CONFIG), source="synthetic",
                 shard_size=shard_size)
    res = train(corpus, root / "run", head="evidential", progress=False,
                config=TrainConfig(epochs=1, batch_size=8, threads=1), model_overrides={"embed_dim": 16})
    return corpus, res.model_path


# mirror images (model.augment): the world reflected across its x axis, built from the raw arrays
FLIP = np.array([1.0, -1.0])


def mirrored_scenario(scn):
    """The scenario reflected across the world x axis, from its raw arrays."""
    m = scn.map
    vmap = None if m is None else dataclasses.replace(m, lane_points=m.lane_points * FLIP,
                                                      crossing_points=m.crossing_points * FLIP)
    return dataclasses.replace(
        scn, positions=scn.positions * FLIP, map=vmap,
        headings=None if scn.headings is None else -scn.headings,
        velocities=None if scn.velocities is None else scn.velocities * FLIP)


def without_u_turns(scn):
    """The scenario without its U-turn lanes: their first and last segments are exactly opposite
    (+-pi), so the feature builder's left/right label there is decided by rounding, not geometry."""
    m = scn.map
    if m is None:
        return scn

    def turn(q):
        v0, v1 = q[1] - q[0], q[-1] - q[-2]
        return abs(abs(_wrap(np.arctan2(v1[1], v1[0]) - np.arctan2(v0[1], v0[0]))) - np.pi)

    keep = [i for i in range(m.num_lanes) if len(m.lane(i)) < 3 or turn(m.lane(i)) > 1e-3]
    vmap = VectorMap.from_polylines([m.lane(i) for i in keep], lane_ids=m.lane_ids[keep],
                                    is_intersection=m.is_intersection[keep], lane_type=m.lane_type[keep])
    return dataclasses.replace(scn, map=vmap)
