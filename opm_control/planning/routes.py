"""Route geometry generators: the shipped routes (config/routes/*.csv) and the benchmark routes.

A path is built from pieces whose curvature is linear in arc length (straights, circular arcs
and clothoids), integrated exactly in heading and numerically (fine step) in position. The
shipped CSVs are sampled from these paths, so ``python bench/routes.py`` regenerates them
byte for byte.

Pure numpy; no rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

KMH = 1.0 / 3.6


@dataclass(frozen=True)
class Piece:
    """A stretch of road with curvature going linearly from k0 to k1 (1/m) over ``length`` m,
    under ``speed_limit`` (m/s; inf = none)."""
    length: float
    k0: float = 0.0
    k1: float = 0.0
    speed_limit: float = float("inf")


def straight(length: float, limit: float = float("inf")) -> list[Piece]:
    return [Piece(length, 0.0, 0.0, limit)]


def turn(angle_deg: float, radius: float, clothoid: float, limit: float = float("inf"),
         k_in: float = 0.0) -> list[Piece]:
    """Clothoid - arc - clothoid turning by angle_deg (positive left, negative right)."""
    k = np.sign(angle_deg) / radius
    total = np.deg2rad(abs(angle_deg))
    arc = total * radius - clothoid  # each clothoid turns clothoid / (2 R)
    if arc < 0:
        raise ValueError(f"turn of {angle_deg} deg at R={radius} too short for {clothoid} m "
                         "clothoids")
    return [Piece(clothoid, k_in, k, limit), Piece(arc, k, k, limit),
            Piece(clothoid, k, 0.0, limit)]


def integrate(pieces: Sequence[Piece], x0: float = 0.0, y0: float = 0.0, heading0: float = 0.0,
              step: float = 0.01) -> dict[str, np.ndarray]:
    """Sample the path every ``step`` m: s, x, y, heading, curvature, speed_limit."""
    lengths = np.array([p.length for p in pieces], dtype=float)
    ends = np.concatenate([[0.0], np.cumsum(lengths)])
    n = int(round(ends[-1] / step))
    s = np.linspace(0.0, ends[-1], n + 1)
    idx = np.clip(np.searchsorted(ends, s, side="right") - 1, 0, len(pieces) - 1)
    k0 = np.array([p.k0 for p in pieces])[idx]
    k1 = np.array([p.k1 for p in pieces])[idx]
    L = lengths[idx]
    u = s - ends[idx]
    kappa = k0 + (k1 - k0) * np.where(L > 0, u / np.where(L > 0, L, 1.0), 0.0)
    # heading exactly: integral of a linear curvature, piece by piece
    th_start = np.concatenate([[heading0], heading0 + np.cumsum(lengths * 0.5 * (
        np.array([p.k0 for p in pieces]) + np.array([p.k1 for p in pieces])))])
    frac2 = np.where(L > 0, u * u / np.where(L > 0, L, 1.0), 0.0)
    heading = th_start[idx] + k0 * u + 0.5 * (k1 - k0) * frac2
    # position: trapezoid on the fine step of the exact heading, with the midpoint heading
    # (second order, error ~ step^2 kappa^2 / 24 per metre: micrometres)
    mid = 0.5 * (heading[1:] + heading[:-1])
    corr = 1.0 - (np.diff(heading) ** 2) / 24.0
    dx = np.diff(s) * np.cos(mid) * corr
    dy = np.diff(s) * np.sin(mid) * corr
    x = x0 + np.concatenate([[0.0], np.cumsum(dx)])
    y = y0 + np.concatenate([[0.0], np.cumsum(dy)])
    limit = np.array([p.speed_limit for p in pieces])[idx]
    return {"s": s, "x": x, "y": y, "heading": heading, "curvature": kappa, "speed_limit": limit}


def sample(path: dict[str, np.ndarray], spacing: float) -> dict[str, np.ndarray]:
    """Every ``spacing`` m of an integrated path (nearest fine sample)."""
    s = path["s"]
    step = s[1] - s[0]
    every = max(1, int(round(spacing / step)))
    keep = np.arange(0, len(s), every)
    return {k: v[keep] for k, v in path.items()}


# -- the routes ---------------------------------------------------------------------------------
URBAN_RADII = (15.0, 20.0, 30.0, 25.0)
URBAN_CLOTHOID = 10.0


def urban_block_pieces(side_a: float = 410.0, side_b: float = 260.0,
                       radii: Sequence[float] = URBAN_RADII, clothoid: float = URBAN_CLOTHOID,
                       limit: float = 50.0 * KMH) -> list[Piece]:
    """A closed rectangular block driven clockwise (four right turns, as in the paper's road
    test), starting in the middle of a long side. ``side_a``/``side_b`` are the corner-to-corner
    lengths of the rectangle; the turns cut the corners with clothoid-arc-clothoid."""
    # corner offsets of each turn: distance from the corner to the tangent points, taken from
    # the integrated turn (starts heading east at the origin, ends heading south; the corner
    # is at (x_end, 0)).
    offsets = []
    for r in radii:
        t = integrate(turn(-90.0, r, clothoid))
        offsets.append((float(t["x"][-1]), float(-t["y"][-1])))
    sides = [side_a, side_b, side_a, side_b]
    pieces: list[Piece] = straight(side_a / 2 - offsets[0][0], limit)
    for i in range(4):
        pieces += turn(-90.0, radii[i], clothoid, limit)
        if i < 3:
            pieces += straight(sides[i + 1] - offsets[i][1] - offsets[i + 1][0], limit)
    pieces += straight(side_a / 2 - offsets[3][1], limit)
    return pieces


def urban_block(spacing: float = 1.0) -> dict[str, np.ndarray]:
    """The 1.3 km urban block, closed (the last sample is not repeated), 50 km/h."""
    path = integrate(urban_block_pieces())
    out = sample(path, spacing)
    if np.hypot(out["x"][-1] - out["x"][0], out["y"][-1] - out["y"][0]) < 0.5 * spacing:
        out = {k: v[:-1] for k, v in out.items()}
    return out


def rural_pieces(seed: int = 7, length: float = 5000.0) -> list[Piece]:
    """A curvy rural road: curves of radius 60-400 m, 20-110 deg, with 25-80 m clothoids and
    short straights; 80 km/h with a 50 km/h village stretch in the middle."""
    rng = np.random.default_rng(seed)
    pieces: list[Piece] = []
    total = 0.0
    side = 1.0
    while total < length:
        in_village = 0.45 * length < total < 0.6 * length
        lim = (50.0 if in_village else 80.0) * KMH
        pieces += straight(float(rng.uniform(20.0, 220.0)), lim)
        r = float(rng.choice([60.0, 80.0, 120.0, 150.0, 200.0, 300.0, 400.0]))
        ang = float(rng.uniform(20.0, 110.0)) * side
        cl = float(min(rng.uniform(25.0, 80.0), 0.9 * np.deg2rad(abs(ang)) * r))
        pieces += turn(ang, r, cl, lim)
        if rng.random() < 0.7:
            side = -side
        total = sum(p.length for p in pieces)
    pieces += straight(100.0, 80.0 * KMH)
    return pieces


def rural_curvy(spacing: float = 2.0) -> dict[str, np.ndarray]:
    return sample(integrate(rural_pieces()), spacing)


def long_route_pieces(seed: int = 11, length: float = 19000.0) -> list[Piece]:
    """About 20 km mixing town (50 km/h, 90 deg junction turns R 12-30 m, a 30 km/h zone) and
    country road (70-80 km/h, R 60-500 m)."""
    rng = np.random.default_rng(seed)
    pieces: list[Piece] = []
    total = 0.0
    while total < length:
        kind = rng.choice(["town", "country", "zone30"], p=[0.45, 0.45, 0.10])
        if kind == "country":
            lim = float(rng.choice([70.0, 80.0])) * KMH
            for _ in range(int(rng.integers(3, 8))):
                pieces += straight(float(rng.uniform(50.0, 400.0)), lim)
                r = float(rng.choice([60.0, 100.0, 150.0, 250.0, 500.0]))
                ang = float(rng.uniform(15.0, 90.0)) * float(rng.choice([-1.0, 1.0]))
                cl = float(min(rng.uniform(30.0, 90.0), 0.9 * np.deg2rad(abs(ang)) * r))
                pieces += turn(ang, r, cl, lim)
        else:
            lim = (30.0 if kind == "zone30" else 50.0) * KMH
            for _ in range(int(rng.integers(2, 6))):
                pieces += straight(float(rng.uniform(60.0, 350.0)), lim)
                r = float(rng.uniform(12.0, 30.0))
                pieces += turn(90.0 * float(rng.choice([-1.0, 1.0])), r, 10.0, lim)
        total = sum(p.length for p in pieces)
    pieces += straight(150.0, 50.0 * KMH)
    return pieces


def long_route(spacing: float = 2.0) -> dict[str, np.ndarray]:
    return sample(integrate(long_route_pieces()), spacing)


def write_csv(path: str | Path, route: dict[str, np.ndarray], with_limit: bool = True,
              comment: str = "") -> None:
    """x,y[,speed_limit] with a # header comment, 4 decimals (0.1 mm)."""
    path = Path(path)
    lines = [f"# {line}" for line in comment.splitlines()] if comment else []
    if with_limit:
        lines.append("# x_m,y_m,speed_limit_mps")
        for x, y, v in zip(route["x"], route["y"], route["speed_limit"]):
            lines.append(f"{x:.4f},{y:.4f},{v:.4f}")
    else:
        lines.append("# x_m,y_m")
        for x, y in zip(route["x"], route["y"]):
            lines.append(f"{x:.4f},{y:.4f}")
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
