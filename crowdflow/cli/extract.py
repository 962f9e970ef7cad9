"""`crowdflow extract VIDEO`: dense optical flow of a video into flow.h5."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, Output
from crowdflow.ui import say

ORDER = 10


def extract(
    video: Annotated[Path, typer.Argument(help="Video file (mp4, avi, ...).", show_default=False)],
    output: Output = None,
    method: Annotated[str, typer.Option(help="Flow method: farneback or dis (farneback measured best on "
                                             "dense crowds).")] = "farneback",
    preset: Annotated[str, typer.Option(help="DIS preset: ultrafast, fast or medium.")] = "medium",
    finest_scale: Annotated[Optional[int], typer.Option(
        help="DIS finest pyramid level (0 = full resolution; default: the preset's).", show_default=False)] = None,
    stride: Annotated[int, typer.Option(help="Flow between frames t and t+K, stored per frame (2 measured "
                                             "best: slow crowds move a fraction of a pixel per frame).")] = 2,
    scale: Annotated[float, typer.Option(help="Resize frames by this factor before flow (0, 1].")] = 1.0,
    start: Annotated[str, typer.Option(help="Where in the video to begin: 10s, 500ms, 2min or seconds.")] = "0",
    duration: Annotated[Optional[str], typer.Option(help="How much of the video to use, e.g. 10s "
                                                         "(default: to the end).", show_default=False)] = None,
    every: Annotated[int, typer.Option(help="Keep every N-th frame pair.")] = 1,
    mask: Annotated[str, typer.Option(help="Crowd mask stored beside the flow: auto (the mode of sampled "
                                           "frames as the background where the floor shows, motion where it never "
                                           "does), median, motion or none.")] = "auto",
    mask_threshold: Annotated[float, typer.Option(help="Grey-level difference from the background "
                                                       "that marks crowd.")] = 18.0,
    codec: Annotated[str, typer.Option(help="How flow.h5 is compressed: blosc-lz4 (fast; h5py needs "
                                            "`import hdf5plugin`), blosc-zstd, lz4, gzip (portable) or none.")
                     ] = "blosc-lz4",
    segment: Annotated[str, typer.Option(help="Video per segment, e.g. 60s: a killed run resumes after its "
                                              "last finished segment.")] = "60s",
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Compute dense optical flow per frame pair (px/frame) and write flow.h5."""
    from crowdflow.cache import default_store
    from crowdflow.stages import extract as stage
    from crowdflow.stages import run

    params = stage.Params(method=method, preset=preset, finest_scale=finest_scale, stride=stride, scale=scale,
                          start=start, duration=duration, every=every, mask=mask, mask_threshold=mask_threshold,
                          codec=codec, segment=segment)
    run(stage.SPEC, {"video": video}, params, store=default_store(cache_dir), force=force, out=output, report=say)

def register(app: typer.Typer) -> None:
    app.command()(extract)
