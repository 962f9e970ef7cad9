"""Errvel and Errflow (paper sec. 4, supp. 1.2, eq. 16-17), with their curves over horizons.

Definitions (as the paper's reference code computes them):

- the per-frame error is the mean of the SQUARED COMPONENTS of the error, ((du^2 + dv^2) / 2),
  over the nodes of a region; it is half the mean of |v - v^|^2. Units: the square of the
  fields' velocity unit, (px s-1)^2 or (m s-1)^2 for Errvel, (px frame-1)^2 for Errflow.
- the region for Errvel is the interior of the grid: `BOUNDARY_CELLS` = 3 cells cut off each
  side. The "occupied" variant keeps, per frame, the interior nodes the true field has people
  in (mass above `OCCUPIED_MASS`, or occupancy > 0 where the fields carry it).
- Errvel at horizon T = mean over the predicted frames 1..T (eq. 16) and the region's nodes,
  pooled: the sum of squared errors over every (node, frame) counted, divided by their number
  (over all interior nodes that is the mean of per-frame means; over occupied nodes, a frame
  with few people weighs less). `eval` pools over start frames the same way. The curve over
  horizons is that mean up to each predicted frame.
- Errflow is the same on pixels (eq. 17): the predicted flow is G2P of the predicted grid
  velocity (`LatticeTransfer.g2p`) converted to px per frame; pixels whose centre lies in the
  interior of the grid and whose true flow is finite count. `eval` computes the same sums from
  grid-side statistics of each true frame (`flow_stats`, `flow_sums_from_stats`): exact, with
  no per-pixel work per prediction. Fields on the ground through a homography (`image_to_ground`,
  not a top-down scale, `scale_form`) have no pixel lattice on the grid: each flow pixel p (centre) maps to
  X = H(p), the predicted ground velocity V(X) is the same quadratic B-spline G2P at X, and the
  predicted flow is H^-1(X + V dt) - p (px per frame, exact for any homography); the pixels whose
  X lies in the grid's interior count (`GroundPixels`, `ground_flow_sums`: per-pixel work per
  prediction, about 30 ms per predicted frame of 140k pixels).
- over stochastic trials: `mean` is the mean of the trials' errors, `best` the smallest (each
  trial's error pooled over every start frame first).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io.calibration import Calibration
from crowdflow.io import names as N
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import LatticeTransfer

BOUNDARY_CELLS = 3  # cells cut off each side of the grid (ref. code)
OCCUPIED_MASS = 1e-3  # P2G weight sum above which a node counts as occupied
COMPONENT_CONVENTION = "mean of squared components, (du^2 + dv^2) / 2"


def interior_mask(ny: int, nx: int, *, cut: int = BOUNDARY_CELLS) -> np.ndarray:
    """[ny, nx] bool, True on nodes at least `cut` cells from every edge of the grid."""
    if ny <= 2 * cut or nx <= 2 * cut:
        raise BadInput(f"grid of {nx} x {ny} cells has no interior once {cut} boundary cells are cut off",
                       f"use a finer grid (more than {2 * cut} cells each way)")
    m = np.zeros((ny, nx), dtype=bool)
    m[cut:ny - cut, cut:nx - cut] = True
    return m


def occupied_mask(fields: xr.Dataset, frames: np.ndarray | slice) -> np.ndarray:
    """[T, ny, nx] bool: where the fields have people at the given frames.

    Occupancy > 0 where the fields carry it (a crowd mask was used), else mass > OCCUPIED_MASS.
    """
    if N.VAR_OCCUPANCY in fields:
        return np.asarray(fields[N.VAR_OCCUPANCY].values[frames]) > 0
    if N.VAR_MASS in fields:
        return np.asarray(fields[N.VAR_MASS].values[frames]) > OCCUPIED_MASS
    raise BadInput("the fields have neither 'occupancy' nor 'mass', so occupied cells are unknown",
                   "grid them with `crowdflow grid`, which writes both")


def velocity_of(fields: xr.Dataset, frames: np.ndarray | slice) -> np.ndarray:
    """[T, ny, nx, 2] (u, v) of the fields at the given frame indices."""
    return np.stack((fields[N.VAR_U].values[frames], fields[N.VAR_V].values[frames]), axis=-1).astype(np.float64)


def compute_frame_sums(*, predicted: np.ndarray, truth: np.ndarray,
                       region: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per trial and frame, the sum of (mean of squared error components) over a region.

    Args:
        predicted: [trials, T, ..., 2] predicted vectors (grid nodes or pixels).
        truth: [T, ..., 2] observed vectors (NaN where unknown: left out).
        region: bool, broadcastable to [T, ...]: the nodes that count.

    Returns:
        sums [trials, T] (square of the vectors' unit, summed over nodes) and counts [T] (nodes).
    """
    if predicted.shape[1:] != truth.shape:
        raise ValueError(f"predicted {predicted.shape} does not match truth {truth.shape}")
    finite = np.isfinite(truth[..., 0]) & np.isfinite(truth[..., 1])
    keep = np.broadcast_to(region, truth.shape[:-1]) & finite  # [T, ...]
    clean = np.nan_to_num(truth)
    du = predicted[..., 0] - clean[..., 0]
    dv = predicted[..., 1] - clean[..., 1]
    sq = 0.5 * (du * du + dv * dv) * keep  # mean of squared components, 0 outside the region
    k, t = sq.shape[:2]
    return sq.reshape(k, t, -1).sum(axis=-1, dtype=np.float64), keep.reshape(t, -1).sum(axis=-1)


def compute_frame_errors(*, predicted: np.ndarray, truth: np.ndarray, region: np.ndarray) -> np.ndarray:
    """Per trial and frame, the mean of squared error components over a region: [trials, T].

    NaN for a frame with no node in the region.
    """
    sums, counts = compute_frame_sums(predicted=predicted, truth=truth, region=region)
    with np.errstate(invalid="ignore", divide="ignore"):
        return sums / np.where(counts > 0, counts, np.nan)


def horizon_curve(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Error at horizon k = mean over every node of frames 1..k (eq. 16), pooled over nodes.

    Args:
        sums: [..., T] squared-error sums per predicted frame; counts: [T] nodes per frame.

    Returns:
        [..., T]; with the same node count every frame it is the running mean of per-frame errors.
    """
    c = np.cumsum(counts, axis=-1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.cumsum(sums, axis=-1) / np.where(c > 0, c, np.nan)


@dataclass
class ErrorSums:
    """Squared-error sums of one metric over many rollouts, per trial and predicted frame.

    Pooled over nodes and start frames: Errvel at horizon k is the sum over starts and frames
    1..k of squared errors over the number of nodes counted (the mean of per-frame means where
    the region is fixed, e.g. all interior nodes; each occupied node-frame weighs the same
    where it is not).

    Attributes:
        sums: [trials, T]; counts: [T] (summed over rollouts).
    """

    sums: np.ndarray
    counts: np.ndarray

    @classmethod
    def empty(cls, trials: int, horizon: int) -> ErrorSums:
        return cls(sums=np.zeros((trials, horizon)), counts=np.zeros(horizon, dtype=np.int64))

    def add(self, sums: np.ndarray, counts: np.ndarray) -> None:
        self.sums += sums
        self.counts += counts

    def curve(self) -> np.ndarray:
        """[trials, T] error at each horizon."""
        return horizon_curve(self.sums, self.counts)


def compute_errvel(*, predicted: np.ndarray, truth: np.ndarray, occupied: np.ndarray | None = None,
                   cut: int = BOUNDARY_CELLS) -> tuple[np.ndarray, np.ndarray]:
    """Errvel at every horizon of one rollout, over interior nodes and over occupied interior nodes.

    Args:
        predicted: [trials, T, ny, nx, 2]; truth: [T, ny, nx, 2] (field units).
        occupied: [T, ny, nx] bool, or None (then the second result is all NaN).

    Returns:
        (all interior [trials, T], occupied interior [trials, T]): entry k is Errvel at horizon k+1.
    """
    ny, nx = truth.shape[1:3]
    inner = interior_mask(ny, nx, cut=cut)
    vel = horizon_curve(*compute_frame_sums(predicted=predicted, truth=truth, region=inner))
    if occupied is None:
        return vel, np.full_like(vel, np.nan)
    return vel, horizon_curve(*compute_frame_sums(predicted=predicted, truth=truth, region=inner & occupied))


@dataclass(frozen=True)
class PixelLattice:
    """How the grid of the fields maps onto the pixels of the flow, and its G2P.

    Attributes:
        transfer: G2P from the grid to the pixel lattice.
        interior: [H, W] bool, pixels whose centre lies in the interior of the grid.
        to_px_per_s: factor from the fields' velocity unit to px s-1 (1 for px fields,
            px_per_m for metric ones); times dt (s per frame) it gives px per frame.
        y_sign: -1 where the grid's y runs up the image (a top-down scale's ground, y up): the image's
            y component of a velocity is then -v.
    """

    transfer: LatticeTransfer
    interior: np.ndarray
    to_px_per_s: float
    y_sign: float = 1.0


def pixel_lattice(fields: xr.Dataset, grid: GridSpec, *, height: int, width: int,
                  cut: int = BOUNDARY_CELLS) -> PixelLattice:
    """The pixel lattice of a flow file in the fields' space units.

    Fields in px: flow pixel (r, c) centre at ((c + 0.5) s, (r + 0.5) s) with s the fields'
    `pixel_size` (video px per flow pixel, 1 by default), flow vectors as `grid` reads them
    (velocity x dt). Fields in metres need a top-down scale: an `image_to_ground` of the axis-aligned
    form `scale_form` (x = X / s + a, y = b + sign Y / s: `grid --px-per-m`), or `px_per_m` alone (the
    ground at the image corner, y down); anything else is a BadInput.
    """
    units = str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px"))
    a, b, y_sign = 0.0, 0.0, 1.0
    form = scale_form(_matrix(fields)) if units != "px" and N.ATTR_IMAGE_TO_GROUND in fields.attrs else None
    if units == "px":
        scale = 1.0
    elif form is not None:
        scale, a, b, y_sign = form
    elif N.ATTR_PX_PER_M in fields.attrs and N.ATTR_IMAGE_TO_GROUND not in fields.attrs:
        scale = float(fields.attrs[N.ATTR_PX_PER_M])
    else:
        raise BadInput(f"fields are in {units} with neither '{N.ATTR_PX_PER_M}' nor '{N.ATTR_IMAGE_TO_GROUND}', "
                       "so the flow's pixels cannot be placed on the grid for Errflow",
                       "drop --flow, or grid the flow with its calibration (`grid --calibration`)")
    step = float(fields.attrs.get("pixel_size", 1.0)) / scale
    x_first, y_first = a + 0.5 * step, b + y_sign * 0.5 * step
    transfer = LatticeTransfer.for_image(grid, height=height, width=width, x_first=x_first, y_first=y_first,
                                         step=step, y_step=y_sign * step)
    xs = x_first + np.arange(width) * step
    ys = y_first + np.arange(height) * (y_sign * step)
    inx = (xs >= grid.x0 + cut * grid.dx) & (xs < grid.x0 + (grid.nx - cut) * grid.dx)
    iny = (ys >= grid.y0 + cut * grid.dx) & (ys < grid.y0 + (grid.ny - cut) * grid.dx)
    return PixelLattice(transfer=transfer, interior=iny[:, None] & inx[None, :], to_px_per_s=scale, y_sign=y_sign)


def _matrix(fields: xr.Dataset) -> np.ndarray:
    return Calibration.from_attr(fields.attrs[N.ATTR_IMAGE_TO_GROUND], where="the fields").matrix


def scale_form(m: np.ndarray) -> tuple[float, float, float, float] | None:
    """(s px per m, a, b, y sign) where the image-to-ground matrix is a top-down scale, ground x = X / s + a and
    y = b + sign Y / s (px X, Y; sign -1: y up, as `grid --px-per-m`); None for any other homography."""
    m = np.asarray(m, dtype=np.float64)
    sx, sy = m[0, 0], m[1, 1]
    plain = np.allclose([m[0, 1], m[1, 0], m[2, 0], m[2, 1]], 0.0, atol=1e-12) and abs(m[2, 2] - 1.0) < 1e-12
    if not plain or sx <= 0 or not np.isclose(abs(sy), sx, rtol=1e-9):
        return None
    return float(1.0 / sx), float(m[0, 2]), float(m[1, 2]), float(np.sign(sy))


def homography_of(fields: xr.Dataset) -> Calibration | None:
    """The fields' image-to-ground homography where the flow's pixels need it for Errflow, else None.

    None for px fields and for a top-down scale (`scale_form`: `grid --px-per-m`, y up or down, any
    origin): those take the separable `PixelLattice` (exact, and no per-pixel work per prediction).
    """
    if str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px")) == "px" or N.ATTR_IMAGE_TO_GROUND not in fields.attrs:
        return None
    cal = Calibration.from_attr(fields.attrs[N.ATTR_IMAGE_TO_GROUND], where="the fields")
    return None if scale_form(cal.matrix) is not None else cal


@dataclass(frozen=True)
class GroundPixels:
    """The flow's pixels seen on a ground-plane grid (fields with `image_to_ground`), for Errflow.

    Flow pixel (r, c) has its centre p = ((c + 0.5) s, (r + 0.5) s) px of the video (s the fields'
    `pixel_size`) and its ground point X = H(p) (m). A pixel counts where X lies in the interior of
    the grid (and on the ground side of the horizon), the ground analogue of `PixelLattice.interior`.

    Attributes:
        cal: the image-to-ground homography H.
        interior: [H, W] bool, the pixels that count; flat: [P] their flat indices (r W + c).
        centres: [P, 2] p (px of the video); ground: [P, 2] X (m).
        g2p: sparse CSR [P, ny nx] float64, the quadratic B-spline G2P weights at X (the same
            weights as the px path's `LatticeTransfer`).
    """

    cal: Calibration
    interior: np.ndarray
    flat: np.ndarray
    centres: np.ndarray
    ground: np.ndarray
    g2p: torch.Tensor


def ground_pixels(fields: xr.Dataset, grid: GridSpec, cal: Calibration, *, height: int, width: int,
                  cut: int = BOUNDARY_CELLS) -> GroundPixels:
    """GroundPixels of a flow of height x width pixels (BadInput where none lies in the grid's interior)."""
    import warnings

    from crowdflow.mpm.transfer import stencil

    interior_mask(grid.ny, grid.nx, cut=cut)  # BadInput for a grid without interior
    step = float(fields.attrs.get("pixel_size", 1.0))
    xs, ys = (np.arange(width) + 0.5) * step, (np.arange(height) + 0.5) * step
    centres = np.stack(np.meshgrid(xs, ys), -1)  # [H, W, 2] px
    w = cal.w(centres)
    ground = cal.to_ground(centres)
    lo_x, hi_x = grid.x0 + cut * grid.dx, grid.x0 + (grid.nx - cut) * grid.dx
    lo_y, hi_y = grid.y0 + cut * grid.dx, grid.y0 + (grid.ny - cut) * grid.dx
    with np.errstate(invalid="ignore"):
        inside = ((np.sign(w) == np.sign(np.median(w))) & (ground[..., 0] >= lo_x) & (ground[..., 0] < hi_x)
                  & (ground[..., 1] >= lo_y) & (ground[..., 1] < hi_y))
    if not inside.any():
        raise BadInput("no pixel of the flow sees the interior of the fields' ground grid",
                       "pass the flow.h5 the fields were gridded from")
    flat = np.flatnonzero(inside.ravel())
    pts, at = centres.reshape(-1, 2)[flat], ground.reshape(-1, 2)[flat]
    st = stencil(torch.as_tensor(at), grid)
    rows = torch.arange(len(flat)).repeat_interleave(9)
    with warnings.catch_warnings():  # torch's beta notice for sparse CSR
        warnings.simplefilter("ignore", UserWarning)
        mat = torch.sparse_coo_tensor(torch.stack((rows, st.index.reshape(-1))), st.weight.reshape(-1).double(),
                                      (len(flat), grid.n_cells)).coalesce().to_sparse_csr()
    return GroundPixels(cal=cal, interior=inside, flat=flat, centres=pts, ground=at, g2p=mat)


GROUND_CHUNK_VALUES = 2_000_000  # pixel values of predicted flow held at once (per component)


def _ground_flow_pkt(gp: GroundPixels, predicted: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """`predicted_ground_flow` laid out [P, trials, T, 2] (the layout the sparse G2P gives)."""
    k, t, ny, nx, _ = predicted.shape
    g = np.ascontiguousarray(np.transpose(np.asarray(predicted, np.float64), (2, 3, 0, 1, 4)))  # [ny, nx, k, T, 2]
    vel = (gp.g2p @ torch.from_numpy(g.reshape(ny * nx, k * t * 2))).numpy().reshape(-1, k, t, 2)  # m s-1
    end = gp.ground[:, None, None, :] + vel * np.asarray(dt, np.float64)[None, None, :, None]
    return gp.cal.to_image(end) - gp.centres[:, None, None, :]


def predicted_ground_flow(gp: GroundPixels, predicted: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """Predicted pixel flow of ground velocities: H^-1(X + V(X) dt) - p, px of the video per frame.

    Args:
        predicted: [trials, T, ny, nx, 2] grid velocities (m s-1, x and y of the ground).
        dt: [T] s per frame of the flow pairs compared.

    Returns:
        [trials, T, P, 2] float64: V(X) is G2P of the grid at each pixel's ground point.
    """
    return np.moveaxis(_ground_flow_pkt(gp, predicted, dt), 0, 2)


def ground_flow_sums(*, gp: GroundPixels, predicted: np.ndarray, truth: np.ndarray, dt: np.ndarray,
                     crowd: np.ndarray | None = None) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Errflow sums per trial and frame (eq. 17) of ground-plane fields on the pixels `gp` counts.

    Args:
        predicted: [trials, T, ny, nx, 2] grid velocities (m s-1).
        truth: [T, P, 2] true flow at gp's pixels (px per frame; NaN: left out); dt: [T] s.
        crowd: [T, P] bool crowd mask at gp's pixels, or None (no crowd pixels).

    Returns:
        ((sums [trials, T], counts [T]) over the pixels, the same over their crowd pixels); the
        same mean of squared components as `compute_frame_sums`.
    """
    k, t = predicted.shape[:2]
    n_px = max(1, len(gp.flat))
    step = max(1, GROUND_CHUNK_VALUES // (n_px * k))
    every = (np.zeros((k, t)), np.zeros(t, np.int64))
    on_crowd = (np.zeros((k, t)), np.zeros(t, np.int64))
    for a in range(0, t, step):
        b = min(t, a + step)
        pf = _ground_flow_pkt(gp, predicted[:, a:b], dt[a:b])  # [P, k, T', 2]
        true = np.transpose(truth[a:b], (1, 0, 2))  # [P, T', 2]
        finite = np.isfinite(true).all(axis=-1)  # [P, T']
        d = pf - np.where(finite[..., None], true, 0.0)[:, None]
        sq = 0.5 * (d * d).sum(axis=-1) * finite[:, None]  # [P, k, T'] mean of squared components
        every[0][:, a:b] = sq.sum(axis=0)
        every[1][a:b] = finite.sum(axis=0)
        if crowd is not None:
            on = finite & crowd[a:b].T
            on_crowd[0][:, a:b] = np.einsum("pkt,pt->kt", sq, on.astype(np.float64))
            on_crowd[1][a:b] = on.sum(axis=0)
    return every, on_crowd


def predicted_flow(lattice: PixelLattice, predicted: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """G2P of predicted grid velocities to pixel flow (px per frame).

    Args:
        predicted: [trials, T, ny, nx, 2] grid velocities (field units per s).
        dt: [T] s per frame of the flow pairs compared.

    Returns:
        [trials, T, H, W, 2] flow in px per frame.
    """
    g = np.moveaxis(predicted, -1, -3).astype(np.float32)  # [trials, T, 2, ny, nx]
    px = lattice.transfer.g2p(g) * (lattice.to_px_per_s * np.asarray(dt, np.float32))[None, :, None, None, None]
    if lattice.y_sign < 0:  # the grid's y runs up the image
        px[..., 1, :, :] *= -1.0
    return np.moveaxis(px, -3, -1)


def compute_flow_sums(*, lattice: PixelLattice, predicted: np.ndarray, truth_flow: np.ndarray, dt: np.ndarray,
                      crowd: np.ndarray | None = None) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
    """Errflow squared-error sums per trial and frame (eq. 17): interior pixels, and crowd pixels.

    Args:
        predicted: [trials, T, ny, nx, 2] grid velocities; truth_flow: [T, H, W, 2] px per frame.
        dt: [T] s per frame; crowd: [T, H, W] bool crowd mask of the flow, or None (no crowd pixels).

    Returns:
        ((sums, counts) over interior pixels, (sums, counts) over interior crowd pixels).
    """
    pf = predicted_flow(lattice, predicted, dt)
    every = compute_frame_sums(predicted=pf, truth=truth_flow, region=lattice.interior)
    if crowd is None:
        return every, (np.zeros_like(every[0]), np.zeros_like(every[1]))
    return every, compute_frame_sums(predicted=pf, truth=truth_flow, region=lattice.interior & crowd)


def summarise_trials(errors: np.ndarray) -> dict[str, float]:
    """[trials] errors of one horizon -> {'mean': ..., 'best': ...} (NaN-aware)."""
    e = np.asarray(errors, dtype=float)
    if not np.isfinite(e).any():
        return {"mean": float("nan"), "best": float("nan")}
    return {"mean": float(np.nanmean(e)), "best": float(np.nanmin(e))}


# --- Errflow from grid-side statistics of the true flow (exact, no per-pixel work per prediction) ----
#
# G2P is linear and separable: pixel (r, c) of a grid field P is g_rc = sum_ij wy[i, r] P_ij wx[j, c]
# (`LatticeTransfer.g2p`). Over a region R of pixels, with a = px-per-s x dt of the frame,
#   sum_R 0.5 |a g - F|^2 = 0.5 (a^2 sum_c P_c^T M_R P_c - 2 a sum_c <P_c, b_R,c> + sum_R |F|^2),
# b_R,c = G^T (R F_c) (P2G of the masked true flow) and M_R the banded Gram matrix of the weights on
# R: node (i, j) meets only nodes within 2 cells on each axis (quadratic B-splines), so M_R is 5 x 5
# diagonals of [ny, nx], M_R[dy, dx, i, j] = sum_R wy[i, r] wy[i+dy, r] wx[j, c] wx[j+dx, c].
# The per-pixel work (b, M, |F|^2) is done once per true frame and shared by every prediction.

GRAM_OFFSETS = 5  # offsets -2..2 along each axis


def _shifted_products(w: np.ndarray) -> np.ndarray:
    """[n, P] weights -> [5 n, P]: row (d, i) is w[i] * w[i + d - 2] (0 where i + d - 2 is off the grid)."""
    n = w.shape[0]
    out = np.zeros((GRAM_OFFSETS, n, w.shape[1]), dtype=np.float64)
    for d in range(GRAM_OFFSETS):
        s = d - 2
        lo, hi = max(0, -s), min(n, n - s)
        out[d, lo:hi] = w[lo:hi] * w[lo + s:hi + s]
    return out.reshape(GRAM_OFFSETS * n, w.shape[1])


@dataclass(frozen=True)
class FlowStats:
    """Grid-side statistics of true flow frames over one region each (see the comment above).

    Attributes:
        gram: [F, 5, 5, ny, nx] M_R; proj: [F, 2, ny, nx] b_R (px per frame, summed with weights);
        energy: [F] sum_R |F|^2 (px per frame)^2; count: [F] pixels in R.
    """

    gram: np.ndarray
    proj: np.ndarray
    energy: np.ndarray
    count: np.ndarray


def flow_stats(lattice: PixelLattice, truth_flow: np.ndarray, region: np.ndarray) -> FlowStats:
    """FlowStats of frames [F, H, W, 2] of true flow (NaN: left out) over region [F, H, W] or [H, W]."""
    return flow_stats_over(lattice, truth_flow, [region])[0]


def flow_stats_over(lattice: PixelLattice, truth_flow: np.ndarray, regions: list[np.ndarray]) -> list[FlowStats]:
    """FlowStats of frames [F, H, W, 2] of true flow (NaN: left out) over each region ([F, H, W] or [H, W]).

    The per-pixel work is shared by the regions and cropped to the pixels any of them holds. The
    sandwiches run in float32 (sums of at most H W weight products: relative error ~1e-6, far below
    what Errflow's expansion cancels); energies are summed in float64. A region that is the same in
    every frame of a flow finite everywhere (the interior) has one Gram, broadcast over the frames.
    """
    f = truth_flow.shape[0]
    rows, cols = _bounding_box(regions)
    comps = np.ascontiguousarray(np.moveaxis(truth_flow[:, rows, cols], -1, 1), dtype=np.float32)  # [F, 2, h, w]
    if lattice.y_sign < 0:  # the true flow's y component in the grid's frame (y up the image)
        comps[:, 1] *= -1.0
    everywhere = bool(np.isfinite(comps).all())
    if everywhere:
        finite = np.ones((f, *comps.shape[2:]), dtype=bool)
    else:
        finite = np.isfinite(comps[:, 0]) & np.isfinite(comps[:, 1])  # [F, h, w]
        comps = np.where(finite[:, None], comps, np.float32(0.0))
    wy = lattice.transfer.wy[:, rows].astype(np.float32)
    wx = lattice.transfer.wx[:, cols].astype(np.float32)
    ny, nx = wy.shape[0], wx.shape[0]
    left, right = _shifted_products(wy).astype(np.float32), _shifted_products(wx).astype(np.float32)
    from crowdflow.mpm.transfer import _sandwich

    out = []
    for region in regions:
        part = np.asarray(region)[..., rows, cols]
        if part.ndim == 2 and everywhere:  # one region in every frame
            keep = np.broadcast_to(part, finite.shape)
            gram = _gram_layout(_sandwich(left, part[None].astype(np.float32), right), 1, ny, nx)
            gram = np.broadcast_to(gram, (f, *gram.shape[1:]))
        else:
            keep = part & finite
            gram = _gram_layout(_sandwich(left, keep.astype(np.float32), right), f, ny, nx)
        masked = comps * keep.astype(np.float32)[:, None]  # [F, 2, h, w]
        proj = _sandwich(wy, masked, wx).astype(np.float64)  # [F, 2, ny, nx]
        energy = np.einsum("fchw,fchw->f", masked, masked, dtype=np.float64)
        out.append(FlowStats(gram=gram, proj=proj, energy=energy,
                             count=keep.reshape(f, -1).sum(axis=1).astype(np.float64)))
    return out


def _bounding_box(regions: list[np.ndarray]) -> tuple[slice, slice]:
    """Row and column slices of the pixels that any frame of any region [.., H, W] holds (one pixel
    where none does, so every shape stays valid)."""
    anywhere = np.zeros(np.asarray(regions[0]).shape[-2:], dtype=bool)
    for r in regions:
        r = np.asarray(r)
        anywhere |= r.reshape(-1, *r.shape[-2:]).any(axis=0)
    ys, xs = np.flatnonzero(anywhere.any(axis=1)), np.flatnonzero(anywhere.any(axis=0))
    if len(ys) == 0:
        return slice(0, 1), slice(0, 1)
    return slice(int(ys[0]), int(ys[-1]) + 1), slice(int(xs[0]), int(xs[-1]) + 1)


def _gram_layout(products: np.ndarray, f: int, ny: int, nx: int) -> np.ndarray:
    """[F, 5 ny, 5 nx] summed weight products -> the [F, 5, 5, ny, nx] Gram M_R (contiguous)."""
    g = products.reshape(f, GRAM_OFFSETS, ny, GRAM_OFFSETS, nx).transpose(0, 1, 3, 2, 4)
    return np.ascontiguousarray(g)


def shifted_pairs(p: np.ndarray) -> np.ndarray:
    """[..., 2, ny, nx] grid fields -> [..., 5, 5, ny, nx]: sum_c P_c[i, j] P_c[i + dy - 2, j + dx - 2]
    (0 off the grid), what `_gram_form` contracts with a region's Gram (the same for every region)."""
    ny, nx = p.shape[-2:]
    pad = np.pad(p, [(0, 0)] * (p.ndim - 2) + [(2, 2), (2, 2)])
    out = np.empty((*p.shape[:-3], GRAM_OFFSETS, GRAM_OFFSETS, ny, nx), dtype=np.result_type(p, np.float64))
    u, v = p[..., 0, :, :], p[..., 1, :, :]
    for dy in range(GRAM_OFFSETS):
        for dx in range(GRAM_OFFSETS):
            o = out[..., dy, dx, :, :]
            np.multiply(u, pad[..., 0, dy:dy + ny, dx:dx + nx], out=o)
            o += v * pad[..., 1, dy:dy + ny, dx:dx + nx]
    return out


def _gram_form(p: np.ndarray, gram: np.ndarray, pairs: np.ndarray | None = None) -> np.ndarray:
    """sum_c P_c^T M P_c: p [..., 2, ny, nx], gram [..., 5, 5, ny, nx] (broadcast) -> [...]; pairs: its
    `shifted_pairs` where computed already."""
    pairs = shifted_pairs(p) if pairs is None else pairs
    flat = pairs.reshape(*pairs.shape[:-4], -1)
    return np.einsum("...f,...f->...", flat, np.ascontiguousarray(gram).reshape(*gram.shape[:-4], -1))


def predicted_pairs(predicted: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(p [trials, T, 2, ny, nx] float64, its `shifted_pairs`) of predicted [trials, T, ny, nx, 2]:
    the part of `flow_sums_from_stats` that does not depend on the region."""
    p = np.moveaxis(np.asarray(predicted, dtype=np.float64), -1, -3)
    return p, shifted_pairs(p)


def flow_sums_from_stats(*, lattice: PixelLattice, predicted: np.ndarray, stats: FlowStats,
                         dt: np.ndarray, pairs: tuple[np.ndarray, np.ndarray] | None = None
                         ) -> tuple[np.ndarray, np.ndarray]:
    """Errflow sums per trial and frame (eq. 17) from FlowStats: as `compute_flow_sums`, exactly.

    Args:
        predicted: [trials, T, ny, nx, 2] grid velocities (field units per s).
        stats: FlowStats of the T true frames; dt: [T] s per frame.
        pairs: (`predicted_pairs` of the same prediction), to score it over several regions once.

    Returns:
        sums [trials, T] ((px per frame)^2 summed over the region's pixels), counts [T].
    """
    p, pp = predicted_pairs(predicted) if pairs is None else pairs
    a = lattice.to_px_per_s * np.asarray(dt, dtype=np.float64)  # [T]
    quad = _gram_form(p, stats.gram[None], pp)  # [trials, T]
    cross = np.einsum("ktcyx,tcyx->kt", p, stats.proj)
    sums = 0.5 * (a * a * quad - 2.0 * a * cross + stats.energy[None])
    return np.maximum(sums, 0.0), stats.count.astype(np.int64)
