"""Argoverse 2 map JSON (``log_map_archive_*.json``) -> :class:`VectorMap` (split out of
:mod:`storage.av2`, which re-exports :func:`parse_av2_map`)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from storage.errors import CorruptFileError, EmptyInputError, NotFoundError, SchemaError, ValueRangeError
from storage.scenario import LANE_TYPE_BY_NAME, LaneType, VectorMap


def _points(path: Path, pts, what: str) -> np.ndarray:
    if not isinstance(pts, list) or not pts:
        raise SchemaError(path, f"{what} must be a non-empty list of {{x, y, z}} points", what)
    try:
        arr = np.array([(p["x"], p["y"]) for p in pts], dtype=np.float64)
    except (KeyError, TypeError, ValueError) as e:
        raise SchemaError(path, f"{what}: points need numeric 'x' and 'y' ({type(e).__name__}: {e})",
                          what) from None
    if not np.isfinite(arr).all():
        raise ValueRangeError(path, f"{what}: NaN/inf coordinates", what)
    return arr


_CENTERLINE_PTS = 10  # av2.geometry.interpolate.NUM_CENTERLINE_INTERP_PTS


def _resample(line: np.ndarray, k: int) -> np.ndarray:
    """Resample a polyline to k points equally spaced in arc length."""
    if len(line) == 1:
        return np.repeat(line, k, axis=0)
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(line[:1], k, axis=0)
    q = np.linspace(0.0, s[-1], k)
    return np.stack([np.interp(q, s, line[:, 0]), np.interp(q, s, line[:, 1])], axis=1)


def _records(path: Path, obj, key: str) -> list[tuple[int, dict]]:
    if isinstance(obj, dict):
        items = list(obj.items())
    elif isinstance(obj, list):
        items = [(None, v) for v in obj]
    else:
        raise SchemaError(path, f"{key!r} must be an object keyed by id (or a list)", key)
    out = []
    for k, rec in items:
        if not isinstance(rec, dict):
            raise SchemaError(path, f"{key}[{k}] is not an object", key)
        rid = rec.get("id", k)
        try:
            rid = int(rid)
        except (TypeError, ValueError):
            raise SchemaError(path, f"{key}[{k}] has no integer 'id'", f"{key}.id") from None
        out.append((rid, rec))
    out.sort(key=lambda kv: kv[0])
    return out


def parse_av2_map(json_path: Path) -> VectorMap:
    """Parse an Argoverse 2 ``log_map_archive_*.json`` into a :class:`VectorMap`.

    Lanes: ``lane_segments[*].centerline`` (x, y; z dropped), sorted by lane id, with
    ``is_intersection`` and ``lane_type`` (VEHICLE / BIKE / BUS; anything else -> UNKNOWN).
    Pedestrian crossings: the polygon ``edge1 + reversed(edge2)``, sorted by id.
    """
    json_path = Path(json_path)
    doc = _load_map_json(json_path)
    lanes, lane_ids, inter, ltype = _parse_lanes(json_path, doc["lane_segments"])
    lane_lens = np.array([len(p) for p in lanes], np.int64)
    lane_points = _lane_points_array(json_path, lanes, lane_ids)
    crossings, crossing_ids = _parse_crossings(json_path, doc.get("pedestrian_crossings") or {})
    cmap = VectorMap.from_polylines([], crossings=crossings, crossing_ids=np.array(crossing_ids, np.int64))
    return VectorMap(
        lane_ids=np.array(lane_ids, np.int64),
        lane_points=lane_points,
        lane_offsets=np.concatenate([[0], np.cumsum(lane_lens)]).astype(np.int64),
        is_intersection=np.array(inter, bool),
        lane_type=np.array(ltype, np.int8),
        crossing_ids=cmap.crossing_ids,
        crossing_points=cmap.crossing_points,
        crossing_offsets=cmap.crossing_offsets,
    )


def _load_map_json(json_path: Path) -> dict:
    """The map file's JSON object (checked to have ``lane_segments``)."""
    try:
        with open(json_path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise NotFoundError(json_path, "map file does not exist") from None
    except OSError as e:
        raise CorruptFileError(json_path, f"cannot read map file: {e.strerror or e}") from None
    if not raw.strip():
        raise EmptyInputError(json_path, "map file is empty")
    try:
        doc = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CorruptFileError(json_path, f"map is not valid JSON ({e})") from None
    if not isinstance(doc, dict):
        raise SchemaError(json_path, "map JSON must be an object with 'lane_segments'", "lane_segments")
    if "lane_segments" not in doc:
        raise SchemaError(json_path, "map JSON has no 'lane_segments'", "lane_segments")
    return doc


def _parse_lanes(json_path: Path, segments) -> tuple[list, list, list, list]:
    """Per lane (sorted by id): its centerline points, id, is_intersection and lane type code."""
    lanes: list = []  # per lane: list of (x, y) tuples (fast path) or an ndarray
    lane_ids, inter, ltype = [], [], []
    for lid, rec in _records(json_path, segments, "lane_segments"):
        if "centerline" in rec:
            cl = rec["centerline"]
            try:  # fast path: plain tuples, one numpy conversion for the whole map below
                pts = [(p["x"], p["y"]) for p in cl] if isinstance(cl, list) and cl else None
            except (KeyError, TypeError):
                pts = None
            lanes.append(pts if pts is not None else
                         _points(json_path, cl, f"lane_segments[{lid}].centerline"))
        elif "left_lane_boundary" in rec and "right_lane_boundary" in rec:
            # Older static-map archives store only the boundaries; the av2 map API then derives the
            # centerline as the midpoint of both boundaries resampled to 10 points. Do the same.
            left = _points(json_path, rec["left_lane_boundary"], f"lane_segments[{lid}].left_lane_boundary")
            right = _points(json_path, rec["right_lane_boundary"],
                            f"lane_segments[{lid}].right_lane_boundary")
            lanes.append(0.5 * (_resample(left, _CENTERLINE_PTS) + _resample(right, _CENTERLINE_PTS)))
        else:
            raise SchemaError(json_path, f"lane segment {lid} has no 'centerline' (nor lane boundaries)",
                              "centerline")
        lane_ids.append(lid)
        inter.append(bool(rec.get("is_intersection", False)))
        lt = LANE_TYPE_BY_NAME.get(str(rec.get("lane_type", "")).upper(), LaneType.UNKNOWN)
        if lt not in (LaneType.VEHICLE, LaneType.BIKE, LaneType.BUS):
            lt = LaneType.UNKNOWN
        ltype.append(int(lt))
    return lanes, lane_ids, inter, ltype


def _lane_points_array(json_path: Path, lanes: list, lane_ids: list) -> np.ndarray:
    """All lanes' points as one float64 [P, 2] array (a non-finite or non-numeric point is named)."""
    flat = [xy for pts in lanes for xy in (pts.tolist() if isinstance(pts, np.ndarray) else pts)]
    try:
        lane_points = np.array(flat, np.float64).reshape(-1, 2)
        ok = bool(np.isfinite(lane_points).all())
    except (TypeError, ValueError):
        ok = False
    if not ok:  # slow path only to name the offending lane
        for lid, pts in zip(lane_ids, lanes):
            _points(json_path, [{"x": x, "y": y} for x, y in pts], f"lane_segments[{lid}].centerline")
        raise CorruptFileError(json_path, "unreadable lane centerlines")  # pragma: no cover
    return lane_points


def _parse_crossings(json_path: Path, pcs) -> tuple[list, list]:
    """Pedestrian crossing polygons (``edge1 + reversed(edge2)``) and their ids, sorted by id."""
    crossings, crossing_ids = [], []
    for cid, rec in _records(json_path, pcs, "pedestrian_crossings"):
        if "edge1" not in rec or "edge2" not in rec:
            raise SchemaError(json_path, f"pedestrian crossing {cid} needs 'edge1' and 'edge2'",
                              "pedestrian_crossings")
        e1 = _points(json_path, rec["edge1"], f"pedestrian_crossings[{cid}].edge1")
        e2 = _points(json_path, rec["edge2"], f"pedestrian_crossings[{cid}].edge2")
        crossings.append(np.concatenate([e1, e2[::-1]], axis=0))
        crossing_ids.append(cid)
    return crossings, crossing_ids
