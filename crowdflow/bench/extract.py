"""Speed against error of flow extraction: method, preset, scale and stride against the true flow.

The scenes are rendered by `synth` (cached), whose flow_truth.h5 holds what perfect optical
flow would give. Each configuration runs `crowdflow.flow.extract.compute_flow` on the video
(no crowd mask: the bench times the flow alone) and is compared with the truth, per pixel, at
the extracted resolution (the truth area-averaged down where --scale < 1):
- EPE: mean end-point error |o - o^| in px per frame, over every pixel and over crowd pixels;
- Errflow: mean of squared components, (px frame-1)^2, over crowd pixels.
Cost: seconds per frame pair on this machine.

Overhead rows put the whole stage (decoding thread, flow, float16 rounding, compression with each
codec, segment files and their join) beside bare OpenCV (VideoCapture, cvtColor and the same
flow call on the same frame pairs, nothing written) on a real 768 x 576 video (vtest.avi of the
shared data, skipped where absent); runs alternate and the faster of `repeats` is kept, so a
loaded machine slows both alike. Costs are per further pair (a run of 0.5 s taken off a longer
one), as for an hours-long video. error = stage time / bare time (1.10 = 10 % slower).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from crowdflow.errors import BadInput

# (method, preset, scale, stride): stride K is the flow between frames t and t + K over K (extract's --stride)
QUICK_CONFIGS = (("dis", "ultrafast", 1.0, 2), ("dis", "medium", 1.0, 2), ("dis", "medium", 0.5, 2))
FULL_STRIDES = (1, 2)
FULL_CONFIGS = tuple((m, p, s, k) for m, presets in (("dis", ("ultrafast", "fast", "medium")), ("farneback", ("medium",)))
                     for p in presets for s in (1.0, 0.5) for k in FULL_STRIDES)


@dataclass(frozen=True, kw_only=True)
class ExtractBenchOptions:
    """Attributes:
        quick: three configurations on 2 s of the demo scene; else every configuration on 8 s of
            the demo and of the Juelich bottleneck.
        scenes: dataset names rendered by synth.
    """

    quick: bool = False
    scenes: tuple[str, ...] = ("demo", "bottleneck")
    overhead_video: Path | None = None
    repeats: int = 2


def _truth_at(truth: np.ndarray, height: int, width: int) -> np.ndarray:
    """[H, W, 2] true flow resized (area average) to the extracted flow's size."""
    if truth.shape[:2] == (height, width):
        return truth
    return cv2.resize(truth, (width, height), interpolation=cv2.INTER_AREA)


def flow_errors(extracted_path: Path, truth_path: Path) -> dict[str, float]:
    """EPE (all pixels, crowd pixels) and Errflow (crowd pixels) of a flow.h5 against the truth."""
    from crowdflow.io.flowfile import open_flow

    with open_flow(extracted_path) as ex, open_flow(truth_path) as tr:
        index = {int(f): i for i, f in enumerate(tr.frame)}
        epe_all, epe_crowd, sq_crowd, n_all, n_crowd = 0.0, 0.0, 0.0, 0, 0
        for i, f in enumerate(ex.frame):
            j = index.get(int(f))
            if j is None:
                continue
            o = ex.read(i)
            t = _truth_at(tr.read(j), ex.height, ex.width)
            crowd = (_truth_at(tr.read_mask(j).astype(np.float32), ex.height, ex.width) >= 0.5
                     if tr.has_mask else np.ones(o.shape[:2], bool))
            d = o - t
            epe = np.sqrt((d**2).sum(-1))
            epe_all += float(epe.sum())
            n_all += epe.size
            epe_crowd += float(epe[crowd].sum())
            sq_crowd += float((d[crowd] ** 2).mean(-1).sum())
            n_crowd += int(crowd.sum())
    if n_all == 0:
        raise BadInput(f"{extracted_path.name} shares no frame with the true flow", "bench the same video")
    return {"epe": epe_all / n_all, "epe_crowd": epe_crowd / max(n_crowd, 1),
            "errflow_crowd": sq_crowd / max(n_crowd, 1)}


def bench_extract_scene(name: str, opts: ExtractBenchOptions, *, store, report=None) -> list[dict[str, Any]]:
    """Rows (seconds per pair, EPE) of every configuration on one synth scene."""
    from crowdflow.flow.extract import ExtractParams, compute_flow
    from crowdflow.stages import run
    from crowdflow.stages import synth as synth_stage

    synth = run(synth_stage.SPEC, {}, synth_stage.Params(scene=name, duration=2.0 if opts.quick else 8.0, quiet=True),
                store=store, report=report)
    video, truth = synth.output("video.mp4"), synth.output("flow_truth.h5")
    rows = []
    with tempfile.TemporaryDirectory(prefix="crowdflow-bench-") as tmp:
        for method, preset, scale, stride in QUICK_CONFIGS if opts.quick else FULL_CONFIGS:
            out = Path(tmp) / f"{method}-{preset}-{scale}-{stride}.h5"
            p = ExtractParams(method=method, preset=preset, scale=scale, stride=stride, mask="none")
            t0 = time.perf_counter()
            info = compute_flow(video, out, p, show_progress=False)
            seconds = time.perf_counter() - t0
            err = flow_errors(out, truth)
            rows.append({"group": "extract", "scene": name,
                         "name": (f"{method} {preset} x{scale:g}" if method == "dis" else f"{method} x{scale:g}")
                         + f" k{stride}",
                         "config": {"method": method, "preset": preset, "scale": scale, "stride": stride,
                                    "pairs": info["pairs"],
                                    "width": info["width"], "height": info["height"]},
                         "cost": seconds / max(info["pairs"], 1), "cost_unit": "s per frame pair",
                         "error": err["epe_crowd"], "error_unit": "EPE on crowd pixels (px frame-1)",
                         "epe_all": err["epe"], "errflow_crowd": err["errflow_crowd"]})
            out.unlink(missing_ok=True)
    if report:
        report(f"{'bench':<9}extract on {name}: {len(rows)} configurations")
    return rows


OVERHEAD_METHODS = (("dis", "ultrafast"), ("dis", "fast"), ("dis", "medium"), ("farneback", "medium"))
QUICK_OVERHEAD = (("dis", "ultrafast"),)
OVERHEAD_CODECS = ("blosc-lz4", "gzip", "none")


def bare_opencv(video: Path, method: str, preset: str, *, stride: int, duration: float) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds (all threads) and pairs of the plain OpenCV loop: read, grey,
    flow(t, t + stride); nothing kept."""
    import collections

    from crowdflow.flow.methods import FlowMethod

    fn = FlowMethod(method=method, preset=preset).build()
    cap = cv2.VideoCapture(str(video))
    fps = cap.get(cv2.CAP_PROP_FPS) or 25.0
    window: collections.deque = collections.deque(maxlen=stride + 1)
    pairs = 0
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(int(round(duration * fps))):
        ok, bgr = cap.read()
        if not ok:
            break
        window.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY))
        if len(window) > stride:
            fn(window[0], window[-1])
            pairs += 1
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    cap.release()
    return seconds, cpu, pairs


SHORT = 0.5  # s: the short run whose time is taken off, leaving the cost of each further pair


def _marginal(runs: list[tuple[float, float, int]]) -> tuple[float, float]:
    """(wall, CPU) seconds per further pair between a short and a long run: the cost per pair of an
    hours-long video, without the start-up (opening the video and files, threads, imports)."""
    (w0, c0, n0), (w1, c1, n1) = runs
    n = max(n1 - n0, 1)
    return (w1 - w0) / n, (c1 - c0) / n


def _default_overhead_video() -> Path | None:
    from crowdflow.datasets import data_roots

    found = [r / "video" / "vtest.avi" for r in data_roots() if (r / "video" / "vtest.avi").is_file()]
    return found[0] if found else None


def bench_overhead(opts: ExtractBenchOptions, report=None) -> list[dict[str, Any]]:
    """The stage against bare OpenCV, per method and codec (see the module docstring)."""
    from crowdflow.flow.extract import ExtractParams, compute_flow

    video = opts.overhead_video or _default_overhead_video()
    if video is None:
        if report:
            report(f"{'bench':<9}[yellow]skipped[/] extract overhead: no vtest.avi in the shared data folder")
        return []
    duration = 1.0 if opts.quick else 4.0
    rows = []
    with tempfile.TemporaryDirectory(prefix="crowdflow-bench-") as tmp:
        compute_flow(video, Path(tmp) / "warm.h5", ExtractParams(mask="none", duration=SHORT), show_progress=False)
        for method, preset in QUICK_OVERHEAD if opts.quick else OVERHEAD_METHODS:
            codecs = OVERHEAD_CODECS[:1] if opts.quick else OVERHEAD_CODECS
            bare, bare_cpu, stage, cpu, size = float("inf"), float("inf"), {c: float("inf") for c in codecs}, {}, {}
            for _ in range(opts.repeats):
                runs = [bare_opencv(video, method, preset, stride=2, duration=d) for d in (SHORT, duration)]
                w, c = _marginal(runs)
                bare, bare_cpu = min(bare, w), min(bare_cpu, c)
                for codec in codecs:
                    runs = []
                    for d in (SHORT, duration):
                        out = Path(tmp) / f"{codec}-{d}.h5"
                        p = ExtractParams(method=method, preset=preset, codec=codec, mask="none", duration=d)
                        t0, c0 = time.perf_counter(), time.process_time()
                        info = compute_flow(video, out, p, show_progress=False)
                        runs.append((time.perf_counter() - t0, time.process_time() - c0, info["pairs"]))
                        size[codec] = out.stat().st_size / max(info["pairs"], 1)
                        out.unlink()
                    w, c = _marginal(runs)
                    stage[codec], cpu[codec] = min(stage[codec], w), min(cpu.get(codec, float("inf")), c)
            label = method if method == "farneback" else f"dis {preset}"
            for codec in codecs:
                rows.append({"group": "extract-overhead", "scene": f"{video.name} against bare OpenCV",
                             "name": f"{label} + {codec} ({stage[codec] * 1e3:.1f} vs {bare * 1e3:.1f} ms)",
                             "config": {"method": method, "preset": preset, "codec": codec, "pairs": info["pairs"],
                                        "bare_s": bare, "kb_per_pair": size[codec] / 1e3,
                                        "cpu_s": cpu[codec], "bare_cpu_s": bare_cpu, "cpu_ratio": cpu[codec] / bare_cpu},
                             "cost": stage[codec], "cost_unit": "s per frame pair",
                             "error": stage[codec] / bare, "error_unit": "stage time / bare OpenCV time"})
    if report:
        report(f"{'bench':<9}extract against bare OpenCV on {video.name}: {len(rows)} rows")
    return rows


def bench_extract(opts: ExtractBenchOptions, *, store, report=None) -> list[dict[str, Any]]:
    """Extract rows for every scene (the demo only in quick mode); a missing dataset is skipped."""
    scenes = ("demo",) if opts.quick else opts.scenes
    rows = bench_overhead(opts, report)
    for name in scenes:
        try:
            rows.extend(bench_extract_scene(name, opts, store=store, report=report))
        except BadInput as exc:
            if report:
                report(f"{'bench':<9}[yellow]skipped[/] extract on {name}: {exc.line()}")
    return rows
