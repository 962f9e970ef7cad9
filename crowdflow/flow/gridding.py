"""The `grid` stage: `flow.h5` in, `fields.nc` out (P2G of every crowd pixel's flow).

Every pixel is a particle of unit mass at its centre carrying its flow as velocity (px s-1 =
flow / dt). P2G with quadratic B-splines (the engine's kernels, `crowdflow.mpm.transfer`),
factored per axis because pixels form a lattice: mass = Wy M Wx^T, momentum = Wy (M v) Wx^T, and
velocity = momentum / mass where a cell has mass. With a crowd mask, M is 1 on crowd pixels
and 0 on floor (so the still floor does not dilute the crowd's velocity) and `occupancy` is the
B-spline-weighted fraction of crowd pixels per cell; without a mask (the paper's way) M = 1.

With a calibration (a scale or a ground-plane homography, crowdflow.io.calibration) the grid is on
the ground in metres: `dx` and `roi` are in m, each pixel and its displacement are mapped to the
ground first (crowdflow.flow.calibration), and the fields are in m and m s-1 with the matrix kept
in the attribute `image_to_ground`.
"""

from __future__ import annotations

import contextlib
import functools
import math
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from crowdflow.errors import BadInput
from crowdflow.flow.calibration import SUPPORT_CELLS, GroundTransfer, ground_grid, pixel_centres
from crowdflow.flow.mask import body_of, crowd_of
from crowdflow.io import names as N
from crowdflow.io.calibration import Calibration, calibration_from
from crowdflow.io.fields import grid_of, make_fields, write_fields
from crowdflow.io.flowfile import FlowFile, open_flow
from crowdflow.io.geometry import WorldToPixel
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import LatticeTransfer
from crowdflow.ui import progress

FIELDS_FILE = "fields.nc"
MASK_MODES = ("none", "background", "png")
MIN_MASS_FRACTION = 1e-3  # of a full cell's pixel count: below it a cell is empty
BATCH = 16  # frames per matrix product


@dataclass(frozen=True, kw_only=True)
class GridParams:
    """Parameters of `grid`.

    Attributes:
        dx: cell size in px of the original video (> 0).
        roi: (x0, y0, x1, y1) region to grid in px, None = the whole frame.
        mask: `none` (every pixel), `background` (the mask extract stored), `png` (a fixed region).
        allow_missing: grid frames with NaN flow as missing (NaN fields) instead of failing.
        px_per_m: a top-down camera's scale: grid on the ground in metres (dx, roi in m). A
            homography comes as the stage's `calibration` file instead.
        segment: seconds of video per segment (crowdflow.flow.grid_segments); does not change the
            result, bounds the memory (one segment's fields at a time) and what a killed run redoes.
    """

    dx: float = 20.0
    roi: tuple[float, float, float, float] | None = None
    mask: str = "background"
    allow_missing: bool = False
    px_per_m: float | None = None
    segment: float = 60.0

    def __post_init__(self) -> None:
        from crowdflow.durations import parse_duration

        object.__setattr__(self, "segment", parse_duration(self.segment, what="--segment"))
        if self.px_per_m is not None and not (math.isfinite(self.px_per_m) and self.px_per_m > 0):
            raise BadInput(f"--px-per-m {self.px_per_m:g} must be a positive number", "give pixels per metre, e.g. 40")
        if not (math.isfinite(self.dx) and self.dx > 0):
            raise BadInput(f"--dx {self.dx:g} must be a positive cell size (px; m with --calibration or --px-per-m)",
                           "give e.g. --dx 16 (px) or --dx 0.5 (m on the ground)")
        if self.mask not in MASK_MODES:
            raise BadInput(f"unknown mask '{self.mask}'", "use none, background or a PNG file")
        if self.roi is not None:
            x0, y0, x1, y1 = self.roi
            if not (x1 > x0 and y1 > y0):
                raise BadInput(f"--roi {x0:g},{y0:g},{x1:g},{y1:g} is empty", "give X0,Y0,X1,Y1 with X1 > X0, Y1 > Y0")


@dataclass(frozen=True)
class Lattice:
    """The pixels gridded: rows r0:r1, columns c0:c1 of the flow frame, each pixel_size px wide."""

    r0: int
    r1: int
    c0: int
    c1: int
    pixel_size: float


def segment_frames(flow: FlowFile, p: GridParams) -> int:
    """Frames of flow per grid segment: p.segment seconds at the flow's frame rate, rounded up to
    whole batches, so batches fall alike with and without segments (the same products, the same bits)."""
    return BATCH * max(1, math.ceil(p.segment * flow.fps / BATCH))


FIELDS_RATIO = 1.0  # zlib level 1 on float32 fields: assumed to save nothing (a moving crowd's velocities hardly compress)


def field_variables(mask: str) -> int:
    """The float32 variables per cell and frame of a fields.nc: u, v, mass, and occupancy where a mask is used,
    the bodies' share where it is extract's."""
    return 3 + (mask != "none") + (mask == "background")


def fields_bytes(frames: int, cells: int, *, mask: str) -> float:
    """Bytes on disk of a fields.nc: its variables (`field_variables`) and its time and frame coordinates (8
    bytes each per frame)."""
    return frames * (field_variables(mask) * 4.0 * cells / FIELDS_RATIO + 16.0)


BATCH_WORK = 8  # [BATCH, cells] and [BATCH, pixels] float32 arrays a batch holds beside the fields (measured)


def grid_memory_bytes(cells: float, frames: int, *, pixels: int, mask: str, segmented: bool) -> float:
    """Peak memory of gridding `frames` frames (one segment's) of `cells` cells from `pixels` pixels a frame, beyond
    the process's own.

    The fields' arrays and one more that the netCDF write copies, a batch's working arrays on the cells and on the
    pixels, and where the run is segmented the join's copy of a segment. Measured on a 73-pair 280 x 280 px flow at
    6e4-1.3e6 cells (pixels and metres, whole and in 32-frame segments): the peak RSS above the process's came to
    0.55-0.85 of this, which carries 30 % more for the allocator's swings (the previous estimate, four arrays, came
    to 1.7-2.3 of its: a run it let through was killed for memory).
    """
    held = (field_variables(mask) + 1) * frames * (2 if segmented else 1)
    work = BATCH_WORK * min(BATCH, frames)
    return 1.3 * 4.0 * (cells * (held + work) + work * pixels)


def _count(length: float, dx: float) -> float:
    """Cells of dx along a length, as a float (inf where they overflow)."""
    n = length / dx
    return float(math.ceil(n)) if math.isfinite(n) else math.inf


def plan_grid(flow: FlowFile, p: GridParams, *, calibration: Calibration | None = None,
              scene_bounds: tuple[float, float, float, float] | None = None) -> tuple[GridSpec, Lattice]:
    """The grid and the pixel lattice for a flow file and parameters (validates dx and ROI).

    With a calibration the grid is on the ground (m; the ROI, else scene_bounds, else the frame's
    ground footprint) and the lattice is the whole frame."""
    ps = float(flow.attrs.get("pixel_size", 1.0))
    width, height = flow.width * ps, flow.height * ps
    if calibration is not None:
        grid = ground_grid(calibration, dx=p.dx, roi=p.roi, scene_bounds=scene_bounds, frame_width=width,
                           frame_height=height)
        from crowdflow.limits import check_memory

        frames = min(flow.n, segment_frames(flow, p))  # one segment's fields are in memory at a time
        check_memory(f"grid --dx {p.dx:g} m ({grid.n_cells:.3g} cells x {frames} frames)",
                     grid_memory_bytes(grid.n_cells, frames, pixels=flow.height * flow.width, mask=p.mask,
                                       segmented=frames < flow.n),
                     "choose a larger --dx or a smaller --roi")
        return grid, Lattice(r0=0, r1=flow.height, c0=0, c1=flow.width, pixel_size=ps)
    x0, y0, x1, y1 = p.roi if p.roi is not None else (0.0, 0.0, width, height)
    if x0 < 0 or y0 < 0 or x1 > width + 1e-9 or y1 > height + 1e-9:
        raise BadInput(f"--roi {x0:g},{y0:g},{x1:g},{y1:g} reaches beyond the {width:g} x {height:g} px frame",
                       f"give a region inside the frame, e.g. --roi 0,0,{width:g},{height:g} (all of it)")
    from crowdflow.limits import check_memory

    cells = _count(x1 - x0, p.dx) * _count(y1 - y0, p.dx)  # floats: --dx 1e-300 overflowed an int, 1e-310 a float
    if not math.isfinite(cells):
        raise BadInput(f"grid --dx {p.dx:g} makes more cells than can be counted", "choose a larger --dx, e.g. "
                       f"--dx {max(width, height) / 100:.3g} (100 cells across the frame)")
    if p.dx < ps * (1 - 1e-9):  # --dx 0.5 meant in metres on px fields: a grid 1600x too fine, trained on (helper-76)
        raise BadInput(f"grid --dx {p.dx:g} px is smaller than a pixel of the flow ({ps:g} px): its cells hold no "
                       "pixel", f"give --dx in px, at least {ps:g} (20 px is the default), or calibrate (--px-per-m, "
                       "--calibration) to give it in metres")
    frames = min(flow.n, segment_frames(flow, p))  # one segment's fields are in memory at a time
    reach = SUPPORT_CELLS * p.dx  # the pixels beyond a --roi inside the frame that its edge cells hold
    c0, c1 = int(math.floor(max(0.0, x0 - reach) / ps)), int(math.ceil(min(width, x1 + reach) / ps))
    r0, r1 = int(math.floor(max(0.0, y0 - reach) / ps)), int(math.ceil(min(height, y1 + reach) / ps))
    pixels = (min(r1, flow.height) - r0) * (min(c1, flow.width) - c0)
    check_memory(f"grid --dx {p.dx:g} ({cells:.3g} cells x {frames} frames)",
                 grid_memory_bytes(cells, frames, pixels=pixels, mask=p.mask, segmented=frames < flow.n),
                 "choose a larger --dx or a smaller --roi")
    grid = GridSpec.covering(x0=x0, y0=y0, width=x1 - x0, height=y1 - y0, dx=p.dx)
    return grid, Lattice(r0=r0, r1=min(r1, flow.height), c0=c0, c1=min(c1, flow.width), pixel_size=ps)


def lattice_transfer(grid: GridSpec, lat: Lattice) -> LatticeTransfer:
    """The separable P2G/G2P between the lattice's pixel centres and the grid (G2P: each pixel's weights sum to 1,
    the grid's edge nodes taking the weight of nodes beyond it)."""
    ps = lat.pixel_size
    return LatticeTransfer.for_image(grid, height=lat.r1 - lat.r0, width=lat.c1 - lat.c0,
                                     x_first=(lat.c0 + 0.5) * ps, y_first=(lat.r0 + 0.5) * ps, step=ps)


def deposit_transfer(grid: GridSpec, lat: Lattice) -> LatticeTransfer:
    """The P2G of gridding: `lattice_transfer`, except where the lattice reaches beyond the grid (a --roi inside the
    frame: `plan_grid` takes the pixels within a cell's B-spline reach of it). There the weights are those of the grid
    extended by two cells on that side, cut to the grid's own rows and columns: each cell gets what it gets in a grid
    over the whole frame, where the outer pixels were folded into the edge cells (the transfer's boundary) or left
    out. At the frame's edge the grid is not extended, and the fold stays as in the whole frame's grid. For P2G only:
    cut, a pixel's weights no longer sum to 1 (its G2P is `lattice_transfer`'s)."""
    ps, tol = lat.pixel_size, 1e-9 * max(1.0, abs(grid.dx))
    pad = [2 if lat.c0 * ps < grid.x0 - tol else 0, 2 if lat.c1 * ps > grid.x0 + grid.nx * grid.dx + tol else 0,
           2 if lat.r0 * ps < grid.y0 - tol else 0, 2 if lat.r1 * ps > grid.y0 + grid.ny * grid.dx + tol else 0]
    if not any(pad):
        return lattice_transfer(grid, lat)
    wide = grid.widened(*pad)
    tr = lattice_transfer(wide, lat)
    return LatticeTransfer(wy=np.ascontiguousarray(tr.wy[pad[2]:pad[2] + grid.ny]),
                           wx=np.ascontiguousarray(tr.wx[pad[0]:pad[0] + grid.nx]))


def read_png_mask(path: Path, height: int, width: int) -> np.ndarray:
    """A fixed crowd region from a PNG (white = crowd), resized to the flow frame, [H, W] float32."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise BadInput(f"cannot read the mask image {path}", "pass a PNG where white marks the crowd")
    h, w = img.shape
    if abs(h / w - height / width) > 0.02:
        raise BadInput(f"mask {path} is {w} x {h} px, the video {width} x {height}: another aspect ratio",
                       "make the mask the size of the video")
    if h < height or w < width:  # a larger mask (drawn on the video, the flow scaled down) is resized
        raise BadInput(f"mask {path} is {w} x {h} px, smaller than the flow's {width} x {height} px frames",
                       "make the mask the size of the video (or of the flow's frames)")
    if (h, w) != (height, width):
        img = cv2.resize(img, (width, height), interpolation=cv2.INTER_NEAREST)
    return (img > 127).astype(np.float32)


def _share(area: np.ndarray, full: np.ndarray) -> np.ndarray:
    """[..., ny, nx] the share of each cell's seen area (`full`) that `area` covers (0 where nothing is seen)."""
    return np.where(full > 0, area / np.where(full > 0, full, 1.0), 0.0)


def grid_flow(flow_path: Path, out: Path, p: GridParams, *, png_mask: Path | None = None,
              show_progress: bool = True, calibration: Calibration | None = None,
              scene_wkt: str | None = None, frames: range | None = None,
              advance: Callable[[int], None] | None = None) -> dict:
    """Grid a flow.h5 (its pairs `frames`, default all) into fields.nc. Returns a summary.

    advance: called with the frames each batch gridded, in place of this call's own progress bar (a caller's bar
        over many calls: `grid_in_segments`).

    calibration: image-to-ground homography (None: p.px_per_m's top-down scale, else pixels).
    scene_wkt: the scene in metres (WKT lines, crowdflow.io.geometry): its bounds are the default
        ground region, and it is kept in fields.nc for the maps' walls.
    """
    bounds = None
    if scene_wkt is not None:
        from crowdflow.io.geometry import parse_lines

        bounds = parse_lines(scene_wkt, source="the scene").bounds()
    with open_flow(flow_path) as flow:
        if calibration is None:
            calibration = calibration_from(None, p.px_per_m, height_px=frame_height_px(flow),
                                           camera=world_to_px_of(flow))
        grid, lat = plan_grid(flow, p, calibration=calibration, scene_bounds=bounds)
        ground = None
        if calibration is not None:  # the hook: pixels and displacements on the ground, then the same deposit
            centres = pixel_centres(lat.r1 - lat.r0, lat.c1 - lat.c0, r0=lat.r0, c0=lat.c0, pixel_size=lat.pixel_size)
            transfer = ground = GroundTransfer.build(calibration, grid, centres, pixel_size=lat.pixel_size)
        else:
            transfer = deposit_transfer(grid, lat)
        fixed = None
        if p.mask == "png":
            if png_mask is None:
                raise BadInput("--mask png needs the PNG file", "pass --mask PATH.png")
            fixed = read_png_mask(png_mask, flow.height, flow.width)[lat.r0:lat.r1, lat.c0:lat.c1]
        elif p.mask == "background" and not flow.has_mask:
            raise BadInput(f"{Path(flow_path).name} has no crowd mask",
                           "re-run `crowdflow extract` with --mask median, or grid with --mask none")
        frames = range(flow.n) if frames is None else frames
        nt, (ny, nx), f0 = len(frames), grid.shape, frames.start
        u = np.zeros((nt, ny, nx), np.float32)
        v = np.zeros_like(u)
        mass = np.zeros_like(u)
        occ = np.zeros_like(u) if p.mask != "none" else None
        body = np.zeros_like(u) if p.mask == "background" and flow.has_body else None
        if ground is not None:
            full = ground.full()  # [ny, nx] m^2 of ground seen
            min_mass = MIN_MASS_FRACTION * grid.dx**2
        else:
            full = transfer.p2g(np.ones((lat.r1 - lat.r0, lat.c1 - lat.c0), np.float32))  # [ny, nx]
            min_mass = MIN_MASS_FRACTION * (grid.dx / lat.pixel_size) ** 2
        ds_flow = flow.h5[N.H5_FLOW]
        reach = max(grid.nx, grid.ny) * grid.dx  # what the grid spans, or in px the frame where it is larger
        if ground is None:
            reach = max(reach, max(flow.width, flow.height) * lat.pixel_size)
        missing: list[int] = []
        bar = progress("frames") if advance is None else contextlib.nullcontext()
        with bar:
            if advance is None:
                advance = functools.partial(bar.advance, bar.add_task(f"grid {Path(flow_path).name}", total=nt,
                                                                      visible=show_progress))
            for s in range(0, nt, BATCH):
                e = min(nt, s + BATCH)
                f = ds_flow[f0 + s:f0 + e, lat.r0:lat.r1, lat.c0:lat.c1, :]  # float16, px/frame
                if p.mask == "background":
                    coded = flow.h5[N.H5_MASK][f0 + s:f0 + e, lat.r0:lat.r1, lat.c0:lat.c1]
                    w = crowd_of(coded).astype(np.float32)
                    if body is not None:
                        b = body_of(coded).astype(np.float32)
                        body[s:e] = _share(transfer.p2g(b * ground.area if ground is not None else b), full)
                elif fixed is not None:
                    w = np.broadcast_to(fixed, f.shape[:3])
                else:
                    w = np.ones(f.shape[:3], np.float32)
                with np.errstate(invalid="ignore", over="ignore"):  # inf flow: said below as one line, not warned
                    if ground is not None:
                        x = ground.particles(w, f)  # m^2 and m^2 * m per frame
                    else:
                        x = np.empty((3, *f.shape[:3]), np.float32)
                        x[0] = w
                        np.multiply(w, f[..., 0], out=x[1])
                        np.multiply(w, f[..., 1], out=x[2])
                if not np.isfinite(x[1:]).all():  # NaN: a frame that could not be computed; inf: a broken file
                    bad = ~np.isfinite(x[1:]).all(axis=(0, 2, 3))
                    missing.extend((f0 + s + np.flatnonzero(bad)).tolist())
                    if not p.allow_missing:
                        first = int(np.flatnonzero(bad)[0])
                        what = "infinite" if np.isinf(f[first]).any() else "NaN"
                        raise BadInput(f"{Path(flow_path).name} has {what} flow (frame {f0 + s + first})",
                                       f"re-extract, or pass --allow-missing to grid {what} frames as missing")
                    np.nan_to_num(x, copy=False, posinf=0.0, neginf=0.0)
                else:
                    bad = np.zeros(e - s, bool)
                m, mu, mv = transfer.p2g(x)
                inv_dt = (1.0 / flow.dt[f0 + s:f0 + e]).astype(np.float32)[:, None, None]  # P2G is linear: px/s after
                mu *= inv_dt
                mv *= inv_dt
                has = m > min_mass
                safe = np.where(has, m, 1.0)
                u[s:e] = np.where(has, mu / safe, 0.0)
                v[s:e] = np.where(has, mv / safe, 0.0)
                check_reach(u[s:e], v[s:e], 1.0 / inv_dt[:, 0, 0], reach, first=f0 + s, name=Path(flow_path).name,
                            units="px" if ground is None else "m")
                mass[s:e] = m if ground is not None else m * lat.pixel_size ** 2  # video px^2, whatever --scale
                if occ is not None:
                    occ[s:e] = _share(m, full)
                u[s:e][bad] = np.nan
                v[s:e][bad] = np.nan
                mass[s:e][bad] = 0.0
                advance(e - s)
        carried = {}
        if calibration is not None:
            carried.update(ground_attrs(calibration, scene_wkt))
        elif (camera := world_to_px_of(flow)) is not None:  # the video's camera, for the stages after
            carried[N.ATTR_WORLD_TO_PX] = camera.to_attr()
        # which video: analyze --over says where it is given another (synth's true flow names its trajectories)
        if flow.attrs.get(N.H5_ATTR_SOURCE_SHA) and str(flow.attrs.get(N.H5_ATTR_METHOD, "")) != "truth":
            carried[N.ATTR_SOURCE_SHA] = str(flow.attrs[N.H5_ATTR_SOURCE_SHA])
        kept = {k: v for k, v in asdict(p).items() if k != "segment"}
        ds = make_fields(grid=grid, time=flow.time[f0:f0 + nt], frame=flow.frame[f0:f0 + nt], fps=sample_rate(flow),
                         space_units="px" if calibration is None else "m",
                         source=str(flow.attrs.get("source_name", Path(flow_path).name)),
                         params={**kept, "png_mask": str(png_mask) if png_mask else None},
                         mask=p.mask, u=u, v=v, mass=mass, occupancy=occ, **{N.VAR_BODY: body},
                         attrs={"pixel_size": lat.pixel_size, "flow_method": str(flow.attrs.get("method", "")),
                                "frame_width": flow.width * lat.pixel_size,
                                "frame_height": flow.height * lat.pixel_size, **carried})
    write_fields(ds, out)
    return {"frames": nt, "nx": nx, "ny": ny, "missing_frames": missing}


def check_reach(u: np.ndarray, v: np.ndarray, dt: np.ndarray, reach: float, *, first: int, name: str,
                units: str) -> None:
    """BadInput where a cell's velocity ([B, ny, nx], finite) moves it farther in one frame interval (dt [B] s) than
    `reach` (what the grid spans, in its units): no optical flow of the video does that (a broken or hand-made
    flow.h5). Checked on the cells, not on every pixel, so that it costs nothing beside the transfer."""
    moved = np.maximum(np.abs(u), np.abs(v)).max(axis=(1, 2), initial=0.0) * dt
    over = np.flatnonzero(moved > reach)
    if over.size:
        k = int(over[0])
        raise BadInput(f"{name}: frame {first + k} moves a cell {moved[k]:.3g} {units} in one frame, farther than "
                       f"the {reach:g} {units} the frame and grid span: not the optical flow of a video",
                       "re-extract the flow with `crowdflow extract`")


def sample_rate(flow: FlowFile) -> float:
    """Frames per second of the fields: the video's rate over the flow's frame step (`extract --every N` keeps
    every N-th pair), so that the fields' fps attribute is the rate of their time axis. Where the container's rate
    is neither that of the median nor of the smallest time step (a variable-rate video's header gives its average:
    4.2 for 6 fps, then 3), the median step's: fields.nc said fps 4.2 and every stage after grid refused it, with
    a hint to set fps = 6 (helper-76)."""
    from crowdflow.io.framerate import FPS_RTOL

    step = float(np.median(np.diff(flow.frame))) if flow.n > 1 else 1.0
    fps = flow.fps / step if step >= 1 else flow.fps
    t = np.asarray(flow.time, dtype=float)
    steps = np.diff(t)
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if not steps.size or any(abs(fps * s - 1.0) <= FPS_RTOL for s in (float(np.median(steps)), float(steps.min()))):
        return fps
    k = min(10, max(1, (len(t) - 1) // 4))  # steps over k frames: ms or float32 timestamps' rounding averaged out
    spans = (t[k:] - t[:-k]) / k  # (a 120 fps video's 8 / 9 ms steps), the header's rate still the rate
    spans = spans[np.isfinite(spans) & (spans > 0)]
    if spans.size and abs(fps * float(np.median(spans)) - 1.0) <= FPS_RTOL:
        return fps
    return float(f"{1.0 / float(np.median(steps)):.9g}")


def check_mask_has_crowd(flow: FlowFile, p: GridParams, lat: Lattice, *, png_mask: Path | None = None) -> None:
    """BadInput where the crowd mask to grid with marks no crowd pixel (inside the ROI) in any frame:
    its fields would hold no crowd anywhere. The stored mask is read a batch of frames at a time and
    only until a crowd pixel shows (one batch for any mask with a crowd in its first frames)."""
    inside = " inside the --roi" if p.roi is not None else ""
    if p.mask == "png" and png_mask is not None:
        img = read_png_mask(png_mask, flow.height, flow.width)[lat.r0:lat.r1, lat.c0:lat.c1]
        if not img.any():
            raise BadInput(f"mask image {Path(png_mask).name} marks no crowd{inside}: no pixel is brighter than "
                           "127 of 255 (crowd is white, floor black)",
                           "paint the crowd white in the PNG, or grid with --mask none")
    elif p.mask == "background" and flow.has_mask:
        coded = flow.h5[N.H5_MASK]
        for s in range(0, flow.n, BATCH):
            if crowd_of(coded[s:s + BATCH, lat.r0:lat.r1, lat.c0:lat.c1]).any():
                return
        raise BadInput(f"{Path(flow.path).name}: its crowd mask marks no crowd pixel{inside} in any of its "
                       f"{flow.n} frames (an empty video?)",
                       "grid with --mask none, or re-extract with a lower --mask-threshold or --mask motion")


def frame_height_px(flow: FlowFile) -> float:
    """The height (px of the original video) of the frames the flow was extracted from: where a top-down
    scale's ground origin lies (`Calibration.from_scale`)."""
    return flow.height * float(flow.attrs.get("pixel_size", 1.0))


def frame_width_px(flow: FlowFile) -> float:
    """The width (px of the original video) of the frames the flow was extracted from."""
    return flow.width * float(flow.attrs.get("pixel_size", 1.0))


def world_to_px_of(flow: FlowFile) -> WorldToPixel | None:
    """The video's world-to-pixel transform a flow carries (`io.geometry`), checked; None where it has none."""
    if N.H5_ATTR_WORLD_TO_PX not in flow.attrs:
        return None
    return WorldToPixel.from_attr(flow.attrs[N.H5_ATTR_WORLD_TO_PX], where=Path(flow.path).name)


def ground_attrs(cal: Calibration, scene_wkt: str | None) -> dict:
    """fields.nc attributes of a calibrated grid: the matrix, how it was found, the scene's walls."""
    out = {N.ATTR_IMAGE_TO_GROUND: cal.to_attr(), N.ATTR_CALIBRATION: cal.describe()}
    if cal.kind == "scale":
        out[N.ATTR_PX_PER_M] = float(1.0 / cal.matrix[0, 0])
    elif cal.kind == "camera":
        out[N.ATTR_PX_PER_M] = cal.affine_px_per_m
    if scene_wkt is not None:
        out[N.ATTR_GEOMETRY_WKT] = scene_wkt
    return out


def fields_to_flow(u: np.ndarray, v: np.ndarray, grid: GridSpec, *, height: int, width: int, dt: float,
                   pixel_size: float = 1.0) -> np.ndarray:
    """G2P of grid velocities back to per-pixel flow (predict and eval need it).

    Args:
        u, v: [..., ny, nx] velocities (px s-1).
        height, width: the flow frame's size (pixels of the flow lattice).
        dt: seconds per frame.
        pixel_size: px of the original video per flow pixel.

    Returns:
        [..., H, W, 2] flow in px per frame.
    """
    lat = Lattice(r0=0, r1=height, c0=0, c1=width, pixel_size=pixel_size)
    tr = lattice_transfer(grid, lat)
    return np.stack((tr.g2p(u), tr.g2p(v)), axis=-1) * np.float32(dt)


__all__ = ["FIELDS_FILE", "GridParams", "check_mask_has_crowd", "fields_to_flow", "grid_flow", "grid_of", "plan_grid"]
