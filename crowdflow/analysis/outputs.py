"""What `analyze` writes and shows: fields or predictions opened, maps rendered, peaks printed.

The stage itself is crowdflow.stages.analyze.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import xarray as xr

from crowdflow.analysis.quantities import space_units
from crowdflow.analysis.render import (MapRenderer, MapStyle, Mp4Writer, frame_title, robust_limits, video_frames,
                                       video_size, write_png)
from crowdflow.analysis.summary import Peak, compute_peaks, peaks_table
from crowdflow.errors import BadInput
from crowdflow.io import cf
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields
from crowdflow.io.framerate import frame_rate
from crowdflow.ui import console, progress

ANALYSIS_FILE = "analysis.nc"
VIDEO_FILE = "analysis.mp4"


def open_any_fields(path: Path) -> xr.Dataset:
    """A fields.nc or prediction.nc (which may carry a `trial` dimension), validated."""
    ds = open_fields(path, require=())
    missing = [v for v in (N.VAR_U, N.VAR_V) if v not in ds.data_vars]
    if missing:
        raise BadInput(f"{path} has no variable(s) {', '.join(missing)}",
                       "pass a fields.nc from `crowdflow grid` or a prediction.nc from `crowdflow predict`")
    dims = set(ds[N.VAR_U].dims)
    if not {N.DIM_TIME, N.DIM_Y, N.DIM_X} <= dims or not dims <= {N.DIM_TIME, N.DIM_Y, N.DIM_X, N.DIM_TRIAL}:
        raise BadInput(f"{path}: variable u has dims {ds[N.VAR_U].dims}, expected (time, y, x)",
                       "pass a fields.nc from `crowdflow grid`")
    from crowdflow.io.fields import check_values

    check_values(ds, path, (N.VAR_U, N.VAR_V))
    return ds


def _style(da: xr.DataArray, su: str) -> MapStyle:
    signed = bool(da.attrs.get(N.ATTR_SIGNED, 0))
    thr = da.attrs.get(N.ATTR_THRESHOLD)
    thr = None if thr is None else float(thr)
    vmin, vmax = robust_limits(da.values, signed=signed, threshold=thr)
    units = cf.display_units(str(da.attrs.get("units", "")), su, kind=cf.kind_of(str(da.name)))
    return MapStyle(label=f"{da.name} ({units})", signed=signed, vmin=vmin, vmax=vmax, threshold=thr,
                    threshold_label=units)


def render_maps(analysis: xr.Dataset, *, out_dir: Path, png: bool, video: bool, over: Path | None,
                name: str) -> list[str]:
    """PNG per time step and/or one MP4 of the variable `name`; returns the PNG file names."""
    da = analysis[name]
    grid = grid_of(analysis)
    renderer = MapRenderer(grid=grid, style=_style(da, space_units(analysis)),
                           space_units=space_units(analysis))
    frames = analysis[N.COORD_FRAME].values if N.COORD_FRAME in analysis.coords else np.arange(da.shape[0])
    if over is None and (len(np.unique(frames)) < len(frames) or (frames < 0).any()):
        frames = np.arange(da.shape[0])  # predictions carry no frame index: number the maps by step
    times = analysis[N.DIM_TIME].values
    if over is not None and ((frames < 0).any() or (np.diff(frames) < 0).any()):
        raise BadInput("--over needs fields whose time steps are video frames (a prediction's are not)",
                       "draw predictions without --over, or analyse the observed fields.nc over the video")
    background = video_frames(over, frames) if over is not None else None
    extent = None
    if over is not None:
        w, h = video_size(over)
        per_px = 1.0 if space_units(analysis) == "px" else 1.0 / float(analysis.attrs.get(N.ATTR_PX_PER_M, 1.0))
        extent = (0.0, w * per_px, h * per_px, 0.0)  # the video's pixels in the fields' space units
    written: list[str] = []
    fps = frame_rate(analysis)
    writer = Mp4Writer(out_dir / VIDEO_FILE, fps) if video else None
    try:
        with progress("frames") as bar:
            task = bar.add_task(f"maps of {name}", total=da.shape[0])
            for t in range(da.shape[0]):
                bg = next(background) if background is not None else None
                rgb = renderer.frame(da.values[t], title=frame_title(name, float(times[t]), int(frames[t])),
                                     background=bg, background_extent=extent)
                if png:
                    fname = f"{name}_{int(frames[t]):05d}.png"
                    write_png(out_dir / fname, rgb)
                    written.append(fname)
                if writer is not None:
                    writer.write(rgb)
                bar.advance(task)
    finally:
        if writer is not None:
            writer.close()
    return written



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
