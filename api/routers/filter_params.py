"""Score filters as query parameters (shared by the score, embedding, similarity and duplicate routes):
``source``, ``shard``, ``behaviour``, ``agent_type`` (repeatable), ``has_map``, ``focal_only``,
``range=field:min:max`` (repeatable; an empty bound is open: ``range=u_agent:2:``), ``tag`` (a tag's
scenarios) and ``view`` (a saved view's filters, which the other parameters narrow)."""

from __future__ import annotations

import re
from typing import Annotated, Any

from fastapi import Query

from api.problems import Problem

_NUM = r"[-+]?(?:\d+(?:\.\d*)?|\.\d+)(?:[eE][-+]?\d+)?"
RANGE = re.compile(rf"^([A-Za-z_][A-Za-z0-9_]{{0,62}}):({_NUM})?:({_NUM})?$")
Str = Annotated[str, Query(min_length=1, max_length=255)]


def filter_params(
    source: Annotated[list[Str] | None, Query(description="Only these sources (repeatable).")] = None,
    shard: Annotated[list[Annotated[int, Query(ge=0, le=2**63 - 1)]] | None,
                     Query(description="Only these shard ids (repeatable).")] = None,
    behaviour: Annotated[list[Str] | None, Query(description="Only these behaviour labels (repeatable).")] = None,
    agent_type: Annotated[list[Str] | None, Query(description="Agent types by name (vehicle, pedestrian, ...) "
                                                              "or code (repeatable).")] = None,
    has_map: Annotated[bool | None, Query(description="Only scenarios with (true) / without (false) a map.")] = None,
    focal_only: Annotated[bool, Query(description="Only focal agents.")] = False,
    range: Annotated[list[Annotated[str, Query(max_length=200, pattern=RANGE.pattern)]] | None, Query(
        description="field:min:max on a score field (u_agent, u_top, novelty, minADE, ...); either bound may "
                    "be empty. Repeatable.", examples=["u_agent:2.5:", "minADE::1.0"])] = None,
    tag: Annotated[str | None, Query(min_length=1, max_length=255, description="Only a tag's scenarios.")] = None,
    view: Annotated[int | None, Query(ge=1, le=2**63 - 1, description="Start from a saved view's filters.")] = None,
) -> dict[str, Any]:
    """The query's filters as a :class:`storage.scores.ScoreFilters` mapping, plus ``tag`` / ``view``
    (resolved against the catalogue by :func:`api.routers.views_common.resolve_filters`)."""
    f: dict[str, Any] = {}
    for k, v in (("source", source), ("shard", shard), ("behaviour", behaviour), ("agent_type", agent_type)):
        if v:
            f[k] = list(v)
    if has_map is not None:
        f["has_map"] = has_map
    if focal_only:
        f["focal_only"] = True
    if range:
        ranges: dict[str, dict] = {}
        for r in range:
            m = RANGE.match(r)
            if m is None:  # the pattern already refused it; kept for direct calls
                raise Problem(422, f"range {r!r} is not field:min:max", field="range")
            lo, hi = (float(x) if x else None for x in m.group(2, 3))
            b = ranges.setdefault(m.group(1), {})
            b.update({k: v for k, v in (("min", lo), ("max", hi)) if v is not None})
        f["ranges"] = ranges
    return {"filters": f, "tag": tag, "view": view}
