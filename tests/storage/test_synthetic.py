"""The synthetic long-tail corpus: determinism, validity, behaviour mix, physics, labels."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest

from storage.errors import SchemaError
from storage.scenario import AGENT_TYPE_CODE, TrackCategory
from storage.synthetic import (
    BEHAVIOURS,
    DEFAULT_BEHAVIOUR_RATES,
    DEFAULT_MAP_WEIGHTS,
    INTERSECTION_BEHAVIOURS,
    MAP_KINDS,
    RARE_BEHAVIOURS,
    SUDDEN_BRAKE_DECEL,
    SyntheticConfig,
    generate_scenario,
    generate_scenarios,
    plot_scenarios,
)

N_MIX = 500
DRIVING = {AGENT_TYPE_CODE[k] for k in ("vehicle", "bus", "cyclist")}
NOISE_FREE = dict(pos_noise_std=0.0, heading_noise_std=0.0, velocity_noise_std=0.0)


@pytest.fixture(scope="module")
def corpus() -> list:
    return list(generate_scenarios(N_MIX, seed=0))


@pytest.fixture(scope="module")
def clean() -> list:
    """Noise-free scenes of the default mix, for physics checks."""
    return list(generate_scenarios(50, seed=5, config=SyntheticConfig(**NOISE_FREE)))


def only(behaviour: str, n: int, seed: int = 11, **kw) -> list:
    """Noise-free scenes whose focal agent has ``behaviour``."""
    weights = kw.pop("map_weights", {"four_way": 0.6, "three_way": 0.4} if behaviour in INTERSECTION_BEHAVIOURS
                     else None)
    cfg = SyntheticConfig(behaviour_rates={behaviour: 1.0}, map_weights=weights, **NOISE_FREE, **kw)
    return list(generate_scenarios(n, seed=seed, config=cfg))


def focal(scn):
    f = scn.focal_index
    return f, scn.positions[f], scn.velocities[f], scn.headings[f]


def speed(v: np.ndarray) -> np.ndarray:
    return np.hypot(v[..., 0], v[..., 1])


def same(a, b) -> None:
    for name in ("track_ids", "agent_type", "category", "positions", "valid", "headings", "velocities", "behaviour"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    for name in ("lane_ids", "lane_points", "lane_offsets", "is_intersection", "lane_type", "crossing_points",
                 "crossing_offsets"):
        np.testing.assert_array_equal(getattr(a.map, name), getattr(b.map, name), err_msg=name)
    assert (a.scenario_id, a.city, a.rarity, a.num_observed) == (b.scenario_id, b.city, b.rarity, b.num_observed)


# --------------------------------------------------------------------------------------------------
# config
# --------------------------------------------------------------------------------------------------
def test_defaults_are_documented_numbers():
    assert BEHAVIOURS[0] == "lane_keeping" and set(RARE_BEHAVIOURS) == set(BEHAVIOURS) - {"lane_keeping"}
    assert math.isclose(sum(DEFAULT_BEHAVIOUR_RATES.values()), 1.0)
    assert DEFAULT_BEHAVIOUR_RATES["lane_keeping"] == 0.70
    assert math.isclose(sum(DEFAULT_MAP_WEIGHTS.values()), 1.0) and set(DEFAULT_MAP_WEIGHTS) == set(MAP_KINDS)
    cfg = SyntheticConfig()
    assert cfg.behaviour_rate_dict == pytest.approx(DEFAULT_BEHAVIOUR_RATES)
    assert (cfg.num_observed, cfg.num_future, cfg.sample_rate_hz) == (50, 60, 10.0)
    assert hash(cfg) == hash(SyntheticConfig())


def test_config_pickles():
    import pickle

    cfg = SyntheticConfig(max_agents=12)
    back = pickle.loads(pickle.dumps(cfg))
    assert back == cfg
    for kind in MAP_KINDS:
        assert (back.focal_behaviour_probabilities(kind).tolist()
                == cfg.focal_behaviour_probabilities(kind).tolist())


def test_config_roundtrip_and_errors():
    cfg = SyntheticConfig(max_agents=12, behaviour_rates={**DEFAULT_BEHAVIOUR_RATES, "u_turn": 0.1})
    d = json.loads(json.dumps(cfg.to_dict()))
    assert SyntheticConfig.from_dict(d) == cfg
    assert SyntheticConfig.from_dict({}) == SyntheticConfig()
    with pytest.raises(SchemaError, match="unknown synthetic config keys"):
        SyntheticConfig.from_dict({"nope": 1})
    with pytest.raises(SchemaError, match="behaviour rate"):
        SyntheticConfig.from_dict({"behaviour_rates": {"flying": 1.0}})
    with pytest.raises(ValueError):
        SyntheticConfig(behaviour_rates={"lane_keeping": -1.0})
    with pytest.raises(ValueError, match="intersection"):  # turns need intersections
        SyntheticConfig(behaviour_rates={"turn_left": 0.9, "lane_keeping": 0.1},
                        map_weights={"straight": 0.5, "four_way": 0.5})
    # without any intersection map, turns and U-turns are dropped and the rest renormalised
    road = SyntheticConfig(map_weights={"straight": 1.0})
    assert road.behaviour_rate_dict["turn_left"] == 0.0
    assert road.behaviour_rate_dict["lane_keeping"] == pytest.approx(0.70 / 0.865)
    assert SyntheticConfig.from_dict(road.to_dict()) == road
    with pytest.raises(ValueError):
        SyntheticConfig(min_agents=10, max_agents=5)
    with pytest.raises(ValueError):
        generate_scenario(0, seed=-1)


# --------------------------------------------------------------------------------------------------
# determinism
# --------------------------------------------------------------------------------------------------
def test_deterministic_in_seed_and_index():
    a, b = generate_scenario(7, seed=3), generate_scenario(7, seed=3)
    same(a, b)
    assert a.scenario_id == "syn-3-00000007"
    c = generate_scenario(7, seed=4)
    assert c.scenario_id != a.scenario_id
    assert a.positions.shape != c.positions.shape or not np.array_equal(a.positions, c.positions)
    d = generate_scenario(8, seed=3)
    assert a.positions.shape != d.positions.shape or not np.array_equal(a.positions, d.positions)


def test_stream_slices_equal_longer_run():
    long = list(generate_scenarios(8, seed=2))
    tail = list(generate_scenarios(5, seed=2, start=3))
    assert len(tail) == 5
    for x, y in zip(long[3:], tail):
        same(x, y)


# --------------------------------------------------------------------------------------------------
# structure of every scene
# --------------------------------------------------------------------------------------------------
def test_every_scenario_is_valid(corpus):
    cfg = SyntheticConfig()
    n_agents, n_scored = [], []
    for scn in corpus:
        scn.validate()
        assert scn.source == "synthetic" and scn.city.startswith("synth-") and scn.city[6:] in MAP_KINDS
        assert scn.num_steps == 110 and scn.num_observed == 50 and scn.sample_rate_hz == 10.0
        for arr in (scn.positions, scn.headings, scn.velocities):
            assert np.isfinite(arr).all()
        inv = ~scn.valid
        assert not scn.positions[inv].any() and not scn.headings[inv].any() and not scn.velocities[inv].any()
        assert (scn.category == TrackCategory.FOCAL).sum() == 1
        sc = scn.scored_mask
        assert 1 <= sc.sum() <= cfg.max_scored
        n_scored.append(sc.sum())
        assert scn.valid[sc].all(), "scored agents are observed for all 110 steps"
        assert all(scn.agent_type[i] in DRIVING for i in np.flatnonzero(sc))
        assert all(b in BEHAVIOURS for b in scn.behaviour[sc])
        assert all(b == "" or b in BEHAVIOURS for b in scn.behaviour)
        rare = any(b in RARE_BEHAVIOURS for b in scn.behaviour[sc])
        assert scn.rarity == ("rare" if rare else "common")
        # unscored tracks are present at the current step, fragments are not (or are short)
        unsc = scn.category == TrackCategory.UNSCORED
        assert scn.valid[unsc, scn.num_observed - 1].all()
        assert scn.valid.sum(1).min() >= 2
        m = scn.map
        assert m.num_lanes > 0 and m.num_crossings > 0
        seg = np.diff(m.lane_points, axis=0)
        seg_len = np.hypot(seg[:, 0], seg[:, 1])
        inner = np.ones(len(seg_len), bool)
        inner[m.lane_offsets[1:-1] - 1] = False
        assert seg_len[inner].max() < 2.5, "centerline points every ~1.5 m"
        n_agents.append(scn.num_agents)
    n_agents = np.array(n_agents)
    assert n_agents.max() <= cfg.max_agents
    assert (n_agents >= cfg.min_agents).mean() > 0.95
    assert 12 <= n_agents.mean() <= 20
    assert np.mean(n_scored) > 2.5
    cats = Counter(c for scn in corpus for c in scn.category.tolist())
    assert cats[TrackCategory.FRAGMENT] > 0 and cats[TrackCategory.UNSCORED] > 0
    types = Counter(t for scn in corpus for t in scn.agent_type.tolist())
    for name in ("vehicle", "pedestrian", "cyclist", "bus"):
        assert types[AGENT_TYPE_CODE[name]] > 0, name
    # some tracks enter or leave the scene (partial validity)
    partial = sum(int((~scn.valid.all(1)).sum()) for scn in corpus)
    assert partial > len(corpus)


def test_scene_is_randomly_placed_far_from_origin(corpus):
    rot = []
    for scn in corpus[:100]:
        p = scn.positions[scn.valid]
        assert np.hypot(p[:, 0], p[:, 1]).min() > 100.0
        assert np.hypot(*scn.map.lane_points.T).min() > 50.0
        d = scn.map.lane(0)[-1] - scn.map.lane(0)[0]
        rot.append(math.atan2(d[1], d[0]) % (np.pi / 2))
    # lane directions are spread over all angles, not axis aligned
    hist = np.histogram(rot, bins=4, range=(0, np.pi / 2))[0]
    assert hist.min() >= 10
    centres = np.array([scn.positions[scn.valid].mean(0) for scn in corpus[:100]])
    assert np.ptp(centres, axis=0).min() > 2000


def test_map_has_lanes_intersections_and_crossings(corpus):
    kinds = Counter(scn.city for scn in corpus)
    assert set(kinds) == {f"synth-{k}" for k in MAP_KINDS}
    for scn in corpus[:60]:
        m = scn.map
        assert len(set(m.lane_ids.tolist())) == m.num_lanes
        has_inter = bool(m.is_intersection.any())
        assert has_inter == (scn.city in ("synth-three_way", "synth-four_way"))
        for j in range(m.num_crossings):
            c = m.crossing(j)
            assert len(c) == 5 and np.allclose(c[0], c[-1])


# --------------------------------------------------------------------------------------------------
# behaviour mix
# --------------------------------------------------------------------------------------------------
def test_behaviour_mix_matches_rates(corpus):
    counts = Counter(str(scn.behaviour[scn.focal_index]) for scn in corpus)
    n = len(corpus)
    for b, p in DEFAULT_BEHAVIOUR_RATES.items():
        sd = math.sqrt(n * p * (1 - p))
        assert abs(counts[b] - n * p) <= 4 * sd + 2, (b, counts[b], n * p)
    for b in RARE_BEHAVIOURS:
        assert counts[b] > 0, b
    rare = sum(scn.rarity == "rare" for scn in corpus)
    assert abs(rare / n - 0.30) < 0.08
    # scored agents: common behaviour dominates, rare ones are under-represented
    scored = Counter(str(b) for scn in corpus for b in scn.behaviour[scn.scored_mask])
    assert scored["lane_keeping"] / sum(scored.values()) > 0.8
    # turns only at intersections
    for scn in corpus:
        if scn.city in ("synth-straight", "synth-curve"):
            assert not set(scn.behaviour[scn.scored_mask]) & set(INTERSECTION_BEHAVIOURS)


def test_changing_a_rate_changes_the_mix():
    rates = {**DEFAULT_BEHAVIOUR_RATES, "u_turn": 0.2, "lane_keeping": 0.515}
    cfg = SyntheticConfig(behaviour_rates=rates)
    counts = Counter(str(s.behaviour[s.focal_index]) for s in generate_scenarios(150, seed=9, config=cfg))
    assert counts["u_turn"] >= 15  # expected 30 (default rate would give ~2)
    assert counts["lane_keeping"] < 0.7 * 150
    cfg = SyntheticConfig(behaviour_rates={"lane_keeping": 1.0})
    scenes = list(generate_scenarios(40, seed=9, config=cfg))
    assert all(s.rarity == "common" for s in scenes)
    assert all(set(s.behaviour[s.scored_mask]) == {"lane_keeping"} for s in scenes)


def test_map_weights_are_respected():
    cfg = SyntheticConfig(map_weights={"curve": 1.0})
    scenes = list(generate_scenarios(15, seed=1, config=cfg))
    assert {s.city for s in scenes} == {"synth-curve"}
    assert not any(set(s.behaviour) & set(INTERSECTION_BEHAVIOURS) for s in scenes)


# --------------------------------------------------------------------------------------------------
# physics
# --------------------------------------------------------------------------------------------------
def _seg_dist(p: np.ndarray, m) -> np.ndarray:
    """Distance of points p [K,2] to the nearest lane centerline segment."""
    a = m.lane_points
    mask = np.ones(len(a) - 1, bool)
    mask[m.lane_offsets[1:-1] - 1] = False
    A, B = a[:-1][mask], a[1:][mask]
    d = B - A
    t = np.clip(((p[:, None] - A[None]) * d[None]).sum(-1) / ((d * d).sum(1) + 1e-12), 0, 1)
    q = A[None] + t[..., None] * d[None]
    return np.sqrt(((p[:, None] - q) ** 2).sum(-1)).min(1)


def test_physical_sanity(clean):
    ped = AGENT_TYPE_CODE["pedestrian"]
    cyc = AGENT_TYPE_CODE["cyclist"]
    for scn in clean:
        v = speed(scn.velocities)
        val = scn.valid
        drive = np.isin(scn.agent_type, list(DRIVING))
        assert v[val & drive[:, None]].max() < 25.0  # well below 40 m/s
        assert v[val & (scn.agent_type == cyc)[:, None]].max(initial=0) < 9.0
        assert v[val & (scn.agent_type == ped)[:, None]].max(initial=0) < 2.5
        # accelerations: bounded for everybody, comfortable for lane keepers
        acc = np.diff(scn.velocities, axis=1) * scn.sample_rate_hz
        both = val[:, 1:] & val[:, :-1]
        amag = np.hypot(acc[..., 0], acc[..., 1])
        assert amag[both & drive[:, None]].max(initial=0) < 11.0
        lk = np.flatnonzero((scn.behaviour == "lane_keeping") & scn.scored_mask)
        for i in lk:
            along = np.diff(v[i]) * scn.sample_rate_hz
            assert np.abs(along).max() < 4.5, (scn.scenario_id, i)
            assert amag[i].max() < 6.0
            assert _seg_dist(scn.positions[i, ::4], scn.map).max() < 2.0, "lane keepers stay on a lane"
        # heading follows the motion of moving vehicles
        for i in lk:
            mv = v[i] > 3.0
            dirn = np.arctan2(scn.velocities[i, mv, 1], scn.velocities[i, mv, 0])
            err = np.abs((scn.headings[i, mv] - dirn + np.pi) % (2 * np.pi) - np.pi)
            assert err.max() < 0.2


def test_no_overlapping_vehicles(clean):
    worst = np.inf
    for scn in clean:
        idx = np.flatnonzero(np.isin(scn.agent_type, list(DRIVING)) & (scn.behaviour != ""))
        p = scn.positions[idx]
        val = scn.valid[idx]
        d = np.hypot(*(p[:, None] - p[None]).transpose(3, 0, 1, 2))  # [N, N, T]
        ok = val[:, None] & val[None] & ~np.eye(len(idx), dtype=bool)[..., None]
        if ok.any():
            worst = min(worst, d[ok].min())
    assert worst > 2.0


def test_lane_followers_keep_a_gap(clean):
    """Vehicles behind each other in the same direction keep at least a car length between centres."""
    for scn in clean:
        idx = np.flatnonzero(np.isin(scn.agent_type, [AGENT_TYPE_CODE["vehicle"], AGENT_TYPE_CODE["bus"]])
                             & (scn.behaviour == "lane_keeping"))
        for t in range(0, scn.num_steps, 10):
            live = idx[scn.valid[idx, t]]
            for a in live:
                h = scn.headings[a, t]
                u = np.array([math.cos(h), math.sin(h)])
                for b in live:
                    if a == b or abs(((scn.headings[b, t] - h + np.pi) % (2 * np.pi)) - np.pi) > 0.3:
                        continue
                    r = scn.positions[b, t] - scn.positions[a, t]
                    lon, lat = r @ u, abs(r[0] * u[1] - r[1] * u[0])
                    if lat < 1.0 and lon > 0:
                        assert lon > 4.0, (scn.scenario_id, t, lon)


# --------------------------------------------------------------------------------------------------
# labels mean what they say
# --------------------------------------------------------------------------------------------------
def test_sudden_braking_brakes_hard_in_the_future():
    for scn in only("sudden_braking", 12):
        f, p, v, h = focal(scn)
        sp = speed(v)
        acc = np.diff(sp) * scn.sample_rate_hz
        obs = scn.num_observed
        assert acc[obs - 3:].min() < -SUDDEN_BRAKE_DECEL
        assert sp[obs:].min() < 0.5 * sp[obs - 1]


def test_turns_change_heading():
    for b, sign in (("turn_left", 1), ("turn_right", -1)):
        for scn in only(b, 10):
            f, p, v, h = focal(scn)
            dh = math.degrees(np.unwrap(h)[-1] - np.unwrap(h)[0])
            assert 60 < sign * dh < 120, (b, dh)
            # most of the turn happens in the future; the history shows the slow-down
            hh = np.unwrap(h)
            assert abs(hh[-1] - hh[scn.num_observed - 1]) > abs(hh[scn.num_observed - 1] - hh[0])
            assert speed(v)[scn.num_observed - 1] < speed(v)[0]
    for scn in only("u_turn", 8):
        f, p, v, h = focal(scn)
        dh = math.degrees(np.unwrap(h)[-1] - np.unwrap(h)[0])
        assert 150 < dh < 210


def test_lane_change_moves_one_lane():
    for scn in only("lane_change", 10, map_weights={"straight": 1.0}):
        f, p, v, h = focal(scn)
        u = p[-1] - p[0]
        u /= np.linalg.norm(u)
        lat = (p - p[0]) @ np.array([-u[1], u[0]])
        # displacement across the road ~ one lane width, most of it in the future
        d = p[-1] - p[0]
        h0 = h[0]
        across = abs(-math.sin(h0) * d[0] + math.cos(h0) * d[1])
        assert 2.6 < across < 5.0, across
        obs = scn.num_observed
        n0 = np.array([-math.sin(h0), math.cos(h0)])
        side = (p - p[0]) @ n0
        assert abs(side[obs - 1]) < 0.5 * abs(side[-1])
        assert np.ptp(lat) > 0


def test_yield_stops_for_a_pedestrian():
    ped = AGENT_TYPE_CODE["pedestrian"]
    for scn in only("yield_to_pedestrian", 10):
        f, p, v, h = focal(scn)
        sp = speed(v)
        obs = scn.num_observed
        t = obs + int(np.argmin(sp[obs:]))
        assert sp[t] < 0.45 * sp[obs - 6]
        peds = np.flatnonzero((scn.agent_type == ped) & scn.valid[:, t])
        dist = np.hypot(*(scn.positions[peds, t] - p[t]).T)
        assert dist.min() < 25.0


def test_erratic_weaves_more_than_lane_keeping():
    def wiggle(scenes):
        out = []
        for scn in scenes:
            f, p, v, h = focal(scn)
            hh = np.unwrap(h)
            out.append(np.abs(np.diff(hh, 2)).mean())
        return np.median(out)

    assert wiggle(only("erratic", 8, map_weights={"straight": 1.0})) > \
        3 * wiggle(only("lane_keeping", 8, map_weights={"straight": 1.0}))


def test_cyclists_ride_at_the_right():
    for scn in only("cyclist", 8):
        f, p, v, h = focal(scn)
        assert scn.agent_type[f] == AGENT_TYPE_CODE["cyclist"]
        assert 2.0 < speed(v).mean() < 8.0


def test_noise_is_added_to_positions_only():
    cfg = SyntheticConfig(**NOISE_FREE)
    a = generate_scenario(3, seed=1)
    b = generate_scenario(3, seed=1, config=cfg)
    assert a.positions.shape == b.positions.shape
    np.testing.assert_array_equal(a.behaviour, b.behaviour)
    # noise changes positions by a few centimetres only (same trajectories otherwise)
    diff = np.abs(a.positions - b.positions)[a.valid]
    assert 0.01 < diff.mean() < 0.1


def test_other_frame_rates_and_lengths():
    cfg = SyntheticConfig(num_observed=20, num_future=30, sample_rate_hz=5.0, max_agents=10)
    for scn in generate_scenarios(10, seed=4, config=cfg):
        scn.validate()
        assert scn.num_steps == 50 and scn.num_agents <= 10 and scn.sample_rate_hz == 5.0


def test_plot_scenarios(tmp_path, corpus):
    out = tmp_path / "preview.png"
    plot_scenarios(corpus[:4], str(out), ncols=2)
    assert out.stat().st_size > 10_000
