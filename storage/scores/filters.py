"""Which agent rows a score query considers: :class:`ScoreFilters`, parsed from a request's mapping."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from storage.errors import ValueRangeError
from storage.scores.schema import check_id
from storage.scores.sql import IDENTIFIER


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

    KEYS = ("source", "shard", "behaviour", "metadata", "scored_only", "focal_only")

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

        empties = [k for k in ("source", "shard", "behaviour") if f.get(k) is not None and _tuple(f.get(k)) == ()]
        if empties:
            raise ValueRangeError("filters", f"filter {empties[0]} is an empty list (matches nothing)", empties[0])
        return ScoreFilters(
            source=_tuple(f.get("source")),
            shard=_tuple(f.get("shard"), shard_id),
            behaviour=_tuple(f.get("behaviour")),
            metadata=tuple(sorted((k, tuple(sorted(_tuple(v, lambda x: x) or (), key=repr))) for k, v in meta.items())),
            scored_only=bool(f.get("scored_only", True)),
            focal_only=bool(f.get("focal_only", False)),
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
        return d
