"""Procedural synthetic long-tail driving corpus, Argoverse-2 style (the embedded default dataset).

Every scene is a deterministic function of ``(seed, index)`` only, so shards can be generated in
parallel and any scene regenerated on its own::

    scn = generate_scenario(17, seed=0)                     # one scene
    for scn in generate_scenarios(1000, seed=0, start=0):   # a stream
        ...

What a scene holds
------------------
* **Map** (:class:`~storage.scenario.VectorMap`): one of four procedurally generated layouts
  (``MAP_KINDS``): a straight multi-lane road, a curved road (arc of radius 70-220 m), a 3-way
  (T) and a 4-way intersection. Roads have 2-3 lanes per direction of width 3.5-3.8 m; lane
  centerlines are stored as polylines with a point every ~1.5 m, cut into segments of <= 40 m.
  Intersections carry connector lanes (``is_intersection=True``) for through, left, right and
  U-turn movements; pedestrian crossings (closed 5-point polygons) sit at intersection arms and
  mid-block on roads; some roads carry bike lanes (``LaneType.BIKE``). The whole scene is rotated
  by a random angle and translated 300-5000 m from the origin (like real city coordinates), so
  models must be translation/rotation invariant.
* **Agents** (``min_agents``..``max_agents`` = 8..24 by default, moderately small so CPU training
  is feasible): vehicles, buses and cyclists are simulated along lane paths with the Intelligent
  Driver Model (desired speed, time headway, minimum gap, max acceleration, comfortable
  deceleration) following leaders on the same lanes, slowing for curves, stopping at red lights
  (a signal phase per intersection: one axis green, or one arm green "split phase") and yielding
  to pedestrians on crossings. Pedestrians walk along sidewalks or cross at crossings; a few
  vehicles are parked. Vehicles enter and leave the scene (partial validity masks); some
  context tracks have short occlusion gaps. T = ``num_observed`` + ``num_future`` = 50 + 60
  steps at 10 Hz.
* **Categories**: one ``FOCAL`` agent per scene carrying the scene's behaviour; ``SCORED``
  agents (focal included: ``min_scored``..``max_scored`` = 2..5) are vehicles/cyclists valid
  for all T steps and moving; other tracks are ``UNSCORED`` (valid at the last observed step
  and >= 20 steps) or ``FRAGMENT``.
* **Labels** (``Scenario.behaviour``): every vehicle / bus / cyclist gets the behaviour it shows
  over the 11 s window (one of ``BEHAVIOURS``); pedestrians and parked vehicles get "". Unscored
  context vehicles turn at intersections too (labelled ``turn_*`` when the turn is visible), so
  count behaviours over ``scored_mask`` only. ``Scenario.rarity`` is "rare" when any scored
  agent has a behaviour in ``RARE_BEHAVIOURS``, else "common". The focal behaviour is checked on
  the simulated trajectory (turn completed, hard braking happened, ...); a scene that does not
  realise it is redrawn from the same (seed, index) random stream.

Behaviour rates (``DEFAULT_BEHAVIOUR_RATES``)
---------------------------------------------
The rates are the distribution of the **focal agent's** behaviour, i.e. the fraction of scenes of
each kind; the defaults are exactly::

    lane_keeping         0.700      yield_to_pedestrian  0.030
    turn_left            0.060      cyclist              0.030
    turn_right           0.060      u_turn               0.015
    lane_change          0.050      erratic              0.015
    sudden_braking       0.040

so 70 % of scenes are "common" and 30 % "rare". The other scored agents drive normally
(``lane_keeping``); in rare scenes they are relabelled by what physics made them do (a follower
of a hard-braking focal agent that brakes harder than 4 m/s^2 becomes ``sudden_braking``, a
vehicle that stops for a crossing pedestrian ``yield_to_pedestrian``). Turns and U-turns need an
intersection: they are drawn only in intersection maps with their rate divided by the
intersection map weight, and the other behaviours are rescaled so the marginals equal the
configured rates exactly (requires sum(turn_left, turn_right, u_turn) <= intersection weight;
with no intersection map at all, turns and U-turns are dropped and the rest renormalised).

Default map weights (``DEFAULT_MAP_WEIGHTS``): straight 0.25, curve 0.15, three_way 0.25,
four_way 0.35.

How the rare behaviours look (timings relative to the end of the observed window, t = 5.0 s)
--------------------------------------------------------------------------------------------
* ``turn_left`` / ``turn_right``: the vehicle enters the turn connector between -0.8 s and
  +1.4 s (left) / -0.6 s and +1.8 s (right); cues in the history: it is in the left-most /
  right-most lane and decelerates (2 m/s^2) for the turn. Heading changes by ~90 degrees.
* ``u_turn``: from the left-most lane into the far lane of the same arm (entering the connector
  between -1.6 s and +0.4 s, slowing strongly before); heading changes by ~180 degrees.
* ``lane_change``: lateral move of one lane width over 3.0-4.2 s starting between -0.8 s and
  +2.0 s, preceded by a 0.2-0.4 m "indicator-like" drift towards the target lane.
* ``sudden_braking``: 4.5-8 m/s^2 braking starting between -0.2 s and +3.0 s down to 0-35 % of the
  speed, spontaneous (half the scenes) or after a slower vehicle cuts in from the adjacent lane
  (then up to 9 m/s^2; the cutter's drift starts ~0.8 s before it enters the lane).
* ``yield_to_pedestrian``: one to three pedestrians step onto a crossing ahead; the vehicle
  starts braking (~2-3 m/s^2) between -0.5 s and +1.5 s and slows to a crawl or stops before the
  crossing while they pass (typically to below 30 % of its speed). Other vehicles whose lane
  the pedestrians cross yield as well.
* ``erratic``: weaving (0.4-1.0 m at 0.15-0.4 Hz) and jerky accelerations (+-2.5 m/s^2), weak in
  the history and full strength in the future.
* ``cyclist``: a cyclist riding in the right-most lane (or the bike lane when there is one).

Observation noise (positions 0.05 m, headings 0.01 rad, velocities 0.05 m/s, all configurable) is
added to the recorded tracks, never to the labels. Positions / headings / velocities of invalid
steps are 0.

Size and speed (default config): ~16 agents per scene (3.5 scored), ~1 550 valid agent-steps and
~1 900 stored centerline points per scene (~87 KB per scene in a shard); ~150 scenes/s of CPU
time on one core (measured 2026-12 on the 2-core dev box; ~100-120/s wall-clock while it was
shared). The car-following model steps at 5 Hz, output steps in between are exact for its
piecewise-constant accelerations.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from storage.errors import SchemaError
from storage.scenario import AGENT_TYPE_CODE, LaneType, Scenario, TrackCategory, VectorMap

__all__ = [
    "BEHAVIOURS",
    "RARE_BEHAVIOURS",
    "INTERSECTION_BEHAVIOURS",
    "MAP_KINDS",
    "DEFAULT_BEHAVIOUR_RATES",
    "DEFAULT_MAP_WEIGHTS",
    "SUDDEN_BRAKE_DECEL",
    "SyntheticConfig",
    "generate_scenario",
    "generate_scenarios",
    "plot_scenarios",
]

DEFAULT_BEHAVIOUR_RATES: dict[str, float] = {
    "lane_keeping": 0.700,
    "turn_left": 0.060,
    "turn_right": 0.060,
    "lane_change": 0.050,
    "sudden_braking": 0.040,
    "yield_to_pedestrian": 0.030,
    "cyclist": 0.030,
    "u_turn": 0.015,
    "erratic": 0.015,
}
BEHAVIOURS: tuple[str, ...] = tuple(DEFAULT_BEHAVIOUR_RATES)
RARE_BEHAVIOURS: tuple[str, ...] = tuple(b for b in BEHAVIOURS if b != "lane_keeping")
INTERSECTION_BEHAVIOURS: tuple[str, ...] = ("turn_left", "turn_right", "u_turn")

DEFAULT_MAP_WEIGHTS: dict[str, float] = {"straight": 0.25, "curve": 0.15, "three_way": 0.25, "four_way": 0.35}
MAP_KINDS: tuple[str, ...] = tuple(DEFAULT_MAP_WEIGHTS)
_INTERSECTION_KINDS = ("three_way", "four_way")

SUDDEN_BRAKE_DECEL = 4.0  # m/s^2: a scored agent braking harder than this is labelled sudden_braking

# internal constants -----------------------------------------------------------------------------
_DS = 0.5  # internal geometry resolution (m)
_EXT = 400.0  # virtual straight lead-in / lead-out of every path (m), where agents enter / leave
_LOOKAHEAD = 150.0  # car-following interaction range (m)
_MAX_ATTEMPTS = 8
_A_LAT = 2.5  # comfortable lateral acceleration for curve speeds (m/s^2)
_B_CURVE = 2.0  # deceleration used to anticipate curves (m/s^2)
_SIM_DT = 0.2  # car-following step (s)
_PED_AHEAD = 6.0  # drivers yield once a crossing pedestrian is this close to their lane centre (m)
_BIKE_KEY = 100_000  # lane-key offset: cyclists in a bike lane only interact with each other


def _pairs(m: Mapping[str, float] | Sequence[tuple[str, float]] | None, names: Sequence[str], what: str,
           default: Mapping[str, float]) -> tuple[tuple[str, float], ...]:
    if m is None:
        m = default
    items = dict(m.items() if isinstance(m, Mapping) else m)
    unknown = sorted(set(items) - set(names))
    if unknown:
        raise ValueError(f"unknown {what} {unknown}; known: {list(names)}")
    vals = []
    for name in names:
        v = float(items.get(name, 0.0))
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{what} {name!r} must be a finite number >= 0, got {v}")
        vals.append(v)
    total = sum(vals)
    if total <= 0:
        raise ValueError(f"{what} must not all be 0")
    if abs(total - 1.0) > 1e-9:  # already-normalised weights are kept bit for bit (round trips)
        vals = [v / total for v in vals]
    return tuple(zip(names, vals))


def _range(v: Any, name: str, lo: float = 0.0) -> tuple[float, float]:
    a, b = (float(x) for x in v)
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b):
        raise ValueError(f"{name} must be (lo, hi) with {lo} <= lo <= hi, got {v}")
    return (a, b)


@dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the synthetic corpus. All fields have defaults; see the module docstring.

    ``behaviour_rates`` / ``map_weights`` accept a mapping (missing names count as 0) and are
    normalised to sum to 1; they are stored as tuples of ``(name, weight)`` so the config stays
    hashable. ``to_dict()`` / ``from_dict()`` round-trip through plain JSON types.
    """

    num_observed: int = 50
    num_future: int = 60
    sample_rate_hz: float = 10.0
    min_agents: int = 8
    max_agents: int = 24
    min_scored: int = 2  # scored agents per scene, the focal agent included
    max_scored: int = 5
    behaviour_rates: Any = None  # focal-behaviour distribution; None -> DEFAULT_BEHAVIOUR_RATES
    map_weights: Any = None  # None -> DEFAULT_MAP_WEIGHTS
    lanes_per_direction: tuple[int, int] = (2, 3)
    lane_width: tuple[float, float] = (3.5, 3.8)  # m
    speed_limit: tuple[float, float] = (11.0, 16.0)  # m/s, drawn per map (drivers vary +-15 %)
    max_pedestrians: int = 4
    max_parked: int = 3
    bike_lane_prob: float = 0.35
    occlusion_prob: float = 0.1  # context tracks with a short occlusion gap
    pos_noise_std: float = 0.05  # m
    heading_noise_std: float = 0.01  # rad
    velocity_noise_std: float = 0.05  # m/s
    translation_range: tuple[float, float] = (300.0, 5000.0)  # distance of the scene from the origin, m
    lane_point_spacing: float = 1.5  # m between stored centerline points
    lane_segment_length: float = 40.0  # m, stored lane polylines are cut into segments this long

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "behaviour_rates", _pairs(self.behaviour_rates, BEHAVIOURS, "behaviour rate",
                                           DEFAULT_BEHAVIOUR_RATES))
        s(self, "map_weights", _pairs(self.map_weights, MAP_KINDS, "map weight", DEFAULT_MAP_WEIGHTS))
        for name in ("num_observed", "num_future", "min_agents", "max_agents", "min_scored", "max_scored",
                     "max_pedestrians", "max_parked"):
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"{name} must be an integer, got {v!r}")
            s(self, name, int(v))
        if self.num_observed < 1 or self.num_future < 1:
            raise ValueError("num_observed and num_future must be >= 1")
        if not (math.isfinite(self.sample_rate_hz) and self.sample_rate_hz > 0):
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}")
        s(self, "sample_rate_hz", float(self.sample_rate_hz))
        if not 1 <= self.min_scored <= self.max_scored:
            raise ValueError("need 1 <= min_scored <= max_scored")
        if not 1 <= self.min_agents <= self.max_agents:
            raise ValueError("need 1 <= min_agents <= max_agents")
        if self.max_pedestrians < 0 or self.max_parked < 0:
            raise ValueError("max_pedestrians and max_parked must be >= 0")
        lo, hi = (int(x) for x in self.lanes_per_direction)
        if not 2 <= lo <= hi <= 4:
            raise ValueError(f"lanes_per_direction must satisfy 2 <= lo <= hi <= 4, got {self.lanes_per_direction}")
        s(self, "lanes_per_direction", (lo, hi))
        s(self, "lane_width", _range(self.lane_width, "lane_width", 2.5))
        if self.lane_width[1] > 5.0:
            raise ValueError("lane_width must be <= 5 m")
        s(self, "speed_limit", _range(self.speed_limit, "speed_limit", 3.0))
        if self.speed_limit[1] > 30.0:
            raise ValueError("speed_limit must be <= 30 m/s")
        s(self, "translation_range", _range(self.translation_range, "translation_range", 0.0))
        for name in ("bike_lane_prob", "occlusion_prob"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
            s(self, name, v)
        for name in ("pos_noise_std", "heading_noise_std", "velocity_noise_std"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
            s(self, name, v)
        for name in ("lane_point_spacing", "lane_segment_length"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= _DS):
                raise ValueError(f"{name} must be >= {_DS}, got {v}")
            s(self, name, v)
        # the intersection-only behaviours are drawn in intersection maps only; rescale the rest
        rates = dict(self.behaviour_rates)
        w_i = sum(w for k, w in self.map_weights if k in _INTERSECTION_KINDS)
        if w_i == 0 and any(rates[b] for b in INTERSECTION_BEHAVIOURS):
            # no intersections at all: turns and U-turns cannot happen, drop them
            s(self, "behaviour_rates", _pairs({k: (0.0 if k in INTERSECTION_BEHAVIOURS else v)
                                               for k, v in rates.items()}, BEHAVIOURS, "behaviour rate", {}))
            rates = dict(self.behaviour_rates)
        r_i = sum(rates[b] for b in INTERSECTION_BEHAVIOURS)
        if r_i > w_i + 1e-9:
            raise ValueError(f"turn_left + turn_right + u_turn rates ({r_i:.3f}) exceed the weight of "
                             f"intersection maps ({w_i:.3f}); they only happen at intersections")
        p_int = np.array([rates[b] / w_i if b in INTERSECTION_BEHAVIOURS else
                          rates[b] * (1 - r_i / w_i) / (1 - r_i) if r_i < 1 else 0.0
                          for b in BEHAVIOURS]) if w_i > 0 else np.zeros(len(BEHAVIOURS))
        p_road = np.array([0.0 if b in INTERSECTION_BEHAVIOURS else rates[b] / (1 - r_i) if r_i < 1 else 0.0
                           for b in BEHAVIOURS])
        s(self, "_p_int", p_int / p_int.sum() if p_int.sum() > 0 else p_int)
        s(self, "_p_road", p_road / p_road.sum() if p_road.sum() > 0 else p_road)

    # -- accessors ---------------------------------------------------------------------------------
    @property
    def num_steps(self) -> int:
        return self.num_observed + self.num_future

    @property
    def dt(self) -> float:
        return 1.0 / self.sample_rate_hz

    @property
    def behaviour_rate_dict(self) -> dict[str, float]:
        return dict(self.behaviour_rates)

    @property
    def map_weight_dict(self) -> dict[str, float]:
        return dict(self.map_weights)

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("behaviour_rates", "map_weights"):
                v = {k: float(w) for k, w in v}
            elif isinstance(v, tuple):
                v = list(v)
            out[f.name] = v
        return out

    @classmethod
    def from_dict(cls, d: Mapping[str, Any], where: str | None = None) -> "SyntheticConfig":
        """Inverse of :meth:`to_dict`; raises ``SchemaError`` on unknown keys or bad values."""
        if not isinstance(d, Mapping):
            raise SchemaError(where, f"synthetic config must be a mapping, got {type(d).__name__}",
                              "synthetic_config")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise SchemaError(where, f"unknown synthetic config keys {unknown}", "synthetic_config")
        kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items()}
        try:
            return cls(**kw)
        except (TypeError, ValueError) as e:
            raise SchemaError(where, f"bad synthetic config: {e}", "synthetic_config") from e


# =================================================================================================
# geometry
# =================================================================================================
def _cumlen(pts: np.ndarray) -> np.ndarray:
    d = np.diff(pts, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.sqrt((d * d).sum(1)))])


def _resample(pts: np.ndarray, ds: float) -> np.ndarray:
    s = _cumlen(pts)
    n = max(int(math.ceil(s[-1] / ds)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], 1)


def _ref_polyline(pieces: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """Reference line from ("line", L) / ("arc", R, signed angle) pieces at _DS spacing."""
    pts = [np.zeros((1, 2))]
    hds = [np.zeros(1)]
    x = y = h = 0.0
    for piece in pieces:
        if piece[0] == "line":
            length = piece[1]
            n = max(int(math.ceil(length / _DS)), 1)
            t = np.arange(1, n + 1) * (length / n)
            px, py, ph = x + t * math.cos(h), y + t * math.sin(h), np.full(n, h)
        else:
            r, ang = piece[1], piece[2]
            sg = 1.0 if ang > 0 else -1.0
            n = max(int(math.ceil(r * abs(ang) / _DS)), 1)
            a = np.arange(1, n + 1) * (ang / n)
            cx, cy = x - sg * r * math.sin(h), y + sg * r * math.cos(h)
            px, py, ph = cx + sg * r * np.sin(h + a), cy - sg * r * np.cos(h + a), h + a
        pts.append(np.stack([px, py], 1))
        hds.append(ph)
        x, y, h = float(px[-1]), float(py[-1]), float(ph[-1])
    return np.concatenate(pts), np.concatenate(hds)


def _bezier(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray, turn: bool) -> np.ndarray:
    dist = float(np.hypot(*(p3 - p0)))
    h0 = h3 = dist / 3.0
    if turn:
        m = np.array([[d0[0], d3[0]], [d0[1], d3[1]]])
        if abs(np.linalg.det(m)) > 1e-6:
            a, b = np.linalg.solve(m, p3 - p0)
            if a > 0.5 and b > 0.5:
                h0, h3 = 0.5523 * a, 0.5523 * b
    p1, p2 = p0 + h0 * d0, p3 - h3 * d3
    t = np.linspace(0.0, 1.0, max(24, int(dist / 0.6)))[:, None]
    c = ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + (t ** 3) * p3
    return _resample(c, _DS)


def _rot(v: np.ndarray, ang: float) -> np.ndarray:
    c, s = math.cos(ang), math.sin(ang)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def _wrap(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


# =================================================================================================
# map
# =================================================================================================
class _Lane:
    __slots__ = ("pts", "cum", "length", "inter", "ltype", "group", "j", "red", "_geo")

    def __init__(self, pts: np.ndarray, inter: bool = False, ltype: int = LaneType.VEHICLE,
                 group: tuple | None = None, j: int = 0, cum: np.ndarray | None = None):
        self.pts = pts
        self.cum = _cumlen(pts) if cum is None else cum
        self.length = float(self.cum[-1])
        self.inter = inter
        self.ltype = int(ltype)
        self.group = group
        self.j = j
        self.red = False  # an approach lane facing a red light
        self._geo = None

    def geo(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(unwrapped heading, cos, sin) per point, computed once."""
        if self._geo is None:
            d = np.diff(self.pts, axis=0)
            hs = np.arctan2(d[:, 1], d[:, 0])
            dh = np.diff(hs)
            if len(dh) and np.abs(dh).max() > np.pi:
                dh -= (2 * np.pi) * np.round(dh / (2 * np.pi))
                hs = hs[0] + np.concatenate([[0.0], np.cumsum(dh)])
            hp = np.empty(len(self.pts))
            hp[0], hp[-1] = hs[0], hs[-1]
            hp[1:-1] = 0.5 * (hs[:-1] + hs[1:])
            self._geo = (hp, np.cos(hp), np.sin(hp))
        return self._geo


class _Route:
    __slots__ = ("lanes", "move", "arm_in", "arm_out", "j", "n_in", "conn")

    def __init__(self, lanes: tuple[int, ...], move: str, arm_in: int = -1, arm_out: int = -1, j: int = 0,
                 n_in: int = 1, conn: int | None = None):
        self.lanes, self.move, self.arm_in, self.arm_out = lanes, move, arm_in, arm_out
        self.j, self.n_in, self.conn = j, n_in, conn


class _Crossing:
    __slots__ = ("poly", "a", "b", "entries", "arm")

    def __init__(self, poly, a, b, entries, arm):
        # entries: (lane index, obstacle lane coordinate, position of the lane centre along a->b)
        self.poly, self.a, self.b, self.entries, self.arm = poly, a, b, entries, arm


class _Map:
    def __init__(self, kind: str, w: float, vlim: float):
        self.kind, self.w, self.vlim = kind, w, vlim
        self.lanes: list[_Lane] = []
        self.routes: list[_Route] = []
        self.crossings: list[_Crossing] = []
        self.sidewalks: list[tuple[np.ndarray, np.ndarray]] = []
        self.parking: list[tuple[float, float, float]] = []
        self.groups: dict[tuple, dict[int, int]] = {}
        self.bike_of: dict[int, int] = {}  # vehicle lane -> bike lane beside it
        self.bike = False
        self.n_arms = 0
        self.green: set[int] = set()
        self.phase = ""
        self.allowed: set[str] = set()

    @property
    def intersection(self) -> bool:
        return self.n_arms > 0

    def add(self, lane: _Lane) -> int:
        self.lanes.append(lane)
        i = len(self.lanes) - 1
        if lane.group is not None:
            self.groups.setdefault(lane.group, {})[lane.j] = i
        return i

    def neighbour(self, li: int, side: int) -> int | None:
        ln = self.lanes[li]
        if ln.group is None:
            return None
        return self.groups[ln.group].get(ln.j + side)

    def route_ok(self, r: _Route) -> bool:
        if not self.intersection:
            return True
        return r.arm_in not in self.green or r.move in self.allowed

    def is_green(self, r: _Route) -> bool:
        return (not self.intersection) or (r.arm_in in self.green and r.move in self.allowed)


def _build_road(kind: str, rng: np.random.Generator, cfg: SyntheticConfig, w: float, vlim: float) -> _Map:
    m = _Map(kind, w, vlim)
    lo, hi = cfg.lanes_per_direction
    nf, nb = int(rng.integers(lo, hi + 1)), int(rng.integers(lo, hi + 1))
    if kind == "straight":
        pieces = [("line", float(rng.uniform(260, 360)))]
    else:
        r = float(rng.uniform(70, 220))
        ang = float(rng.uniform(math.radians(45), math.radians(110))) * (1 if rng.random() < 0.5 else -1)
        pieces = [("line", float(rng.uniform(50, 100))), ("arc", r, ang), ("line", float(rng.uniform(50, 100)))]
    ref, hd = _ref_polyline(pieces)
    ref = ref - 0.5 * (ref.min(0) + ref.max(0))
    nrm = np.stack([-np.sin(hd), np.cos(hd)], 1)
    m.bike = rng.random() < cfg.bike_lane_prob
    park = (not m.bike) and rng.random() < 0.5
    for sgn, n, grp in ((-1, nf, ("rf",)), (1, nb, ("rb",))):
        rev = sgn > 0
        for j in range(n):
            p = ref + (sgn * (j + 0.5) * w) * nrm
            m.add(_Lane(p[::-1].copy() if rev else p, group=grp, j=j))
        outer = m.groups[grp][n - 1]
        if m.bike:
            p = ref + (sgn * (n * w + 0.9)) * nrm
            m.bike_of[outer] = m.add(_Lane(p[::-1].copy() if rev else p, ltype=LaneType.BIKE))
    m.routes = [_Route((i,), "road", j=m.lanes[i].j, n_in=(nf if m.lanes[i].group == ("rf",) else nb))
                for i in range(len(m.lanes)) if m.lanes[i].ltype == LaneType.VEHICLE]
    extra = 1.8 if m.bike else (2.6 if park else 0.0)
    hw_f, hw_b = nf * w + extra, nb * w + extra
    # sidewalks (pedestrian paths) and parking
    for sgn, hwx in ((-1, hw_f), (1, hw_b)):
        sw = ref + (sgn * (hwx + 2.5)) * nrm
        m.sidewalks.append((sw[0].copy(), sw[-1].copy()))
    if park:
        for sgn, n in ((-1, nf), (1, nb)):
            idx = np.arange(20, len(ref) - 20, 14)  # every 7 m
            for k in idx:
                p = ref[k] + sgn * (n * w + 1.3) * nrm[k]
                m.parking.append((float(p[0]), float(p[1]), float(hd[k] + (np.pi if sgn > 0 else 0.0))))
    # mid-block crossing
    k = int(rng.uniform(0.3, 0.7) * (len(ref) - 1))
    c, t, nn = ref[k], np.array([math.cos(hd[k]), math.sin(hd[k])]), nrm[k]
    y0, y1 = -(hw_f + 0.8), hw_b + 0.8
    poly = np.array([c + y0 * nn - 1.5 * t, c + y0 * nn + 1.5 * t, c + y1 * nn + 1.5 * t,
                     c + y1 * nn - 1.5 * t, c + y0 * nn - 1.5 * t])
    ya, yb = -(hw_f + 2.5), hw_b + 2.5
    entries = []
    for li, ln in enumerate(m.lanes):
        if ln.ltype != LaneType.VEHICLE:
            continue
        rev = ln.group == ("rb",)
        kk = len(ref) - 1 - k if rev else k
        q = float(_cumlen(ln.pts[: kk + 1])[-1]) - 1.5 - 1.0
        y = (-1 if not rev else 1) * (ln.j + 0.5) * w
        entries.append((li, q, y - ya))
    m.crossings.append(_Crossing(poly, c + ya * nn, c + yb * nn, entries, -1))
    return m


def _build_intersection(kind: str, rng: np.random.Generator, cfg: SyntheticConfig, w: float, vlim: float) -> _Map:
    m = _Map(kind, w, vlim)
    n_arms = 4 if kind == "four_way" else 3
    m.n_arms = n_arms
    ang = np.arange(n_arms) * (np.pi / 2) + rng.uniform(-0.14, 0.14, n_arms)
    lo, hi = cfg.lanes_per_direction
    if n_arms == 4:
        a0, a1 = (int(x) for x in rng.integers(lo, hi + 1, 2))
        nl = [a0, a1, a0, a1]
    else:
        a0, a1 = (int(x) for x in rng.integers(lo, hi + 1, 2))
        nl = [a0, a1, a0]
    m.bike = rng.random() < cfg.bike_lane_prob
    extra = 1.8 if m.bike else 0.0
    hw = [n * w + extra for n in nl]
    r0 = max(hw) * 1.12 + 2.5
    rc0 = r0 + 0.5
    rc1 = rc0 + 3.0
    r_stop = rc1 + 1.0
    us = np.stack([np.cos(ang), np.sin(ang)], 1)
    ns = np.stack([-np.sin(ang), np.cos(ang)], 1)
    arm_len = rng.uniform(110, 160, n_arms)
    inc: list[list[int]] = []
    out: list[list[int]] = []
    park_arm = (not m.bike) and rng.random() < 0.35
    for k in range(n_arms):
        u, nv, length = us[k], ns[k], float(arm_len[k])
        npt = max(int(math.ceil(length / _DS)), 1)
        r = np.linspace(r_stop + length, r_stop, npt + 1)
        cum = np.linspace(0.0, length, npt + 1)
        ru, rr = r[:, None] * u, r[::-1, None] * u
        ik, ok = [], []
        for j in range(nl[k]):
            ik.append(m.add(_Lane(ru + ((j + 0.5) * w) * nv, group=("in", k), j=j, cum=cum)))
            ok.append(m.add(_Lane(rr - ((j + 0.5) * w) * nv, group=("out", k), j=j, cum=cum)))
        if m.bike:
            m.bike_of[ik[-1]] = m.add(_Lane(ru + (nl[k] * w + 0.9) * nv, ltype=LaneType.BIKE, cum=cum))
            m.bike_of[ok[-1]] = m.add(_Lane(rr - (nl[k] * w + 0.9) * nv, ltype=LaneType.BIKE, cum=cum))
        inc.append(ik)
        out.append(ok)
        sw_extra = 2.6 if park_arm else 0.0
        for sgn in (-1, 1):
            y = sgn * (hw[k] + sw_extra + 2.5)
            m.sidewalks.append((rc1 * u + y * nv + 0.5 * u, (r_stop + length) * u + y * nv))
        if park_arm:
            for rr in np.arange(r_stop + 25, r_stop + length - 10, 7.0):
                for sgn in (-1, 1):
                    p = rr * u + sgn * (nl[k] * w + 1.3) * nv
                    h = ang[k] + (np.pi if sgn > 0 else 0.0)
                    m.parking.append((float(p[0]), float(p[1]), float(h)))
    # connectors
    for k in range(n_arms):
        for mm in range(n_arms):
            if mm == k:
                # U-turn: from the left-most incoming lane into the far outgoing lane of the same arm
                u, nv = us[k], ns[k]
                y0, y1 = 0.5 * w, -(nl[k] - 0.5) * w
                ru, yc = (y0 - y1) / 2, (y0 + y1) / 2
                xc = r0 - 0.3 * ru
                th = np.linspace(np.pi / 2, 1.5 * np.pi, max(12, int(np.pi * ru / 0.25)))
                xs = np.concatenate([np.linspace(r_stop, xc, 8), xc + ru * np.cos(th), np.linspace(xc, r_stop, 8)])
                ys = np.concatenate([np.full(8, y0), yc + ru * np.sin(th), np.full(8, y1)])
                pts = _resample(xs[:, None] * u + ys[:, None] * nv, _DS)
                c = m.add(_Lane(pts, inter=True))
                m.routes.append(_Route((inc[k][0], c, out[k][-1]), "uturn", k, k, 0, nl[k], 1))
                continue
            delta = float(_wrap(ang[mm] - ang[k] - np.pi))
            if abs(delta) < np.pi / 4:
                move = "through"
                pairs = [(j, j) for j in range(min(nl[k], nl[mm]))]
            elif delta > 0:
                move = "left"
                pairs = [(0, 0)]
            else:
                move = "right"
                pairs = [(nl[k] - 1, nl[mm] - 1)]
            for ji, jo in pairs:
                a, b = m.lanes[inc[k][ji]], m.lanes[out[mm][jo]]
                pts = _bezier(a.pts[-1], -us[k], b.pts[0], us[mm], move != "through")
                grp = ("thr", k, mm) if move == "through" else None
                c = m.add(_Lane(pts, inter=True, group=grp, j=ji))
                m.routes.append(_Route((inc[k][ji], c, out[mm][jo]), move, k, mm, ji, nl[k], 1))
    # crossings at the arms
    rmid = 0.5 * (rc0 + rc1)
    for k in range(n_arms):
        if rng.random() > 0.9:
            continue
        u, nv = us[k], ns[k]
        sw_extra = 2.6 if park_arm else 0.0
        y0, y1 = -(hw[k] + 0.8), hw[k] + 0.8
        poly = np.array([rc0 * u + y0 * nv, rc1 * u + y0 * nv, rc1 * u + y1 * nv, rc0 * u + y1 * nv, rc0 * u + y0 * nv])
        ya, yb = -(hw[k] + sw_extra + 2.5), hw[k] + sw_extra + 2.5
        entries = []
        for j in range(nl[k]):
            entries.append((inc[k][j], m.lanes[inc[k][j]].length - 0.3, (j + 0.5) * w - ya))
            entries.append((out[k][j], -(r_stop - rc0) - 1.0, -(j + 0.5) * w - ya))
        m.crossings.append(_Crossing(poly, rmid * u + ya * nv, rmid * u + yb * nv, entries, k))
    m.arm_inc, m.arm_out, m.nl, m.arm_angles = inc, out, nl, ang
    return m


def _set_phase(m: _Map, rng: np.random.Generator, need_move: str | None) -> bool:
    """Pick a signal phase (which arms are green, which movements allowed) offering ``need_move``."""
    n = m.n_arms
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
        moves = {r.move for r in m.routes if r.arm_in in green and r.move in allowed}
        if need_move is None or need_move in moves:
            m.green, m.allowed, m.phase = green, allowed, phase
            for k in range(n):
                for li in m.arm_inc[k]:
                    m.lanes[li].red = k not in green
            return True
    return False


def _stored_map(m: _Map, cfg: SyntheticConfig, theta: float, tr: np.ndarray, id_base: int) -> VectorMap:
    """The map as stored: centerlines every ~lane_point_spacing, cut into <= lane_segment_length
    polylines (neighbouring segments share their end point), rotated by theta and shifted by tr."""
    stride = max(1, int(round(cfg.lane_point_spacing / _DS)))
    seg_pts = max(2, int(round(cfg.lane_segment_length / (stride * _DS))))
    idx_l, lens, inter, ltype = [], [], [], []
    base = 0
    for ln in m.lanes:
        npts = len(ln.pts)
        idx = np.arange(0, npts, stride)
        if idx[-1] != npts - 1:
            idx = np.append(idx, npts - 1)
        n = len(idx)
        nseg = max(1, int(math.ceil((n - 1) / seg_pts)))
        cuts = np.linspace(0, n - 1, nseg + 1).round().astype(np.int64)
        for a, b in zip(cuts[:-1].tolist(), cuts[1:].tolist()):
            idx_l.append(idx[a: b + 1] + base)
            lens.append(b - a + 1)
            inter.append(ln.inter)
            ltype.append(ln.ltype)
        base += npts
    all_pts = np.concatenate([ln.pts for ln in m.lanes])
    pts = _rot(all_pts[np.concatenate(idx_l)], theta) + tr
    nl = len(lens)
    offsets = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
    nc = len(m.crossings)
    if nc:
        cpts = _rot(np.concatenate([c.poly for c in m.crossings]), theta) + tr
        coff = np.concatenate([[0], np.cumsum([len(c.poly) for c in m.crossings])]).astype(np.int64)
    else:
        cpts, coff = np.zeros((0, 2)), np.zeros(1, np.int64)
    return VectorMap(
        lane_ids=np.arange(nl, dtype=np.int64) + id_base,
        lane_points=pts,
        lane_offsets=offsets,
        is_intersection=np.array(inter, bool),
        lane_type=np.array(ltype, np.int8),
        crossing_ids=np.arange(nc, dtype=np.int64) + id_base + nl,
        crossing_points=cpts,
        crossing_offsets=coff,
    )


# =================================================================================================
# paths
# =================================================================================================
class _Path:
    """A route as one polyline with arc length s; s in [0, L] is on the map, beyond is virtual."""

    __slots__ = ("s", "xy", "c", "sn", "va", "L", "segs", "route")

    def __init__(self, m: _Map, route: _Route):
        pts_l, s_l, h_l, c_l, sn_l, segs = [], [], [], [], [], []
        acc = 0.0
        nlanes = len(route.lanes)
        h_off = 0.0
        for k, li in enumerate(route.lanes):
            ln = m.lanes[li]
            hp, c, sn = ln.geo()
            a = 0 if k == 0 else 1
            if k > 0:  # keep the heading continuous across lanes
                h_off = 2 * np.pi * round(float(h_l[-1][-1] - hp[0]) / (2 * np.pi))
            pts_l.append(ln.pts[a:])
            s_l.append(ln.cum[a:] + acc)
            h_l.append(hp[a:] + h_off)
            c_l.append(c[a:])
            sn_l.append(sn[a:])
            lo = -np.inf if k == 0 else acc
            hi = np.inf if k == nlanes - 1 else acc + ln.length
            segs.append((li, acc, lo, hi))
            acc += ln.length
        pts = np.concatenate(pts_l)
        s = np.concatenate(s_l)
        uh = np.concatenate(h_l)
        c = np.concatenate(c_l)
        sn = np.concatenate(sn_l)
        self.L = float(s[-1])
        ds = np.maximum(np.diff(s), 1e-6)
        ks = np.abs(np.diff(uh)) / ds
        kappa = np.empty(len(s))
        kappa[0], kappa[-1] = ks[0], ks[-1]
        kappa[1:-1] = np.maximum(ks[:-1], ks[1:])
        # widen curvature peaks by +-2 m so discretisation never underestimates it
        kk = kappa.copy()
        for sh in (1, 2, 3, 4):
            kk[sh:] = np.maximum(kk[sh:], kappa[:-sh])
            kk[:-sh] = np.maximum(kk[:-sh], kappa[sh:])
        vlim = np.minimum(np.sqrt(_A_LAT / np.maximum(kk, 1e-4)), 40.0)
        d0 = np.array([c[0], sn[0]])
        d1 = np.array([c[-1], sn[-1]])
        self.xy = np.concatenate([[pts[0] - _EXT * d0], pts, [pts[-1] + _EXT * d1]])
        self.s = np.concatenate([[-_EXT], s, [self.L + _EXT]])
        self.c = np.concatenate([[d0[0]], c, [d1[0]]])
        self.sn = np.concatenate([[d0[1]], sn, [d1[1]]])
        vl = np.concatenate([[40.0], vlim, [40.0]])
        wv = vl * vl + 2 * _B_CURVE * self.s
        wmin = np.minimum.accumulate(wv[::-1])[::-1]
        self.va = np.sqrt(np.maximum(wmin - 2 * _B_CURVE * self.s, 0.0))
        self.segs = segs
        self.route = route

    def seg_start(self, li: int) -> float:
        for lane, ps, _, _ in self.segs:
            if lane == li:
                return ps
        raise KeyError(li)

    def ff_time(self, v0: float) -> np.ndarray:
        """Free-flow travel time from the start of the path (s=-_EXT) at desired speed v0."""
        v = np.maximum(np.minimum(v0, self.va), 0.3)
        return np.concatenate([[0.0], np.cumsum(np.diff(self.s) * 2.0 / (v[:-1] + v[1:]))])

    def pose(self, s: float) -> tuple[float, float, float]:
        ss = self.s
        i = min(max(int(np.searchsorted(ss, s)) - 1, 0), len(ss) - 2)
        f = min(max((s - ss[i]) / (ss[i + 1] - ss[i]), 0.0), 1.0)
        (x0, y0), (x1, y1) = self.xy[i], self.xy[i + 1]
        c = self.c[i] + f * (self.c[i + 1] - self.c[i])
        sn = self.sn[i] + f * (self.sn[i + 1] - self.sn[i])
        return float(x0 + f * (x1 - x0)), float(y0 + f * (y1 - y0)), math.atan2(sn, c)


# =================================================================================================
# agents
# =================================================================================================
class _Veh:
    __slots__ = ("path", "s0", "v", "v0", "th", "gap0", "amax", "b", "length", "vtype", "label", "scored",
                 "focal", "rows", "d", "cap", "noise", "bike", "tff", "occl", "meta", "wander")

    def __init__(self, path: _Path, vtype: str, params: tuple, label: str):
        self.path = path
        self.vtype = vtype
        self.v0, self.th, self.gap0, self.amax, self.b, self.length = params
        self.label = label
        self.scored = False
        self.focal = False
        self.s0 = 0.0
        self.v = 0.0
        self.rows: list[tuple] = []  # (lane key, ps, lo, hi, ls, sc, t0, t1, base lane)
        self.d: np.ndarray | None = None  # lateral offset per output step
        self.cap: np.ndarray | None = None  # acceleration cap per sim step
        self.noise: np.ndarray | None = None  # additive acceleration per sim step
        self.bike = False
        self.tff = path.ff_time(self.v0)
        self.occl = False
        self.meta: dict = {}
        self.wander = 1.0

    def s_at(self, s_init: float, t_sec: float) -> float:
        return float(np.interp(np.interp(s_init, self.path.s, self.tff) + t_sec, self.tff, self.path.s))


def _params(rng: np.random.Generator, vtype: str, vlim: float) -> tuple:
    if vtype == "bus":
        return (vlim * rng.uniform(0.75, 0.9), rng.uniform(1.5, 2.2), 3.0, rng.uniform(0.8, 1.2), 1.5,
                rng.uniform(11.0, 13.0))
    if vtype == "cyclist":
        return (rng.uniform(3.5, 7.0), 1.0, 1.0, rng.uniform(0.8, 1.5), rng.uniform(1.5, 2.5), 1.8)
    return (vlim * rng.uniform(0.85, 1.15), rng.uniform(1.0, 1.8), rng.uniform(1.5, 3.0), rng.uniform(1.2, 2.0),
            rng.uniform(1.5, 2.5), rng.uniform(4.3, 5.2))


def _smooth(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)


# =================================================================================================
# scene builder
# =================================================================================================
class _Fail(Exception):
    """This attempt cannot realise the requested scene; the caller retries with fresh randomness."""


class _Builder:
    def __init__(self, cfg: SyntheticConfig, rng: np.random.Generator, strict: bool = True):
        self.cfg = cfg
        self.rng = rng
        self.strict = strict  # False: accept the scene even if the focal behaviour did not come out
        self.T = cfg.num_steps
        self.dt = cfg.dt
        # the car-following model runs at 5 Hz (or finer when the output rate is below 5 Hz); the
        # output steps in between follow exactly from the piecewise-constant accelerations
        self.sdt = _SIM_DT if self.dt <= _SIM_DT else self.dt / math.ceil(self.dt / _SIM_DT - 1e-9)
        self.Ts = int(math.ceil((self.T - 1) * self.dt / self.sdt - 1e-9)) + 1
        self.tobs = cfg.num_observed - 1  # index of the last observed step
        self.window = (self.T - 1) * self.dt
        self.vehs: list[_Veh] = []
        self.peds: list[dict] = []
        self.parked: list[tuple[float, float, float]] = []
        self.occ: list[tuple] = []  # t=0 occupancy: (key, sigma, v, length, headway, gap0)
        self.boxes: list[tuple] = []  # t=0 poses: (x, y, h, length)
        self.paths: dict[tuple, _Path] = {}
        self.ped_obstacles: list[tuple] = []  # (lane, q, t0, t1)  sim steps
        self.focal_lanes: set[int] = set()
        self.ctx_routes: dict[bool, tuple] = {}  # cyclist? -> (routes, cumulative weights)

    # -- helpers -----------------------------------------------------------------------------------
    def ss(self, t_out: float) -> int:
        """Simulation step of output step ``t_out``."""
        return int(round(t_out * self.dt / self.sdt))

    def path(self, r: _Route) -> _Path:
        p = self.paths.get(r.lanes)
        if p is None:
            p = self.paths[r.lanes] = _Path(self.m, r)
        return p

    def ev(self, lo: float, hi: float, need_after: float = 0.0) -> int:
        """Output step of an event drawn uniformly lo..hi seconds after the last observed step."""
        t = self.tobs + self.rng.uniform(lo, hi) / self.dt
        t_max = self.T - 1 - need_after / self.dt
        return int(round(min(max(t, 1.0), max(t_max, 1.0))))

    def rows_for(self, veh: _Veh, t0: int = 0, t1: int | None = None, path: _Path | None = None,
                 lanes: Sequence[int] | None = None, scales: Sequence[float] | None = None) -> list[tuple]:
        """Lane-occupancy rows of ``veh`` along ``path`` (default its own), optionally remapped onto
        parallel ``lanes`` (lane-change ghost) with arc-length ``scales``."""
        path = path or veh.path
        t1 = self.Ts if t1 is None else t1
        rows = []
        for k, (li, ps, lo, hi) in enumerate(path.segs):
            lane = li if lanes is None else lanes[k]
            sc = 1.0 if scales is None else scales[k]
            key = lane + (_BIKE_KEY if veh.bike else 0)
            rows.append((key, ps, lo, hi, 0.0, sc, t0, t1, lane))
        return rows

    def sigma0(self, veh: _Veh, row: tuple) -> float | None:
        key, ps, lo, hi, ls, sc, t0, t1, base = row
        if t0 > 0 or not (lo <= veh.s0 <= hi):
            return None
        return ls + (veh.s0 - ps) * sc

    def fits(self, veh: _Veh, rows: list[tuple]) -> bool:
        """Does ``veh`` (s0, v, rows, d set) fit among the already placed agents at t=0?"""
        x, y, h = veh.path.pose(veh.s0)
        if veh.d is not None and veh.d[0] != 0.0:
            x, y = x - math.sin(h) * veh.d[0], y + math.cos(h) * veh.d[0]
        ch, sh = math.cos(h), math.sin(h)
        for (bx, by, _bh, bl) in self.boxes:
            dx, dy = bx - x, by - y
            along, lat = dx * ch + dy * sh, -dx * sh + dy * ch
            if abs(along) < 0.5 * (bl + veh.length) + 1.0 and abs(lat) < 2.3:
                return False
        for row in rows:
            sg = self.sigma0(veh, row)
            if sg is None:
                continue
            for key, s2, v2, l2, th2, g2 in self.occ:
                if key != row[0]:
                    continue
                gap = abs(sg - s2) - 0.5 * (veh.length + l2)
                if sg < s2:  # new vehicle behind
                    need = veh.gap0 + veh.v * veh.th * 0.8 + max(0.0, veh.v - v2) * 2.0
                else:
                    need = g2 + v2 * th2 * 0.8 + max(0.0, v2 - veh.v) * 2.0
                if gap < need:
                    return False
        return True

    def commit(self, veh: _Veh, rows: list[tuple]) -> None:
        veh.rows = rows
        for row in rows:
            sg = self.sigma0(veh, row)
            if sg is not None:
                self.occ.append((row[0], sg, veh.v, veh.length, veh.th, veh.gap0))
        x, y, h = veh.path.pose(veh.s0)
        if veh.d is not None:
            x, y = x - math.sin(h) * veh.d[0], y + math.cos(h) * veh.d[0]
        self.boxes.append((x, y, h, veh.length))
        self.vehs.append(veh)

    def free_ahead(self, veh: _Veh) -> float:
        """Distance from the front of ``veh`` to the nearest standing thing ahead (red stop line or a
        standing vehicle on the same lane) at t=0."""
        best = np.inf
        for li, ps, lo, hi in veh.path.segs:
            if self.m.lanes[li].red and veh.s0 <= ps + self.m.lanes[li].length:
                best = min(best, ps + self.m.lanes[li].length - 0.3 - veh.s0 - veh.length / 2)
        for row in self.rows_for(veh):
            sg = self.sigma0(veh, row)
            if sg is None:
                continue
            for key, s2, v2, l2, _, _ in self.occ:
                if key == row[0] and s2 > sg and v2 < 0.5:
                    best = min(best, s2 - sg - 0.5 * (veh.length + l2))
        return best

    def init_speed(self, veh: _Veh, frac: tuple[float, float] = (0.85, 1.0)) -> None:
        v = float(min(veh.v0, np.interp(veh.s0, veh.path.s, veh.path.va))) * self.rng.uniform(*frac)
        d = self.free_ahead(veh)
        if np.isfinite(d):
            v = min(v, math.sqrt(2 * 1.3 * max(d - veh.gap0 - 2.0, 0.0)))
        veh.v = max(v, 0.0)

    def observed_range(self, veh: _Veh, margin: float = 3.0) -> tuple[float, float] | None:
        """s0 range keeping ``veh`` on the map for the whole window (free-flow estimate)."""
        p = veh.path
        lo = margin
        t_end = np.interp(p.L - margin, p.s, veh.tff) - self.window
        if t_end <= np.interp(lo, p.s, veh.tff):
            return None
        return lo, float(np.interp(t_end, veh.tff, p.s))

    def new_veh(self, route: _Route, vtype: str, label: str) -> _Veh:
        return _Veh(self.path(route), vtype, _params(self.rng, vtype, self.m.vlim), label)

    def lateral_wander(self, n: int = 1) -> np.ndarray:
        t = np.arange(self.T) * self.dt
        rng = self.rng
        a = rng.uniform(0.03, 0.15, (n, 2))
        f = rng.uniform(0.04, 0.15, (n, 2))
        ph = rng.uniform(0, 2 * np.pi, (n, 2))
        return (a[:, :, None] * np.sin(2 * np.pi * f[:, :, None] * t + ph[:, :, None])).sum(1)

    # -- routes ------------------------------------------------------------------------------------
    def green_routes(self, move: str | None = None) -> list[_Route]:
        return [r for r in self.m.routes if self.m.is_green(r) and (move is None or r.move == move)]

    def red_routes(self) -> list[_Route]:
        return [r for r in self.m.routes if self.m.intersection and r.arm_in not in self.m.green]

    def straight_routes(self) -> list[_Route]:
        return [r for r in self.m.routes if r.move in ("road", "through") and self.m.is_green(r)]

    # -- focal behaviours --------------------------------------------------------------------------
    def place_event(self, veh: _Veh, s_event: float, t_event: int, t_min: int | None = None) -> bool:
        """Choose s0 so that (free flow) the vehicle is at ``s_event`` at output step ``t_event``;
        if the approach is too short, move the event earlier down to ``t_min``."""
        p = veh.path
        te = float(np.interp(s_event, p.s, veh.tff))
        t_first = float(np.interp(3.0, p.s, veh.tff))
        t_sec = t_event * self.dt
        if te - t_sec < t_first:
            if t_min is None or te - t_min * self.dt < t_first:
                return False
            t_sec = te - t_first
        t0 = te - t_sec
        veh.s0 = float(np.interp(t0, veh.tff, p.s))
        t_end = np.interp(p.L - 3.0, p.s, veh.tff)
        return t0 + self.window <= t_end

    def place_focal(self, beh: str) -> _Veh:
        rng, m = self.rng, self.m
        for _ in range(12):
            veh = self._try_focal(beh)
            if veh is not None:
                veh.scored = veh.focal = True
                self.focal_lanes.update(veh.path.route.lanes)
                return veh
        raise _Fail(beh)

    def _try_focal(self, beh: str) -> _Veh | None:
        rng, m = self.rng, self.m
        T = self.T
        if beh in ("turn_left", "turn_right", "u_turn"):
            move = {"turn_left": "left", "turn_right": "right", "u_turn": "uturn"}[beh]
            routes = self.green_routes(move)
            if not routes:
                return None
            r = routes[int(rng.integers(len(routes)))]
            veh = self.new_veh(r, "vehicle", beh)
            s_conn = veh.path.segs[1][1]
            if beh == "turn_left":
                te = self.ev(-0.8, 1.4, 4.4)
            elif beh == "turn_right":
                te = self.ev(-0.6, 1.8, 3.4)
            else:
                te = self.ev(-1.6, 0.4, 5.4)
            if not self.place_event(veh, s_conn, te, t_min=max(1, te - 12)):
                return None
            self.init_speed(veh, (0.95, 1.0))
            rows = self.rows_for(veh)
            if not self.fits(veh, rows):
                return None
            veh.meta["t_event"] = te
            self.commit(veh, rows)
            return veh
        if beh == "cyclist":
            routes = [r for r in self.straight_routes() if r.j == r.n_in - 1]
            if not routes:
                return None
            r = routes[int(rng.integers(len(routes)))]
            veh = self.new_veh(r, "cyclist", "cyclist")
            veh.bike = r.lanes[0] in m.bike_of
            rng_ = self.observed_range(veh)
            if rng_ is None:
                return None
            veh.s0 = float(rng.uniform(*rng_))
            off = -(m.w / 2 + 0.9) if veh.bike else -(m.w / 2 - 0.9)
            veh.d = np.full(self.T, off)
            veh.wander = 0.5
            self.init_speed(veh)
            rows = self.rows_for(veh)
            if not self.fits(veh, rows):
                return None
            self.commit(veh, rows)
            return veh
        # straight-driving behaviours
        routes = self.straight_routes()
        if beh == "lane_change":
            cand = []
            for r in routes:
                for side in (-1, 1):
                    if all(m.neighbour(li, side) is not None for li in r.lanes):
                        cand.append((r, side))
            if not cand:
                return None
            r, side = cand[int(rng.integers(len(cand)))]
            veh = self.new_veh(r, "vehicle", beh)
            t_lc = self.ev(-0.8, 2.0, 3.0)
            dur = int(round(rng.uniform(3.0, 4.2) / self.dt))
            rr = self.observed_range(veh)
            if rr is None:
                return None
            veh.s0 = float(rng.uniform(*rr))
            # the change must happen on a road lane, not inside the intersection
            s_a = veh.s_at(veh.s0, max(t_lc - 15, 0) * self.dt)
            s_b = veh.s_at(veh.s0, (t_lc + dur) * self.dt)
            if m.intersection:
                conn0, conn1 = veh.path.segs[1][1], veh.path.segs[2][1]
                if not (s_b < conn0 - 5 or s_a > conn1 + 5):
                    return None
            self.setup_lane_change(veh, side, t_lc, dur, rng.uniform(0.2, 0.4))
            self.init_speed(veh)
            if not self.fits(veh, veh.rows):
                return None
            veh.meta["t_event"] = t_lc
            self.commit(veh, veh.rows)
            return veh
        if beh == "yield_to_pedestrian":
            return self._try_yield(routes)
        r = routes[int(rng.integers(len(routes)))]
        veh = self.new_veh(r, "vehicle", beh)
        rr = self.observed_range(veh)
        if rr is None:
            return None
        veh.s0 = float(rng.uniform(*rr))
        if beh == "sudden_braking":
            return self._setup_braking(veh)
        if beh == "erratic":
            veh.v0 *= 1.1
            veh.tff = veh.path.ff_time(veh.v0)
            tr = self.ev(-1.5, 1.5)
            t = np.arange(T)
            ramp = 0.35 + 0.65 / (1 + np.exp(-(t - tr) / 5.0))
            tt = t * self.dt
            amp = rng.uniform(0.4, 1.0)
            f1, f2 = rng.uniform(0.15, 0.4), rng.uniform(0.25, 0.5)
            ph1, ph2 = rng.uniform(0, 2 * np.pi, 2)
            weave = amp * (0.75 * np.sin(2 * np.pi * f1 * tt + ph1) + 0.35 * np.sin(2 * np.pi * f2 * tt + ph2))
            veh.d = ramp * weave
            nseg = int(math.ceil(self.Ts / (0.8 / self.sdt))) + 2
            vals = rng.uniform(-2.5, 2.5, nseg)
            idx = np.minimum((np.arange(self.Ts) * self.sdt / 0.8).astype(int), nseg - 1)
            raw = vals[idx]
            ker = np.ones(5) / 5
            noise = np.convolve(np.concatenate([np.full(2, raw[0]), raw, np.full(2, raw[-1])]), ker, "valid")
            ramp_s = np.interp(np.arange(self.Ts) * (self.sdt / self.dt), t, ramp)
            veh.noise = noise * ramp_s
            veh.meta["t_event"] = tr
        self.init_speed(veh)
        rows = self.rows_for(veh)
        if not self.fits(veh, rows):
            return None
        self.commit(veh, rows)
        return veh

    def setup_lane_change(self, veh: _Veh, side: int, t_lc: int, dur: int, drift: float) -> None:
        """``veh`` drives its path (target lane B); it starts on the parallel lanes A on ``side``
        (+1: A is right of B, the vehicle moves left) and moves over at output step ``t_lc``."""
        m = self.m
        lanes_a = [m.neighbour(li, side) for li in veh.path.route.lanes]
        scales = [m.lanes[a].length / m.lanes[b].length for a, b in zip(lanes_a, veh.path.route.lanes)]
        d_a = -side * m.w  # A lies on the right (negative normal) when side = +1
        t = np.arange(self.T)
        pre = np.clip((t - (t_lc - 15)) / 15.0, 0.0, 1.0) * drift
        prog = _smooth((t - t_lc) / max(dur, 1))
        d = (d_a - np.sign(d_a) * pre) * (1 - prog)
        veh.d = d
        veh.wander = 0.5
        # followers on the target lane react once the vehicle is a third of the way over
        t_in = self.ss(t_lc + 0.3 * dur)
        veh.rows = self.rows_for(veh, t0=t_in) + self.rows_for(veh, t1=self.ss(t_lc + dur), lanes=lanes_a,
                                                               scales=scales)

    def _setup_braking(self, veh: _Veh) -> _Veh | None:
        rng, m = self.rng, self.m
        cut = rng.random() < 0.5
        sides = [sd for sd in (-1, 1) if all(m.neighbour(li, sd) is not None for li in veh.path.route.lanes)]
        if cut and sides:
            t_c = self.ev(0.0, 2.4, 4.0)
            t_b = t_c + int(round(0.6 / self.dt))
        else:
            cut = False
            t_b = self.ev(-0.2, 3.0, 2.5)
        v_b = min(veh.v0, float(np.interp(veh.s_at(veh.s0, t_b * self.dt), veh.path.s, veh.path.va)))
        if v_b < 6.0:
            return None
        b = rng.uniform(4.5, 8.0)
        v_end = v_b * rng.uniform(0.0, 0.35)
        n_b = int(math.ceil((v_b - v_end) / b / self.sdt))
        hold = int(rng.uniform(1.0, 2.5) / self.sdt)
        cap = np.full(self.Ts, np.inf)
        s0 = self.ss(t_b)
        cap[s0: s0 + n_b] = -b
        cap[s0 + n_b: s0 + n_b + hold] = 0.0
        veh.cap = cap
        veh.meta["t_event"] = t_b
        self.init_speed(veh)
        rows = self.rows_for(veh)
        if not self.fits(veh, rows):
            return None
        self.commit(veh, rows)
        if cut:
            side = sides[int(rng.integers(len(sides)))]
            self._place_cutter(veh, side, t_c)
        return veh

    def _place_cutter(self, braker: _Veh, side: int, t_c: int) -> None:
        rng = self.rng
        for _ in range(4):
            cut = _Veh(braker.path, "vehicle", _params(rng, "vehicle", self.m.vlim), "lane_change")
            cut.v0 = braker.v0 * rng.uniform(0.6, 0.8)
            cut.tff = cut.path.ff_time(cut.v0)
            t_b_sec = (t_c + 6) * self.dt
            s_b = braker.s_at(braker.s0, t_b_sec)
            s_target = s_b + 0.5 * (braker.length + cut.length) + braker.v0 * rng.uniform(0.5, 0.9) + 3.0
            te = float(np.interp(s_target, cut.path.s, cut.tff))
            cut.s0 = float(np.interp(te - t_b_sec, cut.tff, cut.path.s))
            dur = int(round(rng.uniform(1.8, 2.6) / self.dt))
            self.setup_lane_change(cut, side, t_c - int(round(0.8 / self.dt)), dur, rng.uniform(0.2, 0.4))
            cut.v = float(min(cut.v0, np.interp(cut.s0, cut.path.s, cut.path.va)))
            if self.fits(cut, cut.rows):
                cut.meta["cutter"] = True
                self.commit(cut, cut.rows)
                return

    def _try_yield(self, routes: list[_Route]) -> _Veh | None:
        rng, m = self.rng, self.m
        cands = []
        for r in routes:
            for ci, cr in enumerate(m.crossings):
                for li, q, ul in cr.entries:
                    if li in r.lanes and (not m.intersection or li == r.lanes[0]):
                        cands.append((r, ci, li, q, ul))
        if not cands:
            return None
        r, ci, li, q, ul = cands[int(rng.integers(len(cands)))]
        veh = self.new_veh(r, "vehicle", "yield_to_pedestrian")
        s_obs = veh.path.seg_start(li) + q
        t_on = self.ev(-0.5, 1.5, 3.0)
        v = min(veh.v0, float(np.interp(s_obs - 40, veh.path.s, veh.path.va)))
        b_y = rng.uniform(1.6, 2.6)
        # short windows: brake harder so that the stop still happens before the end
        b_y = min(max(b_y, 0.6 * v / max((self.T - 1 - t_on) * self.dt, 0.5)), 4.0)
        d_on = v * v / (2 * b_y) + 0.3 * v + 3.0
        if not self.place_event(veh, s_obs - veh.length / 2 - d_on, t_on, t_min=max(1, t_on - 8)):
            return None
        self.init_speed(veh, (0.95, 1.0))
        rows = self.rows_for(veh)
        if not self.fits(veh, rows):
            return None
        self.commit(veh, rows)
        # the pedestrian: reaches the point `ahead` metres before the lane centre at t_on
        cr = m.crossings[ci]
        span = float(np.hypot(*(cr.b - cr.a)))
        forward = rng.random() < 0.5
        u_l = ul if forward else span - ul
        vp = rng.uniform(1.0, 1.4)
        t_go = t_on * self.dt - (u_l - _PED_AHEAD) / vp
        self.add_crossing_ped(ci, forward, vp, t_go)
        # sometimes a small group walks behind the first pedestrian
        for _ in range(int(rng.random() < 0.4) + int(rng.random() < 0.15)):
            t_go += rng.uniform(0.6, 2.0)
            self.add_crossing_ped(ci, forward, vp * rng.uniform(0.9, 1.1), t_go)
        veh.meta["t_event"] = t_on
        veh.meta["crossing"] = ci
        return veh

    # -- other agents ------------------------------------------------------------------------------
    def place_scored_lane_keeper(self) -> bool:
        rng, m = self.rng, self.m
        for _ in range(10):
            red_routes = [r for r in self.red_routes() if r.move == "through"]
            green_routes = self.straight_routes()
            red = bool(red_routes) and (not green_routes or rng.random() < 0.3)
            routes = red_routes if red else green_routes
            if not routes:
                return False
            r = routes[int(rng.integers(len(routes)))]
            vtype = "bus" if rng.random() < 0.05 else "vehicle"
            veh = self.new_veh(r, vtype, "lane_keeping")
            if red:
                stop = veh.path.segs[1][1]
                if stop < 40:
                    continue
                veh.s0 = float(rng.uniform(3.0, stop - 30.0))
            else:
                rr = self.observed_range(veh)
                if rr is None:
                    continue
                veh.s0 = float(rng.uniform(*rr))
            self.init_speed(veh)
            rows = self.rows_for(veh)
            if self.fits(veh, rows):
                veh.scored = True
                self.commit(veh, rows)
                return True
        return False

    def place_queue(self) -> None:
        """Vehicles standing at red lights."""
        rng, m = self.rng, self.m
        for r in self.red_routes():
            if r.move != "through" or rng.random() > 0.45:
                continue
            stop = self.path(r).segs[1][1]
            pos = stop - 0.3 - 1.0
            for _ in range(int(rng.integers(1, 4))):
                if len(self.vehs) >= self.n_vehicle_budget:
                    return
                vtype = "bus" if rng.random() < 0.05 else "vehicle"
                veh = self.new_veh(r, vtype, "lane_keeping")
                veh.s0 = pos - veh.length / 2
                veh.v = 0.0
                rows = self.rows_for(veh)
                if veh.s0 < 0 or not self.fits(veh, rows):
                    break
                self.commit(veh, rows)
                pos = veh.s0 - veh.length / 2 - rng.uniform(2.0, 3.5)

    def place_context_vehicle(self, cyclist: bool = False) -> bool:
        rng, m = self.rng, self.m
        if cyclist not in self.ctx_routes:
            if m.intersection:
                routes = [r for r in m.routes if m.route_ok(r)]
                w = np.array([{"through": 3.0, "left": 1.0, "right": 1.0, "uturn": 0.08}[r.move] for r in routes])
            else:
                routes = list(m.routes)
                w = np.ones(len(routes))
            if cyclist:
                keep = [i for i, r in enumerate(routes) if r.j == r.n_in - 1 and r.move in ("road", "through", "right")]
                keep = [i for i in keep if routes[i].lanes[0] not in self.focal_lanes] or keep
                routes = [routes[i] for i in keep]
                w = w[keep]
            self.ctx_routes[cyclist] = (routes, np.cumsum(w) / w.sum() if len(routes) else w)
        routes, cw = self.ctx_routes[cyclist]
        if not routes:
            return False
        for _ in range(6):
            r = routes[min(int(np.searchsorted(cw, rng.random(), side="right")), len(routes) - 1)]
            vtype = "cyclist" if cyclist else ("bus" if rng.random() < 0.06 else "vehicle")
            label = "cyclist" if cyclist else {"road": "lane_keeping", "through": "lane_keeping", "left": "turn_left",
                                               "right": "turn_right", "uturn": "u_turn"}[r.move]
            veh = self.new_veh(r, vtype, label)
            p = veh.path
            veh.s0 = float(rng.uniform(-60.0, p.L - 5.0))
            if m.intersection and m.lanes[r.lanes[0]].red:
                stop = p.segs[1][1]
                if stop - 2 < veh.s0 < p.segs[2][1] + 5:
                    continue
            # must be visible at some point of the window
            if veh.s0 < 0 and veh.s_at(veh.s0, self.window - 2.0) < 0:
                continue
            if cyclist:
                veh.bike = r.lanes[0] in m.bike_of
                off = -(m.w / 2 + 0.9) if veh.bike else -(m.w / 2 - 0.9)
                veh.d = np.full(self.T, off)
                veh.wander = 0.5
            # do not slow the focal agent down: drivers ahead of it on its lanes are not slower
            if self.focal is not None and r.lanes[0] in self.focal_lanes and not cyclist:
                veh.v0 = max(veh.v0, self.focal.v0 * 1.05)
                veh.tff = p.ff_time(veh.v0)
            self.init_speed(veh)
            rows = self.rows_for(veh)
            if self.fits(veh, rows):
                veh.occl = rng.random() < self.cfg.occlusion_prob
                self.commit(veh, rows)
                return True
        return False

    def add_crossing_ped(self, ci: int, forward: bool, vp: float, t_go: float) -> None:
        cr = self.m.crossings[ci]
        a, b = (cr.a, cr.b) if forward else (cr.b, cr.a)
        span = float(np.hypot(*(b - a)))
        t = np.arange(self.T) * self.dt
        u = np.clip(vp * (t - t_go), 0.0, span + 2.0)
        dirv = (b - a) / span
        pos = a + u[:, None] * dirv
        wob = self.rng.uniform(-0.4, 0.4)
        pos = pos + wob * np.array([-dirv[1], dirv[0]])
        self.peds.append({"pos": pos, "valid": np.ones(self.T, bool), "h": math.atan2(dirv[1], dirv[0])})
        # obstacles for every lane crossing it: while the pedestrian is between `ahead` before the
        # lane centre and past the lane
        w = self.m.w
        for li, q, ul in cr.entries:
            if self.m.lanes[li].red:  # stopped by the red light anyway
                continue
            u_l = ul if forward else span - ul
            t_a = t_go + (u_l - _PED_AHEAD) / vp
            t_b = t_go + (u_l + w / 2 + 0.8) / vp
            s_a = int(math.floor(t_a / self.sdt))
            s_b = int(math.ceil(t_b / self.sdt))
            if s_b <= 0 or s_a >= self.Ts:
                continue
            self.ped_obstacles.append((li, q, max(s_a, 0), min(s_b, self.Ts)))

    def place_sidewalk_ped(self) -> None:
        rng = self.rng
        if not self.m.sidewalks:
            return
        p0, p1 = self.m.sidewalks[int(rng.integers(len(self.m.sidewalks)))]
        if rng.random() < 0.5:
            p0, p1 = p1, p0
        span = float(np.hypot(*(p1 - p0)))
        dirv = (p1 - p0) / span
        t = np.arange(self.T) * self.dt
        standing = rng.random() < 0.2
        vp = 0.0 if standing else rng.uniform(0.9, 1.6)
        u = rng.uniform(0, span) + vp * t
        pos = p0 + u[:, None] * dirv
        lat = rng.uniform(-0.8, 0.8) + 0.1 * np.sin(2 * np.pi * rng.uniform(0.05, 0.2) * t + rng.uniform(0, 6))
        pos = pos + lat[:, None] * np.array([-dirv[1], dirv[0]])
        if standing:
            pos = pos + np.cumsum(rng.normal(0, 0.01, (self.T, 2)), 0)
        valid = (u >= 0) & (u <= span)
        if valid.sum() < 2:
            return
        self.peds.append({"pos": pos, "valid": valid, "h": math.atan2(dirv[1], dirv[0]) + rng.uniform(-0.3, 0.3)})

    # -- simulation --------------------------------------------------------------------------------
    def simulate(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        vehs = self.vehs
        n = len(vehs)
        Ts, dt = self.Ts, self.sdt
        # rows -> arrays
        ra, rkey, rps, rlo, rhi, rls, rsc, rt0, rt1, rbase = ([] for _ in range(10))
        for i, v in enumerate(vehs):
            for key, ps, lo, hi, ls, sc, t0, t1, base in v.rows:
                ra.append(i), rkey.append(key), rps.append(ps), rlo.append(lo), rhi.append(hi)
                rls.append(ls), rsc.append(sc), rt0.append(t0), rt1.append(t1), rbase.append(base)
        ra = np.array(ra, np.int64)
        rkey = np.array(rkey, np.int64)
        rps, rlo, rhi, rls, rsc = (np.array(x, float) for x in (rps, rlo, rhi, rls, rsc))
        rt0, rt1, rbase = (np.array(x, np.int64) for x in (rt0, rt1, rbase))
        length = np.array([v.length for v in vehs])
        # vehicle-vehicle pairs on the same lane
        eq = (rkey[:, None] == rkey[None, :]) & (ra[:, None] != ra[None, :])
        e, f = np.nonzero(eq)
        base_e = rls[e] - rps[e] * rsc[e]
        c0 = [(rls[f] - rps[f] * rsc[f]) - base_e]
        sce, scf = [rsc[e]], [rsc[f]]
        pa, pb = [ra[e]], [ra[f]]
        elo, ehi, flo, fhi = [rlo[e] - _LOOKAHEAD], [rhi[e]], [rlo[f]], [rhi[f]]
        tlo, thi = [np.maximum(rt0[e], rt0[f])], [np.minimum(rt1[e], rt1[f])]
        lsum = [0.5 * (length[ra[e]] + length[ra[f]])]
        isped = [np.zeros(len(e), bool)]
        # obstacles: red lights and crossing pedestrians
        obs = [(li, self.m.lanes[li].length - 0.3, 0, Ts, False) for li in range(len(self.m.lanes))
               if self.m.lanes[li].red]
        obs += [(li, q, a, b, True) for li, q, a, b in self.ped_obstacles]
        if obs:
            ol = np.array([o[0] for o in obs], np.int64)
            oq = np.array([o[1] for o in obs])
            oa = np.array([o[2] for o in obs], np.int64)
            ob = np.array([o[3] for o in obs], np.int64)
            op = np.array([o[4] for o in obs], bool)
            r_i, o_i = np.nonzero(rbase[:, None] == ol[None, :])
            c0.append(oq[o_i] - (rls[r_i] - rps[r_i] * rsc[r_i]))
            sce.append(rsc[r_i])
            scf.append(np.zeros(len(r_i)))
            pa.append(ra[r_i])
            pb.append(np.full(len(r_i), n, np.int64))
            elo.append(rlo[r_i] - _LOOKAHEAD), ehi.append(rhi[r_i])
            flo.append(np.full(len(r_i), -np.inf)), fhi.append(np.full(len(r_i), np.inf))
            tlo.append(np.maximum(rt0[r_i], oa[o_i])), thi.append(np.minimum(rt1[r_i], ob[o_i]))
            lsum.append(0.5 * length[ra[r_i]])
            isped.append(op[o_i])
        c0, sce, scf, elo, ehi, flo, fhi, lsum = (np.concatenate(x) for x in (c0, sce, scf, elo, ehi, flo, fhi, lsum))
        pa, pb, tlo, thi = (np.concatenate(x) for x in (pa, pb, tlo, thi))
        isped = np.concatenate(isped)
        keep = tlo < thi
        c0, sce, scf, elo, ehi, flo, fhi, lsum, pa, pb, tlo, thi, isped = (
            x[keep] for x in (c0, sce, scf, elo, ehi, flo, fhi, lsum, pa, pb, tlo, thi, isped))
        v0 = np.array([v.v0 for v in vehs])
        th = np.array([v.th for v in vehs])
        g0 = np.array([v.gap0 for v in vehs])
        amax = np.array([v.amax for v in vehs])
        bb = np.array([v.b for v in vehs])
        # global path coordinates: G = s + offset, one state array for all agents (+1 dummy at 0)
        offs = np.zeros(n + 1)
        gs, gva = [], []
        acc_off = 0.0
        for i, v in enumerate(vehs):
            offs[i] = acc_off - v.path.s[0]
            gs.append(v.path.s + offs[i])
            gva.append(v.path.va)
            acc_off = gs[-1][-1] + 1000.0
        gs = np.concatenate(gs)
        gva = np.concatenate(gva)
        # one inert pair per agent so that every agent owns a contiguous, non-empty block of pairs
        ar_n = np.arange(n)
        c0 = np.concatenate([c0, np.full(n, 1e7)])
        sce = np.concatenate([sce, np.zeros(n)])
        scf = np.concatenate([scf, np.zeros(n)])
        elo = np.concatenate([elo, np.full(n, -np.inf)])
        ehi = np.concatenate([ehi, np.full(n, np.inf)])
        flo = np.concatenate([flo, np.full(n, -np.inf)])
        fhi = np.concatenate([fhi, np.full(n, np.inf)])
        lsum = np.concatenate([lsum, np.zeros(n)])
        pa = np.concatenate([pa, ar_n])
        pb = np.concatenate([pb, np.full(n, n, np.int64)])
        tlo = np.concatenate([tlo, np.zeros(n, np.int64)])
        thi = np.concatenate([thi, np.full(n, Ts, np.int64)])
        isped = np.concatenate([isped, np.zeros(n, bool)])
        order = np.argsort(pa, kind="stable")
        c0, sce, scf, elo, ehi, flo, fhi, lsum, pa, pb, tlo, thi, isped = (
            x[order] for x in (c0, sce, scf, elo, ehi, flo, fhi, lsum, pa, pb, tlo, thi, isped))
        c0 = c0 - scf * offs[pb] + sce * offs[pa]
        elo, ehi = elo + offs[pa], ehi + offs[pa]
        flo, fhi = flo + offs[pb], fhi + offs[pb]
        starts = np.flatnonzero(np.r_[True, pa[1:] != pa[:-1]])
        ap, thp, g0p = amax[pa], th[pa], g0[pa]
        inv2 = 1.0 / (2.0 * np.sqrt(amax[pa] * bb[pa]))
        ar = np.arange(Ts)
        tact = (tlo[None, :] <= ar[:, None]) & (ar[:, None] < thi[None, :])  # [Ts, P]
        ped_idx = np.flatnonzero(isped)
        act_at: dict[int, np.ndarray] = {}
        for p in ped_idx:
            act_at.setdefault(int(tlo[p]), []).append(p)
        act_at = {t: np.array(v) for t, v in act_at.items()}
        # validity ranges are refreshed every 0.3 s (a driver's reaction time) and at window edges
        refresh = np.zeros(Ts, bool)
        refresh[:: max(1, int(round(0.3 / dt)))] = True
        refresh[np.clip(np.concatenate([tlo, thi]), 0, Ts - 1)] = True
        rec_ped = np.zeros((Ts, len(ped_idx)))
        cap = np.full((Ts, n), np.inf)
        noise = np.zeros((Ts, n))
        has_cap = has_noise = False
        for i, v in enumerate(vehs):
            if v.cap is not None:
                cap[:, i] = v.cap
                has_cap = True
            if v.noise is not None:
                noise[:, i] = v.noise
                has_noise = True
        amax_clip = np.where(noise.any(0), 4.0, amax)
        G = offs.copy()
        G[:n] += [v.s0 for v in vehs]
        V = np.zeros(n + 1)
        V[:n] = [v.v for v in vehs]
        s_all = np.zeros((Ts, n))
        v_all = np.zeros((Ts, n))
        a_all = np.zeros((Ts, n))
        s_all[0], v_all[0] = G[:n], V[:n]
        sv = G[:n]
        vv = V[:n]
        inv_v0 = 1.0 / v0
        half_dt2 = 0.5 * dt * dt
        inv_dt = 1.0 / dt
        okr = None
        for t in range(Ts - 1):
            ge = G[pa]
            gf = G[pb]
            gc = c0 + scf * gf - sce * ge
            if refresh[t]:
                okr = tact[t] & (ge >= elo) & (ge <= ehi) & (gf >= flo) & (gf <= fhi)
                if t in act_at:
                    ps_ = act_at[t]
                    ve_ = V[pa[ps_]]
                    bad = okr[ps_] & (gc[ps_] > 0) & (ve_ * ve_ / (2 * np.maximum(gc[ps_] - lsum[ps_], 0.1)) > 5.0)
                    if bad.any():
                        tact[t:, ps_[bad]] = False
                        okr[ps_[bad]] = False
            ok = okr & (gc > 0)
            gn = np.maximum(gc - lsum, 0.2)
            ve = V[pa]
            sstar = g0p + np.maximum(ve * (thp + (ve - V[pb]) * inv2), 0.0)
            sstar /= gn
            sstar *= sstar
            accp = np.where(ok, -ap * sstar, 0.0)
            acc_int = np.minimum.reduceat(accp, starts)
            if len(ped_idx):
                rec_ped[t] = accp[ped_idx]
            r4 = vv * inv_v0
            r4 *= r4
            r4 *= r4
            acc = amax - amax * r4
            acc += acc_int
            va = np.interp(sv + vv * 0.5, gs, gva)
            va -= vv
            va *= 2.0
            np.minimum(acc, va, out=acc)
            if has_cap:
                np.minimum(acc, cap[t], out=acc)
            if has_noise:
                acc += noise[t]
            np.minimum(acc, amax_clip, out=acc)
            np.maximum(acc, np.maximum(vv * -inv_dt, -9.0), out=acc)
            sv += vv * dt + acc * half_dt2
            vv += acc * dt
            s_all[t + 1] = sv
            v_all[t + 1] = vv
            a_all[t] = acc
        self.rec_ped = rec_ped
        self.ped_pair_agent = pa[ped_idx]
        self.offs, self.gs = offs[:n], gs
        # output steps from the piecewise-constant accelerations
        t_out = np.arange(self.T) * self.dt
        j = np.minimum((t_out / dt + 1e-9).astype(np.int64), Ts - 1)
        tau = (t_out - j * dt)[:, None]
        aj = a_all[j]
        s_hist = s_all[j] + v_all[j] * tau + 0.5 * aj * tau * tau - offs[:n]
        v_hist = np.maximum(v_all[j] + aj * tau, 0.0)
        a_hist = np.zeros((self.T, n))
        if self.T > 1:
            a_hist[:-1] = np.diff(v_hist, axis=0) / self.dt
            a_hist[-1] = a_hist[-2]
        return s_hist.T.copy(), v_hist.T.copy(), a_hist.T.copy()

    # -- the scene ---------------------------------------------------------------------------------
    def build(self, beh: str, kind: str) -> dict:
        cfg, rng = self.cfg, self.rng
        w = float(rng.uniform(*cfg.lane_width))
        vlim = float(rng.uniform(*cfg.speed_limit))
        if kind in _INTERSECTION_KINDS:
            m = _build_intersection(kind, rng, cfg, w, vlim)
        else:
            m = _build_road(kind, rng, cfg, w, vlim)
        self.m = m
        if m.intersection:
            need = {"turn_left": "left", "turn_right": "right", "u_turn": "uturn"}.get(beh, "through")
            if not _set_phase(m, rng, need):
                raise _Fail("phase")
        n_total = int(rng.integers(cfg.min_agents, cfg.max_agents + 1))
        n_scored = min(int(rng.integers(cfg.min_scored, cfg.max_scored + 1)), n_total)
        n_ped = int(rng.integers(0, min(cfg.max_pedestrians, max(n_total - n_scored, 0)) + 1))
        if not m.intersection:
            n_ped = min(n_ped, 2)
        n_park = int(rng.integers(0, cfg.max_parked + 1)) if m.parking else 0
        n_park = min(n_park, max(n_total - n_scored - n_ped, 0))
        self.n_vehicle_budget = max(n_total - n_ped - n_park, n_scored)
        self.focal = None
        self.focal = self.place_focal(beh)
        # a yielding scene brings its own pedestrians, a cut-in its cutter
        n_ped = max(n_ped, len(self.peds))
        self.n_vehicle_budget = max(n_total - n_ped - n_park, len(self.vehs) + n_scored - 1)
        for _ in range(n_scored - 1):
            self.place_scored_lane_keeper()
        if m.intersection:
            self.place_queue()
        if rng.random() < 0.2 and len(self.vehs) < self.n_vehicle_budget:
            self.place_context_vehicle(cyclist=True)
        tries = 0
        while len(self.vehs) < self.n_vehicle_budget and tries < 2 * self.n_vehicle_budget:
            self.place_context_vehicle()
            tries += 1
        # pedestrians: some cross at red arms (legal) where no focal turner goes, the rest walk
        crossable = []
        if m.intersection and m.phase == "axis":
            focal_out = self.focal.path.route.arm_out
            crossable = [ci for ci, cr in enumerate(m.crossings) if cr.arm not in m.green and cr.arm != focal_out]
        n_ped_left = n_ped - len(self.peds)
        for _ in range(max(n_ped_left, 0)):
            if crossable and rng.random() < 0.5:
                ci = crossable[int(rng.integers(len(crossable)))]
                vp = rng.uniform(1.0, 1.6)
                self.add_crossing_ped(ci, rng.random() < 0.5, vp, rng.uniform(-15.0, 8.0))
            else:
                self.place_sidewalk_ped()
        if n_park:
            idx = rng.choice(len(m.parking), size=min(n_park, len(m.parking)), replace=False)
            for i in idx:
                x, y, h = m.parking[int(i)]
                if all(abs(x - bx) > 4 or abs(y - by) > 4 for bx, by, _, _ in self.boxes):
                    self.parked.append((x, y, h))
        s, v, a = self.simulate()
        return self.finish(s, v, a)

    def _yielded(self, v: np.ndarray, t_on: int) -> bool:
        """Speed fell below max(2 m/s, 30 %) after ``t_on`` (less drop asked of short windows)."""
        keep = 1.0 - min(0.7, 0.13 * (self.T - 1 - t_on) * self.dt)
        return bool(v[t_on:].min() < max(2.0, keep * v[t_on]))

    def finish(self, s: np.ndarray, v: np.ndarray, a: np.ndarray) -> dict:
        """Positions from the simulated arc lengths; validity, labels, categories."""
        cfg, rng = self.cfg, self.rng
        vehs = self.vehs
        n = len(vehs)
        T = self.T
        dlat = np.stack([vv.d if vv.d is not None else np.zeros(T) for vv in vehs])
        dlat += np.array([vv.wander for vv in vehs])[:, None] * self.lateral_wander(n)
        q = (s + self.offs[:, None]).ravel()
        gx = np.concatenate([vv.path.xy[:, 0] for vv in vehs])
        gy = np.concatenate([vv.path.xy[:, 1] for vv in vehs])
        gc = np.concatenate([vv.path.c for vv in vehs])
        gsn = np.concatenate([vv.path.sn for vv in vehs])
        x = np.interp(q, self.gs, gx).reshape(n, T)
        y = np.interp(q, self.gs, gy).reshape(n, T)
        c = np.interp(q, self.gs, gc).reshape(n, T)
        sn = np.interp(q, self.gs, gsn).reshape(n, T)
        nrm = np.sqrt(c * c + sn * sn)
        c, sn = c / nrm, sn / nrm
        pos = np.stack([x - sn * dlat, y + c * dlat], -1)
        L = np.array([vv.path.L for vv in vehs])
        valid = (s >= 0.0) & (s <= L[:, None])
        vel = np.gradient(pos, self.dt, axis=1) if T > 1 else np.zeros_like(pos)
        speed = np.hypot(vel[..., 0], vel[..., 1])
        hd = np.where(speed > 1.0, np.arctan2(vel[..., 1], vel[..., 0]), np.arctan2(sn, c))
        # --- verification / labels
        fut = slice(self.tobs + 1, T)
        labels = [vv.label for vv in vehs]
        fi = next(i for i, vv in enumerate(vehs) if vv.focal)
        fv = vehs[fi]
        if not valid[fi].all():
            raise _Fail("focal not fully observed")
        beh = fv.label
        dh = float(np.unwrap(hd[fi])[-1] - np.unwrap(hd[fi])[0])
        checks = [
            (np.hypot(*(pos[fi, -1] - pos[fi, 0])) >= min(5.0, 1.5 * self.window), "focal not moving"),
            (beh != "turn_left" or 0.95 < dh < 2.2, "left turn not completed"),
            (beh != "turn_right" or -2.2 < dh < -0.95, "right turn not completed"),
            (beh != "u_turn" or dh > 2.6, "u-turn not completed"),
            (beh != "sudden_braking" or a[fi, max(self.tobs - 2, 0):].min() <= -SUDDEN_BRAKE_DECEL, "no hard braking"),
            (beh != "yield_to_pedestrian" or self._yielded(v[fi], fv.meta.get("t_event", 0)), "no yield"),
            (beh != "erratic" or v[fi, fut].mean() >= 3.0, "erratic vehicle stuck"),
            (beh in ("sudden_braking", "yield_to_pedestrian") or a[fi].min() > -3.5, "focal agent brakes hard"),
        ]
        for ok, why in checks:
            if not ok and self.strict:
                raise _Fail(why)
        # incidental labels of the other scored agents
        yielded = np.zeros(n, bool)
        if self.rec_ped.size:
            mins = self.rec_ped.min(0)
            for p_agent, mn in zip(self.ped_pair_agent, mins):
                if mn < -1.0:
                    yielded[p_agent] = True
        scored = np.array([vv.scored for vv in vehs])
        moving = np.hypot(*(pos[:, -1] - pos[:, 0]).T) >= min(2.0, 0.6 * self.window)
        for i, vv in enumerate(vehs):
            if not vv.scored or vv.focal:
                if not vv.scored and labels[i] == "lane_keeping" and vv.vtype != "cyclist":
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
        if self.strict and beh == "lane_keeping" and any(labels[i] != "lane_keeping" for i in range(n) if scored[i]):
            raise _Fail("incidental " + ",".join(labels[i] for i in range(n) if scored[i] and labels[i] != "lane_keeping"))
        # context turners that never show their turn inside their visible window
        for i, vv in enumerate(vehs):
            r = vv.path.route
            if not vv.scored and r.conn is not None and labels[i] in ("turn_left", "turn_right", "u_turn"):
                cs, ce = vv.path.segs[1][1], vv.path.segs[2][1]
                vs = s[i, valid[i]]
                if not vs.size or vs.max() < cs + 0.6 * (ce - cs) or vs.min() > cs + 0.4 * (ce - cs):
                    labels[i] = "lane_keeping"
        # occlusion gaps on some context tracks
        for i, vv in enumerate(vehs):
            if vv.occl and not scored[i]:
                idx = np.flatnonzero(valid[i])
                if len(idx) > 30:
                    g0 = int(rng.integers(idx[5], idx[-15]))
                    valid[i, g0: g0 + int(rng.integers(3, 15))] = False
        return {"pos": pos, "valid": valid, "hd": hd, "vel": vel, "labels": labels, "scored": scored,
                "focal": fi, "speed_sim": v, "acc_sim": a, "s": s}


# =================================================================================================
# public API
# =================================================================================================
_DEFAULT_CONFIG = SyntheticConfig()


def _generate(index: int, seed: int, cfg: SyntheticConfig, debug: bool = False):
    if int(seed) < 0 or int(index) < 0:
        raise ValueError(f"seed ({seed}) and index ({index}) must be >= 0")
    rng = np.random.default_rng([int(seed), int(index)])
    kinds = [k for k, _ in cfg.map_weights]
    kw = np.array([w for _, w in cfg.map_weights])
    kind = kinds[int(rng.choice(len(kinds), p=kw))]
    probs = cfg._p_int if kind in _INTERSECTION_KINDS else cfg._p_road
    beh = BEHAVIOURS[int(rng.choice(len(BEHAVIOURS), p=probs))]
    res = b = None
    for attempt in range(_MAX_ATTEMPTS):
        b = _Builder(cfg, rng)
        try:
            res = b.build(beh, kind)
            break
        except _Fail:
            res = None
    if res is None:
        # rare (a few per 10 000 with the defaults; more with extreme configs): fall back to a plain
        # lane-keeping scene of the same map kind, accepted as it comes out
        for _ in range(_MAX_ATTEMPTS):
            b = _Builder(cfg, rng, strict=False)
            try:
                res = b.build("lane_keeping", kind)
                break
            except _Fail:
                res = None
        if res is None:
            raise RuntimeError(f"synthetic generator could not build a scene (seed={seed}, index={index}); "
                               "the config leaves no room (check speed_limit, lanes_per_direction, ...)")
    scn = _assemble(b, res, cfg, seed, index, rng)
    return (scn, b, res) if debug else scn


def _assemble(b: _Builder, res: dict, cfg: SyntheticConfig, seed: int, index: int,
              rng: np.random.Generator) -> Scenario:
    T = cfg.num_steps
    dt = cfg.dt
    vehs = b.vehs
    pos_l = [res["pos"]]
    valid_l = [res["valid"]]
    hd_l = [res["hd"]]
    vel_l = [res["vel"]]
    types = [AGENT_TYPE_CODE[vv.vtype] for vv in vehs]
    labels = list(res["labels"])
    scored = list(res["scored"])
    focal = res["focal"]
    for p in b.peds:
        pos = p["pos"]
        vel = np.gradient(pos, dt, axis=0)
        sp = np.hypot(vel[:, 0], vel[:, 1])
        hd = np.where(sp > 0.3, np.arctan2(vel[:, 1], vel[:, 0]), p["h"])
        pos_l.append(pos[None])
        valid_l.append(p["valid"][None])
        hd_l.append(hd[None])
        vel_l.append(vel[None])
        types.append(AGENT_TYPE_CODE["pedestrian"])
        labels.append("")
        scored.append(False)
    for x, y, h in b.parked:
        pos_l.append(np.tile([x, y], (T, 1))[None])
        valid_l.append(np.ones((1, T), bool))
        hd_l.append(np.full((1, T), h))
        vel_l.append(np.zeros((1, T, 2)))
        types.append(AGENT_TYPE_CODE["vehicle"])
        labels.append("")
        scored.append(False)
    pos = np.concatenate(pos_l)
    valid = np.concatenate(valid_l)
    hd = np.concatenate(hd_l)
    vel = np.concatenate(vel_l)
    n = pos.shape[0]
    scored = np.array(scored, bool)
    tobs = cfg.num_observed - 1
    cat = np.where(valid[:, tobs] & (valid.sum(1) >= min(20, T)), TrackCategory.UNSCORED,
                   TrackCategory.FRAGMENT).astype(np.int8)
    cat[scored] = TrackCategory.SCORED
    cat[focal] = TrackCategory.FOCAL
    keep = valid.sum(1) >= 2
    keep[focal] = True
    # random rigid transform of the whole scene, agent order and ids (noise is drawn last, so
    # configs that differ only in noise give the same scene)
    theta = float(rng.uniform(-np.pi, np.pi))
    dist = float(rng.uniform(*cfg.translation_range))
    phi = float(rng.uniform(-np.pi, np.pi))
    tr = np.array([dist * math.cos(phi), dist * math.sin(phi)])
    vmap = _stored_map(b.m, cfg, theta, tr, int(rng.integers(10_000_000, 90_000_000)))
    idx = np.flatnonzero(keep)
    idx = idx[rng.permutation(len(idx))]
    tid0 = int(rng.integers(1000, 90000))
    pos, valid, hd, vel = pos[idx], valid[idx], hd[idx], vel[idx]
    if cfg.pos_noise_std:
        pos = pos + rng.normal(0.0, cfg.pos_noise_std, pos.shape)
    if cfg.heading_noise_std:
        hd = hd + rng.normal(0.0, cfg.heading_noise_std, hd.shape)
    if cfg.velocity_noise_std:
        vel = vel + rng.normal(0.0, cfg.velocity_noise_std, vel.shape)
    pos = _rot(pos, theta) + tr
    vel = _rot(vel, theta)
    hd = _wrap(hd + theta)
    m = ~valid
    pos[m] = 0.0
    hd[m] = 0.0
    vel[m] = 0.0
    track_ids = np.array([str(tid0 + i) for i in range(len(idx))], dtype=object)
    beh = np.array([labels[i] for i in idx], dtype=object)
    cat = cat[idx]
    is_scored = cat >= TrackCategory.SCORED
    rare = any(b_ in RARE_BEHAVIOURS for b_ in beh[is_scored])
    scn = Scenario(
        scenario_id=f"syn-{seed}-{index:08d}",
        track_ids=track_ids,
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
        city=f"synth-{b.m.kind}",
        behaviour=beh,
        rarity="rare" if rare else "common",
    )
    return scn.validate()


def generate_scenario(index: int, seed: int, config: SyntheticConfig | None = None) -> Scenario:
    """Scene ``index`` of the corpus with ``seed``: a deterministic function of (seed, index, config)."""
    return _generate(index, seed, config or _DEFAULT_CONFIG)


def generate_scenarios(n: int, seed: int, config: SyntheticConfig | None = None, start: int = 0) -> Iterator[Scenario]:
    """Scenes ``start`` .. ``start + n - 1``; any slice equals the same slice of a longer run."""
    cfg = config or _DEFAULT_CONFIG
    for i in range(int(start), int(start) + int(n)):
        yield _generate(i, seed, cfg)


# =================================================================================================
# preview
# =================================================================================================
_BEHAVIOUR_COLOURS = {
    "lane_keeping": "#1f77b4", "turn_left": "#d62728", "turn_right": "#ff7f0e", "lane_change": "#9467bd",
    "sudden_braking": "#e377c2", "yield_to_pedestrian": "#8c564b", "cyclist": "#2ca02c", "u_turn": "#bcbd22",
    "erratic": "#17becf", "": "#7f7f7f",
}


def plot_scenarios(scenarios: Sequence[Scenario], path: str, ncols: int = 3, size: float = 5.0,
                   radius: float | None = None) -> None:
    """Write a PNG grid of scenes to ``path``: lanes grey (intersection lanes lighter, bike lanes
    green), crossings hatched, agents coloured by behaviour with the observed part solid and the
    future dashed, scored agents thicker, the focal agent thickest, pedestrians as dots. Each panel
    is centred on the focal agent (``radius`` metres around it; default: fit its track).

    Needs only matplotlib (imported lazily; no pyplot, so any interactive backend is left alone).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D

    scenarios = list(scenarios)
    ncols = max(1, min(ncols, len(scenarios)))
    nrows = max(1, int(math.ceil(len(scenarios) / ncols)))
    fig = Figure(figsize=(size * ncols, size * nrows + 0.4))
    FigureCanvasAgg(fig)
    axes = fig.subplots(nrows, ncols, squeeze=False)
    ped_code = AGENT_TYPE_CODE["pedestrian"]
    for ax, scn in zip(axes.ravel(), scenarios):
        vm = scn.map
        if vm is not None:
            for i in range(vm.num_lanes):
                p = vm.lane(i)
                col = "#b0b0b0" if not vm.is_intersection[i] else "#dadada"
                if vm.lane_type[i] == LaneType.BIKE:
                    col = "#a8d8a8"
                ax.plot(p[:, 0], p[:, 1], color=col, lw=0.8, zorder=1)
            for j in range(vm.num_crossings):
                c = vm.crossing(j)
                ax.fill(c[:, 0], c[:, 1], facecolor="none", edgecolor="#999999", hatch="///", lw=0.5, zorder=1)
        obs = scn.num_observed
        for a in range(scn.num_agents):
            v = scn.valid[a]
            if not v.any():
                continue
            p = scn.positions[a]
            b_ = str(scn.behaviour[a]) if scn.behaviour is not None else ""
            col = _BEHAVIOUR_COLOURS.get(b_, "#7f7f7f")
            focal = scn.category[a] == TrackCategory.FOCAL
            scored = scn.category[a] >= TrackCategory.SCORED
            lw = 2.6 if focal else (1.6 if scored else 0.9)
            alpha = 1.0 if scored else 0.55
            if scn.agent_type[a] == ped_code:
                ax.scatter(p[v, 0], p[v, 1], s=1.5, color="#333333", zorder=3)
                continue
            ho = np.flatnonzero(v[:obs])
            fu = np.flatnonzero(v[obs - 1:]) + obs - 1
            if len(ho):
                ax.plot(p[ho, 0], p[ho, 1], "-", color=col, lw=lw, alpha=alpha, zorder=4)
            if len(fu):
                ax.plot(p[fu, 0], p[fu, 1], "--", color=col, lw=lw, alpha=alpha, zorder=4)
            last = ho[-1] if len(ho) else np.flatnonzero(v)[0]
            ax.scatter([p[last, 0]], [p[last, 1]], s=18 if focal else 8, color=col, zorder=5,
                       edgecolors="k" if focal else "none")
        foc = scn.focal_index
        fb = str(scn.behaviour[foc]) if foc is not None and scn.behaviour is not None else "?"
        ax.set_title(f"{scn.scenario_id} {scn.city}\nfocal: {fb} ({scn.rarity or '-'})", fontsize=9)
        ax.set_aspect("equal")
        if foc is not None:
            pv = scn.positions[foc][scn.valid[foc]]
            c = 0.5 * (pv.min(0) + pv.max(0))
            r = radius if radius is not None else max(45.0, 0.5 * np.ptp(pv, 0).max() + 25)
            ax.set_xlim(c[0] - r, c[0] + r)
            ax.set_ylim(c[1] - r, c[1] + r)
        ax.tick_params(labelsize=6)
    for ax in axes.ravel()[len(scenarios):]:
        ax.axis("off")
    handles = [Line2D([0], [0], color=c, lw=2, label=k or "context") for k, c in _BEHAVIOUR_COLOURS.items()]
    fig.legend(handles=handles, loc="lower center", ncol=5, fontsize=8)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=90)
