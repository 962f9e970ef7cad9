"""`crowdflow grid [FLOW]`: P2G of optical flow into Eulerian velocity fields (fields.nc)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, Output, parse_floats
from crowdflow.ui import say

ORDER = 20


def parse_roi(text: str | None) -> tuple[float, float, float, float] | None:
    """`X0,Y0,X1,Y1` in px -> a tuple; a malformed ROI is a BadInput."""
    if text is None:
        return None
    return parse_floats(text, 4, option="--roi", meaning="X0,Y0,X1,Y1 in px", example="0,0,640,480")  # type: ignore


def grid(
    flow: Annotated[Optional[Path], typer.Argument(
        help="flow.h5 (default: the latest extract artifact in the cache).", show_default=False)] = None,
    output: Output = None,
    dx: Annotated[float, typer.Option(help="Cell size in px.")] = 20.0,
    roi: Annotated[Optional[str], typer.Option(help="Region X0,Y0,X1,Y1 in px (default: whole frame).",
                                               show_default=False)] = None,
    mask: Annotated[str, typer.Option(help="Crowd mask: background (estimated by extract), none (every "
                                           "pixel, the paper's way) or a PNG file (white = crowd).")] = "background",
    allow_missing: Annotated[bool, typer.Option(help="Grid frames with NaN flow as missing frames.")] = False,
    segment: Annotated[str, typer.Option(help="Video per segment, e.g. 60s: memory holds one segment, a killed "
                                              "run resumes after the last finished one.")] = "60s",
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Grid per-pixel flow into velocity fields u, v (px/s), mass and occupancy on (time, y, x)."""
    from crowdflow.cache import default_store
    from crowdflow.stages import grid as stage
    from crowdflow.stages import run

    png = None
    mode = mask
    if mask not in ("none", "background"):
        png, mode = Path(mask), "png"
    params = stage.Params(dx=dx, roi=parse_roi(roi), mask=mode, allow_missing=allow_missing,
                          segment=segment)
    run(stage.SPEC, {"flow": flow, "mask_png": png}, params, store=default_store(cache_dir), force=force,
        out=output, report=say)

def register(app: typer.Typer) -> None:
    app.command()(grid)
