"""Feature building and batching (model/features.py) on small hand-made scenarios."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model.features import (
    TURN_LEFT,
    TURN_NONE,
    TURN_RIGHT,
    Batch,
    FeatureConfig,
    build_features,
    collate,
    to_world,
)
from storage.scenario import Scenario, TrackCategory, VectorMap


# ------------------------------------------------------------------------------------------------
# synthetic scenes: agents driving along a few straight / curved lanes
# ------------------------------------------------------------------------------------------------
def _lanes(rng: np.random.Generator, n: int = 4, pts: int = 12, extent: float = 40.0) -> list[np.ndarray]:
    lanes = []
    for _ in range(n):
        p0 = rng.uniform(-extent, extent, 2)
        a0 = rng.uniform(-math.pi, math.pi)
        curv = rng.choice([0.0, 0.08, -0.08])
        ang = a0 + curv * np.arange(pts - 1)
        steps = 3.0 * np.stack([np.cos(ang), np.sin(ang)], -1)
        lanes.append(np.concatenate([p0[None], p0 + np.cumsum(steps, 0)]))
    return lanes


def make_scenario(
    rng: np.random.Generator,
    n_agents: int = 5,
    t_obs: int = 10,
    t_fut: int = 12,
    with_map: bool = True,
    focal: bool = True,
    headings: bool = True,
    drop: float = 0.0,
    sid: str = "scn",
) -> Scenario:
    T = t_obs + t_fut
    start = rng.uniform(-20, 20, (n_agents, 2))
    h0 = rng.uniform(-math.pi, math.pi, n_agents)
    speed = rng.uniform(0.5, 8.0, n_agents)
    h = h0[:, None] + np.cumsum(rng.normal(0, 0.05, (n_agents, T)), 1)
    vel = speed[:, None, None] * np.stack([np.cos(h), np.sin(h)], -1)
    pos = start[:, None] + np.cumsum(vel * 0.1, 1)
    valid = np.ones((n_agents, T), bool)
    if drop:
        valid &= rng.random((n_agents, T)) > drop
        valid[:, t_obs - 1] |= rng.random(n_agents) > 0.3
    cat = np.full(n_agents, int(TrackCategory.SCORED), np.int8)
    if focal:
        cat[0] = int(TrackCategory.FOCAL)
        valid[0] = True
    cat[-1] = int(TrackCategory.UNSCORED) if n_agents > 2 else cat[-1]
    vm = None
    if with_map:
        lanes = _lanes(rng)
        vm = VectorMap.from_polylines(
            lanes,
            is_intersection=[i % 2 == 0 for i in range(len(lanes))],
            lane_type=[0, 1, 0, 2][: len(lanes)],
        )
    return Scenario(
        scenario_id=sid,
        track_ids=np.array([f"{sid}-{i}" for i in range(n_agents)], dtype=object),
        agent_type=np.zeros(n_agents, np.int8),
        category=cat,
        positions=pos,
        valid=valid,
        num_observed=t_obs,
        sample_rate_hz=10.0,
        headings=h if headings else None,
        velocities=vel if headings else None,
        map=vm,
    )


def transform_scenario(scn: Scenario, angle: float, shift: np.ndarray) -> Scenario:
    """Rotate the whole scene by ``angle`` about the world origin, then translate by ``shift``."""
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])

    def tp(p: np.ndarray) -> np.ndarray:
        return p @ R.T + shift

    vm = scn.map
    if vm is not None:
        vm = VectorMap(
            lane_ids=vm.lane_ids,
            lane_points=tp(vm.lane_points),
            lane_offsets=vm.lane_offsets,
            is_intersection=vm.is_intersection,
            lane_type=vm.lane_type,
        )
    return Scenario(
        scenario_id=scn.scenario_id,
        track_ids=scn.track_ids,
        agent_type=scn.agent_type,
        category=scn.category,
        positions=tp(scn.positions),
        valid=scn.valid,
        num_observed=scn.num_observed,
        sample_rate_hz=scn.sample_rate_hz,
        headings=None if scn.headings is None else scn.headings + angle,
        velocities=None if scn.velocities is None else scn.velocities @ R.T,
        map=vm,
    )


INVARIANT = ["x", "positions", "theta", "anchor", "y", "lane_positions", "lane_vectors"]


def _angle_close(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    return bool(np.all(np.abs((a - b + np.pi) % (2 * np.pi) - np.pi) < tol))


# ------------------------------------------------------------------------------------------------
def test_shapes_and_semantics() -> None:
    rng = np.random.default_rng(0)
    scn = make_scenario(rng, n_agents=6, t_obs=10, t_fut=12)
    f = build_features(scn)
    N = 6
    assert f.x.shape == (N, 10, 2) and f.positions.shape == (N, 10, 2)
    assert f.y.shape == (N, 12, 2) and f.y_valid.shape == (N, 12)
    assert f.x.dtype == np.float32 and f.bos_mask.dtype == bool
    # focal agent sits at the scene origin at the last observed step, heading along +x
    fi = int(np.flatnonzero(f.focal)[0])
    np.testing.assert_allclose(f.anchor[fi], 0.0, atol=1e-5)
    assert abs(f.theta[fi]) < 1e-6
    assert f.scored.sum() == N - 1
    # displacements are differences of positions, 0 at the first step
    np.testing.assert_allclose(f.x[:, 1:], f.positions[:, 1:] - f.positions[:, :-1], atol=1e-5)
    assert np.all(f.x[:, 0] == 0) and np.all(f.bos_mask[:, 0]) and not f.bos_mask[:, 1:].any()
    # y: future relative to the last observed position, in the agent frame
    a = 2
    th = float(f.theta[a])
    c, s = math.cos(th), math.sin(th)
    pw = scn.positions[a, 10:] - scn.positions[a, 9]  # world displacement
    rot = f.rotation
    cr, sr = math.cos(-rot), math.sin(-rot)
    ps = pw @ np.array([[cr, -sr], [sr, cr]]).T  # scene frame
    pa = ps @ np.array([[c, s], [-s, c]]).T  # agent frame
    np.testing.assert_allclose(f.y[a], pa, atol=1e-4)
    # agents move forward: the first future step is ahead (+x) in their own frame
    assert np.all(f.y[:, 0, 0] > 0)
    assert f.num_lanes > 0 and f.lane_vectors.shape == (f.num_lanes, 2)
    assert set(np.unique(f.lane_type)) <= {0, 1, 2}


@pytest.mark.parametrize("focal,headings", [(True, True), (False, True), (True, False), (False, False)])
def test_features_rotation_translation_invariant(focal: bool, headings: bool) -> None:
    rng = np.random.default_rng(1)
    scn = make_scenario(rng, n_agents=7, focal=focal, headings=headings, drop=0.15)
    f0 = build_features(scn)
    for angle, shift in [(0.7, np.array([1234.5, -987.0])), (-2.9, np.array([-3.0, 4.0]))]:
        f1 = build_features(transform_scenario(scn, angle, shift))
        for name in INVARIANT:
            a, b = getattr(f0, name), getattr(f1, name)
            if name == "theta":
                assert _angle_close(a, b, 1e-4)
            else:
                np.testing.assert_allclose(a, b, atol=1e-4, err_msg=name)
        for name in ["obs_valid", "bos_mask", "y_valid", "lane_turn", "lane_type", "lane_is_intersection"]:
            np.testing.assert_array_equal(getattr(f0, name), getattr(f1, name), err_msg=name)


def test_to_world_roundtrip_and_equivariance() -> None:
    rng = np.random.default_rng(2)
    scn = make_scenario(rng, n_agents=5, drop=0.1)
    f = build_features(scn)
    world = to_world(f.y, f)  # [N, T_fut, 2]
    fut = scn.positions[f.agent_index, scn.num_observed :]
    np.testing.assert_allclose(world[f.y_valid], fut[f.y_valid], atol=1e-3)
    # K modes, torch input
    loc = torch.from_numpy(np.repeat(f.y[:, None], 3, axis=1))
    wt = to_world(loc, f)
    assert isinstance(wt, torch.Tensor) and wt.shape == (5, 3, 12, 2) and wt.dtype == torch.float64
    # the same agent-frame prediction maps to the transformed world in a transformed scene
    angle, shift = 1.1, np.array([500.0, 20.0])
    f2 = build_features(transform_scenario(scn, angle, shift))
    w2 = to_world(f.y, f2)
    R = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    np.testing.assert_allclose(w2, world @ R.T + shift, atol=1e-3)
    # through a batch
    b = collate([build_features(make_scenario(rng, n_agents=3, sid="other")), f])
    wb = to_world(torch.from_numpy(np.concatenate([np.zeros((3, 12, 2), np.float32), f.y])), b)
    np.testing.assert_allclose(wb[3:].numpy()[f.y_valid], fut[f.y_valid], atol=1e-3)


def test_no_map_eth_horizon_partial_tracks() -> None:
    rng = np.random.default_rng(3)
    scn = make_scenario(rng, n_agents=4, t_obs=8, t_fut=12, with_map=False, focal=False, headings=False)
    scn.sample_rate_hz = 2.5
    # agent 1: only its last observed step valid; agent 2: never observed (dropped)
    scn.valid[1, :7] = False
    scn.valid[2, :8] = False
    f = build_features(scn)
    assert f.num_agents == 3 and f.num_lanes == 0
    assert list(f.agent_index) == [0, 1, 3]
    assert f.num_observed == 8 and f.num_future == 12
    i1 = 1
    assert f.bos_mask[i1, 7] and f.bos_mask[i1].sum() == 1
    assert np.all(f.x[i1] == 0)
    assert not f.heading_valid[i1] and f.theta[i1] == 0.0  # no heading, no motion observed
    assert f.y_valid[i1].any()  # still predicted: present at the last observed step
    # the map can also be switched off
    scn2 = make_scenario(rng)
    assert build_features(scn2, FeatureConfig(use_map=False)).num_lanes == 0


def test_invalid_steps_zero_displacement_and_bos() -> None:
    rng = np.random.default_rng(4)
    scn = make_scenario(rng, n_agents=3, t_obs=10)
    scn.valid[1, 3:5] = False  # gap
    f = build_features(scn)
    assert np.all(f.x[1, 3:6] == 0)  # invalid steps and the step after a gap
    assert f.bos_mask[1, 0] and f.bos_mask[1, 5] and f.bos_mask[1].sum() == 2
    assert np.all(f.positions[1, 3:5] == 0)
    assert not f.obs_valid[1, 3:5].any()


def test_heading_from_displacement_when_not_recorded() -> None:
    rng = np.random.default_rng(5)
    scn = make_scenario(rng, n_agents=3, headings=False)
    f = build_features(scn)
    with_h = build_features(make_scenario(np.random.default_rng(5), n_agents=3, headings=True))
    # the displacement-derived heading is close to the recorded one for smooth motion
    assert _angle_close(f.theta, with_h.theta, 0.2)
    assert f.heading_valid.all()


def test_lane_turn_direction_and_cap() -> None:
    straight = np.stack([np.arange(10.0), np.zeros(10)], -1)
    ang = np.linspace(0, math.pi / 2, 10)
    left = np.stack([10 * np.sin(ang), 10 - 10 * np.cos(ang)], -1)
    right = left * np.array([1.0, -1.0])
    vm = VectorMap.from_polylines([straight, left, right])
    scn = Scenario(
        scenario_id="turns",
        track_ids=np.array(["a"], dtype=object),
        agent_type=np.zeros(1, np.int8),
        category=np.array([int(TrackCategory.FOCAL)], np.int8),
        positions=np.stack([np.arange(5.0), np.zeros(5)], -1)[None],
        valid=np.ones((1, 5), bool),
        num_observed=3,
        sample_rate_hz=10.0,
        map=vm,
    )
    f = build_features(scn)
    assert f.num_lanes == 27
    np.testing.assert_array_equal(f.lane_turn[:9], TURN_NONE)
    np.testing.assert_array_equal(f.lane_turn[9:18], TURN_LEFT)
    np.testing.assert_array_equal(f.lane_turn[18:], TURN_RIGHT)
    capped = build_features(scn, FeatureConfig(max_lane_vectors=5))
    assert capped.num_lanes == 5
    # the kept vectors are the nearest to the agent (at x = 2)
    d = np.linalg.norm(capped.lane_positions - capped.anchor[0], axis=1)
    assert d.max() <= np.sort(np.linalg.norm(f.lane_positions - f.anchor[0], axis=1))[4] + 1e-5
    far = build_features(scn, FeatureConfig(lane_radius=3.0))
    assert 0 < far.num_lanes < 27


def test_collate_offsets_and_horizon_check() -> None:
    rng = np.random.default_rng(6)
    fs = [build_features(make_scenario(rng, n_agents=n, sid=f"s{n}")) for n in (3, 5, 1)]
    fs[2] = build_features(make_scenario(rng, n_agents=1, with_map=False, sid="s1"))
    b = collate(fs)
    assert isinstance(b, Batch)
    assert b.num_scenes == 3 and b.num_agents == 9 and b.max_agents == 5
    assert b.agent_ptr.tolist() == [0, 3, 8, 9]
    assert b.batch.tolist() == [0, 0, 0, 1, 1, 1, 1, 1, 2]
    assert b.agent_slot.tolist() == [0, 1, 2, 0, 1, 2, 3, 4, 0]
    assert b.num_lanes == fs[0].num_lanes + fs[1].num_lanes
    assert b.lane_ptr[-1] == b.num_lanes and b.lane_batch.max() <= 1
    assert b.scenario_ids == ["s3", "s5", "s1"] and list(b.track_ids[1]) == list(fs[1].track_ids)
    assert b.x.dtype == torch.float32 and b.origin.dtype == torch.float64
    np.testing.assert_allclose(b.y[3:8].numpy(), fs[1].y)
    assert b.to("cpu").x.shape == b.x.shape
    other = build_features(make_scenario(rng, t_obs=8, t_fut=12))
    with pytest.raises(ValueError, match="horizon"):
        collate([fs[0], other])
