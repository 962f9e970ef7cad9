"""`flow.h5`: dense optical flow per frame pair (h5py).

Layout (README "Files"): dataset `flow` [n_pairs, H, W, 2] (u, v) in px per
frame, float16 on disk, one chunk per frame, compressed by the codec named in the `codec`
attribute (crowdflow.io.codecs: Blosc-LZ4 by default, gzip + shuffle the portable one); datasets `time` [n_pairs] (s, first
frame of each pair), `frame` [n_pairs] and `dt` [n_pairs] (s per frame over the pair, for
variable frame rates); optional `mask` [n_pairs, H, W] uint8 (bit 0, 1: crowd pixel; bit 1, 2: a body
shows there, where the attribute `mask_body` is 1); attributes `fps`, `units`, `method`, `params` (JSON), `source_sha`,
`source_name`, `crowdflow_version`.
Frames that could not be computed are NaN, never silently zero.

Writing rounds, casts and compresses each chunk in a background thread (numpy's cast, zlib and
Blosc release the GIL), so HDF5 output overlaps the flow computation. `copy_chunks` moves
compressed chunks from one file to another unchanged (joining extract's segments).
"""

from __future__ import annotations

import json
import queue
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from crowdflow import __version__
from crowdflow.errors import BadInput, require_file
from crowdflow.io import names as N
from crowdflow.io.codecs import DEFAULT_CODEC, get_codec
from crowdflow.io.framerate import first_out_of_order, fps_from
from crowdflow.limits import FPS_RANGE, check_range

# Flow is rounded to 1/128 px before float16 (error <= 0.004 px, far below any flow method's
# 0.08 px end-point error): the shuffled bytes then compress 3x better and 3x faster
# (measured on vtest.avi: 35 ms -> 10 ms per 768 x 576 frame with deflate's RLE strategy).
FLOW_QUANTUM = 1.0 / 128.0


_ROUNDER = np.float32(1.5 * 2**16)  # x + R - R rounds float32 x to a multiple of 2**-7 (half to even)


def _to_float16(a: np.ndarray) -> np.ndarray:
    """float32 -> float16 through torch, in slices below torch's parallel grain (32768 elements):
    0.4 ms of CPU per 768 x 576 x 2 frame, against numpy's 2-3 ms and torch's own threads' spinning."""
    import torch

    src = torch.from_numpy(np.ascontiguousarray(a).reshape(-1))
    out = torch.empty(src.shape, dtype=torch.float16)
    for s in range(0, src.numel(), _SLICE):
        out[s:s + _SLICE].copy_(src[s:s + _SLICE])
    return out.numpy().reshape(a.shape)


_SLICE = 32768


def quantize_flow(flow: np.ndarray) -> np.ndarray:
    """Round flow to FLOW_QUANTUM px and cast to float16 (NaN stays NaN).

    Equal to round(flow / FLOW_QUANTUM) * FLOW_QUANTUM (half to even) for |flow| < 2**15 px.
    """
    a = np.add(np.asarray(flow, np.float32), _ROUNDER)
    a -= _ROUNDER
    return _to_float16(a)


class FlowWriter:
    """Append flow frames to a new flow.h5, compressing in a background thread.

    Use as a context manager; `append` one frame pair at a time; memory stays bounded by the
    queue (a few frames). codec: a name of crowdflow.io.codecs.CODECS.
    """

    def __init__(self, path: Path, *, height: int, width: int, fps: float, method: str,
                 params: dict[str, Any], source_sha: str, source_name: str, with_mask: bool = False,
                 extra_attrs: dict[str, Any] | None = None, queue_size: int = 4,
                 codec: str = DEFAULT_CODEC) -> None:
        self.path = Path(path)
        self.h, self.w = height, width
        self.codec = get_codec(codec)
        # no chunk cache: each chunk is written once, straight to disk, so a write error (a full
        # disk) surfaces in append / close rather than in a later flush when h5py frees the file
        self.f = h5py.File(self.path, "w", rdcc_nbytes=0)
        self.flow = self.f.create_dataset(
            N.H5_FLOW, shape=(0, height, width, 2), maxshape=(None, height, width, 2), dtype="f2",
            chunks=(1, height, width, 2), **self.codec.dataset_options())
        self.flow.attrs[N.H5_ATTR_UNITS] = N.FLOW_UNITS
        self.flow.attrs["quantum"] = FLOW_QUANTUM
        self.mask = None
        if with_mask:
            self.mask = self.f.create_dataset(
                N.H5_MASK, shape=(0, height, width), maxshape=(None, height, width), dtype="u1",
                chunks=(1, height, width), **self.codec.dataset_options())
        attrs = {N.H5_ATTR_FPS: float(fps), N.H5_ATTR_UNITS: N.FLOW_UNITS, N.H5_ATTR_METHOD: method,
                 N.H5_ATTR_PARAMS: json.dumps(params, sort_keys=True), N.H5_ATTR_SOURCE_SHA: source_sha,
                 N.H5_ATTR_SOURCE_NAME: source_name, N.H5_ATTR_VERSION: __version__,
                 N.H5_ATTR_CODEC: self.codec.name}
        attrs.update(extra_attrs or {})
        for k, v in attrs.items():
            self.f.attrs[k] = v
        self.times: list[float] = []
        self.frames: list[int] = []
        self.dts: list[float] = []
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                return
            if self._error is not None:
                continue
            try:
                i, flow, mask = item
                if callable(mask):  # a deferred mask, computed here off the main thread
                    mask = mask()
                # every HDF5 call of the pairs in this one thread, in one order: where the chunks and
                # their index land in the file does not depend on how the two threads interleave
                self.flow.resize(i + 1, axis=0)
                if self.mask is not None:
                    self.mask.resize(i + 1, axis=0)
                self.codec.write(self.flow, i, quantize_flow(flow))
                if mask is not None and self.mask is not None:
                    self.codec.write(self.mask, i, mask.astype(np.uint8))
            except BaseException as exc:  # surfaced in append / close
                self._error = exc

    def append(self, flow: np.ndarray, *, time: float, frame: int, dt: float, mask: np.ndarray | None = None) -> None:
        """Add one pair: flow [H, W, 2] px/frame (NaN where not computed).

        mask: [H, W] crowd mask, or a no-argument callable returning it (computed in the writer
        thread, overlapping the next flow computation).
        """
        if self._error is not None:
            raise self._error
        i = len(self.times)
        self.times.append(float(time))
        self.frames.append(int(frame))
        self.dts.append(float(dt))
        self._q.put((i, flow, mask))

    def close(self, attrs: dict[str, Any] | None = None) -> None:
        """Finish the file: the pairs written, then `attrs` (file attributes known only now) and the
        time, frame and dt arrays, all after the writer thread is done (the same bytes every run)."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        try:
            if self._error is not None:
                raise self._error
            for k, v in (attrs or {}).items():
                self.f.attrs[k] = v
            t = self.f.create_dataset(N.H5_TIME, data=np.asarray(self.times, dtype="f8"))
            t.attrs[N.H5_ATTR_UNITS] = "s"
            self.f.create_dataset(N.H5_FRAME, data=np.asarray(self.frames, dtype="i8"))
            d = self.f.create_dataset(N.H5_DT, data=np.asarray(self.dts, dtype="f8"))
            d.attrs[N.H5_ATTR_UNITS] = "s"
        finally:
            self.f.close()

    def __enter__(self) -> FlowWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is not None:
            self._q.put(None)
            self._thread.join()
            self.f.close()
        else:
            self.close()


@dataclass
class FlowFile:
    """An open, validated flow.h5 (read-only). Frames are read one at a time.

    Attributes:
        n: number of pairs; height, width: frame size (px); fps: nominal frames per second.
        time, frame, dt: [n] arrays; attrs: all file attributes.
    """

    path: Path
    h5: h5py.File
    n: int
    height: int
    width: int
    fps: float
    time: np.ndarray
    frame: np.ndarray
    dt: np.ndarray
    attrs: dict[str, Any]

    @property
    def has_mask(self) -> bool:
        return N.H5_MASK in self.h5

    def read(self, i: int) -> np.ndarray:
        """Pair i as float32 [H, W, 2] px/frame."""
        return self.h5[N.H5_FLOW][i].astype(np.float32)

    def read_mask(self, i: int) -> np.ndarray:
        """Pair i's crowd mask, bool [H, W]."""
        return (self.h5[N.H5_MASK][i] & 1).astype(bool)

    @property
    def has_body(self) -> bool:
        """Whether the mask marks the persons' bodies too (its bit 1, `crowdflow.flow.mask.body_silhouette`)."""
        return self.has_mask and bool(int(self.attrs.get(N.H5_ATTR_MASK_BODY, 0)))

    def velocity(self, i: int) -> np.ndarray:
        """Pair i in px/s, float32 [H, W, 2]."""
        return self.read(i) / np.float32(self.dt[i])

    def close(self) -> None:
        self.h5.close()

    def __enter__(self) -> FlowFile:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_flow(path: Path) -> FlowFile:
    """Open and validate a flow.h5; a file of another layout is a BadInput naming what is wrong."""
    path = require_file(path, "flow file", "run `crowdflow extract VIDEO` to make one")
    from crowdflow.io.kinds import require_kind

    require_kind(path, "flow")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        raise BadInput(f"{path} is not an HDF5 file ({exc})", "pass a flow.h5 written by `crowdflow extract`") from exc
    try:
        hint = "pass a flow.h5 written by `crowdflow extract`"
        if N.H5_FLOW not in h5 or N.H5_TIME not in h5:
            raise BadInput(f"{path} has no '{N.H5_FLOW}' and '{N.H5_TIME}' datasets: not a crowdflow flow file", hint)
        for name in (N.H5_FLOW, N.H5_TIME, N.H5_FRAME, N.H5_DT, N.H5_MASK):
            if name in h5 and not isinstance(h5[name], h5py.Dataset):  # a group: 'Group' has no attribute 'ndim'
                raise BadInput(f"{path}: '{name}' is a group, not a dataset", hint)
        flow = h5[N.H5_FLOW]
        if not np.issubdtype(flow.dtype, np.number) or np.issubdtype(flow.dtype, np.complexfloating):
            raise BadInput(f"{path}: dataset '{N.H5_FLOW}' holds {flow.dtype}, not real numbers (px per frame)", hint)
        if N.H5_MASK in h5 and not np.issubdtype(h5[N.H5_MASK].dtype, np.integer):  # its bits: bitwise_and failed
            raise BadInput(f"{path}: dataset '{N.H5_MASK}' holds {h5[N.H5_MASK].dtype}, not the uint8 crowd bits "
                           "extract writes", hint + " (or remove the mask and grid with --mask none)")
        if not _is_flag(h5.attrs.get(N.H5_ATTR_MASK_BODY, 0)):
            raise BadInput(f"{path}: attribute {N.H5_ATTR_MASK_BODY} = {h5.attrs[N.H5_ATTR_MASK_BODY]!r} is not 0 or 1",
                           hint)
        for name in (N.H5_TIME, N.H5_FRAME, N.H5_DT):  # strings there failed in numpy's isfinite, exit 1
            if name in h5 and not np.issubdtype(h5[name].dtype, np.number):
                raise BadInput(f"{path}: '{name}' holds {h5[name].dtype}, not numbers"
                               + (" (seconds)" if name != N.H5_FRAME else ""), hint)
        if flow.ndim != 4 or flow.shape[-1] != 2:
            raise BadInput(f"{path}: dataset '{N.H5_FLOW}' has shape {flow.shape}, expected [n, H, W, 2]", hint)
        n = flow.shape[0]
        if n == 0:
            raise BadInput(f"{path} holds no flow frames", "extract from a video with at least two frames")
        time = h5[N.H5_TIME][()]
        if time.shape != (n,):
            raise BadInput(f"{path}: '{N.H5_TIME}' has {time.shape} values for {n} flow frames", hint)
        fps = fps_from(h5.attrs, time, where=str(path))
        check_range(f"{path}: its frame rate of", fps, FPS_RANGE, unit="frames per second",  # 1e308 overflowed
                    hint="set the video's frame rate as the 'fps' attribute, or extract the flow again")
        frame = h5[N.H5_FRAME][()] if N.H5_FRAME in h5 else np.arange(n)
        dt = h5[N.H5_DT][()] if N.H5_DT in h5 else np.full(n, 1.0 / fps)
        if np.shape(dt) != (n,) or not (np.all(np.isfinite(dt)) and np.all(dt > 0)):
            raise BadInput(f"{path}: '{N.H5_DT}' (seconds per pair) must be {n} finite values > 0, "
                           "a zero or NaN step makes infinite velocities", hint)
        if np.shape(frame) != (n,):
            raise BadInput(f"{path}: '{N.H5_FRAME}' has {np.shape(frame)} values for {n} flow frames", hint)
        if N.H5_MASK in h5 and h5[N.H5_MASK].shape != flow.shape[:3]:
            raise BadInput(f"{path}: dataset '{N.H5_MASK}' has shape {h5[N.H5_MASK].shape} for flow frames of "
                           f"{flow.shape[:3]}", hint)
        if not np.all(np.isfinite(time)) or (n > 1 and not np.all(np.diff(time) > 0)):
            raise BadInput(f"{path}: '{N.H5_TIME}' is not finite and increasing", hint)
        k = first_out_of_order(frame)  # a repeated frame gridded with exit 0
        if k is not None:
            raise BadInput(f"{path}: '{N.H5_FRAME}' is not finite and increasing (pair {k}: video frame "
                           f"{float(frame[k]):g})", hint)
        check_rates(fps, time, frame, dt, where=str(path), hint=hint)
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in h5.attrs.items()}
        return FlowFile(path=path, h5=h5, n=n, height=flow.shape[1], width=flow.shape[2], fps=fps, time=time,
                        frame=frame, dt=dt, attrs=attrs)
    except BaseException:
        h5.close()
        raise


def _is_flag(value: Any) -> bool:
    """Whether an attribute is 0 or 1 (an int, float or bool of HDF5's), not `'yes'` (int() of it failed, exit 1)."""
    try:
        return float(value) in (0.0, 1.0)
    except (TypeError, ValueError):
        return False


RATE_FACTOR = 100.0  # how much shorter than the nominal 1 / fps a pair's dt may be (a variable rate's bursts)


def check_rates(fps: float, time: np.ndarray, frame: np.ndarray, dt: np.ndarray, *, where: str, hint: str) -> None:
    """BadInput where a flow's clocks contradict each other: its median time step per video frame ([n] time s, [n]
    frame index, increasing) more than a factor 2 from 1 / fps, or a pair's dt [n] (s per frame) under 1 / fps /
    RATE_FACTOR or longer than the whole recording (a pair across a gap in the timestamps is as long as the gap).
    A hand-made file with fps 1000 over times 0.1 s apart gridded velocities 100 times too large, exit 0."""
    span = float(time[-1] - time[0]) if len(time) > 1 else 0.0
    if len(time) > 1:  # frames increase (open_flow checks that first)
        step = float(np.median(np.diff(time) / np.diff(np.asarray(frame, dtype=np.float64))))  # s per video frame
        if not 0.5 <= step * fps <= 2.0:
            raise BadInput(f"{where}: its time axis steps {step:.3g} s per video frame ({1 / step:.3g} fps), "
                           f"but its fps says {fps:g}", hint + " (or set the 'fps' attribute to the "
                           "video's frame rate)")
    longest = max(span, 1.0 / fps) * 2.0  # a stride's pair past the last time, at the most
    bad = np.flatnonzero((dt > longest) | (dt < 1.0 / (RATE_FACTOR * fps)))  # no product: 1e308 overflows
    if bad.size:
        k = int(bad[0])
        raise BadInput(f"{where}: '{N.H5_DT}' of pair {k} is {dt[k]:.3g} s per frame, against the {1 / fps:.3g} s "
                       f"of its {fps:g} fps over {span:.3g} s of time", hint)


def join_flow_files(parts: list[Path], out: Path, *, after_each=None, drop_attrs: tuple[str, ...] = ()) -> int:
    """Concatenate flow.h5 files of one video (extract's segments, in order) into `out`.

    Compressed chunks are copied unchanged (read_direct_chunk / write_direct_chunk), so the
    joined flow is byte-equal to the parts' and no chunk is decoded. Attributes are the first
    part's; every part must have the same frame size, codec and mask. after_each(path) is called
    once a part is copied (e.g. to delete it); drop_attrs: file attributes not carried over.
    Returns the number of pairs.
    """
    parts = [Path(p) for p in parts]
    if not parts:
        raise BadInput("no flow segments to join", "extract at least one segment")
    with h5py.File(parts[0], "r") as first:
        attrs = {k: v for k, v in first.attrs.items() if k not in drop_attrs}
        shape = first[N.H5_FLOW].shape[1:]
        with_mask = N.H5_MASK in first
        flow_attrs = dict(first[N.H5_FLOW].attrs)
    codec = get_codec(str(attrs.get(N.H5_ATTR_CODEC, "gzip")))
    times, frames, dts = [], [], []
    with h5py.File(out, "w", rdcc_nbytes=0) as f:
        for k, v in attrs.items():
            f.attrs[k] = v
        flow = f.create_dataset(N.H5_FLOW, shape=(0, *shape), maxshape=(None, *shape), dtype="f2",
                                chunks=(1, *shape), **codec.dataset_options())
        for k, v in flow_attrs.items():
            flow.attrs[k] = v
        mask = (f.create_dataset(N.H5_MASK, shape=(0, *shape[:2]), maxshape=(None, *shape[:2]), dtype="u1",
                                 chunks=(1, *shape[:2]), **codec.dataset_options()) if with_mask else None)
        n = 0
        for part in parts:
            with h5py.File(part, "r") as g:
                src = g[N.H5_FLOW]
                if src.shape[1:] != shape or (N.H5_MASK in g) != with_mask or g.attrs.get(N.H5_ATTR_CODEC) != codec.name:
                    raise BadInput(f"flow segment {part.name} does not match {parts[0].name} (size, mask or codec)",
                                   "extract the segments with the same parameters")
                m = src.shape[0]
                flow.resize(n + m, axis=0)
                if mask is not None:
                    mask.resize(n + m, axis=0)
                for i in range(m):
                    fm, data = src.id.read_direct_chunk((i, 0, 0, 0))
                    flow.id.write_direct_chunk((n + i, 0, 0, 0), data, fm)
                    if mask is not None:
                        fm, data = g[N.H5_MASK].id.read_direct_chunk((i, 0, 0))
                        mask.id.write_direct_chunk((n + i, 0, 0), data, fm)
                times.append(g[N.H5_TIME][()])
                frames.append(g[N.H5_FRAME][()])
                dts.append(g[N.H5_DT][()])
                n += m
            if after_each is not None:
                after_each(part)
        t = f.create_dataset(N.H5_TIME, data=np.concatenate(times).astype("f8"))
        t.attrs[N.H5_ATTR_UNITS] = "s"
        f.create_dataset(N.H5_FRAME, data=np.concatenate(frames).astype("i8"))
        d = f.create_dataset(N.H5_DT, data=np.concatenate(dts).astype("f8"))
        d.attrs[N.H5_ATTR_UNITS] = "s"
    return n


def write_flow(path: Path, flow: np.ndarray, *, time: np.ndarray, fps: float, method: str = "truth",
               params: dict | None = None, source_sha: str = "", source_name: str = "",
               mask: np.ndarray | None = None, dt: np.ndarray | None = None, codec: str = DEFAULT_CODEC,
               frame: np.ndarray | None = None) -> None:
    """Write a whole flow array [n, H, W, 2] (px/frame) at once (ground truth, tests); frame: the video frame of
    each pair [n] (default 0, 1, 2, ...: one pair per frame)."""
    n, h, w, _ = flow.shape
    dt = np.full(n, 1.0 / fps) if dt is None else dt
    frame = np.arange(n) if frame is None else frame
    with FlowWriter(path, height=h, width=w, fps=fps, method=method, params=params or {}, source_sha=source_sha,
                    source_name=source_name, with_mask=mask is not None, codec=codec) as wr:
        for i in range(n):
            wr.append(flow[i], time=float(time[i]), frame=int(frame[i]), dt=float(dt[i]),
                      mask=None if mask is None else mask[i])
