"""Simulated road users (vehicles, buses, cyclists) and their Intelligent Driver Model parameters."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from storage.synthetic.paths import LanePath

BIKE_LANE_KEY = 100_000  # lane-key offset: cyclists in a bike lane only interact with each other


class OccupancyRow(NamedTuple):
    """A stretch of a path during which a vehicle occupies a lane (followers there react to it).

    A vehicle at path coordinate s is at lane coordinate ``lane_offset + (s - path_start) * scale``
    while ``lo <= s <= hi`` and the simulation step is in ``[step_from, step_to)``.
    """

    key: int  # lane index, + BIKE_LANE_KEY for cyclists in a bike lane
    path_start: float
    lo: float
    hi: float
    lane_offset: float
    scale: float  # lane length / path-lane length (a lane-change ghost on a parallel lane)
    step_from: int
    step_to: int
    lane: int  # the lane itself (obstacles are per lane)


class Vehicle:
    """One simulated vehicle, bus or cyclist driving along ``path``."""

    __slots__ = ("path", "s_start", "speed", "desired_speed", "time_headway", "min_gap", "max_accel",
                 "comfort_decel", "length", "agent_type", "label", "scored", "focal", "occupancy",
                 "lateral_offset", "accel_cap", "accel_noise", "in_bike_lane", "travel_time", "occluded",
                 "event_step", "wander_scale")

    def __init__(self, path: LanePath, agent_type: str, params: tuple, label: str):
        self.path = path
        self.agent_type = agent_type
        (self.desired_speed, self.time_headway, self.min_gap, self.max_accel, self.comfort_decel,
         self.length) = params
        self.label = label
        self.scored = False
        self.focal = False
        self.s_start = 0.0  # path coordinate at t = 0
        self.speed = 0.0  # at t = 0
        self.occupancy: list[OccupancyRow] = []
        self.lateral_offset: np.ndarray | None = None  # m left of the path, per output step
        self.accel_cap: np.ndarray | None = None  # per simulation step
        self.accel_noise: np.ndarray | None = None  # additive acceleration per simulation step
        self.in_bike_lane = False
        self.travel_time = path.free_flow_time(self.desired_speed)  # per path point
        self.occluded = False
        self.event_step = 0  # output step of the focal behaviour's event
        self.wander_scale = 1.0

    def set_desired_speed(self, desired_speed: float) -> None:
        self.desired_speed = desired_speed
        self.travel_time = self.path.free_flow_time(desired_speed)

    def free_flow_position(self, s_from: float, seconds: float) -> float:
        """Path coordinate ``seconds`` after being at ``s_from``, driving at free flow."""
        return float(np.interp(np.interp(s_from, self.path.arc_length, self.travel_time) + seconds,
                               self.travel_time, self.path.arc_length))


def draw_driver_params(rng: np.random.Generator, agent_type: str, speed_limit: float) -> tuple:
    """(desired speed m/s, time headway s, minimum gap m, max acceleration m/s^2, comfortable
    deceleration m/s^2, length m) of a new ``agent_type`` on a road with ``speed_limit``."""
    if agent_type == "bus":
        return (speed_limit * rng.uniform(0.75, 0.9), rng.uniform(1.5, 2.2), 3.0, rng.uniform(0.8, 1.2), 1.5,
                rng.uniform(11.0, 13.0))
    if agent_type == "cyclist":
        return (rng.uniform(3.5, 7.0), 1.0, 1.0, rng.uniform(0.8, 1.5), rng.uniform(1.5, 2.5), 1.8)
    return (speed_limit * rng.uniform(0.85, 1.15), rng.uniform(1.0, 1.8), rng.uniform(1.5, 3.0),
            rng.uniform(1.2, 2.0), rng.uniform(1.5, 2.5), rng.uniform(4.3, 5.2))
