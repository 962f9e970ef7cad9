"""Streaming video frames with their container timestamps (OpenCV), memory bounded.

Frames are decoded in a background thread (OpenCV releases the GIL while decoding) into a small
queue, so decoding overlaps the flow computation and memory stays at a few frames whatever
the video's length.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from crowdflow.errors import BadInput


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
    path = Path(path)
    if not path.exists():
        raise BadInput(f"video not found: {path}", "check the path")
    if not path.is_file():
        raise BadInput(f"{path} is not a file", "pass a video file (mp4, avi, ...)")
    if path.stat().st_size == 0:
        raise BadInput(f"video {path} is empty (0 bytes)", "pass a complete video file")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise BadInput(f"cannot open {path} as a video: not a video, or a codec OpenCV cannot read",
                           "convert it, e.g. `ffmpeg -i IN -c:v libx264 OUT.mp4`")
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


def _to_gray(bgr: np.ndarray, scale: float) -> np.ndarray:
    gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY) if bgr.ndim == 3 else bgr
    if scale != 1.0:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return gray


class FrameStream:
    """Frames of [start, start + duration) s, grey and rescaled, decoded in a background thread.

    After iteration, `n_read` says how many frames were decoded in total and `timestamps_ok`
    whether the container's timestamps were usable (else the nominal fps was used).
    """

    def __init__(self, info: VideoInfo, *, start: float = 0.0, duration: float | None = None,
                 scale: float = 1.0, queue_size: int = 8) -> None:
        self.info = info
        self.start = start
        self.end = None if duration is None else start + duration
        self.scale = scale
        self.n_read = 0
        self.timestamps_ok = True
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._stop = threading.Event()
        self._error: BaseException | None = None

    def _fallback_time(self, index: int) -> float:
        return index / self.info.fps if self.info.fps > 0 else float(index)

    def _read(self) -> None:
        cap = cv2.VideoCapture(str(self.info.path))
        last_t = -np.inf
        try:
            index = 0
            while not self._stop.is_set():
                ok, bgr = cap.read()
                if not ok or bgr is None:
                    break
                self.n_read += 1
                t = cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0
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


def sample_frames(info: VideoInfo, *, n: int, start: float = 0.0, duration: float | None = None,
                  scale: float = 1.0) -> np.ndarray:
    """Up to n grey frames spread evenly over the window, [n, H, W] uint8 (decodes sequentially).

    Only n frames are kept at a time; used for the background estimate.
    """
    if info.n_frames > 0 and info.fps > 0:
        left = max(0, info.n_frames - int(round(start * info.fps)))  # frames from `start` to the end
        total = left if duration is None else min(left, int(np.ceil(duration * info.fps)) + 1)
    else:
        total = 0
    every = max(1, total // n) if total else 1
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
