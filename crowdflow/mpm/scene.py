"""The static scene of a run: grid, walls and obstacles, exits, goals, body forces (never changes).

Geometry is shapely polygons (or WKT), the JuPedSim / PedPy convention: a walkable area with
obstacles as holes, exits where people leave, goals people head for. Everything is rasterised once
onto the grid nodes (flat [ny * nx] tensors, the layout of `Stencil.index`), so a step only indexes.

The goal direction is the straight line to the nearest goal (`goal="straight"`) or the shortest
walkable path (`goal="path"`, crowdflow.mpm.navigation), the one simulate, train and predict use.

Resolution: exits and the grid boundary (eq. 4) see the grid's spacing; people are kept out of walls
through a signed distance a few times finer (`wall_fine`), so obstacles down to about half a cell hold.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import shapely
import torch
from shapely.geometry.base import BaseGeometry

from crowdflow.errors import BadInput
from crowdflow.io.geometry import SceneGeometry, as_geometry
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.navigation import goal_field
from crowdflow.mpm.params import CENTRIPETAL, GOAL

NEAR_WALL_CELLS = 1.5  # a particle within 0.71 dx of its nearest node moves < 0.5 dx: 1.21 + margin
CHUNK = 65_536  # points per shapely call while rasterising
# Eq. 4 acts at the nodes inside walls only (0 cells of band): the particles' wall projection keeps people
# out, and a node beside a wall carries the people walking along it. On the demo's validation frames a
# force-free step from a state whose P2G matches its frame (0.13 (px/s)^2) moved it 4.67 off that frame with a
# band of 1 cell and 2.04 with none (the P2G -> G2P round trip alone: 1.25); a trained model's Errvel at the
# first predicted frame fell from 4.81 to 3.81 and at 2 s from 10.1 to 9.4. A one-cell door stays open.
WALL_BAND_CELLS = 0.0
NO_WALL = 1e30  # |signed distance| where a scene has no walls (walkable everywhere)
BODY_FORCES = (GOAL, CENTRIPETAL)
GOAL_MODES = ("straight", "path")


def signed_distance(area: BaseGeometry, xs: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance to the boundary of `area` (< 0 inside) and the unit normal pointing out of it.

    Args:
        area: polygon (with holes) of the walkable region.
        xs, ys: [M] query points.

    Returns:
        sdf [M] (space units), normal [M, 2] (direction of increasing sdf; 0 where undefined).
    """
    if xs.size > CHUNK:  # shapely geometries cost ~100 bytes each: bound the peak memory
        parts = [signed_distance(area, xs[k:k + CHUNK], ys[k:k + CHUNK]) for k in range(0, xs.size, CHUNK)]
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])
    pts = shapely.points(xs, ys)
    boundary = area.boundary
    dist = shapely.distance(pts, boundary)
    inside = shapely.contains_xy(area, xs, ys)
    sdf = np.where(inside, -dist, dist)
    nearest = shapely.get_coordinates(shapely.shortest_line(pts, boundary)).reshape(-1, 2, 2)[:, 1]
    away = np.stack((xs, ys), axis=-1) - nearest  # from the boundary to the point
    norm = np.linalg.norm(away, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(norm > 1e-12, away / norm, 0.0)
    normal = np.where(inside[:, None], -normal, normal)
    return sdf, normal


def fill_normals(sdf: np.ndarray, normal: np.ndarray, h: float) -> np.ndarray:
    """Where a node lies on the boundary itself (no nearest-point direction), use the sdf gradient.

    Args:
        sdf: [ny, nx]; normal: [ny, nx, 2]; h: node spacing.
    """
    missing = ~np.any(normal != 0, axis=-1)
    if not missing.any():
        return normal
    gy, gx = np.gradient(sdf, h)
    grad = np.stack((gx, gy), axis=-1)
    norm = np.linalg.norm(grad, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        grad = np.where(norm > 1e-12, grad / norm, 0.0)
    return np.where(missing[..., None], grad, normal)


def cells_inside(geoms: list[BaseGeometry], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """[M] bool, points inside any of the geometries."""
    out = np.zeros(xs.shape, dtype=bool)
    for g in geoms:
        out |= shapely.contains_xy(g, xs, ys) | shapely.intersects_xy(g.boundary, xs, ys)
    return out


def direction_to(geoms: list[BaseGeometry], xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
    """[M, 2] unit direction from each point to the nearest point of the geometries (0 inside)."""
    union = shapely.union_all(geoms)
    pts = shapely.points(xs, ys)
    nearest = shapely.get_coordinates(shapely.shortest_line(pts, union)).reshape(-1, 2, 2)[:, 1]
    to = nearest - np.stack((xs, ys), axis=-1)
    norm = np.linalg.norm(to, axis=-1, keepdims=True)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(norm > 1e-12, to / norm, 0.0)


@dataclass(frozen=True, kw_only=True)
class Scene:
    """Static model of a scene, on the grid's nodes (flat index j * nx + i).

    Attributes:
        grid: the grid (spacing dx, origin, size).
        sdf: [n_cells] signed distance to the walls (< 0 walkable, > 0 in walls / obstacles),
            space units; -NO_WALL everywhere when the scene has no walls.
        wall_normal: [n_cells, 2] unit normal into the walls at nodes within `band` of a wall
            (0 elsewhere): eq. 4 acts where it is non-zero.
        exit_cell: [n_cells] bool, cells whose centre lies in an exit: people there leave.
        goal_dir: [n_cells, 2] unit direction to the nearest goal (0 where no goal).
        centre: (x, y) of the centripetal force, or None.
        body_forces: names of the body-force terms the scene uses (`goal`, `centripetal`).
        wall_fine: [nyf * nxf, 3] (sdf, normal) on nodes `fine` times finer than the grid, where
            people are kept inside (bilinear lookups resolve obstacles down to a fraction of a cell).
        fine: refinement factor of wall_fine (4, less for very large grids).
        near_wall: [n_cells] bool, nodes from which a particle can reach a wall within one step
            (sdf > -NEAR_WALL_CELLS dx); only particles nearest to these are projected.
        has_walls, walkable, exits, goals: the geometry it came from.
        tiles: copies of the scene side by side in one run (`tiled`): the node arrays above then
            hold tiles * n_cells rows (copy b at rows b * n_cells ...), wall_fine and the geometry
            stay one copy (looked up from positions in the scene's own coordinates).
    """

    grid: GridSpec
    sdf: torch.Tensor
    wall_normal: torch.Tensor
    exit_cell: torch.Tensor
    goal_dir: torch.Tensor
    wall_fine: torch.Tensor | None = None
    fine: int = 1
    near_wall: torch.Tensor | None = None
    centre: tuple[float, float] | None = None
    body_forces: tuple[str, ...] = ()
    has_walls: bool = False
    walkable: BaseGeometry | None = field(default=None, repr=False)
    exits: tuple = field(default=(), repr=False)
    goals: tuple = field(default=(), repr=False)
    tiles: int = 1

    @property
    def grid_shape(self) -> tuple[int, ...]:
        """Shape of the grid arrays of a step: (ny, nx), or (tiles, ny, nx) for a tiled scene."""
        return self.grid.shape if self.tiles == 1 else (self.tiles, *self.grid.shape)

    def tiled(self, tiles: int) -> Scene:
        """B = tiles independent copies of this scene in one run (particles say which by
        `ParticleState.tile`): one P2G, grid update and G2P serve B runs at the cost of one with
        B times the particles and cells; each copy's results are those of a run on its own."""
        if tiles < 1:
            raise BadInput(f"tiles={tiles} must be >= 1")
        if self.tiles != 1:
            raise BadInput("the scene is already tiled", "tile the scene of one run")
        if tiles == 1:
            return self

        def rep(a):
            return None if a is None else a.repeat(tiles, *([1] * (a.dim() - 1)))
        return replace(self, sdf=rep(self.sdf), wall_normal=rep(self.wall_normal), exit_cell=rep(self.exit_cell),
                       goal_dir=rep(self.goal_dir), near_wall=rep(self.near_wall), tiles=tiles)

    @classmethod
    def build(cls, grid: GridSpec, *, walkable=None, obstacles=(), exits=(), goals=(), centre=None,
              body_forces=(), goal: str = "straight", band_cells: float = WALL_BAND_CELLS, dtype=torch.float32,
              device=None) -> Scene:
        """Rasterise the geometry onto the grid.

        Args:
            grid: the grid (cells of the scene's space units).
            walkable: polygon (holes = obstacles) where people can be; None = no walls at all.
            obstacles: extra polygons removed from the walkable area.
            exits: polygons where people leave (cells whose centre is inside).
            goals: polygons people head for (goal attraction).
            centre: (x, y) centre of the centripetal force.
            body_forces: which body forces apply: any of `goal`, `centripetal`.
            goal: the goal direction: `straight` (to the nearest goal point) or `path` (along the
                shortest walkable path, crowdflow.mpm.navigation; straight where no path exists).
            band_cells: eq. 4 acts at nodes closer than this many cells to a wall, and inside it
                (default `WALL_BAND_CELLS`).
        """
        body_forces = tuple(body_forces)
        bad = [b for b in body_forces if b not in BODY_FORCES]
        if bad:
            raise BadInput(f"unknown body force {', '.join(repr(b) for b in bad)}",
                           f"valid body forces: {', '.join(BODY_FORCES)}")
        if goal not in GOAL_MODES:
            raise BadInput(f"unknown goal direction '{goal}'", f"use one of {', '.join(GOAL_MODES)}")
        walk = as_geometry(walkable, "walkable area")
        obst = [as_geometry(o, "obstacle") for o in obstacles]
        exit_g = tuple(as_geometry(e, "exit") for e in exits)
        goal_g = tuple(as_geometry(g, "goal") for g in goals)
        if walk is None and obst:
            walk = shapely.box(grid.x0, grid.y0, grid.x0 + grid.nx * grid.dx, grid.y0 + grid.ny * grid.dx)
        if walk is not None and obst:
            walk = walk.difference(shapely.union_all(obst))
        if walk is not None and (walk.is_empty or walk.area <= 0):
            raise BadInput("the walkable area is empty", "check the scene's polygons (obstacles cover it all?)")
        if "goal" in body_forces and not goal_g:
            raise BadInput("the scene uses the goal force but has no goals", "add goal polygons or drop `goal`")
        if "centripetal" in body_forces and centre is None:
            raise BadInput("the scene uses the centripetal force but has no centre", "pass centre=(x, y)")

        gx, gy = np.meshgrid(grid.x_centres(), grid.y_centres())
        xs, ys = gx.ravel(), gy.ravel()
        if walk is not None:
            sdf, normal = signed_distance(walk, xs, ys)
            normal = np.where((sdf > -band_cells * grid.dx)[:, None], normal, 0.0)
        else:
            sdf, normal = np.full(xs.shape, -NO_WALL), np.zeros((xs.size, 2))
        fine = next(f for f in (4, 2, 1) if grid.n_cells * f * f <= 4_000_000 or f == 1)
        wall_fine = None
        if walk is not None:
            h = grid.dx / fine
            fx, fy = np.meshgrid(grid.x0 + (np.arange(grid.nx * fine) + 0.5) * h,
                                 grid.y0 + (np.arange(grid.ny * fine) + 0.5) * h)
            f_sdf, f_normal = signed_distance(walk, fx.ravel(), fy.ravel())
            f_normal = fill_normals(f_sdf.reshape(fx.shape), f_normal.reshape(*fx.shape, 2), h).reshape(-1, 2)
            still = ~np.any(f_normal != 0, axis=-1)  # a corner of the area exactly on an edge node
            if still.any():
                c = np.array(walk.centroid.coords[0])
                away = np.stack((fx.ravel()[still], fy.ravel()[still]), -1) - c
                f_normal[still] = away / np.maximum(np.linalg.norm(away, axis=-1, keepdims=True), 1e-12)
            wall_fine = np.concatenate((f_sdf[:, None], f_normal), axis=1)
        exit_cell = cells_inside(list(exit_g), xs, ys) if exit_g else np.zeros(xs.shape, dtype=bool)
        goal_dir = direction_to(list(goal_g), xs, ys) if goal_g else np.zeros((xs.size, 2))
        if goal == "path" and GOAL in body_forces and walk is not None:
            goal_dir = goal_field(grid, walk, goal_g, goal_dir)

        def t(a):
            return torch.as_tensor(a, dtype=dtype, device=device)
        sdf_t, goal_t = t(sdf), t(goal_dir)
        return cls(grid=grid, sdf=sdf_t, wall_normal=t(normal),
                   exit_cell=torch.as_tensor(exit_cell, device=device), goal_dir=goal_t,
                   wall_fine=None if wall_fine is None else t(wall_fine), fine=fine,
                   near_wall=torch.as_tensor(sdf > -NEAR_WALL_CELLS * grid.dx, device=device),
                   centre=None if centre is None else (float(centre[0]), float(centre[1])),
                   body_forces=body_forces, has_walls=walk is not None, walkable=walk, exits=exit_g,
                   goals=goal_g)

    @classmethod
    def from_geometry(cls, grid: GridSpec, geometry: SceneGeometry | None, *, extra_obstacles: tuple = (),
                      removed: tuple = (), goal: str = "path", dtype=torch.float32, device=None) -> Scene:
        """The scene of a SceneGeometry (no walls where None), goal direction along walkable paths.

        Args:
            extra_obstacles: polygons added to the geometry's obstacles (events).
            removed: obstacles that intersect any of these are left out (events).
        """
        if geometry is None:
            return cls.build(grid, dtype=dtype, device=device)
        obst = tuple(o for o in geometry.obstacles if not any(o.intersects(r) for r in removed))
        walk = geometry.replace(obstacles=obst).walkable_area(tuple(extra_obstacles))
        return cls.build(grid, walkable=walk, exits=[e.area for e in geometry.exits], goals=geometry.goal_areas(),
                         centre=geometry.centre, body_forces=geometry.body_forces, goal=goal, dtype=dtype,
                         device=device)

    def to(self, device=None, dtype: torch.dtype | None = None) -> Scene:
        """The same scene with its float tensors in dtype on device."""
        def mv(a):
            return a.to(device=device, dtype=dtype if a.is_floating_point() else None)
        return Scene(grid=self.grid, sdf=mv(self.sdf), wall_normal=mv(self.wall_normal),
                     exit_cell=mv(self.exit_cell), goal_dir=mv(self.goal_dir),
                     wall_fine=None if self.wall_fine is None else mv(self.wall_fine), fine=self.fine,
                     near_wall=None if self.near_wall is None else mv(self.near_wall),
                     centre=self.centre, body_forces=self.body_forces, has_walls=self.has_walls,
                     walkable=self.walkable, exits=self.exits, goals=self.goals, tiles=self.tiles)
