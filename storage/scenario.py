"""The scenario record: one scene of agents (and optionally a vector map), columnar and numpy-based.

Shapes use N = agents, T = time steps (observed + future), L = lane segments, P = polyline points.
Units: metres, radians, metres/second, Hz. World frame as recorded (no normalisation here; the
model's feature builder makes inputs translation/rotation invariant).

Unlike the av2 API (one Python object per agent per step), all agent state lives in dense arrays
so thousands of scenes per second can move through readers, shards and the feature builder.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, is_dataclass
from enum import Enum, IntEnum

import numpy as np

from storage.errors import ValueRangeError


MAX_COORDINATE_M = 1e7  # no map frame is larger than this; beyond it a value is corrupt, not a position


class AgentType(str, Enum):
    """Agent classes, spelled as Argoverse 2 spells ``object_type``."""

    VEHICLE = "vehicle"
    PEDESTRIAN = "pedestrian"
    MOTORCYCLIST = "motorcyclist"
    CYCLIST = "cyclist"
    BUS = "bus"
    STATIC = "static"
    BACKGROUND = "background"
    CONSTRUCTION = "construction"
    RIDERLESS_BICYCLE = "riderless_bicycle"
    UNKNOWN = "unknown"


AGENT_TYPES: tuple[AgentType, ...] = tuple(AgentType)
AGENT_TYPE_CODE: dict[str, int] = {t.value: i for i, t in enumerate(AGENT_TYPES)}


class TrackCategory(IntEnum):
    """Argoverse 2 ``object_category``: which tracks are evaluated."""

    FRAGMENT = 0
    UNSCORED = 1
    SCORED = 2
    FOCAL = 3


class LaneType(IntEnum):
    VEHICLE = 0
    BIKE = 1
    BUS = 2
    PEDESTRIAN = 3  # pedestrian crossings, when stored as polylines
    UNKNOWN = 4


LANE_TYPE_BY_NAME: dict[str, LaneType] = {t.name: t for t in LaneType}


@dataclass
class VectorMap:
    """Lane centerlines and pedestrian crossings as polylines in CSR layout.

    lane_points[lane_offsets[i]:lane_offsets[i+1]] is the centerline of lane i, shape [P_i, 2].
    crossing_points[crossing_offsets[j]:crossing_offsets[j+1]] is the outline of crossing j.
    """

    lane_ids: np.ndarray  # int64 [L]
    lane_points: np.ndarray  # float64 [P, 2]
    lane_offsets: np.ndarray  # int64 [L + 1]
    is_intersection: np.ndarray  # bool [L]
    lane_type: np.ndarray  # int8 [L], LaneType codes
    crossing_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))  # int64 [C]
    crossing_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))  # float64 [Q, 2]
    crossing_offsets: np.ndarray = field(default_factory=lambda: np.zeros(1, np.int64))  # int64 [C + 1]

    @property
    def num_lanes(self) -> int:
        return int(self.lane_ids.shape[0])

    @property
    def num_crossings(self) -> int:
        return int(self.crossing_ids.shape[0])

    def lane(self, i: int) -> np.ndarray:
        return self.lane_points[self.lane_offsets[i] : self.lane_offsets[i + 1]]

    def crossing(self, j: int) -> np.ndarray:
        return self.crossing_points[self.crossing_offsets[j] : self.crossing_offsets[j + 1]]

    @staticmethod
    def from_polylines(
        lanes: list[np.ndarray],
        lane_ids: list[int] | np.ndarray | None = None,
        is_intersection: list[bool] | np.ndarray | None = None,
        lane_type: list[int] | np.ndarray | None = None,
        crossings: list[np.ndarray] | None = None,
        crossing_ids: list[int] | np.ndarray | None = None,
    ) -> "VectorMap":
        """Build a map from a list of [P_i, 2] polylines (convenience for readers/generators)."""
        n = len(lanes)
        lens = np.array([len(p) for p in lanes], dtype=np.int64)
        offsets = np.concatenate([[0], np.cumsum(lens)]).astype(np.int64)
        pts = np.concatenate(lanes, axis=0).astype(np.float64) if n else np.zeros((0, 2))
        crossings = crossings or []
        clens = np.array([len(p) for p in crossings], dtype=np.int64)
        coffsets = np.concatenate([[0], np.cumsum(clens)]).astype(np.int64)
        cpts = np.concatenate(crossings, axis=0).astype(np.float64) if crossings else np.zeros((0, 2))
        return VectorMap(
            lane_ids=np.asarray(lane_ids if lane_ids is not None else np.arange(n), dtype=np.int64),
            lane_points=pts,
            lane_offsets=offsets,
            is_intersection=np.asarray(
                is_intersection if is_intersection is not None else np.zeros(n, bool), dtype=bool
            ),
            lane_type=np.asarray(lane_type if lane_type is not None else np.zeros(n), dtype=np.int8),
            crossing_ids=np.asarray(
                crossing_ids if crossing_ids is not None else np.arange(len(crossings)), dtype=np.int64
            ),
            crossing_points=cpts,
            crossing_offsets=coffsets,
        )


@dataclass
class Scenario:
    """One scene.

    Agent arrays share the leading dimension N; time arrays have T = num_observed + future steps.
    Entries where ``valid`` is False are undefined (readers fill them with 0) and must be ignored.
    """

    scenario_id: str
    track_ids: np.ndarray  # str (object) [N]
    agent_type: np.ndarray  # int8 [N], index into AGENT_TYPES
    category: np.ndarray  # int8 [N], TrackCategory codes
    positions: np.ndarray  # float64 [N, T, 2], metres
    valid: np.ndarray  # bool [N, T]
    num_observed: int
    sample_rate_hz: float
    headings: np.ndarray | None = None  # float64 [N, T], radians; None when the source has none
    velocities: np.ndarray | None = None  # float64 [N, T, 2], m/s; None when the source has none
    map: VectorMap | None = None
    source: str = "unknown"  # "av2", "eth-ucy/zara1", "synthetic", ...
    city: str = ""
    shard: str = ""
    behaviour: np.ndarray | None = None  # str (object) [N], ground-truth behaviour label ("" = none)
    rarity: str = ""  # scenario-level tag (synthetic corpus: "common" / "rare")
    size_bytes: int = 0  # bytes on disk of this scenario inside its shard (0 until stored)

    # -- derived views -------------------------------------------------------------------------
    @property
    def num_agents(self) -> int:
        return int(self.positions.shape[0])

    @property
    def num_steps(self) -> int:
        return int(self.positions.shape[1])

    @property
    def num_future(self) -> int:
        return self.num_steps - self.num_observed

    @property
    def scored_mask(self) -> np.ndarray:
        """bool [N]: agents that are evaluated (scored or focal)."""
        return self.category >= TrackCategory.SCORED

    @property
    def focal_index(self) -> int | None:
        idx = np.flatnonzero(self.category == TrackCategory.FOCAL)
        return int(idx[0]) if idx.size else None

    def agent_type_names(self) -> list[str]:
        return [AGENT_TYPES[int(c)].value for c in self.agent_type]

    def validate(self, where: str | None = None) -> "Scenario":
        """Check shapes, dtypes and finiteness; raises ValueRangeError naming the field."""
        where = where or f"scenario {self.scenario_id}"
        n, t = self.valid.shape if self.valid.ndim == 2 else (-1, -1)
        if self.positions.ndim != 3 or self.positions.shape != (n, t, 2):
            raise ValueRangeError(where, f"positions has shape {self.positions.shape}, expected [N,T,2]",
                                  "positions")
        for name, arr, shape in (
            ("track_ids", self.track_ids, (n,)),
            ("agent_type", self.agent_type, (n,)),
            ("category", self.category, (n,)),
            ("headings", self.headings, (n, t)),
            ("velocities", self.velocities, (n, t, 2)),
            ("behaviour", self.behaviour, (n,)),
        ):
            if arr is not None and arr.shape != shape:
                raise ValueRangeError(where, f"{name} has shape {arr.shape}, expected {shape}", name)
        if not 0 < self.num_observed <= t:
            raise ValueRangeError(where, f"num_observed={self.num_observed} not in 1..{t}", "num_observed")
        if not (self.sample_rate_hz > 0 and np.isfinite(self.sample_rate_hz)):
            raise ValueRangeError(where, f"sample_rate_hz={self.sample_rate_hz} must be > 0", "sample_rate_hz")
        if n == 0:
            raise ValueRangeError(where, "scenario has no agents", "track_ids")
        pv = self.positions[self.valid]
        if not np.isfinite(pv).all():
            raise ValueRangeError(where, "NaN/inf in valid positions", "positions")
        if pv.size and np.abs(pv).max() > MAX_COORDINATE_M:
            raise ValueRangeError(where, f"position beyond {MAX_COORDINATE_M:g} m from the origin", "positions")
        if self.headings is not None and not np.isfinite(self.headings[self.valid]).all():
            raise ValueRangeError(where, "NaN/inf in valid headings", "heading")
        if self.velocities is not None and not np.isfinite(self.velocities[self.valid]).all():
            raise ValueRangeError(where, "NaN/inf in valid velocities", "velocity")
        if len(set(self.track_ids.tolist())) != n:
            raise ValueRangeError(where, "duplicate track ids", "track_id")
        return self

# where and how a scenario is stored, not what it is: left out of its content digest
_STORAGE_FIELDS = frozenset({"shard", "size_bytes"})


def update_content_digest(h, value) -> None:
    """Feed a scenario (or any of its fields) into hash ``h`` by content: every field but where and
    how it is stored, arrays by dtype, shape and bytes (object arrays by their strings). Two
    scenarios with equal content give equal digests whatever Parquet writer stored them."""
    if value is None:
        h.update(b"\x00N")
    elif is_dataclass(value):
        for f in fields(value):
            if f.name not in _STORAGE_FIELDS:
                h.update(f"\x00{f.name}=".encode())
                update_content_digest(h, getattr(value, f.name))
    elif isinstance(value, np.ndarray):
        h.update(f"\x00{value.dtype.str}{value.shape}".encode())
        if value.dtype == object:
            h.update("\x1f".join(map(str, value.ravel())).encode())
        else:
            h.update(np.ascontiguousarray(value).tobytes())
    else:
        h.update(f"\x00{type(value).__name__}:{value!r}".encode())
