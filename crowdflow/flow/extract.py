"""The `extract` stage: a video in, `flow.h5` out (dense optical flow per frame pair).

Decoding (a reader thread), flow (OpenCV, multi-threaded) and compression + HDF5 writing (a
writer thread) overlap, and at most a few frames are in memory whatever the video's length.
With `stride` K the flow of pair t is between frames t and t + K, divided by K, so it is always
in px per frame of the video's time base; `dt` holds the seconds per frame of each pair
(from the container's timestamps, so variable frame rates are handled).

A video with a world-to-pixel transform beside it (`video.world_to_px.json`, written by `synth`
or by hand for a calibrated camera, crowdflow.io.geometry) gets it into flow.h5's attributes,
and `grid` carries it on into fields.nc: the stages after never need the camera.
"""

from __future__ import annotations

import collections
import functools
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from crowdflow.durations import optional_duration, parse_duration
from crowdflow.errors import BadInput
from crowdflow.flow.mask import MASK_METHODS, choose_mask
from crowdflow.flow.methods import FlowMethod
from crowdflow.flow.video import FrameStream, VideoInfo, probe, sample_frames
from crowdflow.io import names as N
from crowdflow.io.flowfile import FlowWriter
from crowdflow.io.geometry import WorldToPixel
from crowdflow.ui import progress, warn

FLOW_FILE = "flow.h5"
# DEFAULTS, from the speed-against-error table of `python -m crowdflow.synth.accuracy` (40 px/m,
# 0.5 m cells, estimated mask; relative error against the people's own field): Farneback with
# stride 2 scored 0.045-0.058 on the demo and the Juelich run, clean and CCTV camera; DIS medium
# at its preset finest scale 0.09-0.20 (it computes its finest flow at half resolution and misses
# the sub-pixel motion of dense crowds), DIS at finest scale 0 0.08-0.15 at 2-3x Farneback's cost.
BACKGROUND_SAMPLES = 31


@dataclass(frozen=True, kw_only=True)
class ExtractParams:
    """Parameters of `extract` (all change the result).

    Attributes:
        method, preset, finest_scale: the flow method (see FlowMethod).
        stride: K, flow between frames t and t + K (>= 1).
        scale: resize factor of frames before flow (0 < scale <= 1); flow is stored at that
            resolution but in px of the original video.
        start: first second of the video to use; duration: seconds to use (None = to the end);
            either may be given as a duration text (`10s`, `500ms`), stored in seconds.
        every: keep every N-th pair.
        mask: crowd mask method (`auto`: the median background where the floor shows, motion
            where it never does; `median`, `motion` or `none`; crowdflow.flow.mask).
        mask_threshold: grey-level difference for the mask.
    """

    method: str = "farneback"  # measured best on dense crowds (python -m crowdflow.synth.accuracy): see DEFAULTS below
    preset: str = "medium"
    finest_scale: int | None = None
    stride: int = 2
    scale: float = 1.0
    start: float = 0.0
    duration: float | None = None
    every: int = 1
    mask: str = "auto"
    mask_threshold: float = 18.0

    def __post_init__(self) -> None:
        FlowMethod(method=self.method, preset=self.preset, finest_scale=self.finest_scale)
        if self.stride < 1:
            raise BadInput(f"--stride {self.stride} must be at least 1")
        if self.every < 1:
            raise BadInput(f"--every {self.every} must be at least 1")
        if not (0 < self.scale <= 1) or not math.isfinite(self.scale):
            raise BadInput(f"--scale {self.scale} must be in (0, 1]")
        # `10s`, `500ms`, `2min` or seconds, from the command line or a pipeline table
        object.__setattr__(self, "start", parse_duration(self.start, what="--start", zero=True))
        object.__setattr__(self, "duration", optional_duration(self.duration, what="--duration"))
        if self.mask not in MASK_METHODS:
            raise BadInput(f"unknown mask method '{self.mask}'", f"choose one of {', '.join(MASK_METHODS)}")

    def flow_method(self) -> FlowMethod:
        return FlowMethod(method=self.method, preset=self.preset, finest_scale=self.finest_scale)


def _expected_pairs(info: VideoInfo, p: ExtractParams) -> int | None:
    if info.n_frames <= 0 or info.fps <= 0:
        return None
    n = info.n_frames - int(round(p.start * info.fps))
    if p.duration is not None:
        n = min(n, int(math.ceil(p.duration * info.fps)))
    return max(0, math.ceil(max(0, n - p.stride) / p.every))


def compute_flow(video: Path, out: Path, p: ExtractParams, *, source_sha: str = "", show_progress: bool = True,
                 world_to_px: WorldToPixel | None = None) -> dict:
    """Compute flow.h5 for a video. Returns a summary (pairs, frames, seconds, rates).

    world_to_px: the video's world-to-pixel transform, written into flow.h5's attributes (None: none).

    Raises BadInput for an unreadable, empty, one-frame or truncated video.
    """
    info = probe(video)
    flow_fn = p.flow_method().build()
    frames = None
    if p.mask in ("median", "auto"):
        frames = sample_frames(info, n=BACKGROUND_SAMPLES, start=p.start, duration=p.duration, scale=p.scale)
    mask_fn, mask_used = choose_mask(p.mask, frames, threshold=p.mask_threshold)
    expected = _expected_pairs(info, p)
    stream = FrameStream(info, start=p.start, duration=p.duration, scale=p.scale)
    window: collections.deque = collections.deque(maxlen=p.stride + 1)
    n_pairs = 0
    n_frames = 0
    writer: FlowWriter | None = None
    params = {**asdict(p), "flow": p.flow_method().params(), "pixel_size": 1.0 / p.scale}
    extra = {"pixel_size": 1.0 / p.scale, "stride": p.stride, N.H5_ATTR_MASK_METHOD: mask_used}
    if world_to_px is not None:
        extra[N.H5_ATTR_WORLD_TO_PX] = world_to_px.to_attr()
    bar = progress("pairs", transient=False)
    try:
        with bar:
            task = bar.add_task(f"extract {Path(video).name}", total=expected, visible=show_progress)
            for frame in stream:
                n_frames += 1
                window.append(frame)
                if len(window) <= p.stride:
                    continue
                first, last = window[0], window[-1]
                if (n_frames - 1 - p.stride) % p.every:
                    continue
                if writer is None:
                    h, w = first.gray.shape
                    writer = FlowWriter(out, height=h, width=w, fps=info.fps if info.fps > 0 else 1.0,
                                        method=p.method, params=params, source_sha=source_sha,
                                        source_name=Path(video).name, with_mask=mask_fn is not None,
                                        extra_attrs=extra)
                flow = flow_fn(first.gray, last.gray)
                flow *= np.float32(1.0 / (p.stride * p.scale))  # px of the original video, per frame
                dt = (last.time - first.time) / p.stride
                if not dt > 0:
                    dt = 1.0 / info.fps if info.fps > 0 else 1.0
                writer.append(flow, time=first.time, frame=first.index, dt=dt,
                              mask=None if mask_fn is None else functools.partial(mask_fn, first.gray, last.gray, flow))
                n_pairs += 1
                bar.advance(task)
        length = info.n_frames / info.fps if info.fps > 0 and info.n_frames > 0 else None
        if n_frames == 0 and p.start > 0 and (length is None or p.start >= length):
            raise BadInput(f"--start {p.start:g} s is at or after the end of {Path(video).name}"
                           + (f" ({length:g} s long)" if length else ""), "pass an earlier --start")
        if n_frames == 0:
            raise BadInput(f"video {Path(video).name} has no readable frames",
                           "the file is corrupt or its codec is unsupported; re-encode it")
        if n_frames <= p.stride:
            raise BadInput(f"video {Path(video).name} has {n_frames} frame(s) in the chosen window: "
                           f"flow with stride {p.stride} needs at least {p.stride + 1}",
                           "use a longer video, a later --duration or a smaller --stride")
        if p.duration is None and p.start == 0 and info.n_frames > 0 and stream.n_read < 0.9 * info.n_frames - 2:
            raise BadInput(f"video {Path(video).name} ends after {stream.n_read} of its {info.n_frames} frames: "
                           "the file is truncated or corrupt", "re-encode or re-download it")
        if not stream.timestamps_ok:
            warn(f"{Path(video).name}: container timestamps unusable, using the nominal {info.fps:g} fps")
        writer.close()
        writer = None
    except BaseException:
        if writer is not None:
            writer.__exit__(RuntimeError, None, None)
        raise
    return {"pairs": n_pairs, "frames": n_frames, "mask": mask_used, "fps": info.fps, "width": info.width, "height": info.height,
            "timestamps": "container" if stream.timestamps_ok else "nominal fps"}

