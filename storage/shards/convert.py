"""One scenario as shard rows and back: :func:`scenario_to_tables` for the writer, and the decoding of
a row group's columns into :class:`~storage.scenario.Scenario` objects for the reader."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow as pa

from storage.errors import CorruptFileError
from storage.scenario import AGENT_TYPES, Scenario, VectorMap
from storage.shards.format import MAP_SCHEMA, TRACK_SCHEMA


def scenario_meta(scn: Scenario) -> dict:
    return {
        "scenario_id": scn.scenario_id,
        "num_agents": scn.num_agents,
        "num_scored": int(scn.scored_mask.sum()),
        "num_steps": scn.num_steps,
        "num_observed": int(scn.num_observed),
        "sample_rate_hz": float(scn.sample_rate_hz),
        "source": scn.source,
        "city": scn.city,
        "rarity": scn.rarity,
        "has_heading": scn.headings is not None,
        "has_velocity": scn.velocities is not None,
        "has_map": scn.map is not None,
    }


def scenario_to_tables(scn: Scenario) -> tuple[pa.Table, pa.Table]:
    """One scenario as (tracks rows, map rows) in the shard schemas."""
    a_idx, t_idx = np.nonzero(scn.valid)  # row order: agent-major, then timestep
    n_rows = a_idx.size
    type_names = np.array([t.value for t in AGENT_TYPES], dtype=object)
    focal = scn.focal_index
    focal_id = str(scn.track_ids[focal]) if focal is not None else ""
    behaviour = scn.behaviour if scn.behaviour is not None else np.full(scn.num_agents, "", dtype=object)

    def col_or_null(arr: np.ndarray | None) -> pa.Array:
        if arr is None:
            return pa.nulls(n_rows, pa.float64())
        return pa.array(np.asarray(arr, dtype=np.float64), pa.float64())

    tracks = pa.table(
        {
            "scenario_id": pa.array(np.full(n_rows, scn.scenario_id, dtype=object), pa.string()),
            "track_id": pa.array(scn.track_ids.astype(str).astype(object)[a_idx], pa.string()),
            "agent_index": pa.array(a_idx.astype(np.int32)),
            "object_type": pa.array(type_names[scn.agent_type.astype(np.int64)][a_idx], pa.string()),
            "object_category": pa.array(scn.category.astype(np.int8)[a_idx]),
            "timestep": pa.array(t_idx.astype(np.int32)),
            "observed": pa.array(t_idx < scn.num_observed),
            "position_x": pa.array(scn.positions[a_idx, t_idx, 0].astype(np.float64)),
            "position_y": pa.array(scn.positions[a_idx, t_idx, 1].astype(np.float64)),
            "heading": col_or_null(None if scn.headings is None else scn.headings[a_idx, t_idx]),
            "velocity_x": col_or_null(None if scn.velocities is None else scn.velocities[a_idx, t_idx, 0]),
            "velocity_y": col_or_null(None if scn.velocities is None else scn.velocities[a_idx, t_idx, 1]),
            "behaviour": pa.array(np.asarray(behaviour, dtype=object)[a_idx].astype(str).astype(object),
                                  pa.string()),
            "focal_track_id": pa.array(np.full(n_rows, focal_id, dtype=object), pa.string()),
            "city": pa.array(np.full(n_rows, scn.city, dtype=object), pa.string()),
        },
        schema=TRACK_SCHEMA,
    )

    m = scn.map
    if m is None:
        maps = MAP_SCHEMA.empty_table()
    else:
        def split(points: np.ndarray, offsets: np.ndarray, axis: int) -> pa.Array:
            values = pa.array(np.ascontiguousarray(points[:, axis], dtype=np.float64))
            return pa.ListArray.from_arrays(pa.array(offsets.astype(np.int32)), values)

        n_l, n_c = m.num_lanes, m.num_crossings
        lanes = pa.table(
            {
                "scenario_id": pa.array([scn.scenario_id] * n_l, pa.string()),
                "kind": pa.array(np.zeros(n_l, np.int8)),
                "feature_id": pa.array(m.lane_ids.astype(np.int64)),
                "is_intersection": pa.array(m.is_intersection.astype(bool)),
                "lane_type": pa.array(m.lane_type.astype(np.int8)),
                "x": split(m.lane_points, m.lane_offsets, 0),
                "y": split(m.lane_points, m.lane_offsets, 1),
            },
            schema=MAP_SCHEMA,
        )
        crossings = pa.table(
            {
                "scenario_id": pa.array([scn.scenario_id] * n_c, pa.string()),
                "kind": pa.array(np.ones(n_c, np.int8)),
                "feature_id": pa.array(m.crossing_ids.astype(np.int64)),
                "is_intersection": pa.array(np.zeros(n_c, bool)),
                "lane_type": pa.array(np.full(n_c, 3, np.int8)),
                "x": split(m.crossing_points, m.crossing_offsets, 0),
                "y": split(m.crossing_points, m.crossing_offsets, 1),
            },
            schema=MAP_SCHEMA,
        )
        maps = pa.concat_tables([lanes, crossings])
    return tracks, maps


def decode_strings(col: pa.ChunkedArray | pa.Array) -> np.ndarray:
    """Arrow string/dictionary column -> numpy object array (decoding each distinct value once)."""
    if isinstance(col, pa.ChunkedArray):
        col = col.combine_chunks()
    if pa.types.is_dictionary(col.type):
        values = np.asarray(col.dictionary.to_pylist(), dtype=object)
        return values[col.indices.to_numpy(zero_copy_only=False)]
    return np.asarray(col.to_pylist(), dtype=object)


def tracks_to_scenario(cols: dict, lo: int, hi: int, meta: dict, vmap: VectorMap | None,
                        shard: str, path: Path) -> Scenario:
    a = cols["agent_index"][lo:hi]
    t = cols["timestep"][lo:hi]
    n, steps = int(meta["num_agents"]), int(meta["num_steps"])
    if a.size == 0 or a.max() >= n or t.max() >= steps or a.min() < 0 or t.min() < 0:
        raise CorruptFileError(path, f"scenario {meta['scenario_id']}: agent/timestep index out of range")
    first = np.flatnonzero(np.r_[True, a[1:] != a[:-1]])  # rows are agent-major and contiguous
    positions = np.zeros((n, steps, 2))
    positions[a, t, 0] = cols["position_x"][lo:hi]
    positions[a, t, 1] = cols["position_y"][lo:hi]
    valid = np.zeros((n, steps), dtype=bool)
    valid[a, t] = True
    headings = velocities = None
    if meta["has_heading"]:
        headings = np.zeros((n, steps))
        headings[a, t] = cols["heading"][lo:hi]
    if meta["has_velocity"]:
        velocities = np.zeros((n, steps, 2))
        velocities[a, t, 0] = cols["velocity_x"][lo:hi]
        velocities[a, t, 1] = cols["velocity_y"][lo:hi]
    agent_rows = lo + first
    behaviour = cols["behaviour"][agent_rows]
    return Scenario(
        scenario_id=meta["scenario_id"],
        track_ids=cols["track_id"][agent_rows],
        agent_type=cols["object_type_code"][agent_rows],
        category=cols["object_category"][agent_rows].astype(np.int8),
        positions=positions,
        valid=valid,
        num_observed=int(meta["num_observed"]),
        sample_rate_hz=float(meta["sample_rate_hz"]),
        headings=headings,
        velocities=velocities,
        map=vmap,
        source=meta["source"],
        city=meta["city"],
        shard=shard,
        behaviour=behaviour if any(behaviour) else None,
        rarity=meta.get("rarity", ""),
        size_bytes=int(meta.get("size_bytes", 0)),
    )


def map_from_rows(cols: dict, lo: int, hi: int) -> VectorMap:
    kind = cols["kind"][lo:hi]
    xs, ys, offs = cols["x_values"], cols["y_values"], cols["x_offsets"]
    lanes = np.flatnonzero(kind == 0) + lo
    crossings = np.flatnonzero(kind == 1) + lo

    def gather(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if rows.size == 0:
            return np.zeros((0, 2)), np.zeros(1, np.int64)
        starts, ends = offs[rows], offs[rows + 1]
        idx = np.concatenate([np.arange(s, e) for s, e in zip(starts, ends)])
        pts = np.stack([xs[idx], ys[idx]], axis=1)
        return pts, np.concatenate([[0], np.cumsum(ends - starts)]).astype(np.int64)

    lp, lo_ = gather(lanes)
    cp, co = gather(crossings)
    return VectorMap(
        lane_ids=cols["feature_id"][lanes],
        lane_points=lp,
        lane_offsets=lo_,
        is_intersection=cols["is_intersection"][lanes].astype(bool),
        lane_type=cols["lane_type"][lanes].astype(np.int8),
        crossing_ids=cols["feature_id"][crossings],
        crossing_points=cp,
        crossing_offsets=co,
    )
