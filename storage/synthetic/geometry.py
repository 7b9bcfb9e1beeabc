"""Plane geometry of the synthetic maps: polylines, arcs, Bezier connectors, rotations (metres, radians)."""

from __future__ import annotations

import math

import numpy as np

from storage.exact_math import cube, solve_2x2

GEOMETRY_STEP = 0.5  # m between the points of every internal lane polyline


def cumulative_length(points: np.ndarray) -> np.ndarray:
    """Arc length at each point of a polyline ``[n, 2]`` -> ``[n]``, starting at 0."""
    d = np.diff(points, axis=0)
    return np.concatenate([[0.0], np.cumsum(np.sqrt((d * d).sum(1)))])


def resample_polyline(points: np.ndarray, step: float) -> np.ndarray:
    """The polyline with evenly spaced points at most ``step`` metres apart (ends kept)."""
    s = cumulative_length(points)
    n = max(int(math.ceil(s[-1] / step)), 1)
    t = np.linspace(0.0, s[-1], n + 1)
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], 1)


def reference_line(pieces: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    """Points ``[n, 2]`` and headings ``[n]`` of a line built from ``("line", length)`` and
    ``("arc", radius, signed angle)`` pieces, starting at the origin heading +x, GEOMETRY_STEP apart."""
    points = [np.zeros((1, 2))]
    headings = [np.zeros(1)]
    x = y = h = 0.0
    for piece in pieces:
        if piece[0] == "line":
            length = piece[1]
            n = max(int(math.ceil(length / GEOMETRY_STEP)), 1)
            t = np.arange(1, n + 1) * (length / n)
            px, py, ph = x + t * math.cos(h), y + t * math.sin(h), np.full(n, h)
        else:
            radius, angle = piece[1], piece[2]
            sign = 1.0 if angle > 0 else -1.0
            n = max(int(math.ceil(radius * abs(angle) / GEOMETRY_STEP)), 1)
            a = np.arange(1, n + 1) * (angle / n)
            cx, cy = x - sign * radius * math.sin(h), y + sign * radius * math.cos(h)
            px, py, ph = cx + sign * radius * np.sin(h + a), cy - sign * radius * np.cos(h + a), h + a
        points.append(np.stack([px, py], 1))
        headings.append(ph)
        x, y, h = float(px[-1]), float(py[-1]), float(ph[-1])
    return np.concatenate(points), np.concatenate(headings)


def bezier_connector(p0: np.ndarray, d0: np.ndarray, p3: np.ndarray, d3: np.ndarray,
                     turn: bool) -> np.ndarray:
    """Cubic Bezier from ``p0`` leaving along unit ``d0`` to ``p3`` arriving along ``d3``. A turn uses
    the circle-like handle length (0.5523 of the distance to the tangents' crossing)."""
    dist = float(np.hypot(*(p3 - p0)))
    h0 = h3 = dist / 3.0
    if turn:
        m = np.array([[d0[0], d3[0]], [d0[1], d3[1]]])
        (a, b), det = solve_2x2(m, p3 - p0)
        if abs(det) > 1e-6 and a > 0.5 and b > 0.5:
            h0, h3 = 0.5523 * a, 0.5523 * b
    p1, p2 = p0 + h0 * d0, p3 - h3 * d3
    t = np.linspace(0.0, 1.0, max(24, int(dist / 0.6)))[:, None]
    c = cube(1 - t) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + cube(t) * p3
    return resample_polyline(c, GEOMETRY_STEP)


def rotate(v: np.ndarray, angle: float) -> np.ndarray:
    """Vectors ``[..., 2]`` rotated counter-clockwise by ``angle``."""
    c, s = math.cos(angle), math.sin(angle)
    return np.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


def wrap_angle(a):
    """Angles wrapped into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def smoothstep(x: np.ndarray) -> np.ndarray:
    """Quintic ease 0 -> 1 over x in [0, 1] (zero slope and curvature at both ends)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * x * (10 - 15 * x + 6 * x * x)
