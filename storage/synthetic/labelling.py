"""From simulated arc lengths to tracks: positions, validity, headings; the check that the focal
behaviour came out, and the labels the other agents earned."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from storage.exact_math import atan2
from storage.synthetic.config import SUDDEN_BRAKE_DECEL
from storage.synthetic.draft import SceneDraft, SceneRejected
from storage.synthetic.traffic import TrafficResult

_TURNS = ("turn_left", "turn_right", "u_turn")


@dataclass
class LabelledTracks:
    """The simulated vehicles as tracks, scene frame, [n, T] (positions and velocities [n, T, 2])."""

    positions: np.ndarray
    valid: np.ndarray
    headings: np.ndarray
    velocities: np.ndarray
    labels: list[str]
    scored: np.ndarray
    focal: int


def label_tracks(draft: SceneDraft, traffic: TrafficResult) -> LabelledTracks:
    """Tracks of ``draft``'s vehicles; raises SceneRejected (strict drafts) when the focal behaviour
    did not come out or a lane-keeping scene got a rare behaviour by accident."""
    pos, valid, heading, vel = _world_tracks(draft, traffic)
    labels = [v.label for v in draft.vehicles]
    focal = next(i for i, v in enumerate(draft.vehicles) if v.focal)
    _check_focal(draft, traffic, pos, valid, heading, focal)
    scored = _incidental_labels(draft, traffic, pos, valid, labels)
    n = len(labels)
    incidental = [labels[i] for i in range(n) if scored[i] and labels[i] != "lane_keeping"]
    if draft.strict and draft.vehicles[focal].label == "lane_keeping" and incidental:
        raise SceneRejected("incidental " + ",".join(incidental))
    _hide_unseen_turns(draft, traffic, valid, labels)
    _occlusion_gaps(draft, valid, scored)
    return LabelledTracks(pos, valid, heading, vel, labels, scored, focal)


def _world_tracks(draft: SceneDraft, traffic: TrafficResult) -> tuple[np.ndarray, ...]:
    """Positions [n, T, 2] (with lateral offsets and wander), validity, headings, velocities."""
    vehicles = draft.vehicles
    n, T = len(vehicles), draft.num_steps
    s = traffic.s
    lateral = np.stack([v.lateral_offset if v.lateral_offset is not None else np.zeros(T) for v in vehicles])
    lateral += np.array([v.wander_scale for v in vehicles])[:, None] * draft.lateral_wander(n)
    q = (s + traffic.offsets[:, None]).ravel()
    gx = np.concatenate([v.path.points[:, 0] for v in vehicles])
    gy = np.concatenate([v.path.points[:, 1] for v in vehicles])
    gc = np.concatenate([v.path.cos_heading for v in vehicles])
    gsn = np.concatenate([v.path.sin_heading for v in vehicles])
    x = np.interp(q, traffic.global_arc, gx).reshape(n, T)
    y = np.interp(q, traffic.global_arc, gy).reshape(n, T)
    c = np.interp(q, traffic.global_arc, gc).reshape(n, T)
    sn = np.interp(q, traffic.global_arc, gsn).reshape(n, T)
    norm = np.sqrt(c * c + sn * sn)
    c, sn = c / norm, sn / norm
    pos = np.stack([x - sn * lateral, y + c * lateral], -1)
    path_length = np.array([v.path.length for v in vehicles])
    valid = (s >= 0.0) & (s <= path_length[:, None])
    vel = np.gradient(pos, draft.dt, axis=1) if T > 1 else np.zeros_like(pos)
    speed = np.hypot(vel[..., 0], vel[..., 1])
    heading = np.where(speed > 1.0, atan2(vel[..., 1], vel[..., 0]), atan2(sn, c))
    return pos, valid, heading, vel


def _yielded(draft: SceneDraft, v: np.ndarray, t_on: int) -> bool:
    """Speed fell below max(2 m/s, 30 %) after ``t_on`` (less drop asked of short windows)."""
    keep = 1.0 - min(0.7, 0.13 * (draft.num_steps - 1 - t_on) * draft.dt)
    return bool(v[t_on:].min() < max(2.0, keep * v[t_on]))


def _check_focal(draft: SceneDraft, traffic: TrafficResult, pos: np.ndarray, valid: np.ndarray,
                 heading: np.ndarray, fi: int) -> None:
    """Raise SceneRejected when the focal agent is not fully observed or (strict) its behaviour
    did not happen on the simulated trajectory."""
    if not valid[fi].all():
        raise SceneRejected("focal not fully observed")
    focal = draft.vehicles[fi]
    behaviour = focal.label
    v, a = traffic.speed, traffic.accel
    future = slice(draft.last_observed + 1, draft.num_steps)
    dh = float(np.unwrap(heading[fi])[-1] - np.unwrap(heading[fi])[0])
    braking_from = max(draft.last_observed - 2, 0)
    checks = [
        (np.hypot(*(pos[fi, -1] - pos[fi, 0])) >= min(5.0, 1.5 * draft.window), "focal not moving"),
        (behaviour != "turn_left" or 0.95 < dh < 2.2, "left turn not completed"),
        (behaviour != "turn_right" or -2.2 < dh < -0.95, "right turn not completed"),
        (behaviour != "u_turn" or dh > 2.6, "u-turn not completed"),
        (behaviour != "sudden_braking" or a[fi, braking_from:].min() <= -SUDDEN_BRAKE_DECEL,
         "no hard braking"),
        (behaviour != "yield_to_pedestrian" or _yielded(draft, v[fi], focal.event_step), "no yield"),
        (behaviour != "erratic" or v[fi, future].mean() >= 3.0, "erratic vehicle stuck"),
        (behaviour in ("sudden_braking", "yield_to_pedestrian") or a[fi].min() > -3.5,
         "focal agent brakes hard"),
    ]
    for ok, why in checks:
        if not ok and draft.strict:
            raise SceneRejected(why)


def _incidental_labels(draft: SceneDraft, traffic: TrafficResult, pos: np.ndarray, valid: np.ndarray,
                       labels: list[str]) -> np.ndarray:
    """Relabel (in place) the vehicles that braked hard or yielded to a pedestrian; returns which
    stay scored (valid for all steps and moving)."""
    vehicles = draft.vehicles
    a = traffic.accel
    yielded = np.zeros(len(vehicles), bool)
    if traffic.pedestrian_pair_accel.size:
        lowest = traffic.pedestrian_pair_accel.min(0)
        for agent, low in zip(traffic.pedestrian_pair_agent, lowest):
            if low < -1.0:
                yielded[agent] = True
    scored = np.array([v.scored for v in vehicles])
    moving = np.hypot(*(pos[:, -1] - pos[:, 0]).T) >= min(2.0, 0.6 * draft.window)
    for i, v in enumerate(vehicles):
        if not v.scored or v.focal:
            if not v.scored and labels[i] == "lane_keeping" and v.agent_type != "cyclist":
                if a[i, valid[i]].min(initial=0.0) <= -SUDDEN_BRAKE_DECEL:
                    labels[i] = "sudden_braking"
                elif yielded[i]:
                    labels[i] = "yield_to_pedestrian"
            continue
        if not (valid[i].all() and moving[i]):
            scored[i] = False
            continue
        if a[i].min() <= -SUDDEN_BRAKE_DECEL:
            labels[i] = "sudden_braking"
        elif yielded[i]:
            labels[i] = "yield_to_pedestrian"
    return scored


def _hide_unseen_turns(draft: SceneDraft, traffic: TrafficResult, valid: np.ndarray,
                       labels: list[str]) -> None:
    """Context turners that never show their turn inside their visible window keep their lane."""
    for i, v in enumerate(draft.vehicles):
        if not v.scored and v.path.route.has_connector and labels[i] in _TURNS:
            cs, ce = v.path.segments[1].start, v.path.segments[2].start
            seen = traffic.s[i, valid[i]]
            if not seen.size or seen.max() < cs + 0.6 * (ce - cs) or seen.min() > cs + 0.4 * (ce - cs):
                labels[i] = "lane_keeping"


def _occlusion_gaps(draft: SceneDraft, valid: np.ndarray, scored: np.ndarray) -> None:
    """A gap of 3-14 steps in the context tracks drawn as occluded."""
    for i, v in enumerate(draft.vehicles):
        if v.occluded and not scored[i]:
            idx = np.flatnonzero(valid[i])
            if len(idx) > 30:
                g0 = int(draft.rng.integers(idx[5], idx[-15]))
                valid[i, g0: g0 + int(draft.rng.integers(3, 15))] = False
