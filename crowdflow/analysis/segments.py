"""`analyze` in segments: the analysis once, its maps drawn segment by segment, joined into the outputs.

The quantity itself (`crowdflow.analysis.quantities.analyze_fields`) is numpy over the whole grid and
cheap; what costs is drawing a map per time step (tens of ms each) and the model rollout of `stress`.
So the work is split as the cache's segmented stages split theirs (`crowdflow.cache.segmented`):

    open      the analysis into the key's work folder (`analysis.nc`, atomically), with the plan: how many
              time steps, how many per segment (`segment` seconds of the fields' time), every Nth drawn
    segment   the maps of segment i's time steps as PNGs in `segment-<i>/` (filled under a temporary name,
              renamed into place), whatever is asked: PNGs, an MP4 or both
    join      analysis.nc, the summary and the PNGs hard-linked into the entry; the MP4 encoded from the
              segments' PNGs in order (lossless: the frames the one-pass renderer would have written)

One process runs them in a row (`analyze_in_segments`, with one progress bar); a cluster runs the segments
on its workers. A killed run keeps the finished segments' maps and goes on from them. Every map's colour
range is the whole analysis's (each segment reads the analysis.nc of the plan), so the maps do not depend
on the segment length.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import xarray as xr

from crowdflow.analysis.outputs import (ANALYSIS_FILE, VIDEO_FILE, map_frames, map_style, scene_line, write_summary)
from crowdflow.analysis.quantities import space_units
from crowdflow.analysis.render import (MapRenderer, Mp4Writer, frame_title, rectified, video_frames, video_size,
                                       write_png, y_is_up)
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields, write_fields
from crowdflow.io.framerate import frame_rate

PLAN_FILE = "analyze-plan.json"
MAPS_FILE = "maps.json"  # in a finished segment's folder: its PNG names in time order


@dataclass(frozen=True)
class MapPlan:
    """What the segments draw.

    Attributes:
        steps: time steps of the analysis; per_segment: time steps per segment; every: every Nth step drawn.
        segment_s: the segment length it was made for (seconds of the fields' time).
        draw: whether any map is drawn (PNGs or an MP4); without, one segment that draws nothing.
    """

    steps: int
    per_segment: int
    every: int
    segment_s: float
    draw: bool = True

    @property
    def count(self) -> int:
        """How many segments (at least one: the join needs a segment to wait for)."""
        return max(1, -(-self.steps // self.per_segment)) if self.draw else 1

    def drawn(self, i: int) -> np.ndarray:
        """[k] the time steps segment i draws: those of [i F, (i + 1) F) that are multiples of `every`."""
        if not self.draw:
            return np.arange(0)
        lo, hi = i * self.per_segment, min(self.steps, (i + 1) * self.per_segment)
        first = -(-lo // self.every) * self.every
        return np.arange(first, hi, self.every)

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


def plan_maps(analysis: xr.Dataset, *, every: int, segment_s: float, draw: bool) -> MapPlan:
    """The plan of an analysis: `segment_s` of its time per segment, at its frame rate (at least one step)."""
    steps = int(analysis.sizes[N.DIM_TIME])
    per = max(1, math.ceil(segment_s * frame_rate(analysis) - 1e-9))
    return MapPlan(steps=steps, per_segment=per, every=int(every), segment_s=float(segment_s), draw=bool(draw))


def planned_segment(work: Path) -> float | None:
    """The segment length (s) of the plan already in a work folder (None: no plan there)."""
    plan = _read_plan(work)
    return None if plan is None else plan.segment_s


def _read_plan(work: Path) -> MapPlan | None:
    try:
        return MapPlan(**json.loads((Path(work) / PLAN_FILE).read_text()))
    except (OSError, ValueError, TypeError):
        return None


def _replace_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".tmp-{os.getpid()}-{path.name}")
    tmp.write_text(text)
    os.replace(tmp, path)


def open_analysis(work: Path, make: Callable[[], xr.Dataset], *, every: int, segment_s: float, draw: bool,
                  over: Path | None = None) -> MapPlan:
    """The analysis (made by `make`, or kept where the work folder has it with a plan) and its plan, in `work`.

    A plan for another segment length, `every` or `draw` empties the folder: its segments are not these.
    With `over`, BadInput where the time steps are not the video's frames (before any map is drawn)."""
    work = Path(work)
    work.mkdir(parents=True, exist_ok=True)
    for name in (ANALYSIS_FILE, PLAN_FILE):  # what a killed open left (only open writes these, under the key's lock)
        for t in work.glob(f".tmp-*-{name}"):
            t.unlink(missing_ok=True)
    kept = _read_plan(work)
    if kept is not None and (work / ANALYSIS_FILE).is_file() and (kept.every, kept.segment_s, kept.draw) == (
            every, segment_s, draw):
        return kept
    shutil.rmtree(work)
    work.mkdir(parents=True)
    analysis = make()
    check_over(analysis, over)
    tmp = work / f".tmp-{os.getpid()}-{ANALYSIS_FILE}"
    write_fields(analysis, tmp)
    os.replace(tmp, work / ANALYSIS_FILE)
    plan = plan_maps(analysis, every=every, segment_s=segment_s, draw=draw)
    _replace_text(work / PLAN_FILE, plan.to_json())
    return plan


def segment_dir(work: Path, i: int) -> Path:
    return Path(work) / f"segment-{i:06d}"


@dataclass(frozen=True)
class MapSource:
    """How the maps are drawn: the variable and, with `over`, the video they are drawn over."""

    name: str
    over: Path | None = None


def _renderer(analysis: xr.Dataset, name: str) -> MapRenderer:
    da = analysis[name]
    su = space_units(analysis)
    frames = map_frames(analysis, da.shape[0])
    renderer = MapRenderer(grid=grid_of(analysis), style=map_style(da, su), space_units=su,
                           y_up=y_is_up(analysis.attrs),
                           title=frame_title(name, float(analysis[N.DIM_TIME].values[0]), int(frames[0]),
                                             scene=scene_line(analysis)))
    if N.ATTR_GEOMETRY_WKT in analysis.attrs:  # the scene's walls, in the fields' metres
        from crowdflow.io.geometry import parse_lines

        renderer.walls(parse_lines(str(analysis.attrs[N.ATTR_GEOMETRY_WKT]), source="the fields' scene").walkable)
    return renderer


def check_over(analysis: xr.Dataset, over: Path | None) -> None:
    """BadInput where maps cannot be drawn over the video: the time steps are not its frames."""
    if over is None:
        return
    frames = map_frames(analysis, analysis.sizes[N.DIM_TIME], over=over)
    if (frames < 0).any() or (np.diff(frames) < 0).any():
        raise BadInput("--over needs fields whose time steps are video frames (a prediction's are not)",
                       "draw predictions without --over, or analyse the observed fields.nc over the video")


def _backgrounds(analysis: xr.Dataset, over: Path | None, frames: np.ndarray):
    """The video frames under the maps (an iterator, or None without `over`) and their extent."""
    if over is None:
        return None, None
    background = video_frames(over, frames)
    if N.ATTR_IMAGE_TO_GROUND in analysis.attrs:  # the frame rectified onto the ground
        return rectified(background, np.asarray(analysis.attrs[N.ATTR_IMAGE_TO_GROUND]), grid_of(analysis)), None
    w, h = video_size(over)
    per_px = 1.0 if space_units(analysis) == "px" else 1.0 / float(analysis.attrs.get(N.ATTR_PX_PER_M, 1.0))
    return background, (0.0, w * per_px, h * per_px, 0.0)  # the video's pixels in the fields' space units


def map_name(name: str, frame: int) -> str:
    return f"{name}_{int(frame):05d}.png"


def draw_segment(work: Path, i: int, source: MapSource, *, advance: Callable[[], None] | None = None) -> list[str]:
    """The maps of segment i as PNGs in `segment_dir(work, i)`; a segment drawn already is kept. Returns
    the PNG names in time order."""
    work = Path(work)
    final = segment_dir(work, i)
    done = final / MAPS_FILE
    if done.is_file():
        names = json.loads(done.read_text())
        if advance:
            for _ in names:
                advance()
        return names
    plan = _read_plan(work)
    if plan is None:
        raise RuntimeError(f"no analyze plan in {work}")
    steps = plan.drawn(i)
    for stale in work.glob(f".tmp-*-{final.name}"):  # a killed drawing of this segment (callers hold its lock)
        shutil.rmtree(stale, ignore_errors=True)
    tmp = work / f".tmp-{os.getpid()}-{final.name}"
    tmp.mkdir()
    names: list[str] = []
    try:
        if steps.size:
            # time as stored, seconds: decoded as datetime64 it reached the maps' titles as nanoseconds
            with xr.open_dataset(work / ANALYSIS_FILE, decode_times=False, decode_timedelta=False) as ds:
                analysis = ds.load()
            da = analysis[source.name]
            frames = map_frames(analysis, da.shape[0], over=source.over)
            times = analysis[N.DIM_TIME].values
            renderer = _renderer(analysis, source.name)
            scene = scene_line(analysis)
            background, extent = _backgrounds(analysis, source.over, frames[steps])
            for t in steps:
                bg = next(background) if background is not None else None
                rgb = renderer.frame(da.values[t], title=frame_title(source.name, float(times[t]), int(frames[t]),
                                                                     scene=scene),
                                     background=bg, background_extent=extent)
                names.append(map_name(source.name, frames[t]))
                write_png(tmp / names[-1], rgb)
                if advance:
                    advance()
        (tmp / MAPS_FILE).write_text(json.dumps(names))
        try:
            os.replace(tmp, final)
        except OSError:
            if not done.is_file():  # not another process's identical maps, finished first
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return names


def _drawn_maps(work: Path, i: int) -> list[str]:
    try:
        return json.loads((segment_dir(work, i) / MAPS_FILE).read_text())
    except (OSError, ValueError) as exc:
        raise RuntimeError(f"segment {i} of the maps in {work} was not drawn") from exc


def _link(src: Path, dst: Path) -> None:
    """dst as a hard link of src (a copy where the filesystem has none): the work folder keeps its files
    until the entry is committed, so a failed join loses nothing."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copyfile(src, dst)


def join_analysis(work: Path, out_dir: Path, *, name: str, png: bool, video: bool) -> dict:
    """The outputs from the work folder into out_dir: analysis.nc, the summary, the PNGs (with `png`) and the
    MP4 (with `video`, at fps / every so it plays in real time); returns the manifest's meta."""
    work, out_dir = Path(work), Path(out_dir)
    plan = _read_plan(work)
    if plan is None:
        raise RuntimeError(f"no analyze plan in {work}")
    _link(work / ANALYSIS_FILE, out_dir / ANALYSIS_FILE)
    analysis = open_fields(out_dir / ANALYSIS_FILE, require=())
    write_summary(analysis, out_dir=out_dir, name=name)
    maps = [segment_dir(work, i) / n for i in range(plan.count) for n in _drawn_maps(work, i)] if plan.draw else []
    if png:
        for m in maps:
            _link(m, out_dir / m.name)
    if video:
        with Mp4Writer(out_dir / VIDEO_FILE, frame_rate(analysis) / plan.every) as writer:
            for m in maps:
                bgr = cv2.imread(str(m), cv2.IMREAD_COLOR)
                if bgr is None:
                    raise RuntimeError(f"cannot read the map {m}")
                writer.write(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return {"png": [m.name for m in maps] if png else [], "video": VIDEO_FILE if video else None}


def analyze_in_segments(work: Path, out_dir: Path, make: Callable[[], xr.Dataset], source: MapSource, *,
                        png: bool, video: bool, every: int, segment_s: float, report=None) -> dict:
    """The whole analyze in one process: open, every segment in a row (one progress bar over the maps), join.

    A killed run's finished segments in `work` are kept (their maps are not drawn again); returns the meta."""
    from crowdflow.cache.segmented import segment_lock
    from crowdflow.ui import progress

    plan = open_analysis(work, make, every=every, segment_s=segment_s, draw=png or video, over=source.over)
    kept = sum((segment_dir(work, i) / MAPS_FILE).is_file() for i in range(plan.count))
    if plan.draw and kept and report:
        report(f"{'analyze':<9}resuming: {kept} of {plan.count} segment(s) of maps kept")
    if plan.draw:
        total = sum(plan.drawn(i).size for i in range(plan.count))
        with progress("maps") as bar:
            task = bar.add_task(f"maps of {source.name}", total=total)
            for i in range(plan.count):
                with segment_lock(work, i):  # as a cluster's segment task holds it
                    draw_segment(work, i, source, advance=lambda: bar.advance(task))
    return join_analysis(work, out_dir, name=source.name, png=png, video=video)
