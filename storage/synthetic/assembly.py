"""Assemble the stored :class:`~storage.scenario.Scenario` from a built scene: every agent's
track, track categories, a random rigid transform, agent order and ids, observation noise."""

from __future__ import annotations

import math

import numpy as np

from storage.exact_math import atan2
from storage.scenario import AGENT_TYPE_CODE, Scenario, TrackCategory
from storage.synthetic.config import RARE_BEHAVIOURS, SyntheticConfig
from storage.synthetic.draft import SceneDraft
from storage.synthetic.geometry import rotate, wrap_angle
from storage.synthetic.labelling import LabelledTracks
from storage.synthetic.road_network import to_vector_map


def assemble_scenario(draft: SceneDraft, tracks: LabelledTracks, cfg: SyntheticConfig, seed: int, index: int,
                      rng: np.random.Generator) -> Scenario:
    pos, valid, hd, vel, types, labels, scored = _all_agents(draft, tracks, cfg)
    cat, keep = _categories(valid, scored, tracks.focal, cfg)
    # random rigid transform of the whole scene, agent order and ids (noise is drawn last, so
    # configs that differ only in noise give the same scene)
    theta = float(rng.uniform(-np.pi, np.pi))
    dist = float(rng.uniform(*cfg.translation_range))
    phi = float(rng.uniform(-np.pi, np.pi))
    shift = np.array([dist * math.cos(phi), dist * math.sin(phi)])
    vmap = to_vector_map(draft.road, cfg, theta, shift, int(rng.integers(10_000_000, 90_000_000)))
    idx = np.flatnonzero(keep)
    idx = idx[rng.permutation(len(idx))]
    first_track_id = int(rng.integers(1000, 90000))
    pos, valid, hd, vel = pos[idx], valid[idx], hd[idx], vel[idx]
    if cfg.pos_noise_std:
        pos = pos + rng.normal(0.0, cfg.pos_noise_std, pos.shape)
    if cfg.heading_noise_std:
        hd = hd + rng.normal(0.0, cfg.heading_noise_std, hd.shape)
    if cfg.velocity_noise_std:
        vel = vel + rng.normal(0.0, cfg.velocity_noise_std, vel.shape)
    pos = rotate(pos, theta) + shift
    vel = rotate(vel, theta)
    hd = wrap_angle(hd + theta)
    invalid = ~valid
    pos[invalid] = 0.0
    hd[invalid] = 0.0
    vel[invalid] = 0.0
    behaviour = np.array([labels[i] for i in idx], dtype=object)
    cat = cat[idx]
    rare = any(b in RARE_BEHAVIOURS for b in behaviour[cat >= TrackCategory.SCORED])
    scn = Scenario(
        scenario_id=f"syn-{seed}-{index:08d}",
        track_ids=np.array([str(first_track_id + i) for i in range(len(idx))], dtype=object),
        agent_type=np.array([types[i] for i in idx], np.int8),
        category=cat,
        positions=pos,
        valid=valid,
        num_observed=cfg.num_observed,
        sample_rate_hz=cfg.sample_rate_hz,
        headings=hd,
        velocities=vel,
        map=vmap,
        source="synthetic",
        city=f"synth-{draft.road.kind}",
        behaviour=behaviour,
        rarity="rare" if rare else "common",
    )
    return scn.validate()


def _all_agents(draft: SceneDraft, tracks: LabelledTracks, cfg: SyntheticConfig) -> tuple:
    """Simulated vehicles, then pedestrians, then parked vehicles: positions [N, T, 2], validity,
    headings, velocities, type codes, labels, scored flags."""
    T, dt = cfg.num_steps, cfg.dt
    pos_l, valid_l, hd_l, vel_l = [tracks.positions], [tracks.valid], [tracks.headings], [tracks.velocities]
    types = [AGENT_TYPE_CODE[v.agent_type] for v in draft.vehicles]
    labels = list(tracks.labels)
    scored = list(tracks.scored)
    for p in draft.pedestrians:
        vel = np.gradient(p.positions, dt, axis=0)
        speed = np.hypot(vel[:, 0], vel[:, 1])
        hd = np.where(speed > 0.3, atan2(vel[:, 1], vel[:, 0]), p.heading)
        pos_l.append(p.positions[None])
        valid_l.append(p.valid[None])
        hd_l.append(hd[None])
        vel_l.append(vel[None])
        types.append(AGENT_TYPE_CODE["pedestrian"])
        labels.append("")
        scored.append(False)
    for x, y, h in draft.parked:
        pos_l.append(np.tile([x, y], (T, 1))[None])
        valid_l.append(np.ones((1, T), bool))
        hd_l.append(np.full((1, T), h))
        vel_l.append(np.zeros((1, T, 2)))
        types.append(AGENT_TYPE_CODE["vehicle"])
        labels.append("")
        scored.append(False)
    return (np.concatenate(pos_l), np.concatenate(valid_l), np.concatenate(hd_l), np.concatenate(vel_l),
            types, labels, np.array(scored, bool))


def _categories(valid: np.ndarray, scored: np.ndarray, focal: int,
                cfg: SyntheticConfig) -> tuple[np.ndarray, np.ndarray]:
    """Track category per agent, and which agents are kept (valid for >= 2 steps, or focal)."""
    T = cfg.num_steps
    last_observed = cfg.num_observed - 1
    cat = np.where(valid[:, last_observed] & (valid.sum(1) >= min(20, T)), TrackCategory.UNSCORED,
                   TrackCategory.FRAGMENT).astype(np.int8)
    cat[scored] = TrackCategory.SCORED
    cat[focal] = TrackCategory.FOCAL
    keep = valid.sum(1) >= 2
    keep[focal] = True
    return cat, keep
