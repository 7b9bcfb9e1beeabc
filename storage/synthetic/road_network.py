"""The road network of one synthetic scene: lanes, routes through them, crossings, signal phase,
and its conversion to the stored :class:`~storage.scenario.VectorMap`.

Internal lanes are polylines GEOMETRY_STEP apart in a scene frame centred near the origin; the
stored map is thinned, cut into segments, rotated and shifted (:func:`to_vector_map`).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from storage.exact_math import atan2
from storage.scenario import LaneType, VectorMap
from storage.synthetic.config import SyntheticConfig
from storage.synthetic.geometry import GEOMETRY_STEP, cumulative_length, rotate


class Lane:
    """One lane centreline, in driving direction."""

    __slots__ = ("points", "arc_length", "length", "is_intersection", "lane_type", "group", "index_in_group",
                 "faces_red", "_headings")

    def __init__(self, points: np.ndarray, is_intersection: bool = False, lane_type: int = LaneType.VEHICLE,
                 group: tuple | None = None, index_in_group: int = 0, arc_length: np.ndarray | None = None):
        self.points = points
        self.arc_length = cumulative_length(points) if arc_length is None else arc_length
        self.length = float(self.arc_length[-1])
        self.is_intersection = is_intersection
        self.lane_type = int(lane_type)
        self.group = group  # lanes side by side in one direction share a group; index 0 is inner-most
        self.index_in_group = index_in_group
        self.faces_red = False  # an approach lane facing a red light
        self._headings = None

    def headings(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(unwrapped heading, cos, sin) per point, computed once."""
        if self._headings is None:
            d = np.diff(self.points, axis=0)
            hs = atan2(d[:, 1], d[:, 0])
            dh = np.diff(hs)
            if len(dh) and np.abs(dh).max() > np.pi:
                dh -= (2 * np.pi) * np.round(dh / (2 * np.pi))
                hs = hs[0] + np.concatenate([[0.0], np.cumsum(dh)])
            hp = np.empty(len(self.points))
            hp[0], hp[-1] = hs[0], hs[-1]
            hp[1:-1] = 0.5 * (hs[:-1] + hs[1:])
            self._headings = (hp, np.cos(hp), np.sin(hp))
        return self._headings


class Route:
    """A drivable sequence of lanes: one road lane, or approach lane -> connector -> exit lane."""

    __slots__ = ("lanes", "move", "arm_in", "arm_out", "lane_index", "approach_lanes", "has_connector")

    def __init__(self, lanes: tuple[int, ...], move: str, arm_in: int = -1, arm_out: int = -1,
                 lane_index: int = 0, approach_lanes: int = 1, has_connector: bool = False):
        self.lanes = lanes
        self.move = move  # "road", "through", "left", "right" or "uturn"
        self.arm_in, self.arm_out = arm_in, arm_out
        self.lane_index = lane_index  # of the first lane in its group (approach_lanes - 1: right-most)
        self.approach_lanes = approach_lanes
        self.has_connector = has_connector


class CrossingEntry(NamedTuple):
    """Where a pedestrian crossing cuts one lane."""

    lane: int
    stop_at: float  # lane coordinate of the obstacle a driver stops behind (m)
    offset: float  # position of the lane centre along the crossing, from its start (m)


class Crossing:
    __slots__ = ("polygon", "start", "end", "entries", "arm")

    def __init__(self, polygon: np.ndarray, start: np.ndarray, end: np.ndarray, entries: list[CrossingEntry],
                 arm: int):
        self.polygon = polygon  # closed 5-point outline
        self.start, self.end = start, end  # where pedestrians step on and off (on the sidewalks)
        self.entries = entries
        self.arm = arm  # intersection arm, -1 mid-block


class RoadMap:
    """Lanes, routes, crossings, sidewalks and parking spots of one scene, plus its signal phase."""

    def __init__(self, kind: str, lane_width: float, speed_limit: float):
        self.kind, self.lane_width, self.speed_limit = kind, lane_width, speed_limit
        self.lanes: list[Lane] = []
        self.routes: list[Route] = []
        self.crossings: list[Crossing] = []
        self.sidewalks: list[tuple[np.ndarray, np.ndarray]] = []
        self.parking: list[tuple[float, float, float]] = []  # (x, y, heading)
        self.groups: dict[tuple, dict[int, int]] = {}  # group -> index in group -> lane
        self.bike_lane_beside: dict[int, int] = {}  # vehicle lane -> bike lane beside it
        self.has_bike_lanes = False
        self.num_arms = 0
        self.incoming_lanes: list[list[int]] = []  # per arm, inner-most first
        self.green_arms: set[int] = set()
        self.phase = ""
        self.allowed_moves: set[str] = set()

    @property
    def is_intersection(self) -> bool:
        return self.num_arms > 0

    def add_lane(self, lane: Lane) -> int:
        self.lanes.append(lane)
        i = len(self.lanes) - 1
        if lane.group is not None:
            self.groups.setdefault(lane.group, {})[lane.index_in_group] = i
        return i

    def neighbour(self, lane: int, side: int) -> int | None:
        """The lane beside ``lane`` in the same direction (``side`` +1: one further out), or None."""
        ln = self.lanes[lane]
        if ln.group is None:
            return None
        return self.groups[ln.group].get(ln.index_in_group + side)

    def route_allowed(self, route: Route) -> bool:
        """May a vehicle be on ``route`` now (waiting at red counts; a green arm's banned move does not)?"""
        if not self.is_intersection:
            return True
        return route.arm_in not in self.green_arms or route.move in self.allowed_moves

    def is_green(self, route: Route) -> bool:
        if not self.is_intersection:
            return True
        return route.arm_in in self.green_arms and route.move in self.allowed_moves


def set_signal_phase(road: RoadMap, rng: np.random.Generator, need_move: str | None) -> bool:
    """Pick a signal phase (which arms are green, which movements allowed) offering ``need_move``."""
    n = road.num_arms
    for _ in range(8):
        if rng.random() < 0.55:
            # axis phase: two opposite arms green (3-way: the main road), through + right only
            if n == 4:
                k = int(rng.integers(0, 2))
                green = {k, k + 2}
            else:
                green = {0, 2}
            allowed = {"through", "right"}
            phase = "axis"
        else:
            green = {int(rng.integers(0, n))}
            allowed = {"through", "left", "right", "uturn"}
            phase = "split"
        moves = {r.move for r in road.routes if r.arm_in in green and r.move in allowed}
        if need_move is None or need_move in moves:
            road.green_arms, road.allowed_moves, road.phase = green, allowed, phase
            for k in range(n):
                for lane in road.incoming_lanes[k]:
                    road.lanes[lane].faces_red = k not in green
            return True
    return False


def _stored_point_indices(road: RoadMap, cfg: SyntheticConfig) -> tuple[list, list, list, list]:
    """Per stored segment: indices into the concatenated lane points, point count, flags, type."""
    stride = max(1, int(round(cfg.lane_point_spacing / GEOMETRY_STEP)))
    seg_points = max(2, int(round(cfg.lane_segment_length / (stride * GEOMETRY_STEP))))
    indices, counts, intersection, lane_type = [], [], [], []
    base = 0
    for ln in road.lanes:
        npts = len(ln.points)
        idx = np.arange(0, npts, stride)
        if idx[-1] != npts - 1:
            idx = np.append(idx, npts - 1)
        n = len(idx)
        nseg = max(1, int(math.ceil((n - 1) / seg_points)))
        cuts = np.linspace(0, n - 1, nseg + 1).round().astype(np.int64)
        for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
            indices.append(idx[a: b + 1] + base)
            counts.append(b - a + 1)
            intersection.append(ln.is_intersection)
            lane_type.append(ln.lane_type)
        base += npts
    return indices, counts, intersection, lane_type


def to_vector_map(road: RoadMap, cfg: SyntheticConfig, theta: float, shift: np.ndarray,
                  id_base: int) -> VectorMap:
    """The map as stored: centerlines every ~lane_point_spacing, cut into <= lane_segment_length
    polylines (neighbouring segments share their end point), rotated by theta and shifted."""
    indices, counts, intersection, lane_type = _stored_point_indices(road, cfg)
    all_points = np.concatenate([ln.points for ln in road.lanes])
    points = rotate(all_points[np.concatenate(indices)], theta) + shift
    num_lanes = len(counts)
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    num_crossings = len(road.crossings)
    if num_crossings:
        crossing_points = rotate(np.concatenate([c.polygon for c in road.crossings]), theta) + shift
        sizes = [len(c.polygon) for c in road.crossings]
        crossing_offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    else:
        crossing_points, crossing_offsets = np.zeros((0, 2)), np.zeros(1, np.int64)
    return VectorMap(
        lane_ids=np.arange(num_lanes, dtype=np.int64) + id_base,
        lane_points=points,
        lane_offsets=offsets,
        is_intersection=np.array(intersection, bool),
        lane_type=np.array(lane_type, np.int8),
        crossing_ids=np.arange(num_crossings, dtype=np.int64) + id_base + num_lanes,
        crossing_points=crossing_points,
        crossing_offsets=crossing_offsets,
    )
