"""One summary figure of an analysis: the peak map and the time series of the peak and of the share of
cells above the danger threshold, with the series beside it as CSV.

The series use every time step of the analysis (the per-frame maps may be thinned). The peak map is,
per cell, the largest value over the run (for signed quantities the value of largest magnitude, sign
kept). The share above the threshold is the fraction of the grid's cells above it per time step, so
its mean over the run equals the "above danger level" share of the peaks table. The map is drawn on
the extent it is given (space units), so a grid in metres draws in metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import Normalize
from matplotlib.figure import Figure

from crowdflow.analysis.render import DIVERGING, OUTLINE, SEQUENTIAL, MapStyle, image_origin
from crowdflow.errors import BadInput

FIGURE_FILE = "summary.png"
SERIES_FILE = "summary.csv"


@dataclass(frozen=True, kw_only=True)
class PeakSeries:
    """Per time step of one analysed variable.

    Attributes:
        time: [T] s; frame: [T] frame index (the step index where there is none).
        peak: [T] maximum over the grid's cells (the variable's units); NaN where a step has no value.
        low: [T] minimum over the cells, for signed quantities (None otherwise).
        threshold: the danger level (None without one); share_above: [T] fraction of the grid's
            cells with a value (out of view: none) above it (None without one; NaN where none has one).
    """

    time: np.ndarray
    frame: np.ndarray
    peak: np.ndarray
    low: np.ndarray | None = None
    threshold: float | None = None
    share_above: np.ndarray | None = None


def peak_series(values: np.ndarray, *, time: np.ndarray, frame: np.ndarray, signed: bool,
                threshold: float | None) -> PeakSeries:
    """The series of a [T, ny, nx] variable (NaN cells ignored; an all-NaN step gives NaN)."""
    flat = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    peak = np.fmax.reduce(flat, axis=1)  # fmax skips NaN and warns about nothing
    low = np.fmin.reduce(flat, axis=1) if signed else None
    share = None
    if threshold is not None:
        seen = np.isfinite(flat).sum(axis=1)  # of the cells with a value: out of view is no area at all
        above = (np.nan_to_num(flat, nan=-np.inf) > threshold).sum(axis=1)
        share = np.where(seen > 0, above / np.maximum(seen, 1), np.nan)
    return PeakSeries(time=np.asarray(time, dtype=np.float64), frame=np.asarray(frame, dtype=np.int64), peak=peak,
                      low=low, threshold=threshold, share_above=share)


def peak_map(values: np.ndarray, *, signed: bool) -> np.ndarray:
    """[ny, nx] per cell the largest value over time (signed: the value of largest magnitude); NaN where
    a cell never has a value."""
    arr = np.asarray(values, dtype=np.float64)
    finite = np.isfinite(arr)
    key = np.where(finite, np.abs(arr) if signed else arr, -np.inf)
    idx = key.argmax(axis=0)[None]
    out = np.take_along_axis(arr, idx, axis=0)[0]
    return np.where(finite.any(axis=0), out, np.nan)


def write_series_csv(path: Path, s: PeakSeries, *, name: str, units: str) -> None:
    """CSV: time, frame, peak (and low, share_above where present), one row per time step."""
    cols, header, fmt = [s.time, s.frame, s.peak], ["time_s", "frame", f"{name}_max_{units}"], ["%.6g", "%d", "%.8g"]
    if s.low is not None:
        cols.append(s.low)
        header.append(f"{name}_min_{units}")
        fmt.append("%.8g")
    if s.share_above is not None:
        cols.append(s.share_above)
        header.append(f"share_above_{s.threshold:g}")
        fmt.append("%.8g")
    table = np.column_stack([np.asarray(c, dtype=np.float64) for c in cols])
    np.savetxt(path, table, delimiter=",", header=",".join(header), comments="", fmt=fmt)


def read_series_csv(path: Path) -> dict[str, np.ndarray]:
    """The columns of a series CSV by header name."""
    data = np.genfromtxt(path, delimiter=",", names=True, ndmin=1)
    return {n: np.asarray(data[n]) for n in data.dtype.names}


def draw_summary(peak: np.ndarray, s: PeakSeries, *, style: MapStyle, extent: tuple[float, float, float, float],
                 space_units: str, title: str, width_px: int = 1280, y_up: bool = False) -> Figure:
    """The figure: the peak map (left; `extent` = (x_left, x_right, y_bottom, y_top) in space units,
    row 0 of `peak` at the top, or at the bottom where y_up: `render.map_extent`) and the peak and
    share-above series over time (right)."""
    w_in = width_px / 100
    fig = Figure(figsize=(w_in, w_in * 0.42), dpi=100)
    FigureCanvasAgg(fig)
    grid = fig.add_gridspec(2, 2, width_ratios=(1.15, 1.0))
    ax_map = fig.add_subplot(grid[:, 0])
    image = ax_map.imshow(np.ma.masked_invalid(peak), cmap=DIVERGING if style.signed else SEQUENTIAL,
                          norm=Normalize(style.vmin, style.vmax), extent=extent, interpolation="nearest",
                          origin=image_origin(y_up))
    fig.colorbar(image, ax=ax_map, fraction=0.04, pad=0.02).set_label(f"peak {style.label}")
    if s.threshold is not None and np.nanmax(peak, initial=-np.inf) > s.threshold:
        ny, nx = peak.shape
        xs = extent[0] + (np.arange(nx) + 0.5) * (extent[1] - extent[0]) / nx
        ys = min(extent[2], extent[3]) + (np.arange(ny) + 0.5) * abs(extent[2] - extent[3]) / ny  # row i: y0 + (i + 0.5) dy
        ax_map.contour(xs, ys, np.nan_to_num(peak, nan=-np.inf), levels=[s.threshold], colors=OUTLINE, linewidths=1.5)
    ax_map.set_xlabel(f"x ({space_units})")
    ax_map.set_ylabel(f"y ({space_units}, {'up' if y_up else 'down'})")
    ax_map.set_title("peak over the run" + (f" (outlined: > {s.threshold:g})" if s.threshold is not None else ""),
                     fontsize=10)
    ax_peak = fig.add_subplot(grid[0, 1])
    ax_peak.plot(s.time, s.peak, color="#b2182b", lw=1.4, label="max")
    if s.low is not None:
        ax_peak.plot(s.time, s.low, color="#2166ac", lw=1.4, label="min")
        ax_peak.axhline(0.0, color="#999999", lw=0.8)
        ax_peak.legend(loc="best", fontsize=8)
    if s.threshold is not None:
        ax_peak.axhline(s.threshold, color=OUTLINE, lw=1.2, ls="--")
    ax_peak.set_ylabel(style.label)
    ax_peak.grid(alpha=0.3)
    ax_share = fig.add_subplot(grid[1, 1], sharex=ax_peak)
    if s.share_above is not None:
        ax_share.plot(s.time, 100 * s.share_above, color="#e08214", lw=1.4)
        ax_share.set_ylabel(f"% cells > {s.threshold:g}")
        ax_share.set_ylim(bottom=0.0)
    else:
        ax_share.text(0.5, 0.5, "no danger threshold for this quantity", ha="center", va="center",
                      transform=ax_share.transAxes, color="#666666")
        ax_share.set_yticks([])
    ax_share.set_xlabel("time (s)")
    ax_share.grid(alpha=0.3)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    return fig


def save_figure(fig: Figure, path: Path) -> None:
    try:
        fig.savefig(path, dpi=fig.dpi)
    except OSError as exc:
        raise BadInput(f"cannot write {path} ({exc})", "check that the folder is writable") from None
