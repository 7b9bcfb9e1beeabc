"""A route as one continuous path with arc length ``s``, and the speed a driver can hold along it."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from storage.synthetic.road_network import RoadMap, Route

PATH_EXTENSION = 400.0  # m of virtual straight lead-in / lead-out of every path, where agents enter / leave
COMFORT_LATERAL_ACCEL = 2.5  # m/s^2, sets curve speeds
CURVE_ANTICIPATION_DECEL = 2.0  # m/s^2 used to slow down ahead of curves
MAX_PATH_SPEED = 40.0  # m/s on straight stretches (the drivers' desired speed caps it well below)


class PathSegment(NamedTuple):
    """One lane of a path: where it starts on the path, and the path range it owns."""

    lane: int
    start: float  # path s of the lane's first point
    lo: float  # -inf for the first lane (the lead-in belongs to it)
    hi: float  # +inf for the last lane


class LanePath:
    """A route as one polyline with arc length s; s in [0, length] is on the map, beyond is virtual."""

    __slots__ = ("arc_length", "points", "cos_heading", "sin_heading", "curve_speed", "length", "segments",
                 "route")

    def __init__(self, road: RoadMap, route: Route):
        points, s, heading, cos_h, sin_h = self._join_lanes(road, route)
        self.length = float(s[-1])
        v_curve = self._curve_speed_limit(s, heading)
        d0 = np.array([cos_h[0], sin_h[0]])
        d1 = np.array([cos_h[-1], sin_h[-1]])
        self.points = np.concatenate([[points[0] - PATH_EXTENSION * d0], points,
                                      [points[-1] + PATH_EXTENSION * d1]])
        self.arc_length = np.concatenate([[-PATH_EXTENSION], s, [self.length + PATH_EXTENSION]])
        self.cos_heading = np.concatenate([[d0[0]], cos_h, [d1[0]]])
        self.sin_heading = np.concatenate([[d0[1]], sin_h, [d1[1]]])
        # the highest speed from which a driver still slows to every later curve's speed in time
        vl = np.concatenate([[MAX_PATH_SPEED], v_curve, [MAX_PATH_SPEED]])
        wv = vl * vl + 2 * CURVE_ANTICIPATION_DECEL * self.arc_length
        wmin = np.minimum.accumulate(wv[::-1])[::-1]
        self.curve_speed = np.sqrt(np.maximum(wmin - 2 * CURVE_ANTICIPATION_DECEL * self.arc_length, 0.0))
        self.route = route

    def _join_lanes(self, road: RoadMap, route: Route) -> tuple[np.ndarray, ...]:
        """Points, arc length, unwrapped heading, cos and sin of the route's lanes joined end to end
        (each lane after the first drops its first point, the previous lane's last)."""
        pts_l, s_l, h_l, c_l, sn_l, segments = [], [], [], [], [], []
        acc = 0.0
        num_lanes = len(route.lanes)
        h_off = 0.0
        for k, lane in enumerate(route.lanes):
            ln = road.lanes[lane]
            hp, c, sn = ln.headings()
            a = 0 if k == 0 else 1
            if k > 0:  # keep the heading continuous across lanes
                h_off = 2 * np.pi * round(float(h_l[-1][-1] - hp[0]) / (2 * np.pi))
            pts_l.append(ln.points[a:])
            s_l.append(ln.arc_length[a:] + acc)
            h_l.append(hp[a:] + h_off)
            c_l.append(c[a:])
            sn_l.append(sn[a:])
            lo = -np.inf if k == 0 else acc
            hi = np.inf if k == num_lanes - 1 else acc + ln.length
            segments.append(PathSegment(lane, acc, lo, hi))
            acc += ln.length
        self.segments = segments
        return tuple(np.concatenate(x) for x in (pts_l, s_l, h_l, c_l, sn_l))

    @staticmethod
    def _curve_speed_limit(s: np.ndarray, heading: np.ndarray) -> np.ndarray:
        ds = np.maximum(np.diff(s), 1e-6)
        ks = np.abs(np.diff(heading)) / ds
        kappa = np.empty(len(s))
        kappa[0], kappa[-1] = ks[0], ks[-1]
        kappa[1:-1] = np.maximum(ks[:-1], ks[1:])
        # widen curvature peaks by +-2 m so discretisation never underestimates it
        kk = kappa.copy()
        for sh in (1, 2, 3, 4):
            kk[sh:] = np.maximum(kk[sh:], kappa[:-sh])
            kk[:-sh] = np.maximum(kk[:-sh], kappa[sh:])
        return np.minimum(np.sqrt(COMFORT_LATERAL_ACCEL / np.maximum(kk, 1e-4)), MAX_PATH_SPEED)

    def segment_start(self, lane: int) -> float:
        for segment in self.segments:
            if segment.lane == lane:
                return segment.start
        raise KeyError(lane)

    def free_flow_time(self, desired_speed: float) -> np.ndarray:
        """Free-flow travel time to each path point from the start of the path (s = -PATH_EXTENSION)."""
        v = np.maximum(np.minimum(desired_speed, self.curve_speed), 0.3)
        return np.concatenate([[0.0], np.cumsum(np.diff(self.arc_length) * 2.0 / (v[:-1] + v[1:]))])

    def pose(self, s: float) -> tuple[float, float, float]:
        """(x, y, heading) at path coordinate ``s``."""
        ss = self.arc_length
        i = min(max(int(np.searchsorted(ss, s)) - 1, 0), len(ss) - 2)
        f = min(max((s - ss[i]) / (ss[i + 1] - ss[i]), 0.0), 1.0)
        (x0, y0), (x1, y1) = self.points[i], self.points[i + 1]
        c = self.cos_heading[i] + f * (self.cos_heading[i + 1] - self.cos_heading[i])
        sn = self.sin_heading[i] + f * (self.sin_heading[i + 1] - self.sin_heading[i])
        return float(x0 + f * (x1 - x0)), float(y0 + f * (y1 - y0)), math.atan2(sn, c)
