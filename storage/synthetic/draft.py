"""A scene under construction: the map, the agents placed so far, and the rules for placing more.

Agents are placed one by one at t = 0; a new one is kept only when it fits among the others
(no overlapping boxes, car-following gaps respected on every lane it occupies).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from storage.synthetic.config import SyntheticConfig
from storage.synthetic.paths import LanePath
from storage.synthetic.road_network import RoadMap, Route
from storage.synthetic.vehicles import BIKE_LANE_KEY, OccupancyRow, Vehicle, draw_driver_params

SIM_DT = 0.2  # s, car-following step


class SceneRejected(Exception):
    """This attempt cannot realise the requested scene; the caller retries with fresh randomness."""


class StartOccupancy(NamedTuple):
    """Where a placed vehicle is on one lane at t = 0."""

    key: int
    s: float  # lane coordinate
    speed: float
    length: float
    time_headway: float
    min_gap: float


class PedestrianObstacle(NamedTuple):
    """A pedestrian on a crossing: drivers on ``lane`` stop before ``stop_at`` during these steps."""

    lane: int
    stop_at: float
    step_from: int
    step_to: int


class Pedestrian(NamedTuple):
    positions: np.ndarray  # [T, 2]
    valid: np.ndarray  # [T]
    heading: float  # used while standing


class SceneDraft:
    """State of one attempt at building a scene; ``strict`` False accepts a scene even if the focal
    behaviour did not come out."""

    def __init__(self, cfg: SyntheticConfig, rng: np.random.Generator, road: RoadMap, strict: bool = True):
        self.cfg = cfg
        self.rng = rng
        self.road = road
        self.strict = strict
        self.num_steps = cfg.num_steps
        self.dt = cfg.dt
        # the car-following model runs at 5 Hz (or finer when the output rate is below 5 Hz); the
        # output steps in between follow exactly from the piecewise-constant accelerations
        self.sim_dt = SIM_DT if self.dt <= SIM_DT else self.dt / math.ceil(self.dt / SIM_DT - 1e-9)
        self.num_sim_steps = int(math.ceil((self.num_steps - 1) * self.dt / self.sim_dt - 1e-9)) + 1
        self.last_observed = cfg.num_observed - 1
        self.window = (self.num_steps - 1) * self.dt  # s
        self.vehicles: list[Vehicle] = []
        self.pedestrians: list[Pedestrian] = []
        self.parked: list[tuple[float, float, float]] = []
        self.occupied: list[StartOccupancy] = []
        self.boxes: list[tuple[float, float, float, float]] = []  # t=0 poses: (x, y, heading, length)
        self.paths: dict[tuple, LanePath] = {}
        self.pedestrian_obstacles: list[PedestrianObstacle] = []
        self.focal: Vehicle | None = None
        self.focal_lanes: set[int] = set()
        self.context_routes: dict[bool, tuple] = {}  # cyclist? -> (routes, cumulative weights)
        self.vehicle_budget = 0

    # -- time --------------------------------------------------------------------------------------
    def sim_step(self, t_out: float) -> int:
        """Simulation step of output step ``t_out``."""
        return int(round(t_out * self.dt / self.sim_dt))

    def event_step(self, lo: float, hi: float, need_after: float = 0.0) -> int:
        """Output step of an event drawn uniformly lo..hi seconds after the last observed step."""
        t = self.last_observed + self.rng.uniform(lo, hi) / self.dt
        t_max = self.num_steps - 1 - need_after / self.dt
        return int(round(min(max(t, 1.0), max(t_max, 1.0))))

    # -- routes and vehicles -----------------------------------------------------------------------
    def path(self, route: Route) -> LanePath:
        p = self.paths.get(route.lanes)
        if p is None:
            p = self.paths[route.lanes] = LanePath(self.road, route)
        return p

    def new_vehicle(self, route: Route, agent_type: str, label: str) -> Vehicle:
        params = draw_driver_params(self.rng, agent_type, self.road.speed_limit)
        return Vehicle(self.path(route), agent_type, params, label)

    def pick(self, items: Sequence):
        return items[int(self.rng.integers(len(items)))]

    def green_routes(self, move: str | None = None) -> list[Route]:
        return [r for r in self.road.routes if self.road.is_green(r) and (move is None or r.move == move)]

    def red_routes(self) -> list[Route]:
        road = self.road
        return [r for r in road.routes if road.is_intersection and r.arm_in not in road.green_arms]

    def straight_routes(self) -> list[Route]:
        return [r for r in self.road.routes if r.move in ("road", "through") and self.road.is_green(r)]

    def ride_at_road_edge(self, veh: Vehicle, route: Route) -> None:
        """A cyclist keeps to the right: in the bike lane beside ``route`` or at the lane's edge."""
        veh.in_bike_lane = route.lanes[0] in self.road.bike_lane_beside
        w = self.road.lane_width
        offset = -(w / 2 + 0.9) if veh.in_bike_lane else -(w / 2 - 0.9)
        veh.lateral_offset = np.full(self.num_steps, offset)
        veh.wander_scale = 0.5

    def lateral_wander(self, n: int = 1) -> np.ndarray:
        """Slow lateral wobble of ``n`` drivers, [n, T] metres."""
        t = np.arange(self.num_steps) * self.dt
        rng = self.rng
        a = rng.uniform(0.03, 0.15, (n, 2))
        f = rng.uniform(0.04, 0.15, (n, 2))
        ph = rng.uniform(0, 2 * np.pi, (n, 2))
        return (a[:, :, None] * np.sin(2 * np.pi * f[:, :, None] * t + ph[:, :, None])).sum(1)

    # -- lane occupancy ----------------------------------------------------------------------------
    def occupancy_rows(self, veh: Vehicle, step_from: int = 0, step_to: int | None = None,
                       path: LanePath | None = None, lanes: Sequence[int] | None = None,
                       scales: Sequence[float] | None = None) -> list[OccupancyRow]:
        """Lane-occupancy rows of ``veh`` along ``path`` (default its own), optionally remapped onto
        parallel ``lanes`` (lane-change ghost) with arc-length ``scales``."""
        path = path or veh.path
        step_to = self.num_sim_steps if step_to is None else step_to
        rows = []
        for k, (lane_on_path, start, lo, hi) in enumerate(path.segments):
            lane = lane_on_path if lanes is None else lanes[k]
            scale = 1.0 if scales is None else scales[k]
            key = lane + (BIKE_LANE_KEY if veh.in_bike_lane else 0)
            rows.append(OccupancyRow(key, start, lo, hi, 0.0, scale, step_from, step_to, lane))
        return rows

    @staticmethod
    def start_lane_coordinate(veh: Vehicle, row: OccupancyRow) -> float | None:
        """Lane coordinate of ``veh`` on ``row`` at t = 0, None when the row does not hold it then."""
        if row.step_from > 0 or not (row.lo <= veh.s_start <= row.hi):
            return None
        return row.lane_offset + (veh.s_start - row.path_start) * row.scale

    def fits(self, veh: Vehicle, rows: list[OccupancyRow]) -> bool:
        """Does ``veh`` (s_start, speed, rows, lateral offset set) fit among the placed agents at t=0?"""
        x, y, h = veh.path.pose(veh.s_start)
        if veh.lateral_offset is not None and veh.lateral_offset[0] != 0.0:
            x, y = x - math.sin(h) * veh.lateral_offset[0], y + math.cos(h) * veh.lateral_offset[0]
        ch, sh = math.cos(h), math.sin(h)
        for (bx, by, _bh, bl) in self.boxes:
            dx, dy = bx - x, by - y
            along, lat = dx * ch + dy * sh, -dx * sh + dy * ch
            if abs(along) < 0.5 * (bl + veh.length) + 1.0 and abs(lat) < 2.3:
                return False
        for row in rows:
            sg = self.start_lane_coordinate(veh, row)
            if sg is None:
                continue
            for other in self.occupied:
                if other.key != row.key:
                    continue
                gap = abs(sg - other.s) - 0.5 * (veh.length + other.length)
                if sg < other.s:  # new vehicle behind
                    need = (veh.min_gap + veh.speed * veh.time_headway * 0.8
                            + max(0.0, veh.speed - other.speed) * 2.0)
                else:
                    need = (other.min_gap + other.speed * other.time_headway * 0.8
                            + max(0.0, other.speed - veh.speed) * 2.0)
                if gap < need:
                    return False
        return True

    def commit(self, veh: Vehicle, rows: list[OccupancyRow]) -> None:
        veh.occupancy = rows
        for row in rows:
            sg = self.start_lane_coordinate(veh, row)
            if sg is not None:
                self.occupied.append(StartOccupancy(row.key, sg, veh.speed, veh.length, veh.time_headway,
                                                    veh.min_gap))
        x, y, h = veh.path.pose(veh.s_start)
        if veh.lateral_offset is not None:
            x, y = x - math.sin(h) * veh.lateral_offset[0], y + math.cos(h) * veh.lateral_offset[0]
        self.boxes.append((x, y, h, veh.length))
        self.vehicles.append(veh)

    def settle(self, veh: Vehicle, speed_fraction: tuple[float, float] = (0.85, 1.0)) -> bool:
        """Give ``veh`` its starting speed and keep it if it fits on its own path's lanes."""
        self.init_speed(veh, speed_fraction)
        rows = self.occupancy_rows(veh)
        if not self.fits(veh, rows):
            return False
        self.commit(veh, rows)
        return True

    # -- starting state ----------------------------------------------------------------------------
    def free_ahead(self, veh: Vehicle) -> float:
        """Distance from the front of ``veh`` to the nearest standing thing ahead (red stop line or a
        standing vehicle on the same lane) at t=0."""
        best = np.inf
        lanes = self.road.lanes
        for lane, start, _lo, _hi in veh.path.segments:
            if lanes[lane].faces_red and veh.s_start <= start + lanes[lane].length:
                best = min(best, start + lanes[lane].length - 0.3 - veh.s_start - veh.length / 2)
        for row in self.occupancy_rows(veh):
            sg = self.start_lane_coordinate(veh, row)
            if sg is None:
                continue
            for other in self.occupied:
                if other.key == row.key and other.s > sg and other.speed < 0.5:
                    best = min(best, other.s - sg - 0.5 * (veh.length + other.length))
        return best

    def init_speed(self, veh: Vehicle, fraction: tuple[float, float] = (0.85, 1.0)) -> None:
        """A fraction of the speed the path allows, low enough to stop behind what stands ahead."""
        v = float(min(veh.desired_speed, np.interp(veh.s_start, veh.path.arc_length, veh.path.curve_speed)))
        v *= self.rng.uniform(*fraction)
        d = self.free_ahead(veh)
        if np.isfinite(d):
            v = min(v, math.sqrt(2 * 1.3 * max(d - veh.min_gap - 2.0, 0.0)))
        veh.speed = max(v, 0.0)

    def observed_range(self, veh: Vehicle, margin: float = 3.0) -> tuple[float, float] | None:
        """s_start range keeping ``veh`` on the map for the whole window (free-flow estimate)."""
        p = veh.path
        lo = margin
        t_end = np.interp(p.length - margin, p.arc_length, veh.travel_time) - self.window
        if t_end <= np.interp(lo, p.arc_length, veh.travel_time):
            return None
        return lo, float(np.interp(t_end, veh.travel_time, p.arc_length))

    def place_event(self, veh: Vehicle, s_event: float, t_event: int, t_min: int | None = None) -> bool:
        """Choose s_start so that (free flow) the vehicle is at ``s_event`` at output step ``t_event``;
        if the approach is too short, move the event earlier down to ``t_min``."""
        p = veh.path
        te = float(np.interp(s_event, p.arc_length, veh.travel_time))
        t_first = float(np.interp(3.0, p.arc_length, veh.travel_time))
        t_sec = t_event * self.dt
        if te - t_sec < t_first:
            if t_min is None or te - t_min * self.dt < t_first:
                return False
            t_sec = te - t_first
        t0 = te - t_sec
        veh.s_start = float(np.interp(t0, veh.travel_time, p.arc_length))
        t_end = np.interp(p.length - 3.0, p.arc_length, veh.travel_time)
        return t0 + self.window <= t_end
