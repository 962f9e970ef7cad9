"""The true motion of a rendered scene, per pixel and on the grid `grid` would use.

Per frame pair (f, f + 1): every pixel a person covers (the front one, coverage >= 1/2) moves by
that person's displacement x(f + 1) - x(f); floor pixels are still. That is what perfect optical
flow would give, and the mask is what a perfect crowd mask would give.

On the grid (px units, like `grid`), per pair:
- `u`, `v`: P2G of the true per-pixel motion over the crowd pixels, each a particle of unit mass,
  with the lattice transfer `grid` uses (velocity = momentum / mass, eq. 2-3; px s-1);
- `u_people`, `v_people`: P2G of the people's own velocities (PedPy's central differences over
  +-5 frames, `crowdflow.io.trajectories`) at their positions in frame f, one unit of mass per
  person (`stencil` / `p2g`): the field CrowdMPM models. Tracking jitter moves the rendered
  bodies (and so `u`, `v`) but is smoothed out of this field;
- `mass_people`: the people's P2G weight sum; `density` = mass_people / cell area (persons m-2);
- `mass`: crowd pixels' P2G weight sum; `occupancy`: the weighted fraction of crowd pixels.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from crowdflow.flow.gridding import MIN_MASS_FRACTION
from crowdflow.io.fields import make_fields
from crowdflow.io.trajectories import Trajectories
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import LatticeTransfer, p2g, stencil, velocity_from_momentum


@dataclass(frozen=True)
class FrameIndex:
    """Rows of each frame and every row's displacement to the next frame.

    Attributes:
        first: first frame index; n_frames: frames from first to last inclusive.
        order: [N] rows sorted by frame; bounds: [n_frames + 1] offsets into order.
        disp: [N, 2] displacement to the same person's next frame (units per frame); where the
            person is not seen in the next frame, their velocity / fps.
    """

    first: int
    n_frames: int
    order: np.ndarray
    bounds: np.ndarray
    disp: np.ndarray

    def rows(self, i: int) -> np.ndarray:
        """Rows of video frame i (trajectory frame first + i), sorted by person id."""
        return self.order[self.bounds[i]:self.bounds[i + 1]]


def frame_index(traj: Trajectories) -> FrameIndex:
    first, last = traj.frame_range
    n = last - first + 1
    order = np.argsort(traj.frame, kind="stable")  # rows are sorted by (id, frame): ids stay sorted
    bounds = np.searchsorted(traj.frame[order], np.arange(first, last + 2))
    nxt = np.r_[(traj.id[1:] == traj.id[:-1]) & (traj.frame[1:] == traj.frame[:-1] + 1), False]
    dx = np.where(nxt, np.r_[traj.x[1:] - traj.x[:-1], 0.0], traj.vx / traj.fps)
    dy = np.where(nxt, np.r_[traj.y[1:] - traj.y[:-1], 0.0], traj.vy / traj.fps)
    return FrameIndex(first=first, n_frames=n, order=order, bounds=bounds, disp=np.stack((dx, dy), axis=-1))


def pixel_flow(owner: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """[H, W, 2] px/frame: the displacement of the person each pixel shows, 0 on the floor.

    Args:
        owner: [H, W] row into disp, -1 on the floor; disp: [n, 2] px per frame.
    """
    table = np.concatenate((disp, np.zeros((1, 2))), axis=0).astype(np.float32)
    return table[np.where(owner >= 0, owner, disp.shape[0])]


def truth_grid(*, width: int, height: int, dx_px: float) -> GridSpec:
    """The grid `grid` would use for a whole frame: cells of dx_px covering the image from (0, 0)."""
    return GridSpec.covering(x0=0.0, y0=0.0, width=width, height=height, dx=dx_px)


class TruthGridder:
    """Accumulates the true fields of each pair on one grid (see the module docstring).

    Args:
        grid: the grid (px); width, height: frame size (px); px_per_m: scale; fps: frame rate.
    """

    def __init__(self, grid: GridSpec, *, width: int, height: int, px_per_m: float, fps: float) -> None:
        self.grid, self.px_per_m, self.fps = grid, float(px_per_m), float(fps)
        self.transfer = LatticeTransfer.for_image(grid, height=height, width=width)
        self.full = self.transfer.p2g(np.ones((height, width), np.float32))
        self.min_mass = MIN_MASS_FRACTION * grid.dx**2
        self.cell_area_m2 = (grid.dx / self.px_per_m) ** 2
        self.frames: dict[str, list[np.ndarray]] = {k: [] for k in
                                                    ("u", "v", "mass", "occupancy", "u_people", "v_people",
                                                     "mass_people", "density")}

    def add(self, *, mask: np.ndarray, flow: np.ndarray, positions: np.ndarray, velocities: np.ndarray) -> None:
        """One pair: mask [H, W] bool, flow [H, W, 2] px/frame, people positions [n, 2] px and
        velocities [n, 2] px/s."""
        m = mask.astype(np.float32)
        x = np.stack((m, m * flow[..., 0], m * flow[..., 1]))
        mass, mu, mv = self.transfer.p2g(x)
        has = mass > self.min_mass
        safe = np.where(has, mass, 1.0)
        f = self.frames
        f["u"].append(np.where(has, mu / safe, 0.0) * self.fps)
        f["v"].append(np.where(has, mv / safe, 0.0) * self.fps)
        f["mass"].append(mass)
        f["occupancy"].append(mass / self.full)
        up, vp, mp = people_fields(positions, velocities, self.grid)
        f["u_people"].append(up)
        f["v_people"].append(vp)
        f["mass_people"].append(mp)
        f["density"].append(mp / self.cell_area_m2)

    def dataset(self, *, time: np.ndarray, source: str = "", params: dict | None = None,
                attrs: dict | None = None) -> xr.Dataset:
        arrays = {k: np.stack(v) if v else np.zeros((0, *self.grid.shape), np.float32)
                  for k, v in self.frames.items()}
        return make_fields(grid=self.grid, time=time, fps=self.fps, space_units="px", source=source, params=params,
                           mask="truth", attrs={"px_per_m": self.px_per_m, **(attrs or {})}, **arrays)


def people_fields(positions: np.ndarray, velocities: np.ndarray, grid: GridSpec
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """P2G of the people, one unit of mass each (eq. 2): (u, v, mass) on [ny, nx]; u = 0 where empty."""
    if positions.shape[0] == 0:
        z = np.zeros(grid.shape, np.float32)
        return z, z, z
    pos = torch.from_numpy(np.array(positions, dtype=np.float64))
    vel = torch.from_numpy(np.array(velocities, dtype=np.float64))
    st = stencil(pos, grid)
    out = p2g(st, torch.cat((torch.ones_like(vel[:, :1]), vel), dim=1))  # [cells, 3]
    mass = out[:, 0]
    v = velocity_from_momentum(out[:, 1:], mass, min_mass=1e-9)
    ny, nx = grid.shape
    return (v[:, 0].reshape(ny, nx).float().numpy(), v[:, 1].reshape(ny, nx).float().numpy(),
            mass.reshape(ny, nx).float().numpy())


def compute_truth_fields(traj_px: Trajectories, *, width: int, height: int, px_per_m: float, dx_px: float,
                         owners, source: str = "") -> xr.Dataset:
    """The true fields of every pair of a rendered scene on a grid of spacing dx_px (px).

    Args:
        traj_px: trajectories in image pixels.
        width, height: frame size (px); px_per_m: scale.
        dx_px: cell size (px), any value: benchmarks compare several.
        owners: callable(i, rows) -> [H, W] owner map of video frame i (row into `rows`, -1 floor),
            e.g. `Renderer.owner`.
    """
    return compute_truth_fields_at(traj_px, width=width, height=height, px_per_m=px_per_m, dxs_px=(dx_px,),
                                   owners=owners, source=source)[dx_px]


def compute_truth_fields_at(traj_px: Trajectories, *, width: int, height: int, px_per_m: float, dxs_px,
                            owners, source: str = "") -> dict[float, xr.Dataset]:
    """`compute_truth_fields` on several cell sizes at once (each frame's owner map drawn once)."""
    idx = frame_index(traj_px)
    gridders = {dx: TruthGridder(truth_grid(width=width, height=height, dx_px=dx), width=width, height=height,
                                 px_per_m=px_per_m, fps=traj_px.fps) for dx in dxs_px}
    for i in range(idx.n_frames - 1):
        rows = idx.rows(i)
        owner = owners(i, rows)
        d = idx.disp[rows]
        flow = pixel_flow(owner, d)
        pos = np.stack((traj_px.x[rows], traj_px.y[rows]), axis=-1)
        for g in gridders.values():
            g.add(mask=owner >= 0, flow=flow, positions=pos,
                  velocities=np.stack((traj_px.vx[rows], traj_px.vy[rows]), axis=-1))
    time = np.arange(idx.n_frames - 1) / traj_px.fps
    return {dx: g.dataset(time=time, source=source, params={"dx": dx}) for dx, g in gridders.items()}
