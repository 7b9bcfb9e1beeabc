"""The focal agent of a scene and how it shows its behaviour (turns, lane change, hard braking,
yielding to pedestrians, erratic driving, cycling, lane keeping).

Each ``_try_*`` draws one candidate and returns it placed, or None when it does not fit; the
random draws happen in a fixed order so a scene is a function of its random stream.
"""

from __future__ import annotations

import math

import numpy as np

from storage.exact_math import exp
from storage.synthetic.draft import SceneDraft, SceneRejected
from storage.synthetic.geometry import smoothstep
from storage.synthetic.pedestrians import PEDESTRIAN_AHEAD, add_crossing_pedestrian
from storage.synthetic.road_network import Route
from storage.synthetic.vehicles import Vehicle, draw_driver_params

TURN_MOVES = {"turn_left": "left", "turn_right": "right", "u_turn": "uturn"}
_FOCAL_TRIES = 12


def place_focal(draft: SceneDraft, behaviour: str) -> Vehicle:
    """Place the focal agent showing ``behaviour``; raises SceneRejected when it does not fit."""
    for _ in range(_FOCAL_TRIES):
        veh = _try_focal(draft, behaviour)
        if veh is not None:
            veh.scored = veh.focal = True
            draft.focal_lanes.update(veh.path.route.lanes)
            return veh
    raise SceneRejected(behaviour)


def _try_focal(draft: SceneDraft, behaviour: str) -> Vehicle | None:
    if behaviour in TURN_MOVES:
        return _try_turn(draft, behaviour)
    if behaviour == "cyclist":
        return _try_cyclist(draft)
    routes = draft.straight_routes()
    if behaviour == "lane_change":
        return _try_lane_change(draft, routes)
    if behaviour == "yield_to_pedestrian":
        return _try_yield(draft, routes)
    veh = draft.new_vehicle(draft.pick(routes), "vehicle", behaviour)
    span = draft.observed_range(veh)
    if span is None:
        return None
    veh.s_start = float(draft.rng.uniform(*span))
    if behaviour == "sudden_braking":
        return _try_sudden_braking(draft, veh)
    if behaviour == "erratic":
        _drive_erratically(draft, veh)
    return veh if draft.settle(veh) else None


def _try_turn(draft: SceneDraft, behaviour: str) -> Vehicle | None:
    """Enter the turn connector between -0.8 s and +1.4 s (left), -0.6 s and +1.8 s (right),
    -1.6 s and +0.4 s (U-turn) around the end of the observed window."""
    routes = draft.green_routes(TURN_MOVES[behaviour])
    if not routes:
        return None
    veh = draft.new_vehicle(draft.pick(routes), "vehicle", behaviour)
    s_connector = veh.path.segments[1].start
    if behaviour == "turn_left":
        t_event = draft.event_step(-0.8, 1.4, 4.4)
    elif behaviour == "turn_right":
        t_event = draft.event_step(-0.6, 1.8, 3.4)
    else:
        t_event = draft.event_step(-1.6, 0.4, 5.4)
    if not draft.place_event(veh, s_connector, t_event, t_min=max(1, t_event - 12)):
        return None
    veh.event_step = t_event
    return veh if draft.settle(veh, (0.95, 1.0)) else None


def _try_cyclist(draft: SceneDraft) -> Vehicle | None:
    """A cyclist in the right-most lane (or the bike lane beside it)."""
    routes = [r for r in draft.straight_routes() if r.lane_index == r.approach_lanes - 1]
    if not routes:
        return None
    route = draft.pick(routes)
    veh = draft.new_vehicle(route, "cyclist", "cyclist")
    draft.ride_at_road_edge(veh, route)
    span = draft.observed_range(veh)
    if span is None:
        return None
    veh.s_start = float(draft.rng.uniform(*span))
    return veh if draft.settle(veh) else None


def _try_lane_change(draft: SceneDraft, routes: list[Route]) -> Vehicle | None:
    """One lane width over 3.0-4.2 s starting between -0.8 s and +2.0 s, on a road lane."""
    road, rng = draft.road, draft.rng
    candidates = []
    for r in routes:
        for side in (-1, 1):
            if all(road.neighbour(lane, side) is not None for lane in r.lanes):
                candidates.append((r, side))
    if not candidates:
        return None
    route, side = draft.pick(candidates)
    veh = draft.new_vehicle(route, "vehicle", "lane_change")
    t_change = draft.event_step(-0.8, 2.0, 3.0)
    duration = int(round(rng.uniform(3.0, 4.2) / draft.dt))
    span = draft.observed_range(veh)
    if span is None:
        return None
    veh.s_start = float(rng.uniform(*span))
    # the change must happen on a road lane, not inside the intersection
    s_a = veh.free_flow_position(veh.s_start, max(t_change - 15, 0) * draft.dt)
    s_b = veh.free_flow_position(veh.s_start, (t_change + duration) * draft.dt)
    if road.is_intersection:
        conn0, conn1 = veh.path.segments[1].start, veh.path.segments[2].start
        if not (s_b < conn0 - 5 or s_a > conn1 + 5):
            return None
    setup_lane_change(draft, veh, side, t_change, duration, rng.uniform(0.2, 0.4))
    draft.init_speed(veh)
    if not draft.fits(veh, veh.occupancy):
        return None
    veh.event_step = t_change
    draft.commit(veh, veh.occupancy)
    return veh


def setup_lane_change(draft: SceneDraft, veh: Vehicle, side: int, t_change: int, duration: int,
                      drift: float) -> None:
    """``veh`` drives its path (target lane B); it starts on the parallel lanes A on ``side``
    (+1: A is right of B, the vehicle moves left) and moves over at output step ``t_change``,
    after an indicator-like ``drift`` (m) towards B."""
    road = draft.road
    lanes_a = [road.neighbour(lane, side) for lane in veh.path.route.lanes]
    scales = [road.lanes[a].length / road.lanes[b].length for a, b in zip(lanes_a, veh.path.route.lanes)]
    d_a = -side * road.lane_width  # A lies on the right (negative normal) when side = +1
    t = np.arange(draft.num_steps)
    pre = np.clip((t - (t_change - 15)) / 15.0, 0.0, 1.0) * drift
    progress = smoothstep((t - t_change) / max(duration, 1))
    veh.lateral_offset = (d_a - np.sign(d_a) * pre) * (1 - progress)
    veh.wander_scale = 0.5
    # followers on the target lane react once the vehicle is a third of the way over
    t_in = draft.sim_step(t_change + 0.3 * duration)
    veh.occupancy = (draft.occupancy_rows(veh, step_from=t_in)
                     + draft.occupancy_rows(veh, step_to=draft.sim_step(t_change + duration), lanes=lanes_a,
                                            scales=scales))


def _try_sudden_braking(draft: SceneDraft, veh: Vehicle) -> Vehicle | None:
    """4.5-8 m/s^2 down to 0-35 % of the speed from -0.2 s..+3.0 s, spontaneous or (half the
    scenes) after a slower vehicle cuts in from the adjacent lane."""
    road, rng = draft.road, draft.rng
    cut_in = rng.random() < 0.5
    lanes = veh.path.route.lanes
    sides = [sd for sd in (-1, 1) if all(road.neighbour(lane, sd) is not None for lane in lanes)]
    if cut_in and sides:
        t_cut = draft.event_step(0.0, 2.4, 4.0)
        t_brake = t_cut + int(round(0.6 / draft.dt))
    else:
        cut_in = False
        t_brake = draft.event_step(-0.2, 3.0, 2.5)
    v_brake = min(veh.desired_speed, float(np.interp(veh.free_flow_position(veh.s_start, t_brake * draft.dt),
                                                     veh.path.arc_length, veh.path.curve_speed)))
    if v_brake < 6.0:
        return None
    decel = rng.uniform(4.5, 8.0)
    v_end = v_brake * rng.uniform(0.0, 0.35)
    n_brake = int(math.ceil((v_brake - v_end) / decel / draft.sim_dt))
    hold = int(rng.uniform(1.0, 2.5) / draft.sim_dt)
    cap = np.full(draft.num_sim_steps, np.inf)
    s0 = draft.sim_step(t_brake)
    cap[s0: s0 + n_brake] = -decel
    cap[s0 + n_brake: s0 + n_brake + hold] = 0.0
    veh.accel_cap = cap
    veh.event_step = t_brake
    if not draft.settle(veh):
        return None
    if cut_in:
        _place_cutter(draft, veh, draft.pick(sides), t_cut)
    return veh


def _place_cutter(draft: SceneDraft, braker: Vehicle, side: int, t_cut: int) -> None:
    """A slower vehicle from the lane on ``side`` that moves in just ahead of ``braker``."""
    rng = draft.rng
    for _ in range(4):
        cutter = Vehicle(braker.path, "vehicle", draw_driver_params(rng, "vehicle", draft.road.speed_limit),
                         "lane_change")
        cutter.set_desired_speed(braker.desired_speed * rng.uniform(0.6, 0.8))
        t_b_sec = (t_cut + 6) * draft.dt
        s_b = braker.free_flow_position(braker.s_start, t_b_sec)
        s_target = (s_b + 0.5 * (braker.length + cutter.length) + braker.desired_speed * rng.uniform(0.5, 0.9)
                    + 3.0)
        te = float(np.interp(s_target, cutter.path.arc_length, cutter.travel_time))
        cutter.s_start = float(np.interp(te - t_b_sec, cutter.travel_time, cutter.path.arc_length))
        duration = int(round(rng.uniform(1.8, 2.6) / draft.dt))
        t_change = t_cut - int(round(0.8 / draft.dt))
        setup_lane_change(draft, cutter, side, t_change, duration, rng.uniform(0.2, 0.4))
        cutter.speed = float(min(cutter.desired_speed,
                                 np.interp(cutter.s_start, cutter.path.arc_length, cutter.path.curve_speed)))
        if draft.fits(cutter, cutter.occupancy):
            draft.commit(cutter, cutter.occupancy)
            return


def _drive_erratically(draft: SceneDraft, veh: Vehicle) -> None:
    """Weaving (0.4-1.0 m at 0.15-0.4 Hz) and jerky accelerations (+-2.5 m/s^2), ramping up from a
    third around the event step to full strength."""
    rng = draft.rng
    veh.set_desired_speed(veh.desired_speed * 1.1)
    t_ramp = draft.event_step(-1.5, 1.5)
    t = np.arange(draft.num_steps)
    ramp = 0.35 + 0.65 / (1 + exp(-(t - t_ramp) / 5.0))
    tt = t * draft.dt
    amp = rng.uniform(0.4, 1.0)
    f1, f2 = rng.uniform(0.15, 0.4), rng.uniform(0.25, 0.5)
    ph1, ph2 = rng.uniform(0, 2 * np.pi, 2)
    weave = amp * (0.75 * np.sin(2 * np.pi * f1 * tt + ph1) + 0.35 * np.sin(2 * np.pi * f2 * tt + ph2))
    veh.lateral_offset = ramp * weave
    n_sim, sim_dt = draft.num_sim_steps, draft.sim_dt
    nseg = int(math.ceil(n_sim / (0.8 / sim_dt))) + 2
    values = rng.uniform(-2.5, 2.5, nseg)
    idx = np.minimum((np.arange(n_sim) * sim_dt / 0.8).astype(int), nseg - 1)
    raw = values[idx]
    kernel = np.ones(5) / 5
    noise = np.convolve(np.concatenate([np.full(2, raw[0]), raw, np.full(2, raw[-1])]), kernel, "valid")
    ramp_sim = np.interp(np.arange(n_sim) * (sim_dt / draft.dt), t, ramp)
    veh.accel_noise = noise * ramp_sim
    veh.event_step = t_ramp


def _yield_candidates(draft: SceneDraft, routes: list[Route]) -> list[tuple]:
    road = draft.road
    candidates = []
    for r in routes:
        for ci, crossing in enumerate(road.crossings):
            for lane, stop_at, offset in crossing.entries:
                if lane in r.lanes and (not road.is_intersection or lane == r.lanes[0]):
                    candidates.append((r, ci, lane, stop_at, offset))
    return candidates


def _try_yield(draft: SceneDraft, routes: list[Route]) -> Vehicle | None:
    """Brake (~2-3 m/s^2) from -0.5 s..+1.5 s for one to three pedestrians stepping onto a
    crossing ahead, to a crawl or a stop before it."""
    rng = draft.rng
    candidates = _yield_candidates(draft, routes)
    if not candidates:
        return None
    route, ci, lane, stop_at, offset = draft.pick(candidates)
    veh = draft.new_vehicle(route, "vehicle", "yield_to_pedestrian")
    s_obstacle = veh.path.segment_start(lane) + stop_at
    t_on = draft.event_step(-0.5, 1.5, 3.0)
    v = min(veh.desired_speed, float(np.interp(s_obstacle - 40, veh.path.arc_length, veh.path.curve_speed)))
    decel = rng.uniform(1.6, 2.6)
    # short windows: brake harder so that the stop still happens before the end
    decel = min(max(decel, 0.6 * v / max((draft.num_steps - 1 - t_on) * draft.dt, 0.5)), 4.0)
    d_on = v * v / (2 * decel) + 0.3 * v + 3.0
    if not draft.place_event(veh, s_obstacle - veh.length / 2 - d_on, t_on, t_min=max(1, t_on - 8)):
        return None
    if not draft.settle(veh, (0.95, 1.0)):
        return None
    # the pedestrian reaches the point PEDESTRIAN_AHEAD metres before the lane centre at t_on
    crossing = draft.road.crossings[ci]
    span = float(np.hypot(*(crossing.end - crossing.start)))
    forward = rng.random() < 0.5
    to_lane = offset if forward else span - offset
    walk_speed = rng.uniform(1.0, 1.4)
    t_go = t_on * draft.dt - (to_lane - PEDESTRIAN_AHEAD) / walk_speed
    add_crossing_pedestrian(draft, ci, forward, walk_speed, t_go)
    # sometimes a small group walks behind the first pedestrian
    for _ in range(int(rng.random() < 0.4) + int(rng.random() < 0.15)):
        t_go += rng.uniform(0.6, 2.0)
        add_crossing_pedestrian(draft, ci, forward, walk_speed * rng.uniform(0.9, 1.1), t_go)
    veh.event_step = t_on
    return veh
