"""`crowdflow grid [FLOW]`: P2G of optical flow into Eulerian velocity fields (fields.nc)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, Output, parse_floats
from crowdflow.errors import BadInput
from crowdflow.ui import say

ORDER = 20


def parse_roi(text: str | None) -> tuple[float, float, float, float] | None:
    """`X0,Y0,X1,Y1` (px, or m once calibrated) -> a tuple; a malformed ROI is a BadInput."""
    if text is None:
        return None
    return parse_floats(text, 4, option="--roi", meaning="X0,Y0,X1,Y1 (px, or m once calibrated)",  # type: ignore
                        example="0,0,640,480")


def grid(
    flow: Annotated[Optional[Path], typer.Argument(
        help="flow.h5 (default: the latest extract artifact in the cache).", show_default=False)] = None,
    output: Output = None,
    dx: Annotated[Optional[float], typer.Option(help="Cell size in px (in m once calibrated). \\[default: 20 px, "
                                                  "0.5 m]", show_default=False)] = None,
    roi: Annotated[Optional[str], typer.Option(help="Region X0,Y0,X1,Y1 in px, in m once calibrated (default: "
                                                    "the whole frame or its ground); its cells hold what they hold "
                                                    "in the whole frame's grid.", show_default=False)] = None,
    calibration: Annotated[Optional[Path], typer.Option(
        help="Grid on the ground in metres: a CSV of 4+ image-to-ground points (header u_px,v_px,x_m,y_m), "
             "a JSON with image_to_ground (9 numbers) or px_per_m, or a video's *.world_to_px.json.",
        show_default=False)] = None,
    px_per_m: Annotated[Optional[float], typer.Option("--px-per-m", help="Grid a top-down camera in metres at "
                                                      "this scale (px per m): x right, y up from the frame's "
                                                      "bottom-left corner.", show_default=False)] = None,
    scene: Annotated[Optional[Path], typer.Option(help="Scene in metres (WKT lines): bounds the ground region, "
                                                       "walls on the maps.", show_default=False)] = None,
    mask: Annotated[str, typer.Option(help="Crowd mask: background (estimated by extract), none (every "
                                           "pixel, the paper's way) or a PNG file (white = crowd).")] = "background",
    allow_missing: Annotated[bool, typer.Option(help="Grid frames with NaN flow as missing frames.")] = False,
    segment: Annotated[str, typer.Option(help="Video per segment, e.g. 60s: memory holds one segment, a killed "
                                              "run resumes after the last finished one.")] = "60s",
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Grid per-pixel flow into velocity fields u, v (px/s, or m/s on the ground once calibrated), mass and
    occupancy on (time, y, x)."""
    from crowdflow.cache import default_store
    from crowdflow.stages import grid as stage
    from crowdflow.stages import run

    png = None
    mode = mask
    if not mask.strip():  # Path('') is '.': "mask image . is a folder"
        raise BadInput("--mask '' is empty", "pass --mask background, --mask none or the path of a mask PNG")
    if mask not in ("none", "background"):
        png, mode = Path(mask), "png"
    metric = calibration is not None or px_per_m is not None
    params = stage.Params(dx=dx if dx is not None else (0.5 if metric else 20.0), roi=parse_roi(roi), mask=mode,
                          allow_missing=allow_missing, px_per_m=px_per_m, segment=segment)
    run(stage.SPEC, {"flow": flow, "mask_png": png, "calibration": calibration, "scene": scene}, params, store=default_store(cache_dir), force=force,
        out=output, report=say)

def register(app: typer.Typer) -> None:
    app.command()(grid)
