"""Walls, exits and the domain edge: the grid boundary (eq. 4) and what keeps people inside.

- Grid (eq. 4): at nodes near or inside a wall, v <- v - gamma n <n, v> where v moves into the
  wall (<n, v> > 0); moving away or along is free (a dampened no-slip boundary in the paper's words).
- Particles: the B-spline interpolation of the grid velocity near a wall can still point into it,
  so after G2P a particle whose new position would be within `margin` of a wall is projected back
  along the interpolated normal and loses its velocity into the wall. This is what makes "walls
  are never crossed" hold, not the grid alone.
- Exits and the edge: a particle whose cell is an exit cell, or who is outside the grid, leaves
  (alive = False for good); its tensors keep their shape.
"""

from __future__ import annotations

import torch

from crowdflow.mpm.grid import GridSpec
from crowdflow.mpm.scene import Scene


def grid_boundary(velocity: torch.Tensor, scene: Scene, gamma: float) -> torch.Tensor:
    """Eq. 4 on the flat grid velocity [n_cells, 2]; nodes with a zero normal are untouched."""
    if not scene.has_walls:
        return velocity
    n = scene.wall_normal
    into = torch.relu((velocity * n).sum(-1, keepdim=True))
    return velocity - gamma * into * n


def wall_projection(x_new: torch.Tensor, v: torch.Tensor, x_old: torch.Tensor, phi_old: torch.Tensor,
                    grad_old: torch.Tensor, margin: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Push positions back inside the walkable area and drop their velocity into the wall.

    The signed distance at the new position is extrapolated from the old one along its gradient
    (exact for flat walls; the B-spline interpolant of a distance to a convex set overestimates
    it, so the projection errs on the safe side).

    Args:
        x_new: [N, 2] positions after the move; v: [N, 2] their velocities.
        x_old: [N, 2] positions before; phi_old [N], grad_old [N, 2]: sdf and gradient there.
        margin: how far inside the walkable area people's centres are kept (space units).

    Returns:
        (x, v) corrected.
    """
    nrm = grad_old / grad_old.norm(dim=-1, keepdim=True).clamp_min(1e-6)
    phi_new = phi_old + ((x_new - x_old) * grad_old).sum(-1)
    depth = torch.relu(phi_new + margin).unsqueeze(-1)  # how far past the margin
    x = x_new - depth * nrm
    into = torch.where(depth > 0, torch.relu((v * nrm).sum(-1, keepdim=True)), torch.zeros_like(depth))
    return x, v - into * nrm


def leaving(x: torch.Tensor, scene: Scene) -> torch.Tensor:
    """[N] bool: outside the grid or in an exit cell."""
    g: GridSpec = scene.grid
    cx = torch.floor((x[:, 0] - g.x0) / g.dx)
    cy = torch.floor((x[:, 1] - g.y0) / g.dx)
    outside = (cx < 0) | (cx >= g.nx) | (cy < 0) | (cy >= g.ny) | ~torch.isfinite(cx + cy)
    if not scene.exits:
        return outside
    cell = (cy.clamp(0, g.ny - 1) * g.nx + cx.clamp(0, g.nx - 1)).long()
    return outside | scene.exit_cell[cell]
