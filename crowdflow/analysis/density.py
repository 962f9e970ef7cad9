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

Where they carry `body` (the share of the cell the persons' bodies cover, from extract's body
silhouettes) the density is body / a, a = BODY_AREA_M2 the area the silhouettes cover per person
(measured on rendered scenes by `crowdflow.bench.body_area`): a dense crowd reads up to 1 / a, about
12 persons m-2, where the disc's occupancy stopped at 1 / (pi r^2) = 7.96. The
crowd mask is closed over a body's size, so its occupancy holds the floor between people too, and
the disc larger than a body made up for it where the crowd was dense, not where it thinned.

Those are counts per cell: a person's body lands in the cells it covers. PedPy's Voronoi density
(what crowd studies report) gives each person the whole of its Voronoi cell instead, so a few
people at the edge of an emptying crowd, whose cells reach far into the empty floor, make a low
density where their bodies alone make a high count. `voronoi_density` does the same on the grid:
every cell where someone is (VORONOI_MIN_DENSITY) is a generator, every cell the crowd uses is
given to its nearest generator, and each generator's people spread evenly over the cells it got.
Where the crowd is dense every cell is its own generator and the count stays as it was.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from crowdflow.datasets import BODY_AREA_M2
from crowdflow.errors import BadInput
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import p2g, stencil

DANGER_DENSITY = 5.0  # persons m-2, the usual threshold of a dangerous crowd (Fruin level F and above)
VORONOI_MIN_DENSITY = 1.0  # persons m-2: a cell with less is nobody's, only the mask's noise at a body's edge
WALKED_SHARE = 0.01  # of the frames: a cell at VORONOI_MIN_DENSITY in at least these is floor the crowd uses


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


def compute_density_from_bodies(*, body: np.ndarray, body_area_m2: float = BODY_AREA_M2) -> np.ndarray:
    """Persons per m^2 from the share of each cell the bodies cover: body / a.

    Args:
        body: [..., ny, nx] fraction of each cell covered by persons' bodies (0-1).
        body_area_m2: a, the plan area of one body (m^2).
    """
    return np.asarray(body, dtype=np.float64) / check_body_area(body_area_m2)


def check_body_area(area_m2: float) -> float:
    if not (area_m2 > 0 and math.isfinite(area_m2)):
        raise BadInput(f"body area {area_m2} m^2 must be a positive number", f"pass --body-area, e.g. {BODY_AREA_M2:g}")
    return area_m2


def _check_radius(radius: float) -> None:
    if not (radius > 0 and math.isfinite(radius)):
        raise BadInput(f"particle radius {radius} must be a positive number",
                       "pass --radius (the person radius in the fields' space units, e.g. 20 px)")


def walked_cells(density: np.ndarray) -> np.ndarray:
    """[ny, nx] bool, the cells the crowd uses: at VORONOI_MIN_DENSITY or more in WALKED_SHARE of the
    frames (at least one), from density [T, ny, nx]. Walls and floor nobody crosses are left out,
    as PedPy's Voronoi cells stop at the walkable area."""
    hits = (np.nan_to_num(density) >= VORONOI_MIN_DENSITY).sum(axis=0)
    return hits >= max(1.0, WALKED_SHARE * density.shape[0])


def voronoi_density(density: np.ndarray, *, walked: np.ndarray | None = None) -> np.ndarray:
    """Count density [T, ny, nx] (persons m-2 per cell, equal cells) -> Voronoi density on the grid.

    Per frame: the generators are the walked cells at VORONOI_MIN_DENSITY or more; every walked
    cell goes to its nearest generator (Euclidean, between cell centres), its people too; each
    generator's people are spread evenly over its cells. The people on walked cells are conserved;
    a frame without a generator keeps its counts. walked: [ny, nx] bool (default `walked_cells`).
    """
    from scipy import ndimage

    rho = np.nan_to_num(np.asarray(density, dtype=np.float64))
    walked = walked_cells(rho) if walked is None else np.asarray(walked, bool)
    out = np.where(walked, rho, 0.0)
    cells = walked.ravel()
    for t in range(rho.shape[0]):
        gen = walked & (out[t] >= VORONOI_MIN_DENSITY)
        if not gen.any() or gen.sum() == walked.sum():
            continue  # nobody, or a generator in every cell: the counts are the Voronoi density already
        _, (iy, ix) = ndimage.distance_transform_edt(~gen, return_indices=True)
        owner = (iy * walked.shape[1] + ix).ravel()[cells]  # the generator of each walked cell
        people = np.bincount(owner, weights=out[t].ravel()[cells], minlength=cells.size)
        share = np.bincount(owner, minlength=cells.size)
        frame = np.zeros(cells.size)
        frame[cells] = people[owner] / share[owner]
        out[t] = frame.reshape(walked.shape)
    return out
