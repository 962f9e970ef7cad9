"""Gridding on the ground plane: pixels and their flow mapped through the camera's homography.

Each pixel centre p (px of the video) maps to the ground point G(p) (m, crowdflow.io.calibration)
and its flow f (px per frame) to the ground displacement G(p + f) - G(p) (m per frame): the
displacement of the start and end points, exact for any homography (not the Jacobian's linear
estimate). A pixel is a particle at G(p) whose weight is its crowd mask times its ground area
|det dG/dp| (m^2), so `mass` is the crowd area per cell in m^2, as for fields of trajectories,
and `occupancy` the crowd share of the ground area seen. The pixels no longer form a lattice on
the ground, so the P2G is the engine's scattered quadratic B-spline stencil (crowdflow.mpm.transfer),
built once as a sparse [cells, pixels] matrix (9 entries per pixel) and applied per frame.
Pixels whose ground point falls outside the gridded region, or beyond the horizon, are dropped.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np
import torch

from crowdflow.errors import BadInput
from crowdflow.io.calibration import Calibration
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import stencil

MAX_CELLS_PER_PIXEL = 1e3  # a region that is mostly beyond the pixels' reach is a mistake
MIN_SEEN_SHARE = 0.5  # of a given region (--roi, --scene): less in the camera's view, and most cells are unseen floor


def pixel_centres(height: int, width: int, *, r0: int = 0, c0: int = 0, pixel_size: float = 1.0) -> np.ndarray:
    """[h, w, 2] (x, y) px of the original video at the centres of flow pixels rows r0.., cols c0.."""
    xs = (c0 + np.arange(width) + 0.5) * pixel_size
    ys = (r0 + np.arange(height) + 0.5) * pixel_size
    gx, gy = np.meshgrid(xs, ys)
    return np.stack((gx, gy), -1)


def frame_corners(frame_width: float, frame_height: float) -> np.ndarray:
    """[4, 2] the frame's corners (px), clockwise from the top left."""
    return np.array([[0, 0], [frame_width, 0], [frame_width, frame_height], [0, frame_height]], np.float64)


def horizon_in_view(cal: Calibration, frame_width: float, frame_height: float) -> bool:
    """Whether the calibration's horizon crosses the frame (its corners on both sides of it): the frame's ground is
    then unbounded, and a pixel's size ranges from centimetres to the horizon's infinity."""
    w = cal.w(frame_corners(frame_width, frame_height))
    return not (np.all(w > 0) or np.all(w < 0))


def ground_region(cal: Calibration, frame_width: float, frame_height: float) -> tuple[float, float, float, float]:
    """(x0, y0, x1, y1) m: the bounding box of the frame's ground footprint (BadInput if the horizon is in view)."""
    corners = frame_corners(frame_width, frame_height)
    if horizon_in_view(cal, frame_width, frame_height):
        fit = (f" (its {cal.n_points} points fit with an rms error of {cal.rms_m:.3g} m: a misplaced point puts "
               "the horizon anywhere)") if cal.kind == "points" and cal.n_points > 4 and cal.rms_m > 0.05 else ""
        raise BadInput(f"the horizon of this calibration is inside the frame: the frame's ground is unbounded{fit}",
                       "check the points, or give --roi X0,Y0,X1,Y1 in metres or a --scene whose bounds are the area "
                       "to grid")
    g = np.round(cal.to_ground(corners), 9)  # nm: a fitted origin of -9e-16 m is no extra row of cells
    return float(g[:, 0].min()), float(g[:, 1].min()), float(g[:, 0].max()), float(g[:, 1].max())


SUPPORT_CELLS = 1.5  # the reach of a cell's quadratic B-spline weight, in cells from its centre


@dataclass(frozen=True)
class GroundTransfer:
    """P2G from a pixel lattice's ground points to a metric grid.

    Attributes:
        cal: the image-to-ground homography.
        centres: [h, w, 2] px, the lattice's pixel centres in the original video.
        ground: [h, w, 2] m, their ground points.
        area: [h, w] m^2 ground area of each pixel (0 where dropped: behind the camera, or beyond the reach of the
            grid's cells).
        matrix: sparse [n_cells, h * w] B-spline weights (float32, CSR).
        grid: the metric grid.
    """

    cal: Calibration
    centres: np.ndarray
    ground: np.ndarray
    area: np.ndarray
    matrix: torch.Tensor
    grid: GridSpec

    @classmethod
    def build(cls, cal: Calibration, grid: GridSpec, centres: np.ndarray, *, pixel_size: float = 1.0) -> GroundTransfer:
        """centres: [h, w, 2] px of the original video; pixel_size: px of the video per flow pixel."""
        h, w = centres.shape[:2]
        wsign = np.sign(np.median(cal.w(centres)))
        ground = cal.to_ground(centres)
        area = cal.pixel_area(centres) * pixel_size**2
        seen = (np.sign(cal.w(centres)) == wsign) & np.isfinite(area)
        gx, gy = ground[..., 0], ground[..., 1]
        x1, y1 = grid.x0 + grid.nx * grid.dx, grid.y0 + grid.ny * grid.dx
        if not (seen & (gx >= grid.x0) & (gx < x1) & (gy >= grid.y0) & (gy < y1)).any():
            raise BadInput("no pixel of the video lies on the gridded ground region",
                           "check the calibration points and the --roi (in metres)")
        # Pixels beyond an edge (a --roi inside the footprint) within a cell's B-spline reach of it deposit their
        # weights for the edge cells, as in the whole footprint's grid, on the grid widened by two cells there
        reach = SUPPORT_CELLS * grid.dx
        out = [seen & (gx < grid.x0) & (gx >= grid.x0 - reach), seen & (gx >= x1) & (gx < x1 + reach),
               seen & (gy < grid.y0) & (gy >= grid.y0 - reach), seen & (gy >= y1) & (gy < y1 + reach)]
        pad = [2 if side.any() else 0 for side in out]
        keep = (seen & (gx >= grid.x0 - reach * (pad[0] > 0)) & (gx < x1 + reach * (pad[1] > 0))
                & (gy >= grid.y0 - reach * (pad[2] > 0)) & (gy < y1 + reach * (pad[3] > 0)))
        area = np.where(keep, area, 0.0)
        flat = np.flatnonzero(keep.ravel())
        wide = grid.widened(*pad)
        st = stencil(torch.as_tensor(ground.reshape(-1, 2)[flat]), wide)
        iy, ix = st.index.reshape(-1) // wide.nx - pad[2], st.index.reshape(-1) % wide.nx - pad[0]
        inside = (ix >= 0) & (ix < grid.nx) & (iy >= 0) & (iy < grid.ny)  # the widened rows and columns cut off
        rows = (iy * grid.nx + ix)[inside]
        cols = torch.as_tensor(flat).repeat_interleave(9)[inside]
        vals = st.weight.reshape(-1).to(torch.float32)[inside]
        with warnings.catch_warnings():  # torch's beta notice for sparse CSR
            warnings.simplefilter("ignore", UserWarning)
            mat = torch.sparse_coo_tensor(torch.stack((rows, cols)), vals, (grid.n_cells, h * w)).coalesce()
            mat = mat.to_sparse_csr()
        return cls(cal=cal, centres=centres, ground=ground, area=area.astype(np.float32), matrix=mat, grid=grid)

    def particles(self, weight: np.ndarray, flow: np.ndarray) -> np.ndarray:
        """Per-pixel values to deposit: [3, B, h, w] = (a m, a m dX, a m dY) with a the ground area (m^2).

        Args:
            weight: [B, h, w] crowd mask (1 crowd, 0 floor).
            flow: [B, h, w, 2] flow (px of the original video per frame).

        Returns:
            float32 [3, B, h, w]: mass (m^2) and momentum (m^2 * m per frame) per pixel.
        """
        end = self.centres[None] + flow.astype(np.float64)
        disp = self.cal.to_ground(end) - self.ground[None]  # m per frame, start and end points mapped
        x = np.empty((3, *weight.shape), np.float32)
        x[0] = weight * self.area
        x[1] = x[0] * disp[..., 0]
        x[2] = x[0] * disp[..., 1]
        return x

    def p2g(self, values: np.ndarray) -> np.ndarray:
        """[..., h, w] per-pixel values -> [..., ny, nx] grid sums (sum_p w_ip values_p)."""
        lead = values.shape[:-2]
        h, w = values.shape[-2:]
        x = torch.from_numpy(np.ascontiguousarray(values, dtype=np.float32).reshape(-1, h * w).T)
        out = (self.matrix @ x).T.numpy()
        return out.reshape(*lead, self.grid.ny, self.grid.nx)

    def full(self) -> np.ndarray:
        """[ny, nx] P2G of every pixel's ground area: the ground seen by the camera per cell (m^2)."""
        return self.p2g(self.area)


def ground_grid(cal: Calibration, *, dx: float, roi: tuple[float, float, float, float] | None,
                scene_bounds: tuple[float, float, float, float] | None, frame_width: float,
                frame_height: float) -> GridSpec:
    """The metric grid: the ROI (m), else the scene's bounds, else the frame's ground footprint."""
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # an absurd scale is said below, once
        x0, y0, x1, y1 = roi or scene_bounds or ground_region(cal, frame_width, frame_height)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1, x1 - x0, y1 - y0)):
        raise BadInput(f"the calibration ({cal.describe()}) maps the {frame_width:g} x {frame_height:g} px frame onto "
                       "no finite ground region", "check the calibration's numbers (a top-down camera sees tens to "
                                                  "hundreds of px per metre), or give --roi X0,Y0,X1,Y1 in metres")
    if roi or scene_bounds:
        check_in_view(cal, (x0, y0, x1, y1), frame_width, frame_height, what="--roi" if roi else "the --scene's bounds")
    pixel = math.sqrt(float(cal.pixel_area(np.array([[frame_width / 2, frame_height / 2]]))[0]))  # m, at the centre
    cells = (pixel / dx) * (pixel / dx)  # per pixel; inf for a --dx of 1e-300
    typical = not horizon_in_view(cal, frame_width, frame_height)  # else the centre's pixel may see the far ground
    if typical and math.isfinite(pixel) and cells > MAX_CELLS_PER_PIXEL:  # said as the region's size before
        raise BadInput(f"--dx {dx:g} m cuts each pixel ({pixel:.3g} m across at the frame's centre) into "
                       f"{f'{cells:.3g}' if math.isfinite(cells) else 'countless'} cells",
                       f"choose a larger --dx, e.g. --dx {min(0.5, 20 * pixel):.2g} (cells of a few pixels or more)")
    grid = GridSpec.covering(x0=x0, y0=y0, width=x1 - x0, height=y1 - y0, dx=dx)
    if grid.n_cells > MAX_CELLS_PER_PIXEL * frame_width * frame_height:
        raise BadInput(f"the ground region {x0:.3g},{y0:.3g},{x1:.3g},{y1:.3g} m is far larger than the frame sees",
                       "give --roi X0,Y0,X1,Y1 in metres or a --scene, or check the calibration points")
    return grid


def check_in_view(cal: Calibration, region: tuple[float, float, float, float], frame_width: float,
                  frame_height: float, *, what: str) -> None:
    """BadInput where less than MIN_SEEN_SHARE of a ground region (x0, y0, x1, y1 m) lies in the frame's ground
    footprint: its cells out of view would read as floor nobody stands on. Not checked where the horizon is in
    view (the footprint is unbounded, and the frame sees far)."""
    import shapely

    if horizon_in_view(cal, frame_width, frame_height):
        return
    view = shapely.Polygon(cal.to_ground(frame_corners(frame_width, frame_height)))
    box = shapely.box(*region)
    share = view.intersection(box).area / box.area if box.area > 0 else 0.0
    if share < MIN_SEEN_SHARE:
        gx0, gy0, gx1, gy1 = (round(v, 3) for v in view.bounds)
        out = 100 * (1 - share)  # "100 %" of a region that holds the whole view read as no overlap at all
        raise BadInput(f"{what} {', '.join(f'{v:g}' for v in region)} m lies "
                       f"{'over 99' if 99 < out < 100 else f'{out:.0f}'} % outside the "
                       f"camera's view (its ground {gx0:g},{gy0:g},{gx1:g},{gy1:g} m): those cells would read as "
                       "empty floor", "give a --roi (or a --scene) within the camera's view, or check the calibration")
