"""Small hand-built scenarios for storage tests (no generator involved)."""

from __future__ import annotations

import numpy as np

from storage.scenario import AGENT_TYPE_CODE, Scenario, TrackCategory, VectorMap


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
