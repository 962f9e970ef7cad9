"""Walls, exits and the domain edge: the grid boundary (eq. 4) and what keeps people inside.

- Grid (eq. 4): at nodes near or inside a wall, v <- v - gamma n <n, v> where v moves into the
  wall (<n, v> > 0); moving away or along is free (a dampened no-slip boundary in the paper's words).
- Particles: the B-spline interpolation of the grid velocity near a wall can still point into it,
  so after G2P a particle whose new position is within `margin` of a wall is projected back along
  the wall's normal and loses its velocity into the wall; the signed distance comes from a grid
  four times finer than the MPM grid (nearest node plus its normal), so pillars of a cell hold. This is what makes "walls
  are never crossed" hold, not the grid alone.
- Exits and the edge: a particle whose cell is an exit cell, or who is outside the grid, leaves
  (alive = False for good); its tensors keep their shape.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.memo import once_per
from crowdflow.mpm.scene import Scene


def grid_boundary(velocity: torch.Tensor, scene: Scene, gamma: float) -> torch.Tensor:
    """Eq. 4 on the flat grid velocity [n_cells, 2]; nodes with a zero normal are untouched."""
    if not scene.has_walls:
        return velocity
    n = scene.wall_normal
    into = (velocity * n).sum(-1, keepdim=True).clamp_min(0.0)
    return torch.addcmul(velocity, into, n, value=-gamma)


@dataclass(frozen=True)
class WallConstants:
    """A scene's fixed tensors for the wall lookup, made once per scene, dtype and device.

    Attributes:
        inv_h: 1 / fine spacing; shift: [2] origin / h + 0.5 (u = x / h - shift is in fine node units
            with fine node k at u = k); kmax: [2] last fine node (x, y); zero: [2] zeros;
        row: [2] (1, nxf), the flat index of fine node k as sum(k * row); h: fine spacing.
    """

    inv_h: float
    shift: torch.Tensor
    kmax: torch.Tensor
    zero: torch.Tensor
    row: torch.Tensor
    h: float


def wall_constants(scene: Scene, like: torch.Tensor) -> WallConstants:
    """The scene's `WallConstants` for tensors like `like`, cached on the scene (it never changes)."""
    def make():
        g, f = scene.grid, scene.fine
        h = g.dx / f

        def t(vals):
            return torch.tensor(vals, dtype=like.dtype, device=like.device)
        return WallConstants(inv_h=1.0 / h, shift=t([g.x0 / h + 0.5, g.y0 / h + 0.5]),
                             kmax=t([g.nx * f - 1.0, g.ny * f - 1.0]), zero=t([0.0, 0.0]),
                             row=t([1.0, float(g.nx * f)]), h=h)
    return once_per(scene, f"wall_constants {like.dtype} {like.device}", make)


def wall_lookup(x: torch.Tensor, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance and unit normal at positions x [N, 2] from the fine wall grid.

    Taylor from the nearest fine node: phi(x) = phi_k + n_k . (x - x_k), exact for flat walls
    (the fine spacing is dx / 4, so near corners the error is a small part of the margin).

    Returns:
        phi [N] (< 0 walkable), normal [N, 2] (into the wall).
    """
    c = wall_constants(scene, x)
    u = x * c.inv_h - c.shift  # fine node units
    k = torch.clamp(u.detach().round(), min=c.zero, max=c.kmax)
    node = scene.wall_fine.index_select(0, (k * c.row).sum(-1).long())  # [N, 3] (sdf, normal)
    nrm = node[:, 1:]
    phi = torch.add(node[:, 0], (nrm * (u - k)).sum(-1), alpha=c.h)
    return phi, nrm


def wall_projection(x: torch.Tensor, v: torch.Tensor, scene: Scene, margin: float
                    ) -> tuple[torch.Tensor, torch.Tensor, bool]:
    """Push positions back inside the walkable area and drop their velocity into the wall.

    Args:
        x: [N, 2] positions after the move; v: [N, 2] their velocities.
        margin: how far inside the walkable area people's centres are kept (space units).

    Returns:
        (x, v, moved): x moved by (phi + margin) against the normal where phi > -margin, v without
        its part into the wall, and whether anyone was moved.
    """
    phi, nrm = wall_lookup(x, scene)
    depth = (phi + margin).clamp_min(0.0).unsqueeze(-1)  # how far past the margin
    hit = depth > 0
    into = (v * nrm).sum(-1, keepdim=True).clamp_min(0.0) * hit
    return torch.addcmul(x, depth, nrm, value=-1.0), torch.addcmul(v, into, nrm, value=-1.0), bool(hit.any())


def leaving(x: torch.Tensor, scene: Scene) -> torch.Tensor:
    """[N] bool: outside the grid or in an exit cell."""
    g: GridSpec = scene.grid

    def make():
        def t(vals):
            return torch.tensor(vals, dtype=x.dtype, device=x.device)
        return t([g.x0, g.y0]), t([float(g.nx), float(g.ny)]), t([g.nx - 1.0, g.ny - 1.0]), t([1.0, float(g.nx)])
    origin, size, last, row = once_per(scene, f"leaving {x.dtype} {x.device}", make)
    c = torch.floor((x - origin) / g.dx)  # [N, 2] cell (column, row)
    outside = ((c < 0) | (c >= size)).any(-1)
    if not scene.exits:
        return outside
    cl = torch.minimum(c.clamp_min(0), last)
    return outside | scene.exit_cell.index_select(0, (cl * row).sum(-1).long())
