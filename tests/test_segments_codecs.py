"""flow.h5 codecs (round trips, h5dump with hdf5plugin's filters, the cache key) and segmented extract
(resume after a failure and after a SIGKILL of the process, byte-equal flow, early refusal of a too-small disk, a real VFR file)."""

from __future__ import annotations

import inspect
import math
import os
import re
import shutil
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from crowdflow.cache.store import Store
from crowdflow.errors import BadInput
from crowdflow.flow import extract as fx
from crowdflow.flow import segments as fs
from crowdflow.flow.extract import ExtractParams, PairStream, compute_flow
from crowdflow.flow.methods import FlowMethod
from crowdflow.flow.video import probe
from crowdflow.io.codecs import CODECS, plugin_path
from crowdflow.io.flowfile import open_flow, quantize_flow, write_flow
from crowdflow.stages import extract as stage
from crowdflow.stages import run
from tests.conftest import textured


def _flow(n=4, h=24, w=32, seed=0) -> np.ndarray:
    f = (np.random.default_rng(seed).normal(size=(n, h, w, 2)) * 3).astype(np.float32)
    f[2, 3:5, 4:9] = np.nan  # not computed: stays NaN through every codec
    return f


@pytest.mark.parametrize("codec", list(CODECS))
def test_every_codec_writes_and_reads_back_the_same_flow(tmp_path, codec):
    flow = _flow()
    mask = flow[..., 0] > 0
    path = tmp_path / f"{codec}.h5"
    write_flow(path, flow, time=np.arange(4) / 10, fps=10, mask=mask, codec=codec)
    with open_flow(path) as f:
        assert f.attrs["codec"] == codec
        for i in range(4):
            back = f.h5["flow"][i]
            assert np.array_equal(back.view(np.uint16), quantize_flow(flow[i]).view(np.uint16))
            assert np.array_equal(f.read_mask(i), mask[i])


def test_quantize_is_round_to_the_quantum():
    x = np.random.default_rng(1).normal(size=(1000, 2)).astype(np.float32) * 50
    x[::97] = np.float32(0.5 / 128) * np.arange(1, 12)[:, None][: len(x[::97])]  # ties: half to even
    ref = (np.round(x * 128) / 128).astype(np.float16)
    assert np.array_equal(quantize_flow(x).view(np.uint16), ref.view(np.uint16))


@pytest.mark.skipif(shutil.which("h5dump") is None, reason="h5dump not installed (apt install hdf5-tools)")
@pytest.mark.parametrize("codec", list(CODECS))
def test_h5dump_reads_every_codec_with_the_plugin_path(tmp_path, codec):
    flow = _flow()
    path = tmp_path / f"{codec}.h5"
    write_flow(path, flow, time=np.arange(4) / 10, fps=10, codec=codec)
    env = {**os.environ, "HDF5_PLUGIN_PATH": plugin_path()}
    r = subprocess.run(["h5dump", "-d", "/flow", "-s", "1,0,0,0", "-c", "1,1,3,2", str(path)],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode == 0, r.stderr
    data = r.stdout.split("DATA {", 1)[1].split("}", 1)[0]
    values = [float(v) for v in re.findall(r"-?\d+\.?\d*(?:e[-+]?\d+)?", re.sub(r"\([\d,]+\):", "", data))]
    assert np.allclose(values, quantize_flow(flow[1, 0, :3]).astype(float).ravel(), atol=1e-4)


def _stage(video: Path, store: Store, **kw):
    return run(stage.SPEC, {"video": video}, stage.Params(**kw), store=store)


def test_codec_is_in_the_cache_key_and_segment_is_not(tmp_path, translation_video):
    video, _ = translation_video
    store = Store(tmp_path / "cache")
    a = _stage(video, store, codec="gzip", mask="none")
    b = _stage(video, store, codec="blosc-lz4", mask="none")
    c = _stage(video, store, codec="gzip", mask="none", segment="0.2s")
    assert a.entry.key != b.entry.key  # a portable gzip file is not a Blosc one
    assert c.cached and c.entry.key == a.entry.key  # the same flow, whatever the segments
    with h5py.File(a.primary) as fa, h5py.File(b.primary) as fb:
        assert fa.attrs["codec"] == "gzip" and fb.attrs["codec"] == "blosc-lz4"
        assert np.array_equal(fa["flow"][()].view(np.uint16), fb["flow"][()].view(np.uint16))


class _CountingFlow:
    """FlowMethod.build replaced: counts flow calls, raises on call number `fail_at`."""

    def __init__(self, fail_at: int | None = None):
        self.calls, self.fail_at = 0, fail_at
        self.real = FlowMethod.build

    def __call__(self, method):
        fn = self.real(method)

        def calc(a, b):
            self.calls += 1
            if self.calls == self.fail_at:
                raise RuntimeError("killed inside a segment")
            return fn(a, b)

        return calc


@pytest.mark.parametrize("mask", ["median", "auto"])
def test_a_failed_segmented_extract_resumes_and_gives_the_same_flow(tmp_path, translation_video, monkeypatch, mask):
    video, _ = translation_video  # 12 frames at 25 fps, stride 2: pairs j = 0..9
    store = Store(tmp_path / "cache")
    kw = dict(segment=0.12, mask=mask, codec="blosc-lz4")  # 3 frames per segment: 4 segments
    failing = _CountingFlow(fail_at=8)  # pair j = 7, inside segment 2
    monkeypatch.setattr(FlowMethod, "build", lambda self: failing(self))
    with pytest.raises(RuntimeError, match="killed inside a segment"):
        _stage(video, store, **kw)
    assert store.latest("extract") is None  # the entry only ever appears complete
    work = list((tmp_path / "cache" / "extract").glob("*/*.work"))
    assert len(work) == 1 and sorted(p.name for p in work[0].glob("segment-*.h5")) == [
        "segment-000000.h5", "segment-000001.h5"]
    resumed = _CountingFlow()
    monkeypatch.setattr(FlowMethod, "build", lambda self: resumed(self))
    sampled = []
    real_sample = fx.sample_frames
    monkeypatch.setattr(fx, "sample_frames", lambda *a, **k: sampled.append(1) or real_sample(*a, **k))
    res = _stage(video, store, **kw)
    assert not sampled  # the resumed run masks with the mask its first run sampled, kept in the work folder
    assert resumed.calls == 10 - 6  # segments 0 and 1 (6 pairs) were not computed again
    assert res.entry.manifest["meta"]["resumed_segments"] == 2 and not work[0].exists()
    whole = tmp_path / "whole.h5"
    compute_flow(video, whole, ExtractParams(**{**kw, "segment": 100.0}), show_progress=False)
    with h5py.File(res.primary) as a, h5py.File(whole) as b:
        for name in ("flow", "mask", "time", "frame", "dt"):
            assert a[name].shape == b[name].shape and a[name][()].tobytes() == b[name][()].tobytes(), name
        assert "segment" not in a.attrs


def test_a_segment_is_a_pure_task_and_the_segments_join(tmp_path, translation_video):
    video, _ = translation_video
    p = ExtractParams(segment=0.12, mask="none")
    parts = [fx.compute_segment(video, p, i, tmp_path / f"s{i}.h5") for i in range(5)]
    assert parts[4] is None and all(q is not None for q in parts[:4])  # 10 pairs in segments of 3
    from crowdflow.io.flowfile import join_flow_files

    join_flow_files(parts[:4], tmp_path / "joined.h5")
    compute_flow(video, tmp_path / "whole.h5", p, show_progress=False)
    with h5py.File(tmp_path / "joined.h5") as a, h5py.File(tmp_path / "whole.h5") as b:
        assert a["flow"][()].tobytes() == b["flow"][()].tobytes()
        assert list(a["frame"][()]) == list(range(10))


def test_memory_is_one_segment_at_a_time(tmp_path, translation_video, monkeypatch):
    video, _ = translation_video
    p = ExtractParams(segment=0.12, mask="none")
    stream = PairStream(probe(video), p)
    assert inspect.isgenerator(iter(stream))  # frames are streamed, never a whole-video array
    assert stream.frames._q.maxsize <= 8
    open_now, most = [0], [0]
    real_init, real_finish = fx._SegmentWriter.__init__, fx._SegmentWriter.finish

    def init(self, *a, **k):
        real_init(self, *a, **k)
        open_now[0] += 1
        most[0] = max(most[0], open_now[0])

    def finish(self):
        open_now[0] -= 1
        return real_finish(self)

    monkeypatch.setattr(fx._SegmentWriter, "__init__", init)
    monkeypatch.setattr(fx._SegmentWriter, "finish", finish)
    info = compute_flow(video, tmp_path / "f.h5", p, show_progress=False)
    assert info["segments"] == 4 and most[0] == 1 and open_now[0] == 0


def test_a_video_larger_than_the_free_space_fails_before_any_flow(tmp_path, translation_video, monkeypatch):
    video, _ = translation_video
    counting = _CountingFlow()
    monkeypatch.setattr(FlowMethod, "build", lambda self: counting(self))
    monkeypatch.setattr(fs.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 5000, 5000))
    store = Store(tmp_path / "cache")
    with pytest.raises(BadInput, match="no space left on device for the flow of shift.avi") as e:
        _stage(video, store, mask="none")
    assert "free" in e.value.line() and counting.calls == 0
    assert store.entries("extract") == [] and not list((tmp_path / "cache").glob("extract/*/*.work"))


def test_space_estimate_follows_the_codec():
    raw = fs.expected_bytes(1000, 576, 768, codec="none", with_mask=False)
    assert raw == 1000 * 576 * 768 * 4
    assert fs.expected_bytes(1000, 576, 768, codec="blosc-lz4", with_mask=False) == raw / 2.0


def _vfr_video(path: Path, times: list[float], speed: tuple[float, float]) -> None:
    """A real variable-frame-rate mp4 (PyAV): a texture moving at `speed` px/s, frames at `times` s."""
    av = pytest.importorskip("av", reason="PyAV writes the VFR test file")
    from fractions import Fraction

    import cv2

    h, w = 96, 128
    base = textured(h + 40, w + 40, seed=3)
    with av.open(str(path), "w") as out:
        s = out.add_stream("mpeg4", rate=25)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.time_base = Fraction(1, 1000)
        s.codec_context.time_base = Fraction(1, 1000)
        s.options = {"qscale": "2"}
        s.codec_context.qmin = 1
        s.codec_context.qmax = 2
        for t in times:
            m = np.float32([[1, 0, -20 + speed[0] * t], [0, 1, -20 + speed[1] * t]])
            g = cv2.warpAffine(base, m, (w, h), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
            frame = av.VideoFrame.from_ndarray(cv2.cvtColor(g, cv2.COLOR_GRAY2RGB), format="rgb24")
            frame.pts = round(t * 1000)
            frame.time_base = Fraction(1, 1000)
            for pkt in s.encode(frame):
                out.mux(pkt)
        for pkt in s.encode():
            out.mux(pkt)


def test_a_real_variable_frame_rate_file(tmp_path):
    gaps = [0.04, 0.08] * 7  # 25 and 12.5 fps in turn
    times = list(np.concatenate([[0.0], np.cumsum(gaps)]))
    video = tmp_path / "vfr.mp4"
    speed = (30.0, -15.0)  # px/s: 1.2 / 2.4 px per frame in turn (u)
    _vfr_video(video, times, speed)
    out = tmp_path / "flow.h5"
    info = compute_flow(video, out, ExtractParams(method="dis", finest_scale=0, stride=1, mask="none",
                                                 segment=0.2), show_progress=False)
    assert info["timestamps"] == "container" and info["segments"] > 1
    with open_flow(out) as f:
        assert np.allclose(f.time, times[:-1], atol=2e-3)
        assert np.allclose(f.dt, gaps, atol=2e-3)  # each pair's own step, not 1 / nominal fps
        vel = np.array([np.median(f.velocity(i)[16:-16, 16:-16], axis=(0, 1)) for i in range(f.n)])
    assert np.allclose(vel, speed, atol=4.0)  # px/s the same at both rates (1 / nominal fps: off by 2x)
    per_frame = vel * np.asarray(gaps)[:, None]
    assert abs(per_frame[1::2, 0].mean() / per_frame[0::2, 0].mean() - 2.0) < 0.2


def fail_grid_at_segment(monkeypatch, n: int) -> list:
    """Make grid's n-th segment raise (a run killed inside it); returns the frames each segment was asked for."""
    from crowdflow.stages import grid as grid_stage

    calls: list[range] = []
    real = grid_stage.grid_flow

    def failing(*a, frames=None, **k):
        calls.append(frames)
        if len(calls) == n:
            raise RuntimeError("killed inside a segment")
        return real(*a, frames=frames, **k)

    monkeypatch.setattr(grid_stage, "grid_flow", failing)
    return calls


def test_a_failed_segmented_grid_resumes_and_gives_the_same_fields(tmp_path, monkeypatch):
    import xarray as xr

    from crowdflow.flow.gridding import GridParams, grid_flow
    from crowdflow.stages import grid as grid_stage

    flow = (np.random.default_rng(4).normal(size=(40, 40, 60, 2))).astype(np.float32)
    path = tmp_path / "flow.h5"
    times = np.arange(40) / 10 + 1 / 7  # times a trip through datetimes would round
    write_flow(path, flow, time=times, fps=10, mask=flow[..., 0] > 0)
    store = Store(tmp_path / "cache")
    params = grid_stage.Params(dx=8, segment=1.6)  # 16 pairs per segment: 3 segments
    calls = fail_grid_at_segment(monkeypatch, 3)
    with pytest.raises(RuntimeError):
        run(grid_stage.SPEC, {"flow": path}, params, store=store)
    assert store.latest("grid") is None
    assert max(len(r) for r in calls) == 16  # one segment's fields in memory at a time
    calls.clear()
    res = run(grid_stage.SPEC, {"flow": path}, params, store=store)
    assert [(r.start, r.stop) for r in calls] == [(32, 40)]  # only the unfinished segment
    assert res.entry.manifest["meta"]["resumed_segments"] == 2
    grid_flow(path, tmp_path / "whole.nc", GridParams(dx=8), show_progress=False)
    with xr.open_dataset(res.primary, decode_times=False) as a, \
            xr.open_dataset(tmp_path / "whole.nc", decode_times=False) as b:  # the times as stored
        assert a.sizes == b.sizes
        for name in ("u", "v", "mass", "occupancy", "time", "frame"):
            assert a[name].values.tobytes() == b[name].values.tobytes(), name


def test_writing_works_with_the_plugin_path_set_as_the_readme_says(tmp_path):
    import sys

    env = {**os.environ, "HDF5_PLUGIN_PATH": plugin_path()}
    code = ("import numpy as np; from crowdflow.io.flowfile import write_flow, open_flow; "
            "write_flow('x.h5', np.ones((2, 8, 8, 2), np.float32), time=[0, 0.1], fps=10); "
            "f = open_flow('x.h5'); assert f.read(1).sum() == 128")
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr


def test_a_resumed_extract_refused_for_space_keeps_its_finished_segments(tmp_path, translation_video, monkeypatch):
    """The disk check of a rerun says to free space and run again: the segments already done stay for it."""
    video, _ = translation_video
    store = Store(tmp_path / "cache")
    kw = dict(segment=0.12, mask="none")
    failing = _CountingFlow(fail_at=8)
    monkeypatch.setattr(FlowMethod, "build", lambda self: failing(self))
    with pytest.raises(RuntimeError):
        _stage(video, store, **kw)
    work = list((tmp_path / "cache" / "extract").glob("*/*.work"))
    assert len(work) == 1 and len(list(work[0].glob("segment-*.h5"))) == 2
    monkeypatch.setattr(fs.shutil, "disk_usage", lambda p: shutil._ntuple_diskusage(10**9, 10**9 - 5000, 5000))
    with pytest.raises(BadInput, match="no space left on device"):
        _stage(video, store, **kw)
    assert len(list(work[0].glob("segment-*.h5"))) == 2 and store.entries("extract") == []
    monkeypatch.undo()
    resumed = _CountingFlow()
    monkeypatch.setattr(FlowMethod, "build", lambda self: resumed(self))
    res = _stage(video, store, **kw)
    assert resumed.calls == 10 - 6 and res.entry.manifest["meta"]["resumed_segments"] == 2


@pytest.mark.parametrize("codec", ["blosc-lz4", "gzip"])
def test_flow_files_are_the_same_bytes_however_the_writer_thread_lags(tmp_path, codec):
    """The writer thread may run behind the pairs appended (a slow mask): the file's bytes must not
    depend on it (a cluster's flow.h5 is compared byte for byte with a local run's)."""
    import time

    from crowdflow.io.flowfile import FlowWriter

    rng = np.random.default_rng(1)
    flows = rng.normal(size=(6, 24, 32, 2)).astype(np.float32)

    def write(path, delay):
        def mask_of(f):
            def slow():
                time.sleep(delay)
                return (f[..., 0] > 0).astype(np.uint8)
            return slow

        w = FlowWriter(path, height=24, width=32, fps=10.0, method="farneback", params={}, source_sha="",
                       source_name="v.avi", with_mask=True, codec=codec)
        for i, f in enumerate(flows):
            w.append(f, time=i / 10, frame=i, dt=0.1, mask=mask_of(f))
        w.close(attrs={"segment_pairs": len(flows)})
        return path.read_bytes()

    assert write(tmp_path / "fast.h5", 0.0) == write(tmp_path / "slow.h5", 0.05)


def _long_video(path: Path, kind: str, n: int) -> None:
    """n frames of a translating texture: MJPG (every frame a keyframe), mp4v (keyframes every 12),
    or H.264 with B-frames (PyAV; keyframes every 25)."""
    import cv2

    h, w = 64, 96
    base = textured(h + 40, w + 40, seed=5)
    frames = [cv2.warpAffine(base, np.float32([[1, 0, -20 + 0.4 * k % 15], [0, 1, -20 + 0.2 * k % 9]]), (w, h),
                             flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT) for k in range(n)]
    if kind == "h264":
        av = pytest.importorskip("av", reason="PyAV writes the H.264 test file")
        with av.open(str(path), "w") as out:
            s = out.add_stream("libx264", rate=25)
            s.width, s.height, s.pix_fmt = w, h, "yuv420p"
            s.options = {"g": "25", "bf": "2", "crf": "18"}
            for g in frames:
                for pkt in s.encode(av.VideoFrame.from_ndarray(cv2.cvtColor(g, cv2.COLOR_GRAY2RGB), format="rgb24")):
                    out.mux(pkt)
            for pkt in s.encode():
                out.mux(pkt)
        return
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*("MJPG" if kind == "mjpg" else "mp4v")), 25.0, (w, h))
    for g in frames:
        wr.write(cv2.cvtColor(g, cv2.COLOR_GRAY2BGR))
    wr.release()


@pytest.mark.parametrize("kind, suffix", [("mjpg", "avi"), ("mp4v", "mp4"), ("h264", "mp4")])
@pytest.mark.parametrize("start", [0.0, 0.5])
def test_a_late_segment_seeks_and_gives_the_same_bytes(tmp_path, monkeypatch, kind, suffix, start):
    video = tmp_path / f"long.{suffix}"
    _long_video(video, kind, n=120)
    p = ExtractParams(method="dis", preset="ultrafast", segment=0.4, mask="none", start=start)  # 10 frames each
    streams = []

    class Spy(fx.FrameStream):
        def __init__(self, *a, **k):
            super().__init__(*a, **k)
            streams.append(self)

    monkeypatch.setattr(fx, "FrameStream", Spy)
    compute_flow(video, tmp_path / "whole.h5", p, show_progress=False)
    n_seg = math.ceil((120 - round(start * 25) - p.stride) / 10)
    assert not streams[-1].seeked and streams[-1].n_decoded == 120  # the whole run decodes from the start
    for i in (n_seg - 1, n_seg // 2):
        out = fx.compute_segment(video, p, i, tmp_path / f"s{i}.h5")
        assert out is not None
        # not the frames before it (the reader thread decodes at most its queue ahead of a finished segment)
        assert streams[-1].seeked and streams[-1].n_decoded <= 10 + p.stride + streams[-1]._q.maxsize + 2
        with h5py.File(out) as a, h5py.File(tmp_path / "whole.h5") as b:
            k = int(a.attrs["segment_pairs"])
            for name in ("flow", "time", "frame", "dt"):
                assert a[name][()].tobytes() == b[name][i * 10:i * 10 + k].tobytes(), name
    assert fx.compute_segment(video, p, n_seg, tmp_path / "none.h5") is None


def test_a_variable_frame_rate_file_is_never_sought(tmp_path, monkeypatch):
    from crowdflow.flow.video import seek_index

    gaps = [0.04, 0.08] * 7
    times = list(np.concatenate([[0.0], np.cumsum(gaps)]))
    video = tmp_path / "vfr.mp4"
    _vfr_video(video, times, (30.0, -15.0))
    assert seek_index(probe(video)) is None  # frame numbers from timestamps x fps are not the decode order
    p = ExtractParams(method="dis", preset="ultrafast", stride=1, mask="none", segment=0.2)
    compute_flow(video, tmp_path / "whole.h5", p, show_progress=False)
    out = fx.compute_segment(video, p, 2, tmp_path / "s2.h5")
    per = fx.SegmentPlan.make(p.segment, probe(video).fps, 1).frames
    with h5py.File(out) as a, h5py.File(tmp_path / "whole.h5") as b:
        k = int(a.attrs["segment_pairs"])
        for name in ("flow", "time", "frame", "dt"):
            assert a[name][()].tobytes() == b[name][2 * per:2 * per + k].tobytes(), name


def test_a_resumed_grid_reports_the_kept_segments_missing_frames(tmp_path, monkeypatch):
    from crowdflow.stages import grid as grid_stage

    flow = (np.random.default_rng(5).normal(size=(40, 24, 32, 2))).astype(np.float32)
    flow[[3, 5, 20, 37], 4:6, 7:9] = np.nan  # NaN pairs in segments 0, 1 and 2 (16 pairs each)
    path = tmp_path / "flow.h5"
    write_flow(path, flow, time=np.arange(40) / 10, fps=10)
    params = grid_stage.Params(dx=8, segment=1.6, mask="none", allow_missing=True)
    whole = run(grid_stage.SPEC, {"flow": path}, params, store=Store(tmp_path / "whole"))
    assert whole.entry.manifest["meta"]["missing_frames"] == [3, 5, 20, 37]
    store = Store(tmp_path / "cache")
    calls = fail_grid_at_segment(monkeypatch, 3)
    with pytest.raises(RuntimeError):
        run(grid_stage.SPEC, {"flow": path}, params, store=store)
    monkeypatch.undo()
    res = run(grid_stage.SPEC, {"flow": path}, params, store=store)
    assert res.entry.manifest["meta"]["resumed_segments"] == 2
    assert res.entry.manifest["meta"]["missing_frames"] == whole.entry.manifest["meta"]["missing_frames"]


@pytest.mark.parametrize("kind, suffix", [("mjpg", "avi"), ("h264", "mp4")])
@pytest.mark.parametrize("start, duration", [(0.0, None), (0.5, 3.0)])
def test_mask_samples_far_apart_are_sought_and_are_the_same_frames(tmp_path, monkeypatch, kind, suffix, start,
                                                                   duration):
    from crowdflow.flow import video as fv

    video = tmp_path / f"long.{suffix}"
    _long_video(video, kind, n=120)
    info = probe(video)
    monkeypatch.setattr(fv, "SEEK_SAMPLES_FROM", 10**9)
    decoded = fv.sample_frames(info, n=7, start=start, duration=duration)
    monkeypatch.setattr(fv, "SEEK_SAMPLES_FROM", 2)
    reads = []
    real = fv._sample_by_seeking

    def spy(*a, **k):
        got = real(*a, **k)
        reads.append(got is not None)
        return got

    monkeypatch.setattr(fv, "_sample_by_seeking", spy)
    sought = fv.sample_frames(info, n=7, start=start, duration=duration)
    assert reads == [True] and sought.shape == decoded.shape and sought.tobytes() == decoded.tobytes()


_STALLING_EXTRACT = """
import sys, threading
from crowdflow.flow.methods import FlowMethod
from crowdflow.cli.main import main

real, calls, last = FlowMethod.build, [0], int(sys.argv[1])

def build(method):
    fn = real(method)

    def calc(a, b):
        calls[0] += 1
        if calls[0] > last:  # inside a later segment: wait here to be killed
            threading.Event().wait()
        return fn(a, b)

    return calc

FlowMethod.build = build
sys.argv = ["crowdflow"] + sys.argv[2:]
main()
"""


def test_a_killed_extract_subprocess_resumes_and_gives_the_same_flow(tmp_path, translation_video):
    """SIGKILL a `crowdflow extract` process once a segment is finished (it stalls in a later one,
    so the kill never races the end of the run), run it again: it resumes, and the flow is the same
    bytes as an uninterrupted run's."""
    import signal
    import sys
    import time

    video, _ = translation_video  # 12 frames at 25 fps, stride 2: pairs j = 0..9; segments of 3 pairs
    cache = tmp_path / "cache"
    args = ["extract", str(video), "--segment", "0.12s", "--mask", "none", "--cache-dir", str(cache)]
    child = subprocess.Popen([sys.executable, "-c", _STALLING_EXTRACT, "7", *args],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120  # a guard against a hang, not a timing
        while not list(cache.glob("extract/*/*.work/segment-*.h5")):
            assert child.poll() is None, child.stderr.read().decode()
            assert time.monotonic() < deadline, "no segment finished"
            time.sleep(0.02)
        child.send_signal(signal.SIGKILL)
    finally:
        child.kill()
        child.wait()
        child.stderr.close()
    assert child.returncode == -signal.SIGKILL
    work = list(cache.glob("extract/*/*.work"))
    done = sorted(p.name for p in work[0].glob("segment-*.h5"))
    assert len(work) == 1 and done[0] == "segment-000000.h5" and len(done) < 4  # killed before the end
    assert Store(cache).latest("extract") is None
    res = subprocess.run([sys.executable, "-m", "crowdflow.cli.main", *args], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert f"resuming: {len(done)} finished segment(s) of 0.12 s kept" in res.stdout + res.stderr
    flow = Store(cache).latest("extract")
    assert flow.manifest["meta"]["resumed_segments"] == len(done) and not work[0].exists()
    from typer.testing import CliRunner
    from crowdflow.cli.main import app

    other = tmp_path / "uninterrupted"
    assert CliRunner().invoke(app, args[:3] + ["100s", "--mask", "none", "--cache-dir", str(other)]).exit_code == 0
    whole = Store(other).latest("extract")
    assert whole.key == flow.key
    with h5py.File(flow.output("flow.h5")) as a, h5py.File(whole.output("flow.h5")) as b:
        for name in ("flow", "time", "frame", "dt"):
            assert a[name].shape == b[name].shape and a[name][()].tobytes() == b[name][()].tobytes(), name
