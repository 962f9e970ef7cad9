"""Small reference scenes for tests and benchmarks (shipped beside the code, like xarray.testing).

Space in metres, dx = 1 m cells unless said otherwise; people of radius 0.2 m.
"""

from __future__ import annotations

import math

import shapely
import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

RADIUS = 0.2


def crowd_params(*, dtype=torch.float32, terms=("stress", "repulsion"), **changes) -> MaterialParams:
    """Hand-set parameters of a metre-scale crowd (eps and k sized for mass = pi r^2)."""
    base = dict(eps=2.0, k=0.05, r_a=0.15, r_b=0.3, desired_speed=1.0)
    base.update(changes)
    return MaterialParams.uniform(dtype=dtype, terms=tuple(terms), **base)


def room(side: float, *, dx: float = 1.0, pad: int = 1, goal: bool = True, body_forces=("goal",),
         dtype=torch.float32) -> Scene:
    """A walled square room [pad dx, pad dx + side]^2 with a goal strip along its right wall."""
    n = math.ceil(side / dx) + 2 * pad
    grid = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=n, ny=n)
    lo, hi = pad * dx, pad * dx + side
    goals = [shapely.box(hi - 0.5 * dx, lo, hi, hi)] if goal else []
    return Scene.build(grid, walkable=shapely.box(lo, lo, hi, hi), goals=goals,
                       body_forces=body_forces if goal else (), dtype=dtype)


def corridor_with_exit(*, length: float = 10.0, width: float = 4.0, dx: float = 1.0, dtype=torch.float32) -> Scene:
    """A corridor along x, open at its right end through an exit one cell deep, goal at the exit."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=math.ceil(length / dx) + 2, ny=math.ceil(width / dx) + 2)
    walk = shapely.box(dx, dx, length + dx, width + dx)
    exit_ = shapely.box(length, dx, length + dx, width + dx)
    return Scene.build(grid, walkable=walk, exits=[exit_], goals=[exit_], body_forces=("goal",), dtype=dtype)


def random_crowd(n: int, scene: Scene, *, speed: float = 0.5, seed: int = 0, radius: float = RADIUS,
                 dtype=torch.float32) -> ParticleState:
    """n people uniformly inside the scene's walkable bounds (rejection-free: its bounding box,
    shrunk by a quarter cell), with Gaussian velocities of the given spread."""
    g = torch.Generator().manual_seed(seed)
    x0, y0, x1, y1 = scene.walkable.bounds if scene.walkable is not None else (
        scene.grid.x0, scene.grid.y0, scene.grid.x0 + scene.grid.nx * scene.grid.dx,
        scene.grid.y0 + scene.grid.ny * scene.grid.dx)
    m = 0.25 * scene.grid.dx
    lo = torch.tensor([x0 + m, y0 + m], dtype=torch.float64)
    size = torch.tensor([x1 - x0 - 2 * m, y1 - y0 - 2 * m], dtype=torch.float64)
    x = lo + torch.rand(n, 2, generator=g, dtype=torch.float64) * size
    v = torch.randn(n, 2, generator=g, dtype=torch.float64) * speed
    return ParticleState.create(x.to(dtype), v.to(dtype), radius=radius)


def bench_case(n: int, *, per_cell: float = 2.0, dtype=torch.float32):
    """N people at `per_cell` people per 1 m cell in a walled room with a goal: (state, scene, params)."""
    side = math.sqrt(n / per_cell)
    scene = room(side, dtype=dtype)
    return random_crowd(n, scene, dtype=dtype), scene, crowd_params(dtype=dtype)
