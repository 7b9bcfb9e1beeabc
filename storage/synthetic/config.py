"""Knobs of the synthetic corpus (:class:`SyntheticConfig`) and the behaviour / map-kind vocabulary."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from storage.errors import SchemaError
from storage.synthetic.geometry import GEOMETRY_STEP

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
INTERSECTION_KINDS: tuple[str, ...] = ("three_way", "four_way")

SUDDEN_BRAKE_DECEL = 4.0  # m/s^2: a scored agent braking harder than this is labelled sudden_braking

_INTEGER_FIELDS = ("num_observed", "num_future", "min_agents", "max_agents", "min_scored", "max_scored",
                   "max_pedestrians", "max_parked")


def _normalised_weights(weights: Mapping[str, float] | Sequence[tuple[str, float]] | None,
                        names: Sequence[str], what: str,
                        default: Mapping[str, float]) -> tuple[tuple[str, float], ...]:
    """``(name, weight)`` for every one of ``names`` (missing ones 0), summing to 1."""
    if weights is None:
        weights = default
    items = dict(weights.items() if isinstance(weights, Mapping) else weights)
    unknown = sorted(set(items) - set(names))
    if unknown:
        raise ValueError(f"unknown {what} {unknown}; known: {list(names)}")
    values = []
    for name in names:
        v = float(items.get(name, 0.0))
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"{what} {name!r} must be a finite number >= 0, got {v}")
        values.append(v)
    total = sum(values)
    if total <= 0:
        raise ValueError(f"{what} must not all be 0")
    if abs(total - 1.0) > 1e-9:  # already-normalised weights are kept bit for bit (round trips)
        values = [v / total for v in values]
    return tuple(zip(names, values))


def _checked_range(value: Any, name: str, lowest: float = 0.0) -> tuple[float, float]:
    lo, hi = (float(x) for x in value)
    if not (math.isfinite(lo) and math.isfinite(hi) and lowest <= lo <= hi):
        raise ValueError(f"{name} must be (lo, hi) with {lowest} <= lo <= hi, got {value}")
    return (lo, hi)


@dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the synthetic corpus. All fields have defaults; see the package docstring.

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

    # The checks run in this order so that a config with several faults always names the same one.
    def __post_init__(self) -> None:
        self._set("behaviour_rates", _normalised_weights(self.behaviour_rates, BEHAVIOURS, "behaviour rate",
                                                         DEFAULT_BEHAVIOUR_RATES))
        self._set("map_weights", _normalised_weights(self.map_weights, MAP_KINDS, "map weight",
                                                     DEFAULT_MAP_WEIGHTS))
        self._check_counts()
        self._check_ranges()
        self._check_scalars()
        self._derive_focal_probabilities()

    def _set(self, name: str, value: Any) -> None:
        object.__setattr__(self, name, value)  # the dataclass is frozen; only __post_init__ normalises

    def _check_counts(self) -> None:
        for name in _INTEGER_FIELDS:
            v = getattr(self, name)
            if isinstance(v, bool) or int(v) != v:
                raise ValueError(f"{name} must be an integer, got {v!r}")
            self._set(name, int(v))
        if self.num_observed < 1 or self.num_future < 1:
            raise ValueError("num_observed and num_future must be >= 1")
        if not (math.isfinite(self.sample_rate_hz) and self.sample_rate_hz > 0):
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}")
        self._set("sample_rate_hz", float(self.sample_rate_hz))
        if not 1 <= self.min_scored <= self.max_scored:
            raise ValueError("need 1 <= min_scored <= max_scored")
        if not 1 <= self.min_agents <= self.max_agents:
            raise ValueError("need 1 <= min_agents <= max_agents")
        if self.max_pedestrians < 0 or self.max_parked < 0:
            raise ValueError("max_pedestrians and max_parked must be >= 0")

    def _check_ranges(self) -> None:
        lo, hi = (int(x) for x in self.lanes_per_direction)
        if not 2 <= lo <= hi <= 4:
            raise ValueError("lanes_per_direction must satisfy 2 <= lo <= hi <= 4, "
                             f"got {self.lanes_per_direction}")
        self._set("lanes_per_direction", (lo, hi))
        self._set("lane_width", _checked_range(self.lane_width, "lane_width", 2.5))
        if self.lane_width[1] > 5.0:
            raise ValueError("lane_width must be <= 5 m")
        self._set("speed_limit", _checked_range(self.speed_limit, "speed_limit", 3.0))
        if self.speed_limit[1] > 30.0:
            raise ValueError("speed_limit must be <= 30 m/s")
        self._set("translation_range", _checked_range(self.translation_range, "translation_range", 0.0))

    def _check_scalars(self) -> None:
        for name in ("bike_lane_prob", "occlusion_prob"):
            v = float(getattr(self, name))
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be in [0, 1], got {v}")
            self._set(name, v)
        for name in ("pos_noise_std", "heading_noise_std", "velocity_noise_std"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be >= 0, got {v}")
            self._set(name, v)
        for name in ("lane_point_spacing", "lane_segment_length"):
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= GEOMETRY_STEP):
                raise ValueError(f"{name} must be >= {GEOMETRY_STEP}, got {v}")
            self._set(name, v)

    def _derive_focal_probabilities(self) -> None:
        """Turns and U-turns are drawn in intersection maps only, with their rate divided by the
        intersection weight; the other behaviours are rescaled so every marginal equals its rate."""
        rates = dict(self.behaviour_rates)
        w_int = sum(w for k, w in self.map_weights if k in INTERSECTION_KINDS)
        if w_int == 0 and any(rates[b] for b in INTERSECTION_BEHAVIOURS):
            # no intersections at all: turns and U-turns cannot happen, drop them
            self._set("behaviour_rates", _normalised_weights(
                {k: (0.0 if k in INTERSECTION_BEHAVIOURS else v) for k, v in rates.items()},
                BEHAVIOURS, "behaviour rate", {}))
            rates = dict(self.behaviour_rates)
        r_int = sum(rates[b] for b in INTERSECTION_BEHAVIOURS)
        if r_int > w_int + 1e-9:
            raise ValueError(f"turn_left + turn_right + u_turn rates ({r_int:.3f}) exceed the weight of "
                             f"intersection maps ({w_int:.3f}); they only happen at intersections")
        p_int = np.array([rates[b] / w_int if b in INTERSECTION_BEHAVIOURS else
                          rates[b] * (1 - r_int / w_int) / (1 - r_int) if r_int < 1 else 0.0
                          for b in BEHAVIOURS]) if w_int > 0 else np.zeros(len(BEHAVIOURS))
        p_road = np.array([0.0 if b in INTERSECTION_BEHAVIOURS else
                           rates[b] / (1 - r_int) if r_int < 1 else 0.0
                           for b in BEHAVIOURS])
        self._set("_focal_probs_intersection", p_int / p_int.sum() if p_int.sum() > 0 else p_int)
        self._set("_focal_probs_road", p_road / p_road.sum() if p_road.sum() > 0 else p_road)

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

    def focal_behaviour_probabilities(self, map_kind: str) -> np.ndarray:
        """Probability of each of ``BEHAVIOURS`` for the focal agent of a scene on ``map_kind``."""
        return self._focal_probs_intersection if map_kind in INTERSECTION_KINDS else self._focal_probs_road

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
    def from_dict(cls, d: Mapping[str, Any], where: str | None = None) -> SyntheticConfig:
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
