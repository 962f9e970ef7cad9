"""The cached `analyze` stage: fields.nc (or prediction.nc) -> analysis.nc (+ PNG maps, MP4).

`analyze(...)` is the one library call behind `crowdflow analyze`: it resolves the input (a file,
or the latest `grid` / `predict` artifact of the cache, named on a status line), runs the
stage through the cache, places the outputs in `-o DIR` and prints where and when the quantity
peaks.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.analysis.quantities import AnalysisOptions, analyze_fields, check_quantity, space_units
from crowdflow.analysis.render import (MapRenderer, MapStyle, Mp4Writer, frame_title, robust_limits, video_frames,
                                       video_size, write_png)
from crowdflow.analysis.summary import Peak, compute_peaks, peaks_table
from crowdflow.cache.stage import Artifact, FileInput, Stage, StageContext, StageResult, run_stage, upstream
from crowdflow.cache.store import MANIFEST, Entry, Store
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields, write_fields
from crowdflow.io.framerate import frame_rate
from crowdflow.ui import console, progress, say

ANALYSIS_FILE = "analysis.nc"
VIDEO_FILE = "analysis.mp4"


def _fields_path(value: Path | Entry) -> Path:
    return value.path / value.manifest["primary"] if isinstance(value, Entry) else Path(value)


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


def _style(da: xr.DataArray) -> MapStyle:
    signed = bool(da.attrs.get(N.ATTR_SIGNED, 0))
    thr = da.attrs.get(N.ATTR_THRESHOLD)
    thr = None if thr is None else float(thr)
    vmin, vmax = robust_limits(da.values, signed=signed, threshold=thr)
    units = str(da.attrs.get("units", ""))
    return MapStyle(label=f"{da.name} ({units})", signed=signed, vmin=vmin, vmax=vmax, threshold=thr,
                    threshold_label=units)


def render_maps(analysis: xr.Dataset, *, out_dir: Path, png: bool, video: bool, over: Path | None,
                name: str) -> list[str]:
    """PNG per time step and/or one MP4 of the variable `name`; returns the PNG file names."""
    da = analysis[name]
    grid = grid_of(analysis)
    renderer = MapRenderer(grid=grid, style=_style(da), space_units=space_units(analysis))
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


def _primary_variable(quantity: str) -> str:
    return {"divergence": N.VAR_DIVERGENCE, "curl": N.VAR_CURL, "speed": N.VAR_SPEED, "density": N.VAR_DENSITY,
            "pressure": N.VAR_PRESSURE, "stress": N.VAR_STRESS}[quantity]


def _analyze_fn(ctx: StageContext) -> dict[str, Any]:
    p = ctx.params
    ds = open_any_fields(_fields_path(ctx.inputs["fields"]))
    opts = AnalysisOptions(**p["options"])
    stress = None
    if p["quantity"] == "stress" and "model" in ctx.inputs:
        from crowdflow.analysis.stress import stress_of_model_rollout
        stress = stress_of_model_rollout(ds, Path(ctx.inputs["model"]))
    analysis = analyze_fields(ds, p["quantity"], opts, stress=stress)
    write_fields(analysis, ctx.output(ANALYSIS_FILE))
    pngs: list[str] = []
    if p["png"] or p["video"]:
        pngs = render_maps(analysis, out_dir=ctx.out_dir, png=p["png"], video=p["video"],
                           over=Path(ctx.inputs["over"]) if "over" in ctx.inputs else None,
                           name=_primary_variable(p["quantity"]))
    return {"png": pngs, "video": VIDEO_FILE if p["video"] else None}


ANALYZE = Stage(name="analyze", version=1, fn=_analyze_fn, outputs=(ANALYSIS_FILE,))


@dataclass(frozen=True)
class AnalyzeResult:
    """What `analyze` produced: the cache entry, the analysis Dataset and its peaks."""

    entry: Entry
    analysis: xr.Dataset
    peaks: list[Peak]

    @property
    def path(self) -> Path:
        return self.entry.output(ANALYSIS_FILE)


def place_outputs(entry: Entry, out_dir: Path) -> None:
    """Copy every output of an entry into out_dir, all or nothing (see crowdflow.cache.stage)."""
    from crowdflow.cache.stage import entry_files
    from crowdflow.cache.stage import place_outputs as place_all

    place_all(entry_files(entry), Path(out_dir))


def run_analyze(fields: Path | Entry, *, quantity: str, store: Store, png: bool = False, video: bool = False,
                over: Path | None = None, model: Path | None = None,
                options: AnalysisOptions = AnalysisOptions(), force: bool = False) -> StageResult:
    """The analyze stage on a fields / prediction file or a `grid` / `predict` cache entry (for pipelines)."""
    check_quantity(quantity)
    if over is not None and not Path(over).is_file():
        raise BadInput(f"video not found: {over}", "pass the source video to --over")
    if model is not None and not Path(model).is_file():
        raise BadInput(f"model not found: {model}", "pass a model.pt written by `crowdflow train`")
    if over is not None and not (png or video):
        video = True  # --over only makes sense drawn: it implies --video
    if isinstance(fields, Entry):
        src: FileInput | Artifact = Artifact(fields)
        label = fields.manifest.get("label", "")
    else:
        src, label = FileInput(Path(fields)), Path(fields).name
    inputs: dict[str, Any] = {"fields": src}
    if over is not None:
        inputs["over"] = FileInput(Path(over))
    if model is not None:
        inputs["model"] = FileInput(Path(model))
    params = {"quantity": quantity, "png": bool(png), "video": bool(video), "options": options.to_params()}
    return run_stage(ANALYZE, inputs=inputs, params=params, store=store, force=force,
                     label=f"{quantity} {label}".strip(), report=say)


def analyze(quantity: str, fields: Path | None, *, store: Store, prediction: bool = False, png: bool = False,
            video: bool = False, over: Path | None = None, model: Path | None = None,
            options: AnalysisOptions = AnalysisOptions(), out_dir: Path | None = None,
            force: bool = False) -> AnalyzeResult:
    """Analyse one quantity of a fields / prediction file (or the cache's latest, named on a line), through
    the cache; print where and when it peaks; copy the outputs to out_dir."""
    check_quantity(quantity)
    if out_dir is not None:
        from crowdflow.cache.stage import check_output_dir

        check_output_dir(out_dir)
    if prediction and fields is not None:
        raise BadInput("--prediction picks the cache's latest prediction, but a file was given too",
                       "pass the prediction.nc itself, or drop the file to use the cache's")
    src: Path | Entry = fields if fields is not None else upstream(
        store, "predict" if prediction else "grid", for_stage="analyze", report=say)
    result = run_analyze(src, quantity=quantity, store=store, png=png, video=video, over=over, model=model,
                         options=options, force=force)
    analysis = open_fields(result.entry.output(ANALYSIS_FILE), require=())
    thresholds = {name: float(da.attrs[N.ATTR_THRESHOLD]) for name, da in analysis.data_vars.items()
                  if N.ATTR_THRESHOLD in da.attrs}
    peaks = compute_peaks(analysis, thresholds=thresholds)
    console.print(peaks_table(peaks, space_units=space_units(analysis), title=f"{quantity}: peaks"))
    if out_dir is not None:
        place_outputs(result.entry, out_dir)
        say(f"{'':<9}-> {out_dir}/")
    return AnalyzeResult(entry=result.entry, analysis=analysis, peaks=peaks)
