"""Geometry helpers of :mod:`model.features` (split out of it; ``model.features`` re-exports the
public names): rotations, last-valid indices, agent headings, and the map's lane-segment vectors
(world frame) with the selection of the segments near the agents (scene frame)."""

from __future__ import annotations

import numpy as np

from storage.exact_math import atan2
from storage.scenario import VectorMap

TURN_NONE, TURN_LEFT, TURN_RIGHT = 0, 1, 2
NUM_TURN_DIRECTIONS = 3


def _rotate(v: np.ndarray, angle: np.ndarray | float) -> np.ndarray:
    """Rotate 2-D vectors ``v [..., 2]`` by ``angle`` (broadcast over leading dims) counter-clockwise."""
    c, s = np.cos(angle), np.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], axis=-1)


def _last_valid_index(valid: np.ndarray) -> np.ndarray:
    """int [N]: index of the last True along axis 1 (-1 when none)."""
    t = valid.shape[1]
    rev = valid[:, ::-1]
    has = rev.any(axis=1)
    return np.where(has, t - 1 - rev.argmax(axis=1), -1)


def _headings(
    pos: np.ndarray,
    valid: np.ndarray,
    headings: np.ndarray | None,
    velocities: np.ndarray | None,
    min_disp: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Heading of every agent at its last valid observed step, in the frame ``pos`` is given in.

    Order of preference: recorded heading; direction from the most recent earlier valid position at
    least ``min_disp`` away; recorded velocity (if faster than ``min_disp`` per second); else 0.

    Returns:
        theta float64 [N], heading_valid bool [N], last int [N] (last valid observed index, -1 if none).
    """
    n = pos.shape[0]
    last = _last_valid_index(valid)
    rows = np.arange(n)
    lc = np.maximum(last, 0)
    theta = np.zeros(n)
    ok = np.zeros(n, bool)
    has_last = last >= 0

    if headings is not None:
        h = headings[rows, lc]
        good = has_last & np.isfinite(h)
        theta = np.where(good, h, theta)
        ok |= good

    # displacement from the most recent earlier valid position at least min_disp away
    p_last = pos[rows, lc]  # [N, 2]
    d = pos - p_last[:, None, :]
    far = valid & ((d * d).sum(-1) >= min_disp * min_disp)
    far &= np.arange(pos.shape[1])[None, :] < lc[:, None]
    k = _last_valid_index(far)
    good = ~ok & has_last & (k >= 0)
    vec = p_last - pos[rows, np.maximum(k, 0)]
    theta = np.where(good, atan2(vec[:, 1], vec[:, 0]), theta)
    ok |= good

    if velocities is not None:
        v = velocities[rows, lc]
        good = ~ok & has_last & np.isfinite(v).all(-1) & ((v * v).sum(-1) >= min_disp * min_disp)
        theta = np.where(good, atan2(v[:, 1], v[:, 0]), theta)
        ok |= good
    return theta, ok, last


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def _lane_vectors(
    vmap: VectorMap, turn_threshold: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Centerline segments of all lanes (world frame).

    Returns start [S, 2], vector [S, 2], is_intersection [S], lane_type [S], turn [S].
    """
    offsets = vmap.lane_offsets.astype(np.int64)
    pts = vmap.lane_points
    lens = np.diff(offsets)
    seg_counts = np.maximum(lens - 1, 0)
    lane_of_seg = np.repeat(np.arange(vmap.num_lanes), seg_counts)
    # start index of each segment: offsets[lane] + j for j < len-1
    first = np.repeat(offsets[:-1], seg_counts)
    local = np.arange(seg_counts.sum()) - np.repeat(np.cumsum(seg_counts) - seg_counts, seg_counts)
    start_idx = first + local
    start = pts[start_idx]
    vec = pts[start_idx + 1] - start

    # turn direction per lane: angle between first and last segment
    turn_lane = np.zeros(vmap.num_lanes, np.int64)
    has = seg_counts >= 2
    if has.any():
        o = offsets[:-1][has]
        e = offsets[1:][has]
        v0 = pts[o + 1] - pts[o]
        v1 = pts[e - 1] - pts[e - 2]
        ang = _wrap(atan2(v1[:, 1], v1[:, 0]) - atan2(v0[:, 1], v0[:, 0]))
        t = np.where(ang > turn_threshold, TURN_LEFT, np.where(ang < -turn_threshold, TURN_RIGHT, TURN_NONE))
        turn_lane[has] = t
    return (
        start,
        vec,
        vmap.is_intersection[lane_of_seg].astype(np.int64),
        vmap.lane_type[lane_of_seg].astype(np.int64),
        turn_lane[lane_of_seg],
    )


def _select_lanes(vmap: VectorMap, turn_threshold: float, origin: np.ndarray, rotation: float, anchor: np.ndarray,
                  at_last: np.ndarray, lane_radius: float, max_lane_vectors: int | None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """The lane segments within ``lane_radius`` of an agent's anchor (those at the last observed
    step, else all), the ``max_lane_vectors`` nearest at most, in the scene frame: positions,
    vectors, is_intersection, lane_type, turn; None when the map has no segment."""
    start_w, vec_w, isect, ltype, turn = _lane_vectors(vmap, turn_threshold)
    if not start_w.shape[0]:
        return None
    start = _rotate(start_w - origin, -rotation)
    centres = anchor[at_last] if at_last.any() else anchor
    d2 = ((start[:, None, :] - centres[None, :, :]) ** 2).sum(-1).min(axis=1)  # [S]
    sel = np.flatnonzero(d2 < lane_radius**2)
    if max_lane_vectors is not None and sel.size > max_lane_vectors:
        part = np.argpartition(d2[sel], max_lane_vectors - 1)[: max_lane_vectors]
        sel = np.sort(sel[part])
    return start[sel], _rotate(vec_w[sel], -rotation), isect[sel], ltype[sel], turn[sel]
