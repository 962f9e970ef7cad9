"""`grid`: flow.h5 in, `fields.nc` out (P2G of the crowd's per-pixel flow; crowdflow.flow.gridding).

Calibration is part of `grid`, not a stage of its own: it is a handful of numbers fitted in
milliseconds from a file the user writes by hand, and what it changes is where the pixels are
deposited. Given as an input file (a points CSV or a calibration JSON, crowdflow.io.calibration),
its content is in grid's cache key like the flow's; a top-down scale is the parameter `px_per_m`.
An optional scene (WKT lines in metres) bounds the ground region and gives the maps their walls.

Gridded in segments (crowdflow.flow.grid_segments): memory is one segment's fields whatever the
video's length, and a killed run resumes from the key's work folder. The segment length is not
in the key: the fields are the same. On a cluster the segments are tasks of their own (`segments`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from crowdflow.cache.stage import FileInput, Segmented, Stage, StageContext
from crowdflow.errors import BadInput, require_file
from crowdflow.flow.extract import FLOW_FILE
from crowdflow.flow.grid_segments import grid_in_segments, grid_one, join_grid, open_grid, planned_segment
from crowdflow.flow.gridding import (FIELDS_FILE, MASK_MODES, GridParams, check_mask_has_crowd, frame_height_px,
                                     frame_width_px, grid_flow, plan_grid, world_to_px_of)
from crowdflow.io.calibration import Calibration, calibration_from
from crowdflow.io.flowfile import open_flow
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path, label_of

Params = GridParams


@dataclass(frozen=True)
class _Setup:
    """What a grid run reads besides the flow: the parameters, the gridding function, the mask image
    and the cells of a frame (for the disk-space check)."""

    flow: Path
    params: GridParams
    grid_fn: Callable
    png_mask: Path | None
    cells: int
    note: str | None = None  # a status line on the grid's extent, where it is not the region asked for


def _setup(ctx: StageContext) -> _Setup:
    params = dict(ctx.params)
    if params.get("roi") is not None:
        params["roi"] = tuple(params["roi"])
    scene = Path(ctx.inputs["scene"]).read_text() if "scene" in ctx.inputs else None
    gp = GridParams(**params)
    bounds = None
    if scene is not None:
        from crowdflow.io.geometry import parse_lines

        bounds = parse_lines(scene, source="the scene").bounds()
    flow = as_path(ctx.inputs["flow"], FLOW_FILE)
    with open_flow(flow) as ff:  # the grid's cells, for the disk-space check
        cal = calibration_from(ctx.inputs.get("calibration"), gp.px_per_m, height_px=frame_height_px(ff),
                               width_px=frame_width_px(ff), camera=world_to_px_of(ff))
        grid = plan_grid(ff, gp, calibration=cal, scene_bounds=bounds)[0]
        note = None if cal is not None else extent_note(grid, gp)
    return _Setup(flow=flow, params=gp, grid_fn=functools.partial(grid_flow, calibration=cal, scene_wkt=scene),
                  png_mask=ctx.inputs.get("mask_png"), cells=grid.n_cells, note=note)


def extent_note(grid, p: GridParams) -> str | None:
    """A status line where the pixel grid reaches past the --roi asked for: the region is no whole number of --dx
    cells, so its last row and column of cells hold only the region's edge (the frame's own edge needs no line)."""
    if p.roi is None:
        return None
    x0, y0, x1, y1 = p.roi
    gx1, gy1 = grid.x0 + grid.nx * grid.dx, grid.y0 + grid.ny * grid.dx
    if gx1 <= x1 + 1e-6 * grid.dx and gy1 <= y1 + 1e-6 * grid.dx:
        return None
    return (f"{'grid':<9}[yellow]--roi {x1 - x0:g} x {y1 - y0:g} px is no whole number of {grid.dx:g} px cells: "
            f"the grid spans {grid.x0:g}..{gx1:g} x {grid.y0:g}..{gy1:g} px[/]")


def _compute(ctx: StageContext) -> dict:
    s = _setup(ctx)
    meta = grid_in_segments(s.flow, ctx.output(FIELDS_FILE), s.params, png_mask=s.png_mask, work_dir=ctx.work_dir,
                            report=ctx.report, grid_fn=s.grid_fn, cells=s.cells)
    if s.note and ctx.report is not None:  # after the work, so that a refused input stays one line
        ctx.report(s.note)
    return meta


def _open(ctx: StageContext) -> int:
    s = _setup(ctx)
    return open_grid(s.flow, ctx.out_dir, s.params, ctx.work_dir, cells=s.cells)


def _adopt(ctx: StageContext) -> dict:
    s = _setup(ctx)
    seconds = planned_segment(ctx.work_dir, s.flow, s.params)
    return {} if seconds is None else {"segment": seconds}


def _segment(ctx: StageContext, i: int, last: bool) -> dict:
    s = _setup(ctx)
    return grid_one(s.flow, s.params, ctx.work_dir, i, png_mask=s.png_mask, grid_fn=s.grid_fn)


def _join(ctx: StageContext, records: list) -> dict:
    meta = join_grid(ctx.work_dir, ctx.output(FIELDS_FILE), records, report=ctx.report)
    note = _setup(ctx).note
    if note and ctx.report is not None:  # the lines a run on one machine gives (`_compute`)
        ctx.report(note)
    return meta


MAX_DX_M = 5.0  # a cell size of metres above this was meant in px


def _calibration(inputs: dict[str, Any], params: GridParams, *, height_px: float, width_px: float | None = None,
                 camera=None) -> tuple[Calibration | None, tuple | None]:
    """The calibration and the scene's bounds a grid run uses, validated (None, None: pixels); height_px, width_px:
    the video's frame size (a top-down scale's ground origin is its bottom-left corner; points lie in the frame);
    camera: the flow's own world_to_px, whose ground a scale uses."""
    scene = inputs.get("scene")
    cal = calibration_from(inputs.get("calibration"), params.px_per_m, height_px=height_px, width_px=width_px,
                           camera=camera)
    bounds = None
    if scene is not None:
        if cal is None:
            raise BadInput("a scene in metres needs a calibration to grid on the ground",
                           "give --calibration POINTS.csv or --px-per-m as well")
        require_file(scene, "scene file", "give a WKT file of the scene in metres")
        from crowdflow.io.geometry import read_lines

        bounds = read_lines(Path(scene)).bounds()
    if cal is not None and params.dx > MAX_DX_M:
        raise BadInput(f"--dx {params.dx:g} m makes cells wider than {MAX_DX_M:g} m: once the video is calibrated, "
                       "--dx is in metres, not pixels", "give a cell size in metres, e.g. --dx 0.5")
    return cal, bounds


def _mask_image(png: str | Path) -> Path:
    """The mask image `--mask` names; a bare word that is no file is a mistyped mask mode, said as such."""
    p = Path(png)
    if not p.exists() and not p.suffix and len(p.parts) == 1:
        modes = ", ".join(m for m in MASK_MODES if m != "png")
        raise BadInput(f"unknown mask '{png}'", f"choose one of {modes}, or give a PNG image (white = crowd)")
    return require_file(p, "mask image", "check the path")


def _prepare(inputs: dict[str, Any], params: GridParams) -> Prepared:
    png = inputs.get("mask_png")
    if png is not None:
        _mask_image(png)
        params = replace(params, mask="png")
    elif params.mask == "png":
        raise BadInput("mask = png needs the mask image", "pass the PNG (white = crowd) as the mask")
    flow = inputs["flow"]
    with open_flow(as_path(flow, FLOW_FILE)) as ff:  # validate before hashing
        camera = world_to_px_of(ff)  # the camera the fields will carry: a singular one is refused here
        cal, bounds = _calibration(inputs, params, height_px=frame_height_px(ff), width_px=frame_width_px(ff),
                                   camera=camera)
        _, lat = plan_grid(ff, params, calibration=cal, scene_bounds=bounds)
        check_mask_has_crowd(ff, params, lat, png_mask=Path(png) if png is not None else None)
    cache_inputs = {"flow": as_input(flow)}
    if png is not None:
        cache_inputs["mask_png"] = FileInput(Path(png))
    for name in ("calibration", "scene"):
        if inputs.get(name) is not None:
            cache_inputs[name] = FileInput(Path(inputs[name]))
    label = label_of(flow) if cal is None else f"{label_of(flow)}, on the ground: {cal.describe()}"
    return Prepared(inputs=cache_inputs, params=asdict(params), label=label)


# version 4: the fields' fps is the rate of their time axis (the video's over `extract --every`)
# version 5: --px-per-m on a flow that carries its camera (world_to_px) grids on the camera's ground
# version 6: a pixel grid's mass in video px^2 whatever extract --scale (it counted the flow's pixels); the fields
#            keep their video's content hash (source_sha), and a metre grid's mass says m2
SPEC = StageSpec(stage=Stage(name="grid", version=7, fn=_compute, outputs=(FIELDS_FILE,), ignore=("segment",),
                             segments=Segmented(open=_open, segment=_segment, join=_join, adopt=_adopt)),
                 params=GridParams,
                 slots=(Slot("flow", upstream=("extract",),
                             hint="run `crowdflow extract VIDEO` first, or pass FLOW"),
                        Slot("mask_png", required=False), Slot("calibration", required=False),
                        Slot("scene", required=False)),
                 prepare=_prepare)
