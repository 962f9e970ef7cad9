"""People (particles) from one observed velocity field, from trajectories, and as they enter.

CrowdMPM rolls out from ONE observed frame: the people are placed where the field shows crowd
(occupied cells: occupancy above a threshold where the gridding used a crowd mask, else mass
above a share of the file's typical full-cell mass; inside the walkable area where the scene
has one) at the density the particle radius implies (a jittered square lattice of spacing
2 r_p: one particle per (2 r_p)^2), with velocities interpolated from the grid by G2P; each stands for
the persons the frame shows there (its bodies, else its occupancy: `with_persons`, read by the density
forecast). Where a dataset has trajectories, people are placed where they are. People entering the view later
join where and when the observed field shows crowd arriving: cells near the edge of the view
that are occupied in the observed field but not by the model's people.
"""

from __future__ import annotations

import numpy as np
import shapely
import torch
import xarray as xr

from crowdflow.datasets import BODY_AREA_M2
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.io.geometry import own_metres_per_unit
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.transfer import g2p, p2g, stencil, velocity_from_momentum

# Share of the reference cell mass (or occupancy) above which a cell has crowd. The crowd's fast
# edge lives in thinly occupied cells: on the demo's fields (every 25th frame of 400..700, interior
# cells) cells of occupancy 0.05..0.2 hold a mean |v|^2 of 383 (px/s)^2 against 43 in cells above
# 0.5, and people sampled above 0.2 gave back their own frame with a P2G error of 5.9 (px/s)^2
# (4.6 of it in those cells) against 2.1 above 0.05, 2.0 above 0.01.
DEFAULT_OCCUPIED = 0.05
# Without occupancy the share is the mass over a full cell's; a P2G-like mass spreads a cell beyond the
# crowd, so thin cells there are its tail, not people: a higher threshold keeps the crowd its size.
DEFAULT_OCCUPIED_MASS = 0.2


def default_threshold(fields: xr.Dataset) -> float:
    """The occupied-cell threshold for these fields: DEFAULT_OCCUPIED on occupancy, else DEFAULT_OCCUPIED_MASS."""
    return DEFAULT_OCCUPIED if N.VAR_OCCUPANCY in fields.data_vars else DEFAULT_OCCUPIED_MASS


def reference_mass(fields: xr.Dataset) -> float:
    """A typical mass of a cell full of crowd: the 95th percentile of positive masses in the file."""
    m = np.asarray(fields[N.VAR_MASS].values, dtype=float)
    pos = m[np.isfinite(m) & (m > 0)]
    return float(np.percentile(pos, 95)) if pos.size else 1.0


def crowd_share(fields: xr.Dataset, index: int, *, ref_mass: float | None = None) -> np.ndarray:
    """[ny, nx] in [0, 1]: how much of each cell of frame `index` is crowd.

    The occupancy where the fields carry it (a crowd mask was used), else the mass relative to
    the reference full-cell mass.
    """
    if N.VAR_OCCUPANCY in fields.data_vars:
        return np.clip(np.nan_to_num(np.asarray(fields[N.VAR_OCCUPANCY].values[index], dtype=float)), 0.0, 1.0)
    if N.VAR_MASS not in fields.data_vars:
        raise BadInput("the fields have neither mass nor occupancy", "grid the flow with `crowdflow grid`")
    ref = reference_mass(fields) if ref_mass is None else ref_mass
    m = np.nan_to_num(np.asarray(fields[N.VAR_MASS].values[index], dtype=float))
    return np.clip(m / ref, 0.0, 1.0)


def occupied_cells(fields: xr.Dataset, index: int, *, threshold: float | None = None,
                   ref_mass: float | None = None) -> np.ndarray:
    """[ny, nx] bool: cells of frame `index` whose crowd share is above `threshold` (default_threshold)."""
    threshold = default_threshold(fields) if threshold is None else threshold
    return crowd_share(fields, index, ref_mass=ref_mass) > threshold


def lattice_points(grid: GridSpec, spacing: float, *, rng: np.random.Generator, jitter: float = 0.25) -> np.ndarray:
    """[M, 2] a square lattice of the given spacing over the grid's region, jittered by +-jitter spacing."""
    xs = grid.x0 + spacing * (np.arange(int(np.floor(grid.nx * grid.dx / spacing))) + 0.5)
    ys = grid.y0 + spacing * (np.arange(int(np.floor(grid.ny * grid.dx / spacing))) + 0.5)
    px, py = np.meshgrid(xs, ys)
    pts = np.stack((px.ravel(), py.ravel()), axis=-1)
    return pts + rng.uniform(-jitter, jitter, size=pts.shape) * spacing


def cell_of(points: np.ndarray, grid: GridSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(row, col, inside) of the cell holding each point."""
    col = np.floor((points[:, 0] - grid.x0) / grid.dx).astype(int)
    row = np.floor((points[:, 1] - grid.y0) / grid.dx).astype(int)
    inside = (col >= 0) & (col < grid.nx) & (row >= 0) & (row < grid.ny)
    return row.clip(0, grid.ny - 1), col.clip(0, grid.nx - 1), inside


def grid_velocities(fields: xr.Dataset, frames) -> np.ndarray:
    """[..., ny, nx, 2] (u, v) of the frame indices `frames` (an int or an array of them), NaN as 0."""
    u = np.asarray(fields[N.VAR_U].values[frames], dtype=np.float64)
    v = np.asarray(fields[N.VAR_V].values[frames], dtype=np.float64)
    return np.nan_to_num(np.stack((u, v), axis=-1))


def grid_velocity(fields: xr.Dataset, index: int) -> np.ndarray:
    """[ny, nx, 2] (u, v) of frame `index`, NaN as 0."""
    return grid_velocities(fields, int(index))


def people_in_cells(cells: np.ndarray, grid: GridSpec, *, radius: float, seed: int, walkable=None) -> np.ndarray:
    """[M, 2] people at the density 1 / (2 r_p)^2 in the True cells of `cells` [ny, nx]."""
    if not radius > 0:
        raise BadInput(f"particle radius {radius} must be > 0", "pass --radius in the fields' space units")
    rng = np.random.default_rng(seed)
    pts = lattice_points(grid, 2.0 * radius, rng=rng)
    row, col, inside = cell_of(pts, grid)
    keep = inside & cells[row, col]
    if walkable is not None:
        keep &= shapely.contains_xy(walkable, pts[:, 0], pts[:, 1])
    return pts[keep]


def particles_at(points: np.ndarray, velocity_grid: np.ndarray, grid: GridSpec, *, radius: float,
                 entry_time: np.ndarray | None = None, t: float = 0.0,
                 dtype: torch.dtype = torch.float32) -> ParticleState:
    """A ParticleState at `points` with velocities by G2P of velocity_grid [ny, nx, 2]."""
    x = torch.as_tensor(points, dtype=dtype).reshape(-1, 2)
    st = stencil(x, grid)
    v = g2p(st, torch.as_tensor(velocity_grid, dtype=dtype).reshape(-1, 2))
    return ParticleState.create(x, v, radius=radius, entry_time=None if entry_time is None else
                                torch.as_tensor(entry_time, dtype=dtype), t=t, dtype=dtype)


def sample_from_frame(fields: xr.Dataset, index: int, *, radius: float, threshold: float | None = None,
                      walkable=None, seed: int = 0, ref_mass: float | None = None,
                      dtype: torch.dtype = torch.float32) -> ParticleState:
    """People from the observed frame `index` (docs/METHOD.md "Data flow": sample particles).

    Args:
        fields: observed fields (u, v, mass; occupancy where a mask was used).
        index: frame index along time.
        radius: particle radius r_p (the fields' space units).
        threshold: occupied-cell threshold (share of occupancy or of the reference cell mass;
            None: default_threshold).
        walkable: optional shapely polygon; people only inside it.
        seed: lattice jitter seed.

    Returns:
        the people at time fields.time[index] (t = that time).
    """
    n = fields.sizes[N.DIM_TIME]
    if not 0 <= index < n:
        raise BadInput(f"frame {index} is outside the fields (0..{n - 1})")
    grid = grid_of(fields)
    share = crowd_share(fields, index, ref_mass=ref_mass)
    cells = share > (default_threshold(fields) if threshold is None else threshold)
    pts = people_in_cells(cells, grid, radius=radius, seed=seed, walkable=walkable)
    if N.VAR_OCCUPANCY not in fields.data_vars:
        pts = inside_the_edge(pts, share, grid)
    t = float(fields[N.DIM_TIME].values[index])
    return with_persons(particles_at(pts, grid_velocity(fields, index), grid, radius=radius, t=t, dtype=dtype),
                        fields, share, grid, body=body_persons(fields, index), radius=radius)


def body_persons(fields: xr.Dataset, index: int) -> np.ndarray | None:
    """[ny, nx] persons per space unit^2 of frame `index` from the share of each cell the bodies cover (`body`, over
    BODY_AREA_M2 in the fields' units); None for fields without bodies or without a scale of their own."""
    m_per_unit = own_metres_per_unit(fields.attrs)
    if N.VAR_BODY not in fields.data_vars or m_per_unit is None:
        return None
    body = np.clip(np.nan_to_num(np.asarray(fields[N.VAR_BODY].values[index], dtype=float)), 0.0, 1.0)
    return body * m_per_unit**2 / BODY_AREA_M2


def with_persons(state: ParticleState, fields: xr.Dataset, share: np.ndarray, grid: GridSpec, *, radius: float,
                 body: np.ndarray | None = None) -> ParticleState:
    """The people, each standing for the persons the frame shows where it stands: a lattice point stands for
    (2 r)^2 of floor, so n_p = (2 r)^2 rho where the bodies give rho (`body_persons`, persons per unit area;
    up to (2 r)^2 / a for a cell full of bodies, 1.9 at r = 0.2 m), else, the crowd's occupancy o standing for
    o / (pi r^2) persons per unit area, n_p = min(1, 4 o / pi). Fields without either (a mass share is no
    coverage): one person each. The dynamics never read it: only the density forecast does
    (`crowdflow.learn.model.observe_persons`).

    On the demo's frames the lattice alone stood for 1.6-1.8 x the trajectories' persons (744 persons-cells
    at frame 600 against 420 in the truth and 461 by occupancy): full's danger forecast above 5 m-2 had
    precision 55 %. Thinning the lattice to the occupancy instead fixed the demo (82 % / 82 %) but left a
    Juelich cell (median occupancy 0.22) 0.4 particles and cost 3-5 % Errvel there; weights keep the dynamics."""
    if (N.VAR_OCCUPANCY not in fields.data_vars and body is None) or state.n == 0:
        return state
    row, col, _ = cell_of(state.x.detach().cpu().numpy().astype(np.float64), grid)
    if body is not None:
        n = body[row, col] * (2.0 * radius) ** 2
    else:
        n = np.clip(share[row, col] * 4.0 / np.pi, 0.0, 1.0)
    return state.replace(persons=torch.as_tensor(n, dtype=state.x.dtype, device=state.x.device))


EDGE_SHARE = 0.5  # a P2G-like mass of a crowd with a sharp edge falls to half its level at the edge


def inside_the_edge(points: np.ndarray, share: np.ndarray, grid: GridSpec) -> np.ndarray:
    """The points where the crowd share interpolated at them (eq. 5's weights) is above EDGE_SHARE,
    and every point of cells whose 3 x 3 neighbourhood never reaches it (a thin crowd keeps its people).

    A mass gridded like P2G spreads a crowd 1.5 cells beyond its edge, and a cell the edge crosses is
    filled whole by `people_in_cells`: the people then stand up to a cell beyond the crowd. On a block
    of people rolled out by the model (the test of estimate_state with crowd edges) this put the first
    predicted frame's error at 1.5 x persistence's, and at 0.93 x with the points inside the edge. On
    occupancy fields (a crowd mask's share of each cell, the demo) it raised the error of one
    force-free step from 6.1 to 6.6 (px/s)^2: it is applied to mass shares only.
    """
    if len(points) == 0:
        return points
    st = stencil(torch.as_tensor(points, dtype=torch.float64), grid)
    at = g2p(st, torch.as_tensor(share, dtype=torch.float64).reshape(-1, 1))[:, 0].numpy()
    padded = np.pad(share, 1)
    neighbourhood = np.max([padded[i:i + grid.ny, j:j + grid.nx] for i in range(3) for j in range(3)], axis=0)
    row, col, _ = cell_of(points, grid)
    return points[(at > EDGE_SHARE) | (neighbourhood[row, col] < EDGE_SHARE)]


def edge_band(grid: GridSpec, cells: int) -> np.ndarray:
    """[ny, nx] bool, cells within `cells` of the edge of the view (where people come into it)."""
    band = np.zeros(grid.shape, dtype=bool)
    band[:cells, :] = band[-cells:, :] = True
    band[:, :cells] = band[:, -cells:] = True
    return band


def sample_entries(fields: xr.Dataset, index: int, model_mass: np.ndarray, *, radius: float,
                   threshold: float | None = None, band_cells: int = 2, walkable=None, seed: int = 0,
                   ref_mass: float | None = None, dtype: torch.dtype = torch.float32) -> ParticleState:
    """People who enter the view by frame `index`: crowd the field shows near the edge of the view
    where the model has nobody (model_mass [ny, nx] below the threshold share of one person's mass).

    Returns the new people at time fields.time[index] (possibly none).
    """
    grid = grid_of(fields)
    person_mass = np.pi * radius**2
    threshold = default_threshold(fields) if threshold is None else threshold
    observed = occupied_cells(fields, index, threshold=threshold, ref_mass=ref_mass)
    empty = np.asarray(model_mass) < threshold * person_mass
    cells = observed & empty & edge_band(grid, band_cells)
    pts = people_in_cells(cells, grid, radius=radius, seed=seed + 7919 * (index + 1), walkable=walkable)
    t = float(fields[N.DIM_TIME].values[index])
    return with_persons(particles_at(pts, grid_velocity(fields, index), grid, radius=radius, t=t, dtype=dtype),
                        fields, crowd_share(fields, index, ref_mass=ref_mass), grid, body=body_persons(fields, index),
                        radius=radius)


def sample_from_trajectories(x: np.ndarray, v: np.ndarray, *, radius: float, t: float = 0.0,
                             dtype: torch.dtype = torch.float32) -> ParticleState:
    """People where a trajectory file says they are at one frame: x, v [M, 2] (space units, per s)."""
    x = np.asarray(x, dtype=float).reshape(-1, 2)
    v = np.asarray(v, dtype=float).reshape(-1, 2)
    keep = np.isfinite(x).all(-1) & np.isfinite(v).all(-1)
    return ParticleState.create(torch.as_tensor(x[keep], dtype=dtype), torch.as_tensor(v[keep], dtype=dtype),
                                radius=radius, t=t, dtype=dtype)


def refine_velocities(state: ParticleState, velocity_grid: np.ndarray, grid: GridSpec, *,
                      iterations: int) -> ParticleState:
    """Correct G2P velocities so that P2G of the people gives back the observed field.

    G2P then P2G smooths a field twice with the B-spline; a few fixed-point iterations
    v_p <- v_p + G2P(v_obs - P2G(v_p)) undo that on the nodes the people cover, so a rollout
    starts from the observed field rather than from a blurred copy of it.
    """
    if iterations <= 0 or state.n == 0:
        return state
    st = stencil(state.x, grid)
    target = torch.as_tensor(velocity_grid, dtype=state.v.dtype).reshape(-1, 2)
    m = state.mass.unsqueeze(-1)
    node_mass = p2g(st, m)[:, 0]
    covered = (node_mass > 0.05 * float(state.mass.max())).unsqueeze(-1)
    v = state.v
    for _ in range(iterations):  # iterations of the whole field, not a loop over particles
        model = velocity_from_momentum(p2g(st, m * v), node_mass)
        v = v + g2p(st, torch.where(covered, target - model, torch.zeros_like(target)))
    return state.replace(v=v)
