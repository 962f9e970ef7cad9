"""The `extract` stage: a video in, `flow.h5` out (dense optical flow per frame pair).

Decoding (a reader thread), flow (OpenCV, multi-threaded) and compression + HDF5 writing (a
writer thread) overlap, and at most a few frames are in memory whatever the video's length. Long videos are cut into
segments (crowdflow.flow.segments): each is a finished flow.h5 of its own in the stage's work
folder, a killed run resumes after its last finished segment, and the segments' compressed
chunks are joined into flow.h5 at the end. `compute_segment` is the pure per-segment task.
With `stride` K the flow of pair t is between frames t and t + K, divided by K, so it is always
in px per frame of the video's time base; `dt` holds the seconds per frame of each pair
(from the container's timestamps, so variable frame rates are handled).

A video with a world-to-pixel transform beside it (`video.world_to_px.json`, written by `synth`
or by hand for a calibrated camera, crowdflow.io.geometry) gets it into flow.h5's attributes,
and `grid` carries it on into fields.nc: the stages after never need the camera.
"""

from __future__ import annotations

import collections
import concurrent.futures
import functools
import math
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import h5py
import numpy as np

from crowdflow.durations import optional_duration, parse_duration
from crowdflow.errors import BadInput
from crowdflow.flow.mask import MASK_METHODS, SAMPLED_MASKS, choose_mask, coded_mask, codes_bodies
from crowdflow.flow.methods import FlowMethod
from crowdflow.flow.segments import (ATTR_SEGMENT, ATTR_SEGMENT_PAIRS, SEGMENT_PREFIX, SegmentPlan, check_space,
                                     expected_bytes, load_mask, open_work, save_mask, segment_ok, segment_path,
                                     temporary_path)
from crowdflow.flow.video import (Frame, FrameStream, SeekIndex, VideoInfo, first_frame_at, probe_rated,
                                  sample_frames, seek_index)
from crowdflow.io import names as N
from crowdflow.io.codecs import DEFAULT_CODEC, get_codec
from crowdflow.io.flowfile import FlowWriter, join_flow_files
from crowdflow.io.geometry import WorldToPixel
from crowdflow.limits import usable_cpus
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
        codec: how flow.h5 is compressed (crowdflow.io.codecs; changes the file, not the flow).
        segment: seconds of video per segment (a duration text or seconds); does not change
            the result, only how much a killed run has to redo.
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
    codec: str = DEFAULT_CODEC
    segment: float = 60.0

    def __post_init__(self) -> None:
        get_codec(self.codec)
        object.__setattr__(self, "segment", parse_duration(self.segment, what="--segment"))
        FlowMethod(method=self.method, preset=self.preset, finest_scale=self.finest_scale)
        if self.stride < 1:
            raise BadInput(f"--stride {self.stride} must be at least 1")
        if self.every < 1:
            raise BadInput(f"--every {self.every} must be at least 1")
        if not (0 < self.scale <= 1) or not math.isfinite(self.scale):
            raise BadInput(f"--scale {self.scale} must be in (0, 1]")
        if not (0 < self.mask_threshold < 255):
            raise BadInput(f"--mask-threshold {self.mask_threshold} must be a grey-level difference in (0, 255)",
                           "e.g. --mask-threshold 18")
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


@dataclass(frozen=True)
class WindowSeek:
    """Where the window starts in a video that can be sought (`video.seek_index`).

    Attributes:
        index: the video's SeekIndex; first: the video frame that is window frame 0.
    """

    index: SeekIndex
    first: int

    @classmethod
    def of(cls, info: VideoInfo, p: ExtractParams) -> WindowSeek | None:
        """None where the video cannot be sought (then the window is decoded from the start)."""
        index = seek_index(info)
        if index is None:
            return None
        first = 0 if p.start <= 0 else first_frame_at(info, index, p.start)
        return None if first is None else cls(index=index, first=first)


class PairStream:
    """The kept frame pairs of a video's window, streamed: (j, first, last) with j the first
    frame's place in the window; after iteration `n_frames` (window frames up to the last one
    read), `n_read`, `timestamps_ok` as FrameStream.

    from_j: the first window frame wanted; with `seek` the stream starts there by a seek (pairs
        before it are not made), where the seek checks out; else every frame is decoded from the
        start (and pairs before from_j are yielded as always: callers skip them).
    """

    def __init__(self, info: VideoInfo, p: ExtractParams, *, from_j: int = 0, seek: WindowSeek | None = None) -> None:
        self.p = p
        self.seek = seek if from_j > 0 else None
        to = 0 if self.seek is None else self.seek.first + from_j
        self.frames = FrameStream(info, start=p.start, duration=p.duration, scale=p.scale, seek_to=to,
                                  seek=None if self.seek is None else self.seek.index)
        self.n_frames = 0

    def __iter__(self) -> Iterator[tuple[int, Frame, Frame]]:
        window: collections.deque = collections.deque(maxlen=self.p.stride + 1)
        first = None  # the video frame that is window frame 0
        for frame in self.frames:
            if first is None:
                first = self.seek.first if self.frames.seeked else frame.index
            place = frame.index - first
            self.n_frames = place + 1
            window.append(frame)
            j = place - self.p.stride
            if j >= 0 and j % self.p.every == 0 and len(window) == self.p.stride + 1:
                yield j, window[0], window[-1]


@dataclass
class _Setup:
    """What every segment of one run shares: the flow and mask functions and the file attributes."""

    info: VideoInfo
    flow_fn: Callable
    mask_fn: Callable | None
    mask_used: str
    params: dict
    extra: dict
    source_sha: str
    source_name: str


MIN_FLOW_PX = 8  # frames scaled below this many pixels a side hold no flow a grid can read
DIS_MIN_PX = 16  # OpenCV's DIS asserts 12 px along one side, and crashes (SIGSEGV) on 12-15 px high frames 40 wide


def check_scaled_size(info, p: ExtractParams) -> None:
    """BadInput where --scale shrinks the video's frames below MIN_FLOW_PX a side."""
    if min(info.height, info.width) < MIN_FLOW_PX:  # no --scale helps: it only shrinks frames
        raise BadInput(f"the {info.width} x {info.height} px frames of the video are too small for flow (at least "
                       f"{MIN_FLOW_PX} px a side)", "pass a video of larger frames")
    h, w = round(info.height * p.scale), round(info.width * p.scale)
    if min(h, w) < MIN_FLOW_PX:
        smallest = MIN_FLOW_PX / min(info.height, info.width)
        raise BadInput(f"--scale {p.scale:g} shrinks the {info.width} x {info.height} px frames to {w} x {h} px",
                       f"pass a --scale that keeps at least {MIN_FLOW_PX} px a side, at least {smallest:.2g}")
    if p.method == "dis" and min(h, w) < DIS_MIN_PX:  # an 'unexpected' error, or a segfault (exit 139), before
        scaled = f" (at --scale {p.scale:g})" if p.scale != 1 else ""
        raise BadInput(f"DIS flow needs frames of at least {DIS_MIN_PX} px a side, and these are {w} x {h} px"
                       f"{scaled}", "pass --method farneback (from 8 px a side)"
                       + (", or a larger --scale" if p.scale < 1 and min(info.height, info.width) >= DIS_MIN_PX
                          else ""))


def _setup(video: Path, p: ExtractParams, *, source_sha: str, world_to_px: WorldToPixel | None,
           work: Path | None) -> _Setup:
    info = probe_rated(video)
    check_scaled_size(info, p)
    saved = load_mask(work, threshold=p.mask_threshold) if p.mask in SAMPLED_MASKS else None
    if saved is not None:  # a resumed run: the mask its finished segments were made with
        mask_fn, mask_used = saved
    elif p.mask == "none":
        mask_fn, mask_used = None, "none"
    else:
        frames = None
        if p.mask in SAMPLED_MASKS:
            frames = sample_frames(info, n=BACKGROUND_SAMPLES, start=p.start, duration=p.duration, scale=p.scale)
        mask_fn, mask_used = choose_mask(p.mask, frames, threshold=p.mask_threshold)
        if work is not None:
            save_mask(work, mask_fn, mask_used)
    params = {k: v for k, v in asdict(p).items() if k != "segment"}
    params = {**params, "flow": p.flow_method().params(), "pixel_size": 1.0 / p.scale}
    extra = {"pixel_size": 1.0 / p.scale, "stride": p.stride, N.H5_ATTR_MASK_METHOD: mask_used,
             N.H5_ATTR_MASK_BODY: int(codes_bodies(mask_fn))}
    if world_to_px is not None:
        extra[N.H5_ATTR_WORLD_TO_PX] = world_to_px.to_attr()
    return _Setup(info=info, flow_fn=p.flow_method().build(), mask_fn=mask_fn, mask_used=mask_used,
                  params=params, extra=extra,
                  source_sha=source_sha, source_name=Path(video).name)


class _SegmentWriter:
    """Writes the pairs of one segment into a temporary file, renamed into place on finish."""

    def __init__(self, s: _Setup, p: ExtractParams, i: int, path: Path, shape: tuple[int, int]) -> None:
        self.i, self.path, self.tmp, self.n = i, path, temporary_path(path), 0
        self.writer = FlowWriter(self.tmp, height=shape[0], width=shape[1], fps=s.info.fps if s.info.fps > 0 else 1.0,
                                 method=p.method, params=s.params, source_sha=s.source_sha,
                                 source_name=s.source_name, with_mask=s.mask_fn is not None,
                                 extra_attrs={**s.extra, ATTR_SEGMENT: i}, codec=p.codec)

    def append(self, s: _Setup, p: ExtractParams, first: Frame, last: Frame, flow: np.ndarray) -> None:
        """Write the pair (first, last) with its flow (`_pair_flow`)."""
        dt = (last.time - first.time) / p.stride
        if not dt > 0:
            dt = 1.0 / s.info.fps if s.info.fps > 0 else 1.0
        mask = None if s.mask_fn is None else functools.partial(coded_mask(s.mask_fn), first.gray, last.gray, flow)
        self.writer.append(flow, time=first.time, frame=first.index, dt=dt, mask=mask)
        self.n += 1

    def finish(self) -> Path:
        self.writer.close(attrs={ATTR_SEGMENT_PAIRS: self.n})  # written once the writer thread is done
        os.replace(self.tmp, self.path)
        return self.path

    def abort(self) -> None:
        self.writer.__exit__(RuntimeError, None, None)
        self.tmp.unlink(missing_ok=True)


def _pair_flow(s: _Setup, p: ExtractParams, first: Frame, last: Frame) -> np.ndarray:
    """[H, W, 2] float32 the flow of a pair in px of the original video per frame (run on a worker thread)."""
    flow = s.flow_fn(first.gray, last.gray)
    flow *= np.float32(1.0 / (p.stride * p.scale))
    return flow


def flow_workers() -> int:
    """Threads computing pairs' flows at once: the CPUs this process may use, at most 4. OpenCV's Farneback
    runs on one core (16 ms per 280 x 280 pair, 8 ms on two threads) and DIS on about 1.5 (5 / 4.5 ms), and
    both release the GIL, so pairs in flight on a pool use the cores that one call leaves idle."""
    return max(1, min(4, usable_cpus()))


def _run_segments(s: _Setup, p: ExtractParams, plan: SegmentPlan, *, wanted: Callable[[int], bool],
                  path_of: Callable[[int], Path], last: int | None = None, first: int = 0,
                  on_pair: Callable[[], None] = lambda: None) -> PairStream:
    """Stream the window once, computing and finishing every wanted segment (from `first`, up to `last`).

    Segments before `first` are reached by a seek where the video allows it (`WindowSeek`), so a
    late segment costs about what an early one does; else by decoding from the start. The pairs' flows
    are computed `flow_workers()` at a time, a few pairs ahead of the writer, and written in order.
    """
    seek = WindowSeek.of(s.info, p) if first > 0 else None
    stream = PairStream(s.info, p, from_j=first * plan.frames, seek=seek)
    current: _SegmentWriter | None = None
    workers = flow_workers()
    ahead: collections.deque = collections.deque()  # (segment, first frame, last frame, flow future), in order

    def write_next() -> None:
        nonlocal current
        i, a, b, flow = ahead.popleft()
        if current is not None and current.i != i:
            current.finish()
            current = None
        if current is None:
            current = _SegmentWriter(s, p, i, path_of(i), a.gray.shape)
        current.append(s, p, a, b, flow.result())
        on_pair()

    with concurrent.futures.ThreadPoolExecutor(workers, thread_name_prefix="crowdflow-flow") as pool:
        try:
            for j, a, b in stream:
                i = plan.index(j)
                if last is not None and i > last:
                    break
                if not wanted(i):
                    continue
                ahead.append((i, a, b, pool.submit(_pair_flow, s, p, a, b)))
                while len(ahead) > 2 * workers:
                    write_next()
            while ahead:
                write_next()
            if current is not None:
                current.finish()
                current = None
        except BaseException:
            for *_, flow in ahead:
                flow.cancel()
            if current is not None:
                current.abort()
            raise
    return stream


def compute_segment(video: Path, p: ExtractParams, i: int, out: Path, *, source_sha: str = "",
                    world_to_px: WorldToPixel | None = None, mask: tuple | None = None) -> Path | None:
    """Segment i of a video's flow into the flow.h5 `out` (a task of a distributed runner).

    mask: (crowd mask, its description) from a first task (`flow.mask.choose_mask`), so the tasks
        do not each decode the window to sample it; None to sample it here.
    Returns `out`, or None where the window has no segment i. join_flow_files joins the results.
    """
    work = None
    if mask is not None:
        work = Path(tempfile.mkdtemp(prefix="crowdflow-mask-"))
        save_mask(work, *mask)
    try:
        s = _setup(video, p, source_sha=source_sha, world_to_px=world_to_px, work=work)
    finally:
        if work is not None:
            shutil.rmtree(work, ignore_errors=True)
    plan = SegmentPlan.make(p.segment, s.info.fps, p.every)
    _run_segments(s, p, plan, wanted=lambda k: k == i, path_of=lambda k: Path(out), last=i, first=i)
    return Path(out) if Path(out).is_file() else None


def _check_stream(video: Path, info: VideoInfo, p: ExtractParams, stream: PairStream) -> None:
    _check_window(video, info, p, n_frames=stream.n_frames, n_read=stream.frames.n_read)


def _check_window(video: Path, info: VideoInfo, p: ExtractParams, *, n_frames: int, n_read: int) -> None:
    """BadInput for a window with no frames, too few for the stride, or a video that ends early.

    n_frames: window frames up to the last one read; n_read: how far into the video frames were read."""
    length = info.n_frames / info.fps if info.fps > 0 and info.n_frames > 0 else None
    last = (info.n_frames - 1) / info.fps if length else None  # s: the last frame's time
    if n_frames == 0 and p.start > 0 and (length is None or p.start > last + 1e-9):
        where = (f"after the last frame ({last:g} s) of {Path(video).name}" if length and p.start < length
                 else f"at or after the end of {Path(video).name}" + (f" ({length:g} s long)" if length else ""))
        raise BadInput(f"--start {p.start:g} s is {where}", "pass an earlier --start")
    window_end = info.n_frames  # the frame the window ends at, where the container says how many it holds
    if p.duration is not None and info.fps > 0:
        window_end = min(window_end, int(round((p.start + p.duration) * info.fps))) if info.n_frames > 0 else 0
    if n_frames == 0 and p.duration is not None and info.fps > 0 and p.duration * info.fps < 1 and n_read > 0:
        raise BadInput(f"the window --start {p.start:g} s --duration {p.duration:g} s of {Path(video).name} holds no "
                       f"frame at {info.fps:g} fps", f"pass a --duration of at least {2 / info.fps:g} s")
    if n_frames == 0:
        raise BadInput(f"video {Path(video).name} has no readable frames",
                       "the file is corrupt or its codec is unsupported; re-encode it")
    if n_frames <= p.stride:
        cut_by_end = p.duration is None or window_end >= info.n_frames > 0  # a longer --duration cannot help then
        raise BadInput(f"video {Path(video).name} has {n_frames} frame(s) in the chosen window: "
                       f"flow with stride {p.stride} needs at least {p.stride + 1}",
                       "use " + ", ".join(([] if p.start > 0 else ["a longer video"]) + ([] if cut_by_end else
                                 ["a longer --duration"]) + (["an earlier --start"] if p.start > 0 else []))
                       + (" or a smaller --stride" if p.stride > 1 else ""))
    first = int(round(p.start * info.fps)) if info.fps > 0 else 0  # a window as well: it crossed where the file breaks
    if window_end > first and n_read - first < 0.9 * (window_end - first) - 2:
        raise BadInput(f"video {Path(video).name} ends after {n_read} of its {info.n_frames} frames: "
                       "the file is truncated or corrupt", "re-encode or re-download it")


def compute_flow(video: Path, out: Path, p: ExtractParams, *, source_sha: str = "", show_progress: bool = True,
                 world_to_px: WorldToPixel | None = None, work_dir: Path | None = None,
                 report: Callable[[str], None] | None = None) -> dict:
    """Compute flow.h5 for a video, segment by segment. Returns a summary (pairs, frames, seconds, rates).

    world_to_px: the video's world-to-pixel transform, written into flow.h5's attributes (None: none).
    work_dir: where finished segments are kept across runs (a killed run resumes from them);
        None: a temporary folder beside `out`, removed at the end.

    Raises BadInput for an unreadable, empty, one-frame or truncated video, and before any
    work where the output will not fit on the disk.
    """
    own_work = work_dir is None
    work = Path(tempfile.mkdtemp(prefix=".segments-", dir=Path(out).parent)) if own_work else Path(work_dir)
    try:
        return _compute_flow(video, Path(out), p, work, source_sha=source_sha, show_progress=show_progress,
                             world_to_px=world_to_px, report=report)
    finally:
        if own_work:
            shutil.rmtree(work, ignore_errors=True)


def _check_space_for(video: Path, info, p: ExtractParams, work: Path, *, pairs: int, done: int) -> None:
    """Refuse, before any flow, a run whose pairs still to do will not fit the cache's free space."""
    if pairs:
        h, w = round(info.height * p.scale), round(info.width * p.scale)
        check_space(work, expected_bytes(max(0, pairs - done), h, w, codec=p.codec, with_mask=p.mask != "none"),
                    what=f"the flow of {Path(video).name} ({pairs} pairs of {w} x {h} px, {p.codec})")


def _compute_flow(video: Path, out: Path, p: ExtractParams, work: Path, *, source_sha: str, show_progress: bool,
                  world_to_px: WorldToPixel | None, report: Callable[[str], None] | None) -> dict:
    info = probe_rated(video)
    plan = SegmentPlan.make(p.segment, info.fps, p.every)
    done = open_work(work, plan)
    expected = _expected_pairs(info, p)
    _check_space_for(video, info, p, work, pairs=expected, done=len(done) * (plan.frames // p.every))
    if done and report:
        report(f"{'extract':<9}resuming: {len(done)} finished segment(s) of {plan.seconds:g} s kept")
    s = _setup(video, p, source_sha=source_sha, world_to_px=world_to_px, work=work)
    bar = progress("pairs", transient=False)
    with bar:
        task = bar.add_task(f"extract {Path(video).name}", total=expected, visible=show_progress)
        first = next(i for i in range(len(done) + 1) if i not in done)  # a resumed run seeks past its done head
        stream = _run_segments(s, p, plan, wanted=lambda i: i not in done, path_of=lambda i: segment_path(work, i),
                               first=first, on_pair=lambda: bar.advance(task))
        _check_stream(video, info, p, stream)  # inside: a refused window leaves no empty bar above its line
    if not stream.frames.timestamps_ok:
        warn(f"{Path(video).name}: container timestamps unusable, using the nominal {info.fps:g} fps")
    last = plan.index(stream.n_frames - 1 - p.stride)
    parts = [segment_path(work, i) for i in range(last + 1)]
    missing = [i for i, q in enumerate(parts) if not q.is_file()]
    if missing:
        raise BadInput(f"flow segment {missing[0]} of {Path(video).name} is missing after the run",
                       "run extract again (finished segments are kept)", keep_work=True)
    n_pairs = _join_parts(parts, out)
    return {"pairs": n_pairs, "frames": stream.n_frames, "mask": s.mask_used, "fps": info.fps, "width": info.width,
            "height": info.height, "segments": last + 1, "resumed_segments": len(done),
            "timestamps": "container" if stream.frames.timestamps_ok else "nominal fps"}


def _join_parts(parts: list[Path], out: Path) -> int:
    """The finished segment files, in order, joined into flow.h5 `out` (each removed); returns its pairs."""
    if len(parts) == 1:  # one segment is the whole flow.h5: no copy
        with h5py.File(parts[0], "r+") as f:
            n_pairs = int(f.attrs[ATTR_SEGMENT_PAIRS])
            del f.attrs[ATTR_SEGMENT], f.attrs[ATTR_SEGMENT_PAIRS]
        os.replace(parts[0], out)
        return n_pairs
    return join_flow_files(parts, out, after_each=lambda q: q.unlink(), drop_attrs=(ATTR_SEGMENT, ATTR_SEGMENT_PAIRS))


# --- the same flow.h5 as segment tasks and a join (crowdflow.cache.segmented, for a cluster) ---------------


def open_segments(video: Path, p: ExtractParams, work: Path, *, source_sha: str = "",
                  world_to_px: WorldToPixel | None = None) -> int:
    """Ready the work folder for segment tasks (run once, under the key's lock); returns how many tasks.

    Checks the disk space as `compute_flow` does, and samples the crowd mask once and keeps it in
    the work folder, where every segment task reads it. The count comes from the container's
    frame count (1 where it gives none); the last task goes on to the video's end, so a short count
    loses nothing. Temporary files are left: each segment task sweeps its own under its lock.
    """
    info = probe_rated(video)
    check_scaled_size(info, p)
    plan = SegmentPlan.make(p.segment, info.fps, p.every)
    done = open_work(work, plan, temporaries=False)
    expected = _expected_pairs(info, p)
    _check_space_for(video, info, p, work, pairs=expected, done=len(done) * (plan.frames // p.every))
    _setup(video, p, source_sha=source_sha, world_to_px=world_to_px, work=work)  # the mask, kept in work
    return plan.index((expected - 1) * p.every) + 1 if expected else 1


def _finished(work: Path, i: int) -> bool:
    path = segment_path(work, i)
    return path.is_file() and segment_ok(path, i)


def flow_segment(video: Path, p: ExtractParams, work: Path, i: int, *, last: bool, source_sha: str = "",
                 world_to_px: WorldToPixel | None = None) -> dict:
    """Segment i of the flow into the work folder (kept where it is finished there); the last task
    (`last`) goes on to the window's end and checks the window as `compute_flow` does.

    Run under segment i's lock: this segment's temporary files (and, for the last task, those of
    every later segment) are a killed writer's and are removed first.

    Returns {"kept": indices found finished, "made": indices computed, "reach": window frames up
    to the last one read (0: nothing read), "read": how far into the video, "timestamps_ok"}.
    """
    work = Path(work)
    for t in work.glob(f".tmp-*-{SEGMENT_PREFIX}*.h5"):
        k = t.name.rsplit(SEGMENT_PREFIX, 1)[-1].split(".")[0]
        if k.isdigit() and (int(k) == i or (last and int(k) > i)):
            t.unlink(missing_ok=True)
    if not last and _finished(work, i):
        return {"kept": [i], "made": [], "reach": 0, "read": 0, "timestamps_ok": True}
    info = probe_rated(video)
    plan = SegmentPlan.make(p.segment, info.fps, p.every)
    kept = {i} if _finished(work, i) else set()
    if last:
        kept |= {k for k in _indices(work) if k > i and _finished(work, k)}
    s = _setup(video, p, source_sha=source_sha, world_to_px=world_to_px, work=work)
    made: set[int] = set()

    def wanted(k: int) -> bool:
        ok = (k == i or (last and k > i)) and k not in kept
        if ok:
            made.add(k)
        return ok

    stream = _run_segments(s, p, plan, wanted=wanted, path_of=lambda k: segment_path(work, k),
                           last=None if last else i, first=i)
    if last:
        _check_window(video, info, p, n_frames=stream.n_frames, n_read=stream.frames.n_read)
    return {"kept": sorted(kept), "made": sorted(made), "reach": stream.n_frames, "read": stream.frames.n_read,
            "timestamps_ok": bool(stream.frames.timestamps_ok)}


def _indices(work: Path) -> list[int]:
    stems = (q.stem[len(SEGMENT_PREFIX):] for q in Path(work).glob(f"{SEGMENT_PREFIX}*.h5"))
    return sorted(int(k) for k in stems if k.isdigit())


def join_segments(video: Path, p: ExtractParams, work: Path, out: Path, records: list[dict | None], *,
                  source_sha: str = "", world_to_px: WorldToPixel | None = None) -> dict:
    """flow.h5 `out` from the finished segments of the work folder; the summary `compute_flow` returns.

    records: every segment task's record (`flow_segment`), by index.
    """
    info = probe_rated(video)
    plan = SegmentPlan.make(p.segment, info.fps, p.every)
    records = [r for r in records if r is not None]
    # a segment found finished had pairs, so the window reaches at least its first pair's second frame
    reach = max([r["reach"] for r in records]
                + [k * plan.frames + p.stride + 1 for r in records for k in r["kept"]] + [0])
    tail = records[-1] if records else {"reach": 0, "read": 0}
    _check_window(video, info, p, n_frames=reach, n_read=max(tail["read"], reach))
    count = plan.index(reach - 1 - p.stride) + 1
    parts = [segment_path(work, i) for i in range(count)]
    missing = [i for i in range(count) if not _finished(work, i)]
    if missing:
        raise BadInput(f"flow segment {missing[0]} of {Path(video).name} is missing after the run",
                       "run extract again (finished segments are kept)", keep_work=True)
    ok = all(r["timestamps_ok"] for r in records)
    if not ok:
        warn(f"{Path(video).name}: container timestamps unusable, using the nominal {info.fps:g} fps")
    s = _setup(video, p, source_sha=source_sha, world_to_px=world_to_px, work=work)
    n_pairs = _join_parts(parts, out)
    resumed = len({k for r in records for k in r["kept"]} - {k for r in records for k in r["made"]})
    return {"pairs": n_pairs, "frames": reach, "mask": s.mask_used, "fps": info.fps, "width": info.width,
            "height": info.height, "segments": count, "resumed_segments": resumed,
            "timestamps": "container" if ok else "nominal fps"}
