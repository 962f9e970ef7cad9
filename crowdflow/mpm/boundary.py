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

import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.scene import Scene


def grid_boundary(velocity: torch.Tensor, scene: Scene, gamma: float) -> torch.Tensor:
    """Eq. 4 on the flat grid velocity [n_cells, 2]; nodes with a zero normal are untouched."""
    if not scene.has_walls:
        return velocity
    n = scene.wall_normal
    into = torch.relu((velocity * n).sum(-1, keepdim=True))
    return velocity - gamma * into * n


def wall_lookup(x: torch.Tensor, scene: Scene) -> tuple[torch.Tensor, torch.Tensor]:
    """Signed distance and unit normal at positions x [N, 2] from the fine wall grid.

    Taylor from the nearest fine node: phi(x) = phi_k + n_k . (x - x_k), exact for flat walls
    (the fine spacing is dx / 4, so near corners the error is a small part of the margin).

    Returns:
        phi [N] (< 0 walkable), normal [N, 2] (into the wall).
    """
    g = scene.grid
    f = scene.fine
    h = g.dx / f
    nxf, nyf = g.nx * f, g.ny * f
    origin = x.new_tensor([g.x0, g.y0])
    k = torch.minimum(((x.detach() - origin) / h - 0.5).round().clamp_min(0), x.new_tensor([nxf - 1, nyf - 1]))
    node = scene.wall_fine.index_select(0, (k[:, 1] * nxf + k[:, 0]).long())  # [N, 3] (sdf, normal)
    nrm = node[:, 1:]
    phi = node[:, 0] + (nrm * (x - origin - (k + 0.5) * h)).sum(-1)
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
    depth = torch.relu(phi + margin).unsqueeze(-1)  # how far past the margin
    hit = depth > 0
    into = torch.where(hit, torch.relu((v * nrm).sum(-1, keepdim=True)), torch.zeros_like(depth))
    return x - depth * nrm, v - into * nrm, bool(hit.any())


def leaving(x: torch.Tensor, scene: Scene) -> torch.Tensor:
    """[N] bool: outside the grid or in an exit cell."""
    g: GridSpec = scene.grid
    c = torch.floor((x - x.new_tensor([g.x0, g.y0])) / g.dx)  # [N, 2] cell (column, row)
    outside = ((c < 0) | (c >= c.new_tensor([g.nx, g.ny]))).any(-1)
    if not scene.exits:
        return outside
    cl = torch.minimum(c.clamp_min(0), c.new_tensor([g.nx - 1, g.ny - 1])).long()
    return outside | scene.exit_cell.index_select(0, cl[:, 1] * g.nx + cl[:, 0])
