"""`extract`: a video in, `flow.h5` out (dense optical flow per frame pair; crowdflow.flow.extract).

The world-to-pixel transform a rendered video carries beside it (`video.world_to_px.json`) is
an input too, so its numbers reach flow.h5's attributes and the cache key. The codec is in the
key (a portable gzip file is not a Blosc one); the segment length is not (the flow is the same,
segment by segment), and the finished segments of a killed run wait in the key's work folder.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from crowdflow.cache.stage import FileInput, Stage, StageContext
from crowdflow.flow.extract import FLOW_FILE, ExtractParams, compute_flow
from crowdflow.flow.video import probe
from crowdflow.io.geometry import read_transform, transform_path
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_path

Params = ExtractParams
VIDEO_FILE = "video.mp4"  # what synth renders


def _compute(ctx: StageContext) -> dict:
    t = read_transform(ctx.inputs["world_to_px"]) if "world_to_px" in ctx.inputs else None
    summary = compute_flow(ctx.inputs["video"], ctx.output(FLOW_FILE), ExtractParams(**ctx.params),
                           source_sha=ctx.keys["video"], world_to_px=t, work_dir=ctx.work_dir, report=ctx.report)
    if ctx.report is not None:
        ctx.report(f"{'extract':<9}mask      {summary['mask']}")
    return summary


def _prepare(inputs: dict[str, Any], params: ExtractParams) -> Prepared:
    video = as_path(inputs["video"], VIDEO_FILE)
    probe(video)  # fail fast, before hashing, on a missing or unreadable file
    cache_inputs = {"video": FileInput(video)}
    if transform_path(video).is_file():
        read_transform(transform_path(video))  # a broken file fails here, before hashing
        cache_inputs["world_to_px"] = FileInput(transform_path(video))
    return Prepared(inputs=cache_inputs, params=asdict(params), label=video.name)


SPEC = StageSpec(stage=Stage(name="extract", version=2, fn=_compute, outputs=(FLOW_FILE,), ignore=("segment",)),
                 params=ExtractParams,
                 slots=(Slot("video", upstream=("synth",), hint="pass the video: crowdflow extract VIDEO"),),
                 prepare=_prepare)
