"""Pedestrians: walking over a crossing (drivers yield to them) or along a sidewalk."""

from __future__ import annotations

import math

import numpy as np

from storage.synthetic.draft import Pedestrian, PedestrianObstacle, SceneDraft

PEDESTRIAN_AHEAD = 6.0  # m: drivers yield once a crossing pedestrian is this close to their lane centre


def add_crossing_pedestrian(draft: SceneDraft, crossing_index: int, forward: bool, walk_speed: float,
                            t_go: float) -> None:
    """A pedestrian stepping onto crossing ``crossing_index`` at ``t_go`` seconds (start -> end when
    ``forward``), and the obstacle it is for every lane it crosses that is not stopped by a red light."""
    road = draft.road
    crossing = road.crossings[crossing_index]
    a, b = (crossing.start, crossing.end) if forward else (crossing.end, crossing.start)
    span = float(np.hypot(*(b - a)))
    t = np.arange(draft.num_steps) * draft.dt
    u = np.clip(walk_speed * (t - t_go), 0.0, span + 2.0)
    direction = (b - a) / span
    pos = a + u[:, None] * direction
    wobble = draft.rng.uniform(-0.4, 0.4)
    pos = pos + wobble * np.array([-direction[1], direction[0]])
    draft.pedestrians.append(Pedestrian(pos, np.ones(draft.num_steps, bool),
                                        math.atan2(direction[1], direction[0])))
    # an obstacle while the pedestrian is between PEDESTRIAN_AHEAD before the lane centre and past the lane
    w = road.lane_width
    for lane, stop_at, offset in crossing.entries:
        if road.lanes[lane].faces_red:  # stopped by the red light anyway
            continue
        to_lane = offset if forward else span - offset
        t_a = t_go + (to_lane - PEDESTRIAN_AHEAD) / walk_speed
        t_b = t_go + (to_lane + w / 2 + 0.8) / walk_speed
        s_a = int(math.floor(t_a / draft.sim_dt))
        s_b = int(math.ceil(t_b / draft.sim_dt))
        if s_b <= 0 or s_a >= draft.num_sim_steps:
            continue
        draft.pedestrian_obstacles.append(PedestrianObstacle(lane, stop_at, max(s_a, 0),
                                                             min(s_b, draft.num_sim_steps)))


def add_sidewalk_pedestrian(draft: SceneDraft) -> None:
    """A pedestrian walking (or, one in five, standing) on a sidewalk; dropped when it is visible
    for fewer than 2 steps."""
    rng = draft.rng
    sidewalks = draft.road.sidewalks
    if not sidewalks:
        return
    p0, p1 = sidewalks[int(rng.integers(len(sidewalks)))]
    if rng.random() < 0.5:
        p0, p1 = p1, p0
    span = float(np.hypot(*(p1 - p0)))
    direction = (p1 - p0) / span
    t = np.arange(draft.num_steps) * draft.dt
    standing = rng.random() < 0.2
    walk_speed = 0.0 if standing else rng.uniform(0.9, 1.6)
    u = rng.uniform(0, span) + walk_speed * t
    pos = p0 + u[:, None] * direction
    lat = rng.uniform(-0.8, 0.8) + 0.1 * np.sin(2 * np.pi * rng.uniform(0.05, 0.2) * t + rng.uniform(0, 6))
    pos = pos + lat[:, None] * np.array([-direction[1], direction[0]])
    if standing:
        pos = pos + np.cumsum(rng.normal(0, 0.01, (draft.num_steps, 2)), 0)
    valid = (u >= 0) & (u <= span)
    if valid.sum() < 2:
        return
    heading = math.atan2(direction[1], direction[0]) + rng.uniform(-0.3, 0.3)
    draft.pedestrians.append(Pedestrian(pos, valid, heading))
