"""Where a scenario was recorded (its *location*), read from the shard index without decoding it.

- ETH/UCY and TrajNet recordings (``source`` ``eth-ucy/<file stem>``): ``eth`` (biwi_eth), ``hotel``
  (biwi_hotel), ``zara`` (crowds_zara*), ``univ`` (students*, uni_examples) and, for the Stanford
  Drone videos (``<scene>_<video>``), the scene: ``bookstore``, ``coupa``, ``deathCircle``,
  ``gates``, ``hyang``, ``nexus``, ...
- the synthetic corpus (``city`` ``synth-<map kind>``): the map layout, ``straight``, ``curve``,
  ``three_way`` (T-junction) or ``four_way``.
- anything else: its ``city`` or, without one, its ``source``.

The shift scenario of protocol v2 draws its seed split from some locations only; the per-location
test metrics group by the same label.
"""

from __future__ import annotations

import re
from pathlib import Path

from storage.shards import ShardReader, shard_paths

_ETH_UCY_PREFIXES = (("biwi_eth", "eth"), ("biwi_hotel", "hotel"), ("crowds_zara", "zara"), ("students", "univ"),
                     ("uni_examples", "univ"))
_VIDEO = re.compile(r"^(?P<scene>[A-Za-z]+)_\d+$")  # a Stanford Drone video: <scene>_<n>


def location_of(source: str, city: str) -> str:
    """The location label of a scenario with this ``source`` and ``city``."""
    if city.startswith("synth-"):
        return city[len("synth-"):]
    if source.startswith("eth-ucy/"):
        stem = source[len("eth-ucy/"):]
        for prefix, loc in _ETH_UCY_PREFIXES:
            if stem.startswith(prefix):
                return loc
        m = _VIDEO.match(stem)
        if m:
            return m.group("scene")
        return stem
    return city or source


def scenario_index(paths: list[str]) -> dict[str, dict]:
    """``{scenario_id: {"location", "size_bytes", "num_scored"}}`` for every scenario of the corpora
    ``paths`` (``num_scored``: its scored agents, what a scenario's score is the max over)."""
    out: dict[str, dict] = {}
    for p in paths:
        for sp in shard_paths(Path(p)):
            for m in ShardReader(sp).index:
                out[m["scenario_id"]] = {"location": location_of(m.get("source", ""), m.get("city", "")),
                                         "size_bytes": int(m.get("size_bytes", 0)),
                                         "num_scored": int(m.get("num_scored", 0))}
    return out


__all__ = ["location_of", "scenario_index"]
