"""Where people head: the direction of the shortest walkable path to the nearest goal, per grid cell.

The engine's own goal field points along the straight line to the nearest goal, which runs into
walls as soon as the goal is round a corner (a room's door, a corridor's far end): people then
press against the wall beside the door instead of walking to it. Here the distance to the goals
is computed through the walkable cells only (8-neighbour Dijkstra-like relaxation, vectorised
over the grid: each sweep relaxes every cell at once, as many sweeps as the longest path has
cells), and each cell's direction points to its lowest neighbour, corrected by the central
difference gradient where that is defined. Cells outside the walkable area keep the engine's
straight-line direction. `Scene.build(..., goal="path")` uses it.
"""

from __future__ import annotations

import math

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from crowdflow.io.grid import GridSpec

_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


def walkable_cells(grid: GridSpec, walkable: BaseGeometry) -> np.ndarray:
    """[ny, nx] bool, cells whose centre lies in the walkable area."""
    gx, gy = np.meshgrid(grid.x_centres(), grid.y_centres())
    return shapely.contains_xy(walkable, gx, gy)


def goal_cells(grid: GridSpec, goals: tuple[BaseGeometry, ...]) -> np.ndarray:
    """[ny, nx] bool, cells whose centre lies in (or on the edge of) a goal."""
    gx, gy = np.meshgrid(grid.x_centres(), grid.y_centres())
    out = np.zeros(gx.shape, dtype=bool)
    for g in goals:
        out |= shapely.contains_xy(g, gx, gy) | shapely.intersects_xy(g.boundary, gx, gy)
    return out


def _shift(a: np.ndarray, dy: int, dx: int, fill: float) -> np.ndarray:
    """out[j, i] = a[j + dy, i + dx] (fill outside)."""
    out = np.full_like(a, fill)
    ny, nx = a.shape
    out[max(0, -dy):ny - max(0, dy), max(0, -dx):nx - max(0, dx)] = a[max(0, dy):ny - max(0, -dy) or None,
                                                                      max(0, dx):nx - max(0, -dx) or None]
    return out


def path_distance(passable: np.ndarray, goal: np.ndarray, dx: float) -> np.ndarray:
    """[ny, nx] shortest 8-neighbour path length (space units) to a goal cell through passable cells (inf elsewhere)."""
    dist = np.where(goal, 0.0, np.inf)
    ok = passable | goal
    for _ in range(4 * (passable.shape[0] + passable.shape[1])):
        best = dist
        for dy, dxx in _NEIGHBOURS:
            step = dx * math.hypot(dy, dxx)
            best = np.minimum(best, _shift(dist, dy, dxx, np.inf) + step)
        new = np.where(ok, best, np.inf)
        if np.array_equal(new, dist):
            break
        dist = new
    return dist


def path_directions(dist: np.ndarray, dx: float) -> np.ndarray:
    """[ny, nx, 2] unit direction of steepest descent of the path distance (0 where none)."""
    with np.errstate(invalid="ignore", over="ignore"):
        return _descent(dist, dx)


def _descent(dist: np.ndarray, dx: float) -> np.ndarray:
    best = np.full(dist.shape, np.inf)
    direction = np.zeros(dist.shape + (2,))
    for dy, dxx in _NEIGHBOURS:
        nb = _shift(dist, dy, dxx, np.inf)
        slope = (nb - dist) / math.hypot(dy, dxx)
        better = slope < best
        best = np.where(better, slope, best)
        direction[better] = np.array([dxx, dy]) / math.hypot(dy, dxx)
    # central differences where both neighbours are finite along an axis: smoother than 8 directions
    gx = (_shift(dist, 0, 1, np.nan) - _shift(dist, 0, -1, np.nan)) / (2 * dx)
    gy = (_shift(dist, 1, 0, np.nan) - _shift(dist, -1, 0, np.nan)) / (2 * dx)
    grad = np.stack((gx, gy), -1)
    good = np.isfinite(grad).all(-1) & (np.linalg.norm(np.nan_to_num(grad), axis=-1) > 0.5)
    smooth = -np.nan_to_num(grad) / np.maximum(np.linalg.norm(np.nan_to_num(grad), axis=-1, keepdims=True), 1e-12)
    # keep the smooth direction only where it does not point up the distance (e.g. across a wall corner)
    agree = (smooth * direction).sum(-1) > 0.5
    out = np.where((good & agree)[..., None], smooth, direction)
    out[~np.isfinite(dist) | ~np.isfinite(best) | (best >= 0)] = 0.0
    return out


def goal_field(grid: GridSpec, walkable: BaseGeometry, goals: tuple[BaseGeometry, ...],
               straight: np.ndarray) -> np.ndarray:
    """[n_cells, 2] direction to the nearest goal along walkable paths; `straight` [n_cells, 2] elsewhere."""
    passable = walkable_cells(grid, walkable)
    dist = path_distance(passable, goal_cells(grid, goals), grid.dx)
    d = path_directions(dist, grid.dx).reshape(-1, 2)
    use = (np.linalg.norm(d, axis=-1) > 0) & passable.reshape(-1)
    return np.where(use[:, None], d, straight)
