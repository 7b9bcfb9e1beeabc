"""The four procedural map layouts (``MAP_KINDS``): a straight or curved multi-lane road, and a
3-way or 4-way intersection with connector lanes for every movement."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from storage.scenario import LaneType
from storage.synthetic.config import SyntheticConfig
from storage.synthetic.geometry import (
    GEOMETRY_STEP,
    bezier_connector,
    cumulative_length,
    reference_line,
    resample_polyline,
    wrap_angle,
)
from storage.synthetic.road_network import Crossing, CrossingEntry, Lane, RoadMap, Route

_FORWARD, _BACKWARD = ("rf",), ("rb",)  # lane groups of the two directions of a road
_PARKING_EXTRA = 2.6  # m of road width taken by a parking strip
_BIKE_EXTRA = 1.8  # m of road width taken by a bike lane


def build_road(kind: str, rng: np.random.Generator, cfg: SyntheticConfig, lane_width: float,
               speed_limit: float) -> RoadMap:
    """A "straight" (260-360 m) or "curve" (arc of radius 70-220 m between two straights) road."""
    road = RoadMap(kind, lane_width, speed_limit)
    w = lane_width
    lo, hi = cfg.lanes_per_direction
    n_fwd, n_bwd = int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))
    if kind == "straight":
        pieces = [("line", float(rng.uniform(260, 360)))]
    else:
        radius = float(rng.uniform(70, 220))
        angle = float(rng.uniform(math.radians(45), math.radians(110))) * (1 if rng.random() < 0.5 else -1)
        lead_in = float(rng.uniform(50, 100))
        pieces = [("line", lead_in), ("arc", radius, angle), ("line", float(rng.uniform(50, 100)))]
    ref, heading = reference_line(pieces)
    ref = ref - 0.5 * (ref.min(0) + ref.max(0))
    normal = np.stack([-np.sin(heading), np.cos(heading)], 1)
    road.has_bike_lanes = rng.random() < cfg.bike_lane_prob
    park = (not road.has_bike_lanes) and rng.random() < 0.5
    for sign, n, group in ((-1, n_fwd, _FORWARD), (1, n_bwd, _BACKWARD)):
        backward = sign > 0
        for j in range(n):
            p = ref + (sign * (j + 0.5) * w) * normal
            road.add_lane(Lane(p[::-1].copy() if backward else p, group=group, index_in_group=j))
        outer = road.groups[group][n - 1]
        if road.has_bike_lanes:
            p = ref + (sign * (n * w + 0.9)) * normal
            road.bike_lane_beside[outer] = road.add_lane(Lane(p[::-1].copy() if backward else p,
                                                              lane_type=LaneType.BIKE))
    road.routes = [Route((i,), "road", lane_index=ln.index_in_group,
                         approach_lanes=(n_fwd if ln.group == _FORWARD else n_bwd))
                   for i, ln in enumerate(road.lanes) if ln.lane_type == LaneType.VEHICLE]
    extra = _BIKE_EXTRA if road.has_bike_lanes else (_PARKING_EXTRA if park else 0.0)
    half_fwd, half_bwd = n_fwd * w + extra, n_bwd * w + extra
    for sign, half in ((-1, half_fwd), (1, half_bwd)):
        sidewalk = ref + (sign * (half + 2.5)) * normal
        road.sidewalks.append((sidewalk[0].copy(), sidewalk[-1].copy()))
    if park:
        for sign, n in ((-1, n_fwd), (1, n_bwd)):
            for k in np.arange(20, len(ref) - 20, 14):  # every 7 m
                p = ref[k] + sign * (n * w + 1.3) * normal[k]
                h = float(heading[k] + (np.pi if sign > 0 else 0.0))
                road.parking.append((float(p[0]), float(p[1]), h))
    _add_midblock_crossing(road, rng, ref, heading, normal, half_fwd, half_bwd)
    return road


def _add_midblock_crossing(road: RoadMap, rng: np.random.Generator, ref: np.ndarray, heading: np.ndarray,
                           normal: np.ndarray, half_fwd: float, half_bwd: float) -> None:
    k = int(rng.uniform(0.3, 0.7) * (len(ref) - 1))
    c, t, nn = ref[k], np.array([math.cos(heading[k]), math.sin(heading[k])]), normal[k]
    y0, y1 = -(half_fwd + 0.8), half_bwd + 0.8
    polygon = np.array([c + y0 * nn - 1.5 * t, c + y0 * nn + 1.5 * t, c + y1 * nn + 1.5 * t,
                        c + y1 * nn - 1.5 * t, c + y0 * nn - 1.5 * t])
    ya, yb = -(half_fwd + 2.5), half_bwd + 2.5
    entries = []
    for i, ln in enumerate(road.lanes):
        if ln.lane_type != LaneType.VEHICLE:
            continue
        backward = ln.group == _BACKWARD
        kk = len(ref) - 1 - k if backward else k
        stop_at = float(cumulative_length(ln.points[: kk + 1])[-1]) - 1.5 - 1.0
        y = (-1 if not backward else 1) * (ln.index_in_group + 0.5) * road.lane_width
        entries.append(CrossingEntry(i, stop_at, y - ya))
    road.crossings.append(Crossing(polygon, c + ya * nn, c + yb * nn, entries, -1))


@dataclass
class _Arms:
    """Geometry of the arms of an intersection (radii in metres from its centre)."""

    angle: np.ndarray  # direction of each arm from the centre
    lanes: list[int]  # lanes per direction on each arm
    half_width: list[float]
    park: bool
    length: np.ndarray
    r_connector: float  # where connectors start bending
    r_crossing: tuple[float, float]  # inner and outer edge of the crossings
    r_stop: float  # stop lines
    along: np.ndarray = field(init=False)  # unit vector along each arm, outwards
    across: np.ndarray = field(init=False)  # unit normal of each arm
    incoming: list[list[int]] = field(default_factory=list)
    outgoing: list[list[int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.along = np.stack([np.cos(self.angle), np.sin(self.angle)], 1)
        self.across = np.stack([-np.sin(self.angle), np.cos(self.angle)], 1)

    @property
    def sidewalk_extra(self) -> float:
        return _PARKING_EXTRA if self.park else 0.0


def build_intersection(kind: str, rng: np.random.Generator, cfg: SyntheticConfig, lane_width: float,
                       speed_limit: float) -> RoadMap:
    """A "three_way" (T) or "four_way" intersection, arms 110-160 m long."""
    road = RoadMap(kind, lane_width, speed_limit)
    road.num_arms = 4 if kind == "four_way" else 3
    arms = _draw_arms(road, rng, cfg)
    for k in range(road.num_arms):
        _add_arm(road, arms, k)
    for k in range(road.num_arms):
        for mm in range(road.num_arms):
            if mm == k:
                _add_uturn(road, arms, k)
            else:
                _add_connectors(road, arms, k, mm)
    _add_arm_crossings(road, rng, arms)
    road.incoming_lanes = arms.incoming
    return road


def _draw_arms(road: RoadMap, rng: np.random.Generator, cfg: SyntheticConfig) -> _Arms:
    n_arms = road.num_arms
    angle = np.arange(n_arms) * (np.pi / 2) + rng.uniform(-0.14, 0.14, n_arms)
    lo, hi = cfg.lanes_per_direction
    a0, a1 = (int(x) for x in rng.integers(lo, hi + 1, 2))
    lanes = [a0, a1, a0, a1] if n_arms == 4 else [a0, a1, a0]
    road.has_bike_lanes = rng.random() < cfg.bike_lane_prob
    extra = _BIKE_EXTRA if road.has_bike_lanes else 0.0
    half_width = [n * road.lane_width + extra for n in lanes]
    r_connector = max(half_width) * 1.12 + 2.5
    crossing_inner = r_connector + 0.5
    r_crossing = (crossing_inner, crossing_inner + 3.0)
    length = rng.uniform(110, 160, n_arms)
    park = (not road.has_bike_lanes) and rng.random() < 0.35
    return _Arms(angle, lanes, half_width, park, length, r_connector, r_crossing, r_crossing[1] + 1.0)


def _add_arm(road: RoadMap, arms: _Arms, k: int) -> None:
    """Approach and exit lanes (and bike lanes), sidewalks and parking of arm ``k``."""
    w = road.lane_width
    u, nv, length, r_stop = arms.along[k], arms.across[k], float(arms.length[k]), arms.r_stop
    npt = max(int(math.ceil(length / GEOMETRY_STEP)), 1)
    r = np.linspace(r_stop + length, r_stop, npt + 1)
    arc = np.linspace(0.0, length, npt + 1)
    inwards, outwards = r[:, None] * u, r[::-1, None] * u
    incoming, outgoing = [], []
    for j in range(arms.lanes[k]):
        side = ((j + 0.5) * w) * nv
        incoming.append(road.add_lane(Lane(inwards + side, group=("in", k), index_in_group=j,
                                           arc_length=arc)))
        outgoing.append(road.add_lane(Lane(outwards - side, group=("out", k), index_in_group=j,
                                           arc_length=arc)))
    if road.has_bike_lanes:
        offset = arms.lanes[k] * w + 0.9
        bike_in = Lane(inwards + offset * nv, lane_type=LaneType.BIKE, arc_length=arc)
        road.bike_lane_beside[incoming[-1]] = road.add_lane(bike_in)
        bike_out = Lane(outwards - offset * nv, lane_type=LaneType.BIKE, arc_length=arc)
        road.bike_lane_beside[outgoing[-1]] = road.add_lane(bike_out)
    arms.incoming.append(incoming)
    arms.outgoing.append(outgoing)
    for sign in (-1, 1):
        y = sign * (arms.half_width[k] + arms.sidewalk_extra + 2.5)
        road.sidewalks.append((arms.r_crossing[1] * u + y * nv + 0.5 * u, (r_stop + length) * u + y * nv))
    if arms.park:
        for rp in np.arange(r_stop + 25, r_stop + length - 10, 7.0):
            for sign in (-1, 1):
                p = rp * u + sign * (arms.lanes[k] * w + 1.3) * nv
                h = arms.angle[k] + (np.pi if sign > 0 else 0.0)
                road.parking.append((float(p[0]), float(p[1]), float(h)))


def _add_uturn(road: RoadMap, arms: _Arms, k: int) -> None:
    """U-turn: from the left-most incoming lane into the far outgoing lane of the same arm."""
    w, n = road.lane_width, arms.lanes[k]
    u, nv, r_stop = arms.along[k], arms.across[k], arms.r_stop
    y0, y1 = 0.5 * w, -(n - 0.5) * w
    radius, yc = (y0 - y1) / 2, (y0 + y1) / 2
    xc = arms.r_connector - 0.3 * radius
    th = np.linspace(np.pi / 2, 1.5 * np.pi, max(12, int(np.pi * radius / 0.25)))
    xs = np.concatenate([np.linspace(r_stop, xc, 8), xc + radius * np.cos(th), np.linspace(xc, r_stop, 8)])
    ys = np.concatenate([np.full(8, y0), yc + radius * np.sin(th), np.full(8, y1)])
    points = resample_polyline(xs[:, None] * u + ys[:, None] * nv, GEOMETRY_STEP)
    c = road.add_lane(Lane(points, is_intersection=True))
    road.routes.append(Route((arms.incoming[k][0], c, arms.outgoing[k][-1]), "uturn", k, k, 0, n, True))


def _add_connectors(road: RoadMap, arms: _Arms, k: int, mm: int) -> None:
    """Connector lanes from arm ``k`` to arm ``mm``: every lane for through, the inner-most for a
    left turn, the outer-most for a right turn."""
    n_in, n_out = arms.lanes[k], arms.lanes[mm]
    delta = float(wrap_angle(arms.angle[mm] - arms.angle[k] - np.pi))
    if abs(delta) < np.pi / 4:
        move = "through"
        pairs = [(j, j) for j in range(min(n_in, n_out))]
    elif delta > 0:
        move = "left"
        pairs = [(0, 0)]
    else:
        move = "right"
        pairs = [(n_in - 1, n_out - 1)]
    for ji, jo in pairs:
        a, b = road.lanes[arms.incoming[k][ji]], road.lanes[arms.outgoing[mm][jo]]
        points = bezier_connector(a.points[-1], -arms.along[k], b.points[0], arms.along[mm],
                                  move != "through")
        group = ("thr", k, mm) if move == "through" else None
        c = road.add_lane(Lane(points, is_intersection=True, group=group, index_in_group=ji))
        lanes = (arms.incoming[k][ji], c, arms.outgoing[mm][jo])
        road.routes.append(Route(lanes, move, k, mm, ji, n_in, True))


def _add_arm_crossings(road: RoadMap, rng: np.random.Generator, arms: _Arms) -> None:
    """A pedestrian crossing on nine arms in ten, between the stop line and the connectors."""
    w = road.lane_width
    rc0, rc1 = arms.r_crossing
    r_mid = 0.5 * (rc0 + rc1)
    for k in range(road.num_arms):
        if rng.random() > 0.9:
            continue
        u, nv = arms.along[k], arms.across[k]
        y0, y1 = -(arms.half_width[k] + 0.8), arms.half_width[k] + 0.8
        polygon = np.array([rc0 * u + y0 * nv, rc1 * u + y0 * nv, rc1 * u + y1 * nv, rc0 * u + y1 * nv,
                            rc0 * u + y0 * nv])
        to_sidewalk = arms.half_width[k] + arms.sidewalk_extra + 2.5
        ya, yb = -to_sidewalk, to_sidewalk
        entries = []
        for j in range(arms.lanes[k]):
            incoming, outgoing = arms.incoming[k][j], arms.outgoing[k][j]
            entries.append(CrossingEntry(incoming, road.lanes[incoming].length - 0.3, (j + 0.5) * w - ya))
            entries.append(CrossingEntry(outgoing, -(arms.r_stop - rc0) - 1.0, -(j + 0.5) * w - ya))
        road.crossings.append(Crossing(polygon, r_mid * u + ya * nv, r_mid * u + yb * nv, entries, k))
