"""The other vehicles of a scene: scored lane keepers, queues at red lights, context traffic."""

from __future__ import annotations

import numpy as np

from storage.synthetic.draft import SceneDraft
from storage.synthetic.road_network import Route

_CONTEXT_MOVE_WEIGHTS = {"through": 3.0, "left": 1.0, "right": 1.0, "uturn": 0.08}
_MOVE_LABELS = {"road": "lane_keeping", "through": "lane_keeping", "left": "turn_left", "right": "turn_right",
                "uturn": "u_turn"}


def place_scored_lane_keeper(draft: SceneDraft) -> bool:
    """A scored vehicle driving normally, on a green route or (three in ten) towards a red light."""
    rng = draft.rng
    for _ in range(10):
        red_routes = [r for r in draft.red_routes() if r.move == "through"]
        green_routes = draft.straight_routes()
        red = bool(red_routes) and (not green_routes or rng.random() < 0.3)
        routes = red_routes if red else green_routes
        if not routes:
            return False
        route = draft.pick(routes)
        agent_type = "bus" if rng.random() < 0.05 else "vehicle"
        veh = draft.new_vehicle(route, agent_type, "lane_keeping")
        if red:
            stop = veh.path.segments[1].start
            if stop < 40:
                continue
            veh.s_start = float(rng.uniform(3.0, stop - 30.0))
        else:
            span = draft.observed_range(veh)
            if span is None:
                continue
            veh.s_start = float(rng.uniform(*span))
        draft.init_speed(veh)
        rows = draft.occupancy_rows(veh)
        if draft.fits(veh, rows):
            veh.scored = True
            draft.commit(veh, rows)
            return True
    return False


def place_queue(draft: SceneDraft) -> None:
    """Vehicles standing at red lights."""
    rng = draft.rng
    for route in draft.red_routes():
        if route.move != "through" or rng.random() > 0.45:
            continue
        stop = draft.path(route).segments[1].start
        front = stop - 0.3 - 1.0
        for _ in range(int(rng.integers(1, 4))):
            if len(draft.vehicles) >= draft.vehicle_budget:
                return
            agent_type = "bus" if rng.random() < 0.05 else "vehicle"
            veh = draft.new_vehicle(route, agent_type, "lane_keeping")
            veh.s_start = front - veh.length / 2
            veh.speed = 0.0
            rows = draft.occupancy_rows(veh)
            if veh.s_start < 0 or not draft.fits(veh, rows):
                break
            draft.commit(veh, rows)
            front = veh.s_start - veh.length / 2 - rng.uniform(2.0, 3.5)


def _context_routes(draft: SceneDraft, cyclist: bool) -> tuple[list[Route], np.ndarray]:
    """Routes context traffic may use and their cumulative weights, computed once per scene."""
    road = draft.road
    if cyclist not in draft.context_routes:
        if road.is_intersection:
            routes = [r for r in road.routes if road.route_allowed(r)]
            w = np.array([_CONTEXT_MOVE_WEIGHTS[r.move] for r in routes])
        else:
            routes = list(road.routes)
            w = np.ones(len(routes))
        if cyclist:
            keep = [i for i, r in enumerate(routes)
                    if r.lane_index == r.approach_lanes - 1 and r.move in ("road", "through", "right")]
            keep = [i for i in keep if routes[i].lanes[0] not in draft.focal_lanes] or keep
            routes = [routes[i] for i in keep]
            w = w[keep]
        draft.context_routes[cyclist] = (routes, np.cumsum(w) / w.sum() if len(routes) else w)
    return draft.context_routes[cyclist]


def place_context_vehicle(draft: SceneDraft, cyclist: bool = False) -> bool:
    """An unscored vehicle (or cyclist) somewhere on or entering the map, visible during the window."""
    rng, road = draft.rng, draft.road
    routes, cumulative = _context_routes(draft, cyclist)
    if not routes:
        return False
    for _ in range(6):
        route = routes[min(int(np.searchsorted(cumulative, rng.random(), side="right")), len(routes) - 1)]
        agent_type = "cyclist" if cyclist else ("bus" if rng.random() < 0.06 else "vehicle")
        label = "cyclist" if cyclist else _MOVE_LABELS[route.move]
        veh = draft.new_vehicle(route, agent_type, label)
        path = veh.path
        veh.s_start = float(rng.uniform(-60.0, path.length - 5.0))
        if road.is_intersection and road.lanes[route.lanes[0]].faces_red:
            stop = path.segments[1].start
            if stop - 2 < veh.s_start < path.segments[2].start + 5:
                continue
        # must be visible at some point of the window
        if veh.s_start < 0 and veh.free_flow_position(veh.s_start, draft.window - 2.0) < 0:
            continue
        if cyclist:
            draft.ride_at_road_edge(veh, route)
        # do not slow the focal agent down: drivers ahead of it on its lanes are not slower
        if draft.focal is not None and route.lanes[0] in draft.focal_lanes and not cyclist:
            veh.set_desired_speed(max(veh.desired_speed, draft.focal.desired_speed * 1.05))
        draft.init_speed(veh)
        rows = draft.occupancy_rows(veh)
        if draft.fits(veh, rows):
            veh.occluded = rng.random() < draft.cfg.occlusion_prob
            draft.commit(veh, rows)
            return True
    return False
