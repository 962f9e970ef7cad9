"""Streaming video frames with their container timestamps (OpenCV), memory bounded.

Frames are decoded in a background thread (OpenCV releases the GIL while decoding) into a small
queue, so decoding overlaps the flow computation and memory stays at a few frames whatever
the video's length.

Seeking (a late segment of a long video): OpenCV's CAP_PROP_POS_FRAMES seeks to the keyframe
before a frame and decodes forward to it, numbering frames by timestamp x fps. That numbering is
the decode order's only where the frame rate is constant, so `seek_index` trusts it only where
the container's frame count, its first timestamp and its last frame's timestamp agree with the
nominal rate; `FrameStream(seek_to=k)` then checks the frame it lands on (its number and its
timestamp) and otherwise decodes from the start as before. A variable-frame-rate file (or one
of unknown length) is always decoded from the start: slower for a late segment, never wrong.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from crowdflow.errors import BadInput, require_file
from crowdflow.limits import FPS_RANGE, check_range


@dataclass(frozen=True)
class VideoInfo:
    """What the container says about a video.

    Attributes:
        width, height: frame size (px); fps: nominal frame rate; n_frames: frame count from the
        container (may be approximate, 0 where unknown).
    """

    path: Path
    width: int
    height: int
    fps: float
    n_frames: int


@dataclass(frozen=True)
class Frame:
    """One decoded frame: index in the video, timestamp (s), grey image [H, W] uint8."""

    index: int
    time: float
    gray: np.ndarray


def probe(path: Path) -> VideoInfo:
    """Open a video and read its header; a missing file or unreadable video is a BadInput."""
    path = require_file(path, "video", "check the path")
    if path.stat().st_size == 0:
        raise BadInput(f"video {path} is empty (0 bytes)", "pass a complete video file")
    still = _not_a_video(path)
    if still:  # OpenCV reads a still image as a video of one frame, then "1 frame(s) in the window"
        raise BadInput(f"{path} is {still}, not a video", "pass the video file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            if _is_text(path):  # after OpenCV: a Y4M's header is text, and its dark frames decode as such
                raise BadInput(f"{path} is a text file, not a video", "pass the video file")
            raise BadInput(f"cannot open {path} as a video: not a video (audio only?), a file cut short (an mp4 "
                           "whose index is lost), or a codec OpenCV cannot read",
                           "convert it, e.g. `ffmpeg -i IN -c:v libx264 OUT.mp4` (a file without a video stream "
                           "cannot be)")
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    finally:
        cap.release()
    if w <= 0 or h <= 0:
        raise BadInput(f"cannot read the frame size of {path}: the video stream is unreadable",
                       "convert it, e.g. `ffmpeg -i IN -c:v libx264 OUT.mp4`")
    return VideoInfo(path=path, width=w, height=h, fps=fps, n_frames=max(n, 0))


_STILLS_AND_SOUNDS = ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"), (b"GIF8", "a GIF image"),
                      (b"ID3", "an audio file (MP3)"), (b"fLaC", "an audio file (FLAC)"))  # (Ogg may hold video)


def _not_a_video(path: Path) -> str | None:
    """What the file is where its first bytes say it is an image, a sound or one of crowdflow's own files (a
    flow.h5 passed to extract), not a video; else None. Text is told only where OpenCV cannot open the file
    (`_is_text`): a Y4M video starts with a text header."""
    from crowdflow.io.kinds import describe_kind, sniff

    with open(path, "rb") as f:
        head = f.read(16)
    if head[:4] == b"RIFF" and head[8:12] == b"WAVE":
        return "an audio file (WAV)"
    kind = sniff(path)
    if kind in ("hdf5", "netcdf3", "zip", "pickle", "sqlite"):
        return describe_kind(kind)
    return next((what for magic, what in _STILLS_AND_SOUNDS if head.startswith(magic)), None)


def _is_text(path: Path) -> bool:
    from crowdflow.io.kinds import sniff

    with open(path, "rb") as f:
        return sniff(path) == "text" and b"\x00" not in f.read(4096)


def check_frame_rate(info: VideoInfo) -> VideoInfo:
    """BadInput where the container's frame rate lies outside FPS_RANGE (a broken header: every speed measured
    from the video would be off by its factor); the info unchanged otherwise."""
    check_range(f"video {info.path.name}: its frame rate of", info.fps, FPS_RANGE, unit="frames per second",
                hint="re-encode it with its real frame rate (e.g. `ffmpeg -r 25 -i IN -c:v libx264 OUT.mp4`)")
    return info


def probe_rated(path: Path) -> VideoInfo:
    """`probe`, then `check_frame_rate`: a video to measure motion in (extract), whose rate every speed rests on."""
    return check_frame_rate(probe(path))


MIN_FRAMES = 2  # a flow is between two frames


def check_frames(info: VideoInfo) -> None:
    """BadInput where the video has fewer than MIN_FRAMES frames: no flow can be extracted from it.

    The container's count is trusted where it says enough; else (0: unknown, or 1) the frames are decoded
    and counted, MIN_FRAMES at most."""
    if info.n_frames >= MIN_FRAMES:
        return
    cap = cv2.VideoCapture(str(info.path))
    try:
        n = 0
        while n < MIN_FRAMES and cap.grab():
            n += 1
    finally:
        cap.release()
    if n < MIN_FRAMES:
        raise BadInput(f"video {info.path.name} has {n} frame(s): no flow can be extracted from fewer than "
                       f"{MIN_FRAMES}", "pass a video of several frames (a few seconds)")


SEEK_TOLERANCE = 0.25  # frames: how far a timestamp may be from where a constant rate puts it


@dataclass(frozen=True)
class SeekIndex:
    """Where frame k of a constant-frame-rate video is: at t0 + k / fps (s).

    Attributes:
        t0: timestamp of frame 0 (s); fps: the nominal rate; n_frames: the container's frame count.
    """

    t0: float
    fps: float
    n_frames: int

    def time_of(self, k: int) -> float:
        return self.t0 + k / self.fps

    def fits(self, k: int, t: float) -> bool:
        """Whether a frame numbered k with timestamp t (s) sits where the constant rate puts it."""
        return bool(np.isfinite(t)) and abs(t - self.time_of(k)) <= SEEK_TOLERANCE / self.fps


def _read_at(cap: cv2.VideoCapture, k: int) -> float | None:
    """Seek to frame k and read it: its timestamp (s), or None where OpenCV lands elsewhere or fails."""
    if k > 0 and not cap.set(cv2.CAP_PROP_POS_FRAMES, k):
        return None
    if k > 0 and int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) != k:
        return None
    ok = cap.grab()
    return cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if ok else None


def seek_index(info: VideoInfo) -> SeekIndex | None:
    """A SeekIndex where seeking by frame number can be trusted, else None (then decode from the start).

    Trusted where the container gives a frame count and a rate, frame 1 and the last frame have
    the timestamps a constant rate gives them, and no frame follows the last one.
    """
    if info.n_frames < 2 or not info.fps > 0:
        return None
    cap = cv2.VideoCapture(str(info.path))
    try:
        t0 = _read_at(cap, 0)
        ok = cap.grab()
        t1 = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if ok else None
        if t0 is None or t1 is None:
            return None
        index = SeekIndex(t0=t0, fps=info.fps, n_frames=info.n_frames)
        last = info.n_frames - 1
        t_last = _read_at(cap, last)
        if not index.fits(1, t1) or t_last is None or not index.fits(last, t_last) or cap.grab():
            return None
        return index
    finally:
        cap.release()


def first_frame_at(info: VideoInfo, index: SeekIndex, t: float) -> int | None:
    """The first frame whose timestamp is at or after t (s), by a seek just before it (None: seek failed)."""
    k = max(0, int(np.floor((t - index.t0) * index.fps)) - 2)
    cap = cv2.VideoCapture(str(info.path))
    try:
        got = _read_at(cap, k)
        while got is not None:
            if not index.fits(k, got):
                return None
            if got >= t - 1e-9:
                return k
            ok = cap.grab()
            got = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if ok else None
            k += 1
        return None
    finally:
        cap.release()


def _to_gray(bgr: np.ndarray, scale: float) -> np.ndarray:
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
    if scale != 1.0:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return gray


class FrameStream:
    """Frames of [start, start + duration) s, grey and rescaled, decoded in a background thread.

    After iteration, `n_read` says how far into the video frames were read (frames decoded, and
    those a seek skipped), `n_decoded` how many were decoded, and `timestamps_ok` whether the container's timestamps were usable (else
    the nominal fps was used).

    seek_to: the first frame to decode, reached by a seek where `seek` (a `seek_index`) trusts it
        and OpenCV lands on that frame with its expected timestamp; else (and with 0) decoding
        starts at frame 0. `seeked` says, before the first frame is yielded, which happened.
    """

    def __init__(self, info: VideoInfo, *, start: float = 0.0, duration: float | None = None,
                 scale: float = 1.0, queue_size: int = 8, seek_to: int = 0,
                 seek: SeekIndex | None = None) -> None:
        self.info = info
        self.start = start
        self.end = None if duration is None else start + duration
        self.scale = scale
        self.seek_to = seek_to if seek is not None else 0
        self.seek = seek
        self.seeked = False
        self.n_read = 0
        self.n_decoded = 0
        self.timestamps_ok = True
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._error: BaseException | None = None

    def _fallback_time(self, index: int) -> float:
        return index / self.info.fps if self.info.fps > 0 else float(index)

    def _open(self) -> tuple[cv2.VideoCapture, int]:
        """The capture and the number of its next frame: seek_to where OpenCV's seek lands there, else 0."""
        cap = cv2.VideoCapture(str(self.info.path))
        k = self.seek_to
        if k > 0 and cap.set(cv2.CAP_PROP_POS_FRAMES, k) and int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) == k:
            self.seeked = True
            self.n_read = k
            return cap, k
        if k > 0:  # decode from the start
            cap.release()
            cap = cv2.VideoCapture(str(self.info.path))
        return cap, 0

    def _read(self) -> None:
        cap = None
        last_t = -np.inf
        try:
            if self.seek_to > 0 and self.seek_to >= self.seek.n_frames:  # past the last frame (the count is checked)
                self.seeked, self.n_read = True, self.seek.n_frames
                return
            cap, index = self._open()
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    if self.seeked and index == self.seek_to:  # nothing yielded yet: decode from the start
                        cap.release()
                        self.seeked, self.seek_to, self.n_read = False, 0, 0
                        cap, index = self._open()
                        continue
                    break
                self.n_read += 1
                self.n_decoded += 1
                t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
                if self.seeked and index == self.seek_to and not self.seek.fits(index, t):
                    cap.release()  # landed off the constant rate's frame, nothing yielded yet
                    self.seeked, self.seek_to, self.n_read = False, 0, 0
                    cap, index = self._open()
                    continue
                if not self.timestamps_ok or not np.isfinite(t) or t <= last_t or (index > 0 and t == 0.0):
                    self.timestamps_ok = False
                    t = self._fallback_time(index)
                last_t = t
                if t >= self.start - 1e-9 and (self.end is None or t < self.end - 1e-9):
                    self._q.put(Frame(index=index, time=t, gray=_to_gray(bgr, self.scale)))
                elif self.end is not None and t >= self.end:
                    break
                index += 1
        except BaseException as exc:  # surfaced to the consumer
            self._error = exc
        finally:
            if cap is not None:
                cap.release()
            self._q.put(None)

    def __iter__(self) -> Iterator[Frame]:
        thread = threading.Thread(target=self._read, daemon=True)
        thread.start()
        try:
            while (item := self._q.get()) is not None:
                yield item
        finally:
            self._stop.set()
            while thread.is_alive():  # drain so the reader can finish
                try:
                    self._q.get(timeout=0.1)
                except queue.Empty:
                    pass
            thread.join()
        if self._error is not None:
            raise self._error


SEEK_SAMPLES_FROM = 50  # frames between samples from which a seek to each beats decoding them all


def _sample_by_seeking(info: VideoInfo, *, places: range, start: float, end: float | None,
                       scale: float) -> list[np.ndarray] | None:
    """The window frames at `places` (window frame numbers) by one seek each, or None where a seek
    cannot be trusted (`seek_index`) or lands off its frame: then the caller decodes them in order."""
    index = seek_index(info)
    first = None if index is None else (0 if start <= 0 else first_frame_at(info, index, start))
    if first is None:
        return None
    cap = cv2.VideoCapture(str(info.path))
    kept: list[np.ndarray] = []
    try:
        for j in places:
            k = first + j
            if k >= index.n_frames:
                break
            if k > 0 and (not cap.set(cv2.CAP_PROP_POS_FRAMES, k) or int(round(cap.get(cv2.CAP_PROP_POS_FRAMES))) != k):
                return None
            ok, bgr = cap.read()
            t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if ok else float("nan")
            if not ok or bgr is None or not index.fits(k, t):
                return None
            if end is not None and t >= end - 1e-9:
                break
            kept.append(_to_gray(bgr, scale))
    finally:
        cap.release()
    return kept


def sample_frames(info: VideoInfo, *, n: int, start: float = 0.0, duration: float | None = None,
                  scale: float = 1.0) -> np.ndarray:
    """Up to n grey frames spread evenly over the window, [n, H, W] uint8: window frames 0, every,
    2 every, ... Reached by one seek each where the samples are far apart (SEEK_SAMPLES_FROM) and
    the video can be sought (`seek_index`), else decoded in order: the same frames either way.

    Only n frames are kept at a time; used for the background estimate.
    """
    if info.n_frames > 0 and info.fps > 0:
        left = max(0, info.n_frames - int(round(start * info.fps)))  # frames from `start` to the end
        total = left if duration is None else min(left, int(np.ceil(duration * info.fps)) + 1)
    else:
        total = 0
    every = max(1, total // n) if total else 1
    if total and every >= SEEK_SAMPLES_FROM:
        got = _sample_by_seeking(info, places=range(0, n * every, every), start=start,
                                 end=None if duration is None else start + duration, scale=scale)
        if got is not None:
            return np.stack(got) if got else np.zeros((0, 1, 1), np.uint8)
    kept: list[np.ndarray] = []
    for k, fr in enumerate(FrameStream(info, start=start, duration=duration, scale=scale)):
        if k % every == 0:
            kept.append(fr.gray)
            if len(kept) >= n and total:
                break
        if not total and len(kept) > 4 * n:  # unknown length: thin out as we go
            kept = kept[::2]
            every *= 2
    return np.stack(kept) if kept else np.zeros((0, 1, 1), np.uint8)
