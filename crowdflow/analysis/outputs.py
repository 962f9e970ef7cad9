"""What `analyze` writes and shows: fields or predictions opened, the summary written, peaks printed.

The stage itself is crowdflow.stages.analyze; its maps are drawn in segments (crowdflow.analysis.segments).
"""

from __future__ import annotations

import textwrap
from dataclasses import replace
from pathlib import Path

import numpy as np
import xarray as xr

from crowdflow.analysis.overview import (FIGURE_FILE, SERIES_FILE, draw_summary, peak_map, peak_series, save_figure,
                                         write_series_csv)
from crowdflow.analysis.quantities import space_units
from crowdflow.analysis.render import MapStyle, map_extent, robust_limits, y_is_up
from crowdflow.analysis.summary import Peak, compute_peaks, peaks_table
from crowdflow.errors import BadInput
from crowdflow.io import cf
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields
from crowdflow.ui import console

ANALYSIS_FILE = "analysis.nc"
VIDEO_FILE = "analysis.mp4"


def open_any_fields(path: Path) -> xr.Dataset:
    """A fields.nc or prediction.nc (which may carry a `trial` dimension), validated."""
    ds = open_fields(path, require=())
    missing = [v for v in (N.VAR_U, N.VAR_V) if v not in ds.data_vars]
    if missing:
        raise BadInput(f"{path} has no variable(s) {', '.join(missing)}",
                       "pass a fields.nc from `crowdflow grid` or a prediction.nc from `crowdflow predict`")
    for v in (N.VAR_U, N.VAR_V):
        dims = ds[v].dims
        if tuple(d for d in dims if d != N.DIM_TRIAL) != (N.DIM_TIME, N.DIM_Y, N.DIM_X):
            raise BadInput(f"{path}: variable {v} has dims {dims}, expected (time, y, x)",
                           "pass a fields.nc from `crowdflow grid` (dims time, y, x) or a prediction.nc")
    from crowdflow.io.fields import check_values

    check_values(ds, path, (N.VAR_U, N.VAR_V))
    return ds


def map_style(da: xr.DataArray, su: str) -> MapStyle:
    """The colour map of a variable: signed or not, its robust range over every time step, its threshold."""
    signed = bool(da.attrs.get(N.ATTR_SIGNED, 0))
    thr = da.attrs.get(N.ATTR_THRESHOLD)
    thr = None if thr is None else float(thr)
    vmin, vmax = robust_limits(da.values, signed=signed, threshold=thr)
    units = cf.display_units(str(da.attrs.get("units", "")), su, kind=cf.kind_of(str(da.name)))
    sense = da.attrs.get(N.ATTR_POSITIVE)  # the curl: which turn a positive value is on the map as drawn
    label = f"{da.name} ({units}; > 0 {sense})" if sense else f"{da.name} ({units})"
    return MapStyle(label=label, signed=signed, vmin=vmin, vmax=vmax, threshold=thr,
                    threshold_label=units)


def scene_line(analysis: xr.Dataset, width: int = 110) -> str:
    """What the maps are of: the file's title (a simulated scene as edited), else its source; wrapped."""
    text = str(analysis.attrs.get(N.ATTR_TITLE) or analysis.attrs.get(N.ATTR_SOURCE) or "")
    return "\n".join(textwrap.wrap(text, width)) if text else ""


def map_frames(analysis: xr.Dataset, n: int, *, over: Path | None = None) -> np.ndarray:
    """[n] the frame index of each time step (the step index for a prediction, which has none)."""
    frames = analysis[N.COORD_FRAME].values if N.COORD_FRAME in analysis.coords else np.arange(n)
    if over is None and (len(np.unique(frames)) < len(frames) or (frames < 0).any()):
        frames = np.arange(n)  # predictions carry no frame index: number the maps by step
    return frames


def check_every(every: int) -> int:
    """BadInput unless `every` (render every Nth time step) is a whole number >= 1."""
    if isinstance(every, bool) or not isinstance(every, (int, np.integer)) or every < 1:
        raise BadInput(f"--every {every!r} must be a whole number >= 1", "e.g. --every 5 draws every 5th frame")
    return int(every)


def write_summary(analysis: xr.Dataset, *, out_dir: Path, name: str) -> tuple[str, str]:
    """The summary figure of the variable `name` (peak map, peak and share above the danger level over
    time, every time step) and its series as CSV; returns their file names."""
    da = analysis[name]
    style = map_style(da, space_units(analysis))
    frames = map_frames(analysis, da.shape[0])
    series = peak_series(da.values, time=analysis[N.DIM_TIME].values, frame=frames, signed=style.signed,
                         threshold=style.threshold)
    units = cf.display_units(str(da.attrs.get("units", "")), space_units(analysis), kind=cf.kind_of(name))
    write_series_csv(out_dir / SERIES_FILE, series, name=name, units=units.replace(" ", "_"))
    grid = grid_of(analysis)
    y_up = y_is_up(analysis.attrs)
    extent = map_extent(grid, y_up=y_up)
    title = scene_line(analysis)
    peak = peak_map(da.values, signed=style.signed)
    vmin, vmax = robust_limits(peak, signed=style.signed, threshold=style.threshold)  # the peaks' own range
    fig = draw_summary(peak, series, style=replace(style, vmin=vmin, vmax=vmax), extent=extent,
                       space_units=space_units(analysis), title=f"{title}\n{name}" if title else name, y_up=y_up)
    save_figure(fig, out_dir / FIGURE_FILE)
    return FIGURE_FILE, SERIES_FILE


PNG_RATIO = 4.0  # raw RGB bytes per PNG byte of a map (measured 4.5 for noise on 160 x 120 cells, 13 on 40 x 30)
MP4_RATIO = 8.0  # and per MP4 (mp4v) byte, per frame (measured 9.7 and 20)


def map_pixels(grid) -> int:
    """Pixels of one rendered map (MapRenderer's figure: 960 px wide, its height from the grid's aspect)."""
    w_in = 9.6
    return int(960 * 100 * max(2.0, w_in * grid.ny / grid.nx * 0.82 + 0.6))


def output_bytes(fields: xr.Dataset, quantity: str, *, png: bool, video: bool, every: int = 1) -> float:
    """Bytes `analyze` will write for these fields: analysis.nc (float32 per cell and frame of each
    variable the quantity makes: two for pressure, which keeps its density), the PNG maps and the MP4
    (every `every`-th step, at the measured PNG_RATIO / MP4_RATIO) and the summary (small, left out)."""
    grid = grid_of(fields)
    frames = fields.sizes[N.DIM_TIME]
    variables = 2 if quantity == "pressure" else 1
    total = frames * (variables * 4.0 * grid.n_cells + 16.0)
    steps = -(-frames // max(1, every))
    raw = 3.0 * map_pixels(grid)
    if png:
        total += steps * raw / PNG_RATIO
    if video:
        total += steps * raw / MP4_RATIO
    return total


def primary_variable(quantity: str) -> str:
    """The analysis variable a quantity's maps show."""
    return {"divergence": N.VAR_DIVERGENCE, "curl": N.VAR_CURL, "speed": N.VAR_SPEED, "density": N.VAR_DENSITY,
            "pressure": N.VAR_PRESSURE, "stress": N.VAR_STRESS}[quantity]


def print_peaks(analysis_path: Path, *, quantity: str) -> list[Peak]:
    """Print where and when each analysed quantity peaks (and its share above the danger threshold)."""
    analysis = open_fields(analysis_path, require=())
    thresholds = {name: float(da.attrs[N.ATTR_THRESHOLD]) for name, da in analysis.data_vars.items()
                  if N.ATTR_THRESHOLD in da.attrs}
    peaks = compute_peaks(analysis, thresholds=thresholds)
    console.print(peaks_table(peaks, space_units=space_units(analysis), title=f"{quantity}: peaks"))
    return peaks
