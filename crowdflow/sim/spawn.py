"""Where people start: a jittered hexagonal lattice in the spawn areas, and entrances over time."""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from crowdflow.errors import BadInput


def hex_lattice(bounds: tuple[float, float, float, float], spacing: float) -> np.ndarray:
    """[M, 2] points of a hexagonal lattice of the given spacing covering the bounds."""
    x0, y0, x1, y1 = bounds
    row = spacing * math.sqrt(3) / 2
    ys = np.arange(y0, y1 + row, row)
    xs = np.arange(x0, x1 + spacing, spacing)
    gx, gy = np.meshgrid(xs, ys)
    gx = gx + (np.arange(len(ys))[:, None] % 2) * spacing / 2
    return np.column_stack((gx.ravel(), gy.ravel()))


def place_people(area: BaseGeometry, n: int, *, radius: float, rng: np.random.Generator,
                 jitter: float = 0.15) -> np.ndarray:
    """[n, 2] positions in `area` (kept `radius` from its edge), as evenly spread as a lattice allows.

    The lattice spacing starts at the one that fits n people and shrinks until n points fit; each
    point is jittered by `jitter` spacings, and n of them are drawn at random.
    """
    if n <= 0:
        return np.zeros((0, 2))
    inner = area.buffer(-radius)
    if inner.is_empty:
        inner = area
    spacing = math.sqrt(2 * inner.area / (math.sqrt(3) * n))
    for _ in range(60):
        pts = hex_lattice(inner.bounds, spacing)
        pts = pts + rng.uniform(-jitter, jitter, pts.shape) * spacing
        pts = pts[shapely.contains_xy(inner, pts[:, 0], pts[:, 1])]
        if len(pts) >= n:
            return pts[np.sort(rng.choice(len(pts), size=n, replace=False))]
        spacing *= 0.95
    raise BadInput(f"cannot place {n} people in an area of {area.area:.3g} m2",
                   "ask for fewer people or a lower density")


def random_points(area: BaseGeometry, n: int, *, rng: np.random.Generator) -> np.ndarray:
    """[n, 2] uniform random points in `area` (rejection sampling in its bounding box, vectorised)."""
    out = np.zeros((0, 2))
    x0, y0, x1, y1 = area.bounds
    while len(out) < n:
        cand = np.column_stack((rng.uniform(x0, x1, 4 * n + 16), rng.uniform(y0, y1, 4 * n + 16)))
        out = np.concatenate((out, cand[shapely.contains_xy(area, cand[:, 0], cand[:, 1])]))
    return out[:n]
