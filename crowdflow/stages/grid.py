"""`grid`: flow.h5 in, `fields.nc` out (P2G of the crowd's per-pixel flow; crowdflow.flow.gridding).

Gridded in segments (crowdflow.flow.grid_segments): memory is one segment's fields whatever the
video's length, and a killed run resumes from the key's work folder. The segment length is not
in the key: the fields are the same.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

from crowdflow.cache.stage import FileInput, Stage, StageContext
from crowdflow.errors import BadInput
from crowdflow.flow.extract import FLOW_FILE
from crowdflow.flow.grid_segments import grid_in_segments
from crowdflow.flow.gridding import FIELDS_FILE, GridParams, grid_flow, plan_grid
from crowdflow.io.flowfile import open_flow
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path, label_of

Params = GridParams


def _compute(ctx: StageContext) -> dict:
    params = dict(ctx.params)
    if params.get("roi") is not None:
        params["roi"] = tuple(params["roi"])
    return grid_in_segments(as_path(ctx.inputs["flow"], FLOW_FILE), ctx.output(FIELDS_FILE), GridParams(**params),
                            png_mask=ctx.inputs.get("mask_png"), work_dir=ctx.work_dir, report=ctx.report,
                            grid_fn=grid_flow)


def _prepare(inputs: dict[str, Any], params: GridParams) -> Prepared:
    png = inputs.get("mask_png")
    if png is not None:
        if not Path(png).is_file():
            raise BadInput(f"mask image not found: {png}", "check the path")
        params = replace(params, mask="png")
    elif params.mask == "png":
        raise BadInput("mask = png needs the mask image", "pass the PNG (white = crowd) as the mask")
    flow = inputs["flow"]
    with open_flow(as_path(flow, FLOW_FILE)) as ff:  # validate before hashing
        plan_grid(ff, params)
    cache_inputs = {"flow": as_input(flow)}
    if png is not None:
        cache_inputs["mask_png"] = FileInput(Path(png))
    return Prepared(inputs=cache_inputs, params=asdict(params), label=label_of(flow))


SPEC = StageSpec(stage=Stage(name="grid", version=1, fn=_compute, outputs=(FIELDS_FILE,), ignore=("segment",)),
                 params=GridParams,
                 slots=(Slot("flow", upstream=("extract",),
                             hint="run `crowdflow extract VIDEO` first, or pass FLOW"),
                        Slot("mask_png", required=False)),
                 prepare=_prepare)
