"""`extract`: a video in, `flow.h5` out (dense optical flow per frame pair; crowdflow.flow.extract).

The world-to-pixel transform a rendered video carries beside it (`video.world_to_px.json`) is
an input too, so its numbers reach flow.h5's attributes and the cache key. The codec is in the
key (a portable gzip file is not a Blosc one); the segment length is not (the flow is the same,
segment by segment), and the finished segments of a killed run wait in the key's work folder.
On a cluster the segments are tasks of their own (`segments`: open, one task per segment, join).
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Any

from crowdflow.cache.stage import FileInput, Segmented, Stage, StageContext
from crowdflow.errors import BadInput
from crowdflow.flow.extract import FLOW_FILE, ExtractParams, compute_flow, flow_segment, join_segments, open_segments
from crowdflow.flow.segments import planned_seconds
from crowdflow.flow.video import probe_rated
from crowdflow.io.geometry import read_transform, transform_path
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_path

Params = ExtractParams
VIDEO_FILE = "video.mp4"  # what synth renders


def _compute(ctx: StageContext) -> dict:
    summary = compute_flow(ctx.inputs["video"], ctx.output(FLOW_FILE), ExtractParams(**ctx.params),
                           work_dir=ctx.work_dir, report=ctx.report, **_source(ctx))
    if ctx.report is not None:
        ctx.report(f"{'extract':<9}mask      {summary['mask']}")
    return summary


def _source(ctx: StageContext) -> dict:
    """What flow.h5's attributes name of the video: its hash and its world-to-pixel transform."""
    t = read_transform(ctx.inputs["world_to_px"]) if "world_to_px" in ctx.inputs else None
    return {"source_sha": ctx.keys["video"], "world_to_px": t}


def _open(ctx: StageContext) -> int:
    return open_segments(ctx.inputs["video"], ExtractParams(**ctx.params), ctx.work_dir, **_source(ctx))


def _adopt(ctx: StageContext) -> dict:
    seconds = planned_seconds(ctx.work_dir)
    return {} if seconds is None or seconds == ExtractParams(**ctx.params).segment else {"segment": seconds}


def _segment(ctx: StageContext, i: int, last: bool) -> dict:
    return flow_segment(ctx.inputs["video"], ExtractParams(**ctx.params), ctx.work_dir, i, last=last, **_source(ctx))


def _join(ctx: StageContext, records: list) -> dict:
    summary = join_segments(ctx.inputs["video"], ExtractParams(**ctx.params), ctx.work_dir, ctx.output(FLOW_FILE),
                            records, **_source(ctx))
    if ctx.report is not None:
        ctx.report(f"{'extract':<9}mask      {summary['mask']}")
    return summary


def _prepare(inputs: dict[str, Any], params: ExtractParams) -> Prepared:
    if params.method != "dis" and (params.preset != ExtractParams.preset or params.finest_scale is not None):
        given = "--preset" if params.preset != ExtractParams.preset else "--finest-scale"
        raise BadInput(f"{given} is an option of the DIS method; --method {params.method} has no use for it",
                       f"drop {given}, or pass --method dis")  # it was ignored, and keyed an entry of its own
    if params.mask == "none" and params.mask_threshold != ExtractParams.mask_threshold:
        raise BadInput("--mask-threshold sets the crowd mask's threshold; --mask none makes no mask",
                       "drop --mask-threshold, or pass --mask auto")  # it was ignored, and keyed an entry of its own
    video = as_path(inputs["video"], VIDEO_FILE)
    probe_rated(video)  # fail fast, before hashing, on a missing or unreadable file or a broken rate
    cache_inputs = {"video": FileInput(video)}
    if transform_path(video).exists():  # a folder of that name is named by read_transform, not silently skipped
        read_transform(transform_path(video))  # a broken file fails here, before hashing
        cache_inputs["world_to_px"] = FileInput(transform_path(video))
    return Prepared(inputs=cache_inputs, params=asdict(params), label=video.name)


SPEC = StageSpec(stage=Stage(name="extract", version=3, fn=_compute, outputs=(FLOW_FILE,), ignore=("segment",),
                             segments=Segmented(open=_open, segment=_segment, join=_join, adopt=_adopt)),
                 params=ExtractParams,
                 slots=(Slot("video", upstream=("synth",), hint="pass the video: crowdflow extract VIDEO"),),
                 prepare=_prepare)
