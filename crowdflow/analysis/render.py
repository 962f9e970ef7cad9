"""Colour maps of analysed quantities per time step: PNG frames and an MP4, optionally over the video.

Signed quantities (curl, divergence) use a diverging colour map centred on zero with symmetric
limits; the others a sequential one from zero. The limits are fixed over the whole run (a high
percentile of the data, so one outlier does not wash the maps out), so colours compare across
frames. A colour bar carries the quantity and its unit; cells above a danger threshold are
outlined. One matplotlib figure is drawn per run and updated per frame (no pyplot state).

Orientation: the grid's y grows down the image (pixels), unless the fields are on the ground through
a homography whose ground frame is mirrored against the image's (`y_is_up`: a floor plan's x right,
y up, seen by a camera, as `grid --px-per-m` puts it); such maps are drawn with y up (origin lower),
so the map is the floor plan and not its mirror image.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from crowdflow.errors import BadInput
from crowdflow.io.grid import GridSpec

DIVERGING = "RdBu_r"
SEQUENTIAL = "magma"
OUTLINE = "#00e5ff"
WALL = "#202020"
RECTIFIED_PX_PER_CELL = 8  # resolution of a video frame rectified onto the ground grid


def y_is_up(attrs: dict) -> bool:
    """Whether maps of fields with these attributes draw y up: on the ground (m) through an
    `image_to_ground` homography that turns the image's x right, y down frame over (det of its
    Jacobian < 0 at the frame's centre, where `frame_width` / `frame_height` say, else at the
    image origin): the ground's y then points up the camera's view, as on a floor plan."""
    from crowdflow.io.fields import ground_mirrors_image

    return ground_mirrors_image(attrs)


def map_extent(grid: GridSpec, *, y_up: bool = False) -> tuple[float, float, float, float]:
    """(x_left, x_right, y_bottom, y_top) of the grid as drawn (imshow with origin `lower` where y_up)."""
    x1, y1 = grid.x0 + grid.nx * grid.dx, grid.y0 + grid.ny * grid.dx
    return (grid.x0, x1, grid.y0, y1) if y_up else (grid.x0, x1, y1, grid.y0)


def image_origin(y_up: bool) -> str:
    """imshow's origin for a grid's row 0 (y0): at the bottom where y is up, else at the top."""
    return "lower" if y_up else "upper"


@dataclass(frozen=True, kw_only=True)
class MapStyle:
    """How one quantity is drawn.

    Attributes:
        label: colour-bar label with unit, e.g. "divergence (s-1)".
        signed: diverging colour map centred on zero.
        vmin, vmax: colour limits.
        threshold: outline cells above this value (None: no outline).
        threshold_label: legend text for the outline.
    """

    label: str
    signed: bool
    vmin: float
    vmax: float
    threshold: float | None = None
    threshold_label: str = ""


def robust_limits(values: np.ndarray, *, signed: bool, percentile: float = 99.5,
                  threshold: float | None = None) -> tuple[float, float]:
    """Colour limits of a whole run: symmetric around 0 for signed data, from 0 otherwise."""
    finite = np.asarray(values)[np.isfinite(values)]
    top = float(np.percentile(np.abs(finite), percentile)) if finite.size else 0.0
    if threshold is not None and not signed:
        top = max(top, 1.25 * threshold)  # the danger level is always on the colour bar
    top = top if top > 0 else 1.0
    return (-top, top) if signed else (0.0, top)


class MapRenderer:
    """Draws [ny, nx] maps of one quantity on a fixed figure; `frame(...)` returns an RGB image.

    Args:
        grid: the grid of the maps (space units).
        style: colour map, limits, outline.
        space_units: axis unit.
        width_px: figure width in pixels.
        alpha: opacity of the map over a background.
        extent: (x_left, x_right, y_bottom, y_top) of the map in space units (default: the grid's).
        title: a title as long as the frames' (lays out room for its lines).
    """

    def __init__(self, *, grid: GridSpec, style: MapStyle, space_units: str, width_px: int = 960,
                 alpha: float = 0.6, extent: tuple[float, float, float, float] | None = None,
                 title: str = "quantity  t = 0.00 s  frame 0", y_up: bool = False) -> None:
        self.grid, self.style, self.alpha, self.y_up = grid, style, alpha, y_up
        aspect = grid.ny / grid.nx
        w_in = width_px / 100
        self.fig = Figure(figsize=(w_in, max(2.0, w_in * aspect * 0.82 + 0.6)), dpi=100)
        FigureCanvasAgg(self.fig)
        self.ax = self.fig.add_subplot(1, 1, 1)
        self.extent = extent or map_extent(grid, y_up=y_up)
        norm = Normalize(vmin=style.vmin, vmax=style.vmax)
        self.image = self.ax.imshow(np.zeros(grid.shape), cmap=DIVERGING if style.signed else SEQUENTIAL,
                                    norm=norm, extent=self.extent, interpolation="nearest", zorder=1,
                                    origin=image_origin(y_up))
        self.background = None
        cbar = self.fig.colorbar(self.image, ax=self.ax, fraction=0.04, pad=0.02)
        cbar.set_label(style.label)
        self.ax.set_xlabel(f"x ({space_units})")
        self.ax.set_ylabel(f"y ({space_units}, {'up' if y_up else 'down'})")
        self.title = self.ax.set_title(title, fontsize=10)
        if style.threshold is not None:
            self.ax.text(1.0, 1.01, f"outlined: > {style.threshold:g} {style.threshold_label}".rstrip(),
                         transform=self.ax.transAxes, ha="right", va="bottom", fontsize=9, color="#007c8a")
        self.contours = None
        self.fig.tight_layout()

    def walls(self, walkable) -> None:
        """Outline a walkable area (a shapely polygon or multipolygon in the grid's units) as walls."""
        polys = getattr(walkable, "geoms", [walkable])
        for poly in polys:
            for ring in (poly.exterior, *poly.interiors):
                xs, ys = ring.xy
                self.ax.plot(xs, ys, color=WALL, linewidth=1.5, zorder=3)
        self.ax.set_xlim(self.extent[0], self.extent[1])
        self.ax.set_ylim(self.extent[2], self.extent[3])

    def frame(self, values: np.ndarray, *, title: str, background: np.ndarray | None = None,
              background_extent: tuple[float, float, float, float] | None = None) -> np.ndarray:
        """Draw one map and return the figure as an RGB uint8 image [H, W, 3]."""
        shown = np.ma.masked_invalid(values)
        self.image.set_data(shown)
        if background is not None:
            if self.background is None:
                # a rectified frame's row 0 is y0 as the grid's; a video frame's own extent is pixels, y down
                self.background = self.ax.imshow(background, extent=background_extent or self.extent, zorder=0,
                                                 origin="upper" if background_extent else image_origin(self.y_up))
                self.ax.set_xlim(self.extent[0], self.extent[1])
                self.ax.set_ylim(self.extent[2], self.extent[3])
            else:
                self.background.set_data(background)
            self.image.set_alpha(self.alpha)
        if self.contours is not None:
            self.contours.remove()
            self.contours = None
        thr = self.style.threshold
        if thr is not None and np.nanmax(values, initial=-np.inf) > thr:
            xs, ys = self.grid.x_centres(), self.grid.y_centres()
            self.contours = self.ax.contour(xs, ys, np.nan_to_num(values, nan=-np.inf), levels=[thr],
                                            colors=OUTLINE, linewidths=1.5, zorder=2)
        self.title.set_text(title)
        canvas = self.fig.canvas
        canvas.draw()
        return np.asarray(canvas.buffer_rgba())[..., :3].copy()


def _seek_before(cap: cv2.VideoCapture, path: Path, first: int) -> int:
    """The frame index the next `cap.read()` gives: `first` where a seek by frame number can be trusted
    (`crowdflow.flow.video.seek_index`: a constant frame rate the timestamps confirm) and lands there, else 0."""
    from crowdflow.flow.video import probe, seek_index

    if first <= 0:
        return 0
    try:
        index = seek_index(probe(Path(path)))
    except BadInput:
        return 0
    def lands(k: int) -> bool:  # a seek to frame k lands on k, by its position and by its timestamp
        return cap.set(cv2.CAP_PROP_POS_FRAMES, k) and int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) == k

    if index is not None and first < index.n_frames and lands(first) and cap.grab() \
            and index.fits(first, cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0) and lands(first):
        return first
    cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
    return 0


def video_frames(path: Path, frames: np.ndarray) -> Iterator[np.ndarray]:
    """The RGB frames of a video at the given (non-decreasing) frame indices: decoded in order from the
    first one's keyframe where the video can be seeked by frame number (a segment of maps late in a long
    video), else from the start."""
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise BadInput(f"cannot open the video {path}", "pass a readable video file to --over")
    try:
        pos, img = (_seek_before(cap, path, int(frames[0])) - 1 if len(frames) else -1), None
        for want in frames:
            while pos < want:
                ok, img = cap.read()
                if not ok:
                    raise BadInput(f"the video {path} ends before frame {want}",
                                   "pass the video the fields were extracted from to --over")
                pos += 1
            yield cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    finally:
        cap.release()


def rectified(frames: Iterator[np.ndarray], image_to_ground: np.ndarray, grid: GridSpec,
              px_per_cell: int = RECTIFIED_PX_PER_CELL) -> Iterator[np.ndarray]:
    """Video frames warped onto the ground grid's extent (cv2.warpPerspective through image_to_ground)."""
    k = px_per_cell / grid.dx
    to_out = np.array([[k, 0.0, -grid.x0 * k], [0.0, k, -grid.y0 * k], [0.0, 0.0, 1.0]])
    m = to_out @ np.asarray(image_to_ground, dtype=np.float64).reshape(3, 3)
    size = (grid.nx * px_per_cell, grid.ny * px_per_cell)
    for img in frames:
        yield cv2.warpPerspective(img, m, size, flags=cv2.INTER_LINEAR)


def video_size(path: Path) -> tuple[int, int]:
    """(width, height) in pixels of a video."""
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise BadInput(f"cannot open the video {path}", "pass a readable video file to --over")
        return int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    finally:
        cap.release()


class Mp4Writer:
    """MP4 through OpenCV's VideoWriter (mp4v), frames of any size padded to even dimensions."""

    def __init__(self, path: Path, fps: float) -> None:
        self.path, self.fps, self.writer, self.size = Path(path), float(fps), None, None

    def write(self, rgb: np.ndarray) -> None:
        h, w = rgb.shape[:2]
        if self.writer is None:
            self.size = (w + w % 2, h + h % 2)
            self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"),
                                          max(self.fps, 1.0), self.size)
            if not self.writer.isOpened():
                raise BadInput(f"OpenCV cannot write the video {self.path}", "check that the folder is writable")
        bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
        if (w, h) != self.size:
            bgr = cv2.copyMakeBorder(bgr, 0, self.size[1] - h, 0, self.size[0] - w, cv2.BORDER_REPLICATE)
        self.writer.write(bgr)

    def close(self) -> None:
        if self.writer is not None:
            self.writer.release()

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def write_png(path: Path, rgb: np.ndarray) -> None:
    """One PNG (OpenCV, lossless)."""
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise BadInput(f"cannot write {path}", "check that the folder is writable")


def frame_title(name: str, time_s: float, frame: int, scene: str = "") -> str:
    """`name   t = ... s   frame ...`, under a line naming the scene where given."""
    line = f"{name}   t = {time_s:.2f} s   frame {frame}"
    return f"{scene}\n{line}" if scene else line

