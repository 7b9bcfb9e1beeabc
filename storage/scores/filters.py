"""Which agent rows a score query considers: :class:`ScoreFilters`, parsed from a request's mapping.

Besides the label filters (source, shard, behaviour, metadata) there are range filters on any score
field (``ranges={"u_agent": {"min": 1.0}, "minADE": {"max": 2.5}}``), agent types (names or codes),
map presence (``has_map``, from a scenario-keyed metadata table) and explicit scenario id lists to
keep (``scenarios``: a tag or a lasso) or drop (``exclude_scenarios``: e.g. near-duplicates).
:func:`extra_conditions` writes their SQL."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import math
import uuid

import pyarrow as pa

from storage.errors import SchemaError, ValueRangeError
from storage.scenario import AGENT_TYPE_CODE
from storage.scores.schema import OPTIONAL_SCORE_FIELDS, SCORE_FIELDS, check_id
from storage.scores.sql import IDENTIFIER

RANGE_FIELDS = SCORE_FIELDS + OPTIONAL_SCORE_FIELDS
MAX_LISTED_SCENARIOS = 1_000_000


def _tuple(v: Any, conv=str) -> tuple | None:
    if v is None:
        return None
    if isinstance(v, (str, int, float, bool)) and not isinstance(v, (list, tuple)):
        v = [v]
    return tuple(sorted({conv(x) for x in v}))


@dataclass(frozen=True)
class ScoreFilters:
    """Which agent rows a query considers. ``metadata`` filters columns of the metadata table passed
    with the query (shard metadata from the catalogue, or any table keyed by shard_id/scenario_id)."""

    source: tuple[str, ...] | None = None
    shard: tuple[int, ...] | None = None
    behaviour: tuple[str, ...] | None = None
    metadata: tuple[tuple[str, tuple], ...] = ()
    scored_only: bool = True
    focal_only: bool = False
    ranges: tuple[tuple[str, float | None, float | None], ...] = ()  # (field, min, max), inclusive
    agent_type: tuple[int, ...] | None = None
    has_map: bool | None = None
    scenarios: tuple[str, ...] | None = None
    exclude_scenarios: tuple[str, ...] | None = None

    KEYS = ("source", "shard", "behaviour", "metadata", "scored_only", "focal_only", "ranges", "agent_type",
            "has_map", "scenarios", "exclude_scenarios")

    @staticmethod
    def of(f: "ScoreFilters | Mapping[str, Any] | None") -> "ScoreFilters":
        if f is None:
            return ScoreFilters()
        if isinstance(f, ScoreFilters):
            return f
        if not isinstance(f, Mapping):
            raise ValueRangeError("filters", f"filters must be a mapping, not {type(f).__name__}", "filters")
        unknown = sorted(set(f) - set(ScoreFilters.KEYS))
        if unknown:
            raise ValueRangeError("filters", f"unknown filter keys {unknown} (allowed: {', '.join(ScoreFilters.KEYS)})",
                                  unknown[0])
        meta = f.get("metadata") or {}
        if not isinstance(meta, Mapping):
            raise ValueRangeError("filters", "metadata filter must be a mapping of column -> value(s)", "metadata")
        for k in meta:
            if not isinstance(k, str) or not IDENTIFIER.match(k):
                raise ValueRangeError("filters", f"metadata column {k!r} is not a plain identifier", "metadata")

        def shard_id(x: Any) -> int:
            try:
                return check_id(int(x), "shard")
            except (TypeError, ValueError):
                raise ValueRangeError("filters", f"shard {x!r} is not a shard id", "shard") from None

        empties = [k for k in ("source", "shard", "behaviour", "agent_type", "scenarios")
                   if f.get(k) is not None and _tuple(f.get(k)) == ()]
        if empties:
            raise ValueRangeError("filters", f"filter {empties[0]} is an empty list (matches nothing)", empties[0])
        has_map = f.get("has_map")
        if has_map is not None and not isinstance(has_map, bool):
            raise ValueRangeError("filters", f"has_map={has_map!r} must be true or false", "has_map")
        return ScoreFilters(
            source=_tuple(f.get("source")),
            shard=_tuple(f.get("shard"), shard_id),
            behaviour=_tuple(f.get("behaviour")),
            metadata=tuple(sorted((k, tuple(sorted(_tuple(v, lambda x: x) or (), key=repr))) for k, v in meta.items())),
            scored_only=bool(f.get("scored_only", True)),
            focal_only=bool(f.get("focal_only", False)),
            ranges=_ranges(f.get("ranges")),
            agent_type=_tuple(f.get("agent_type"), _agent_type),
            has_map=has_map,
            scenarios=_ids(f.get("scenarios"), "scenarios"),
            exclude_scenarios=_ids(f.get("exclude_scenarios"), "exclude_scenarios") or None,
        )

    def canonical(self) -> dict:
        """A JSON-able, order-independent form (for manifests, hashes and cursor digests)."""
        d: dict[str, Any] = {"scored_only": self.scored_only}
        if self.focal_only:
            d["focal_only"] = True
        for k in ("source", "shard", "behaviour"):
            v = getattr(self, k)
            if v is not None:
                d[k] = list(v)
        if self.metadata:
            d["metadata"] = {k: list(v) for k, v in self.metadata}
        if self.ranges:
            d["ranges"] = {name: {k: v for k, v in (("min", lo), ("max", hi)) if v is not None}
                           for name, lo, hi in self.ranges}
        for k in ("agent_type", "scenarios", "exclude_scenarios"):
            v = getattr(self, k)
            if v is not None:
                d[k] = list(v)
        if self.has_map is not None:
            d["has_map"] = self.has_map
        return d


def _number(v: Any, where: str) -> float | None:
    if v is None:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueRangeError("filters", f"range bound {where}={v!r} must be a finite number", "ranges")
    return float(v)


def _ranges(r: Any) -> tuple[tuple[str, float | None, float | None], ...]:
    """``{field: {"min": a, "max": b}}`` (or ``{field: [a, b]}``, None for an open end), checked."""
    if r is None:
        return ()
    if not isinstance(r, Mapping):
        raise ValueRangeError("filters", "ranges must be a mapping of score field -> {min, max}", "ranges")
    out = []
    for name, bounds in r.items():
        if name not in RANGE_FIELDS:
            raise ValueRangeError("filters", f"range on unknown score field {name!r} (one of "
                                             f"{', '.join(RANGE_FIELDS)})", "ranges")
        if isinstance(bounds, Mapping):
            extra = sorted(set(bounds) - {"min", "max"})
            if extra:
                raise ValueRangeError("filters", f"range {name!r} has unknown bounds {extra} (min, max)", "ranges")
            lo, hi = bounds.get("min"), bounds.get("max")
        elif isinstance(bounds, (list, tuple)) and len(bounds) == 2:
            lo, hi = bounds
        else:
            raise ValueRangeError("filters", f"range {name!r} must be {{min, max}} or [min, max]", "ranges")
        lo, hi = _number(lo, f"{name}.min"), _number(hi, f"{name}.max")
        if lo is None and hi is None:
            continue
        if lo is not None and hi is not None and lo > hi:
            raise ValueRangeError("filters", f"range {name!r}: min {lo} > max {hi} (matches nothing)", "ranges")
        out.append((name, lo, hi))
    return tuple(sorted(out))


def _agent_type(x: Any) -> int:
    if isinstance(x, str) and x in AGENT_TYPE_CODE:
        return AGENT_TYPE_CODE[x]
    if isinstance(x, (int, str)) and not isinstance(x, bool) and str(x).isdigit() \
            and int(x) in AGENT_TYPE_CODE.values():
        return int(x)
    raise ValueRangeError("filters", f"agent_type {x!r} is not an agent type (one of "
                                     f"{', '.join(AGENT_TYPE_CODE)})", "agent_type")


def _ids(v: Any, name: str) -> tuple[str, ...] | None:
    if v is None:
        return None
    if isinstance(v, str) or not isinstance(v, (list, tuple, set, frozenset)):
        raise ValueRangeError("filters", f"{name} must be a list of scenario ids", name)
    if len(v) > MAX_LISTED_SCENARIOS:
        raise ValueRangeError("filters", f"{name} lists {len(v)} ids (at most {MAX_LISTED_SCENARIOS})", name)
    if any(not isinstance(x, str) or not x for x in v):
        raise ValueRangeError("filters", f"{name} must hold non-empty strings", name)
    return tuple(sorted(set(v)))


def extra_conditions(f: ScoreFilters, columns: frozenset[str], mt: pa.Table | None, params: dict[str, Any],
                     register: dict[str, Any], root: Any) -> list[str]:
    """WHERE conditions for the range, agent-type, map and scenario-list filters (values bound in
    ``params``; id lists registered as Arrow tables in ``register`` and semi-joined)."""
    where: list[str] = []
    for i, (name, lo, hi) in enumerate(f.ranges):
        if name not in columns:
            raise SchemaError(root, f"the score files of this run have no {name} column to filter on", "ranges")
        if lo is not None:
            params[f"r{i}_lo"] = lo
            where.append(f"s.{name} >= $r{i}_lo")
        if hi is not None:
            params[f"r{i}_hi"] = hi
            where.append(f"s.{name} <= $r{i}_hi")
    if f.agent_type is not None:
        if "agent_type" not in columns:
            raise SchemaError(root, "the score files of this run have no agent_type column", "agent_type")
        params["f_agent_type"] = list(f.agent_type)
        where.append("list_contains($f_agent_type, CAST(s.agent_type AS INTEGER))")
    if f.has_map is not None:
        if mt is None or "has_map" not in mt.column_names:
            raise ValueRangeError("filters", "the has_map filter needs scenario metadata with a has_map column "
                                             "(the API and the CLI join it from the shards)", "has_map")
        params["f_has_map"] = f.has_map
        where.append("coalesce(m.has_map, false) = $f_has_map")
    for key, neg in (("scenarios", ""), ("exclude_scenarios", "NOT ")):
        ids = getattr(f, key)
        if ids is None:
            continue
        name = f"ids_{uuid.uuid4().hex[:12]}"
        register[name] = pa.table({"scenario_id": pa.array(ids, pa.string())})
        where.append(f"s.scenario_id {neg}IN (SELECT scenario_id FROM {name})")
    return where
