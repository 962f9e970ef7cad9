"""Crowd density in persons per square metre, from particles or from gridded mass.

From particles (people of a simulation or of trajectories): every person adds its quadratic
B-spline weights (which sum to 1) to the 3 x 3 nodes around it, so the grid holds persons per
cell and the sum over the grid is the head count; divided by the cell area it is a density.

From the gridded mass of a fields.nc: `grid` gives every (crowd) pixel a weight of one, so the
mass of a cell is the crowd area it covers in px^2 (B-spline smoothed). A person covers a disc
of the particle radius r (the paper's calibration: density 1, mass pi r^2; 20 px for the drill
videos, 5 px for Hajj), so persons per cell = mass / (pi r^2). Where the fields carry an
`occupancy` (fraction of crowd pixels per cell) the density is occupancy / (pi r^2) with r in
metres, which needs no pixel scale of the cell itself.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from crowdflow.errors import BadInput
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import p2g, stencil

DANGER_DENSITY = 5.0  # persons m-2, the usual threshold of a dangerous crowd (Fruin level F and above)


def compute_density_from_particles(*, positions: np.ndarray | torch.Tensor, grid: GridSpec,
                                   m_per_unit: float = 1.0, alive: np.ndarray | torch.Tensor | None = None
                                   ) -> np.ndarray:
    """Persons per m^2 on the grid of the people at `positions`.

    Args:
        positions: [N, 2] (x, y) in the grid's space units.
        grid: the grid.
        m_per_unit: metres per space unit (1 for a grid in metres, 1 / px_per_m for pixels).
        alive: [N] bool, people still in the scene (default all).

    Returns:
        [ny, nx] persons m-2.
    """
    pos = torch.as_tensor(positions, dtype=torch.float64).reshape(-1, 2)
    ones = torch.ones((pos.shape[0], 1), dtype=torch.float64, device=pos.device)
    if alive is not None:
        ones = ones * torch.as_tensor(alive, dtype=torch.float64, device=pos.device).reshape(-1, 1)
    counts = p2g(stencil(pos, grid), ones)[:, 0].reshape(grid.ny, grid.nx)
    cell_area_m2 = (grid.dx * m_per_unit) ** 2
    return (counts / cell_area_m2).cpu().numpy()


def compute_density_from_mass(*, mass: np.ndarray, dx: float, radius: float, m_per_unit: float) -> np.ndarray:
    """Persons per m^2 from a P2G mass that is the crowd area per cell (space units^2).

    Args:
        mass: [..., ny, nx] crowd area per cell (space units^2, e.g. px^2 of crowd pixels).
        dx: cell size (space units).
        radius: particle (person) radius r (space units): one person covers pi r^2.
        m_per_unit: metres per space unit.
    """
    _check_radius(radius)
    persons_per_cell = np.asarray(mass, dtype=np.float64) / (math.pi * radius**2)
    return persons_per_cell / (dx * m_per_unit) ** 2


def compute_density_from_occupancy(*, occupancy: np.ndarray, radius_m: float) -> np.ndarray:
    """Persons per m^2 from the fraction of a cell covered by crowd: occupancy / (pi r^2).

    Args:
        occupancy: [..., ny, nx] fraction of crowd pixels per cell (0-1).
        radius_m: person radius in metres.
    """
    _check_radius(radius_m)
    return np.asarray(occupancy, dtype=np.float64) / (math.pi * radius_m**2)


def _check_radius(radius: float) -> None:
    if not (radius > 0 and math.isfinite(radius)):
        raise BadInput(f"particle radius {radius} must be a positive number",
                       "pass --radius (the person radius in the fields' space units, e.g. 20 px)")
