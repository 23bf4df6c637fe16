"""Where a point lies along a sampled path: the arc length of its nearest point.

Used to start a replan from the vehicle's position. No rclpy.
"""
from __future__ import annotations

import numpy as np


def project(s: np.ndarray, x: np.ndarray, y: np.ndarray, px: float, py: float,
            closed: bool = False, length: float | None = None) -> tuple[float, float]:
    """(arc length, distance) of the point of the polyline (s, x, y) nearest to (px, py).
    A closed path also uses the segment from the last sample back to the first (its total
    length is ``length``). Raises ValueError for fewer than two samples."""
    s = np.asarray(s, dtype=float)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    if len(s) < 2 or len(x) != len(s) or len(y) != len(s):
        raise ValueError("project: need at least two samples of equal-length s, x, y")
    if closed:
        total = float(length) if length is not None else float(
            s[-1] + np.hypot(x[0] - x[-1], y[0] - y[-1]))
        s = np.append(s, total)
        x = np.append(x, x[0])
        y = np.append(y, y[0])
    dx, dy = np.diff(x), np.diff(y)
    seg2 = dx * dx + dy * dy
    seg2[seg2 == 0.0] = 1e-18
    u = np.clip(((px - x[:-1]) * dx + (py - y[:-1]) * dy) / seg2, 0.0, 1.0)
    qx, qy = x[:-1] + u * dx, y[:-1] + u * dy
    d = np.hypot(px - qx, py - qy)
    i = int(np.argmin(d))
    s_at = float(s[i] + u[i] * (s[i + 1] - s[i]))
    if closed and s_at >= s[-1]:
        s_at -= float(s[-1])
    return s_at, float(d[i])
