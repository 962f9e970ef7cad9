"""Trajectories in metres -> video.mp4, flow_truth.h5, truth.nc and the trajectories in px and m.

The camera's world-to-pixel transform goes with them: beside the video (video.world_to_px.json,
which `extract` carries into flow.h5) and in the attributes of flow_truth.h5 and truth.nc.

One pass over the frames: each frame's bodies are evaluated once and give the image (through
the camera) and the owner map, from which the true flow, the true mask and the true fields
follow.
"""

from __future__ import annotations

import contextlib
import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from crowdflow.durations import optional_duration, parse_duration
from crowdflow.errors import BadInput
from crowdflow.io.flowfile import FlowWriter
from crowdflow.io import names as N
from crowdflow.io.fields import write_fields
from crowdflow.io.geometry import SceneGeometry, transform_path, write_transform
from crowdflow.io.trajectories import Trajectories, make_trajectories, write_juelich_text, write_pixel_csv
from crowdflow.synth.render import (CAMERAS, Body, Ownership, apply_camera, composite, floor_image, make_people,
                                    owner_map, sprites)
from crowdflow.synth.truth import TruthGridder, frame_index, pixel_flow, truth_grid
from crowdflow.synth.view import View
from crowdflow.ui import progress

VIDEO = "video.mp4"
FLOW_TRUTH = "flow_truth.h5"
TRUTH = "truth.nc"
TRAJ_PX = "trajectories_px.csv"  # columns id,frame,time_s,x_px,y_px (no metre reader takes it)
TRAJ_M = "trajectories_m.txt"
VIDEO_TRANSFORM = transform_path(VIDEO).name  # the video's world-to-pixel transform, read by `extract`
OUTPUTS = (VIDEO, FLOW_TRUTH, TRUTH, TRAJ_PX, TRAJ_M, VIDEO_TRANSFORM)
MAX_FRAMES = 100_000


@dataclass(frozen=True, kw_only=True)
class SynthParams:
    """Parameters of `synth`.

    Attributes:
        px_per_m: image scale (px per metre).
        fps: video frame rate; None keeps the trajectories' own (others resample them linearly).
        camera: `clean` (quantised only) or `cctv` (blur, sensor noise, JPEG compression).
        dx: cell size of truth.nc in px (as `grid --dx`).
        start, duration: time window of the trajectories to render (s); None = to the end.
        margin: metres of the scene shown around the geometry (or the trajectories).
        seed: people's looks, floor texture and camera noise.
    """

    px_per_m: float = 40.0
    fps: float | None = None
    camera: str = "clean"
    dx: float = 20.0
    start: float = 0.0
    duration: float | None = None
    margin: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        from crowdflow.limits import check_seed

        check_seed(self.seed)
        if self.camera not in CAMERAS:
            raise BadInput(f"unknown camera '{self.camera}'", f"use --camera {' or '.join(CAMERAS)}")
        if self.fps is not None and not (math.isfinite(self.fps) and self.fps > 0):
            raise BadInput(f"--fps {self.fps:g} must be a positive number")
        if self.fps is not None:  # above it the encoder fails, and the error blamed the OpenCV install
            from crowdflow.limits import FPS_RANGE, check_range

            check_range("--fps", self.fps, FPS_RANGE, unit="fps", hint="render at a camera's frame rate, e.g. --fps 25")
        if not (math.isfinite(self.dx) and self.dx > 0):
            raise BadInput(f"--dx {self.dx:g} must be a positive number of pixels")
        object.__setattr__(self, "start", parse_duration(self.start, what="--start", zero=True))
        object.__setattr__(self, "duration", optional_duration(self.duration, what="--duration"))


def window(traj: Trajectories, start: float, duration: float | None) -> Trajectories:
    """The rows within [start, start + duration) s of the first frame, frames renumbered from 0."""
    t = (traj.frame - traj.frame.min()) / traj.fps
    keep = (t >= start - 1e-9) & ((t < start + duration - 1e-9) if duration is not None else True)
    if not keep.any() and start > t.max():  # "between 1e+06 s and 1e+06 s" for --start 1e6 --duration 1
        raise BadInput(f"--start {start:g} s is after the trajectories end ({t.max():g} s)",
                       f"give a --start before {t.max():g} s")
    if not keep.any():
        raise BadInput(f"no trajectory rows between {start:g} s and "
                       f"{'the end' if duration is None else f'{start + duration:g} s'}",
                       f"the trajectories last {t.max():g} s: give a longer --duration")
    check_duration_within(t, start, duration, traj.fps)
    f = traj.frame[keep]
    return replace(traj, id=traj.id[keep], frame=f - f.min(), x=traj.x[keep], y=traj.y[keep],
                   vx=traj.vx[keep], vy=traj.vy[keep])


def check_duration_within(t: np.ndarray, start: float, duration: float | None, fps: float) -> None:
    """BadInput where --duration reaches more than a frame past the trajectories' last frame (times t, s): the
    video would be shorter than asked, as a --start past the end is refused."""
    left = float(t.max()) + 1.0 / fps - start  # seconds of video from --start to the end of the last frame
    if duration is not None and duration > left + 0.5 / fps:
        raise BadInput(f"--duration {duration:g} s is longer than the trajectories from {start:g} s "
                       f"({left:.3g} s, {round(left * fps)} frames at {fps:g} fps)",
                       f"pass --duration {left:.3g}s or less, or leave it out")


ROW_BYTES = 160  # per resampled person-frame at its peak (int64 / float64 ids, frames, keys, positions, temporaries)


def resample(traj: Trajectories, fps: float) -> Trajectories:
    """Trajectories at another frame rate, positions linearly interpolated within each person's span."""
    if abs(fps - traj.fps) < 1e-9:
        return traj
    ids, first, counts = np.unique(traj.id, return_index=True, return_counts=True)
    rank = np.repeat(np.arange(ids.size), counts)
    t = traj.frame / traj.fps
    span = float(t.max() - t.min()) + 1.0
    key = rank * span + (t - t.min())
    t0, t1 = t[first], t[first + counts - 1]
    f0 = np.ceil(t0 * fps - 1e-9).astype(np.int64)
    f1 = np.floor(t1 * fps + 1e-9).astype(np.int64)
    n = np.maximum(f1 - f0 + 1, 0)
    if n.sum() == 0:
        raise BadInput(f"no frames left at {fps:g} fps", "choose a higher --fps")
    from crowdflow.limits import check_memory

    check_memory(f"trajectories resampled to {fps:g} fps ({n.sum():.3g} person-frames)",
                 ROW_BYTES * float(n.sum()), hint="choose a lower --fps (the video's frame rate, e.g. 25)")
    new_rank = np.repeat(np.arange(ids.size), n)
    new_frame = np.repeat(f0, n) + (np.arange(n.sum()) - np.repeat(np.cumsum(n) - n, n))
    new_key = new_rank * span + (new_frame / fps - t.min())
    x = np.interp(new_key, key, traj.x)
    y = np.interp(new_key, key, traj.y)
    return make_trajectories(id=ids[new_rank], frame=new_frame, x=x, y=y, fps=fps, units=traj.units)


class Renderer:
    """The static scene (view, floor, people's looks) and the per-frame drawing."""

    def __init__(self, traj_px: Trajectories, view: View, geometry: SceneGeometry | None, *, body: Body = Body(),
                 seed: int = 0) -> None:
        self.traj, self.view, self.body = traj_px, view, body
        self.people = make_people(traj_px, body, px_per_m=view.px_per_m, seed=seed)
        if geometry is not None:
            walk = view.rasterise(geometry.walkable)
            exits = None
            if geometry.exits:
                exits = np.zeros_like(walk)
                for e in geometry.exits:
                    exits |= view.rasterise(e.area)
        else:
            walk, exits = np.ones((view.height, view.width), bool), None
        self.floor = floor_image(walk, px_per_m=view.px_per_m, exit_mask=exits, seed=seed)

    def _sprites(self, rows: np.ndarray, with_color: bool):
        k = self.people.index(self.traj.id[rows])
        sp = sprites(self.traj.x[rows], self.traj.y[rows], k, self.people, self.body,
                     px_per_m=self.view.px_per_m, height=self.view.height, width=self.view.width,
                     with_color=with_color)
        return sp, self.people.depth[k]

    def frame(self, rows: np.ndarray) -> tuple[np.ndarray, Ownership]:
        """The frame's image [H, W, 3] float BGR in [0, 1] and its owner map."""
        sp, depth = self._sprites(rows, with_color=True)
        return composite(self.floor, sp, depth), owner_map(sp, depth, height=self.view.height, width=self.view.width)

    def owner(self, i: int, rows: np.ndarray) -> np.ndarray:
        """Owner map of the people `rows` (for `compute_truth_fields`)."""
        sp, depth = self._sprites(rows, with_color=False)
        return owner_map(sp, depth, height=self.view.height, width=self.view.width).owner


def scene_view(traj_m: Trajectories, geometry: SceneGeometry | None, p: SynthParams) -> View:
    bounds = geometry.bounds() if geometry is not None else traj_m.bounds()
    margin = p.margin if geometry is not None else max(p.margin, 0.5)
    if geometry is None:
        check_no_stray_position(traj_m, bounds, px_per_m=p.px_per_m, margin=margin)
    else:
        check_people_in_geometry(traj_m, geometry)
    return View.covering(bounds, px_per_m=p.px_per_m, margin=margin)


MIN_INSIDE_SHARE = 0.5  # of the positions: fewer within a metre of the walkable area, and it is another scene's
SAMPLED_POSITIONS = 100_000


def check_people_in_geometry(traj: Trajectories, geometry: SceneGeometry) -> None:
    """BadInput where most positions lie more than a metre off the geometry's walkable area: the view covers the
    geometry, so the people were rendered outside the frame (a video with nobody in it, exit 0)."""
    import shapely

    n = len(traj.x)
    if n == 0:
        return
    step = max(1, n // SAMPLED_POSITIONS)
    near = geometry.walkable.buffer(1.0)
    inside = float(np.mean(shapely.contains_xy(near, traj.x[::step], traj.y[::step])))
    if inside < MIN_INSIDE_SHARE:
        x0, y0, x1, y1 = geometry.walkable.bounds
        raise BadInput(f"only {100 * inside:.0f} % of the trajectories' positions lie on the --geometry's walkable "
                       f"area (x {x0:.3g}..{x1:.3g}, y {y0:.3g}..{y1:.3g} m); the people walk at x "
                       f"{traj.x.min():.3g}..{traj.x.max():.3g}, y {traj.y.min():.3g}..{traj.y.max():.3g} m",
                       "give the geometry of the scene the trajectories come from, in the same coordinates and "
                       "units (metres)")


STRAY_SHARE = 0.001  # of the rows (at least one): the positions at either end of x or y not where people walk


def check_no_stray_position(traj: Trajectories, bounds, *, px_per_m: float, margin: float) -> None:
    """BadInput naming the row that makes the view too large, where the trajectories' bulk would fit it: one
    position far off the others (a tracking error) is blamed on that row, not on --px-per-m."""
    from crowdflow.synth.view import MAX_SIDE_PX

    xmin, ymin, xmax, ymax = bounds
    if max(xmax - xmin, ymax - ymin) + 2 * margin <= MAX_SIDE_PX / px_per_m or len(traj.x) < 10:
        return
    n = len(traj.x)
    k = max(1, int(STRAY_SHARE * n))  # rows left out at each end
    xs, ys = np.sort(traj.x), np.sort(traj.y)
    lo, hi = np.array([xs[k], ys[k]]), np.array([xs[n - 1 - k], ys[n - 1 - k]])
    if max(hi - lo) + 2 * margin > MAX_SIDE_PX / px_per_m:
        return  # the people themselves span more than the largest video: --px-per-m is what to change
    xy = np.column_stack((traj.x, traj.y))
    off = np.max(np.maximum(lo - xy, xy - hi), axis=1)  # m outside the bulk's box
    k = int(np.argmax(off))
    where = f"x {lo[0]:.3g}..{hi[0]:.3g}, y {lo[1]:.3g}..{hi[1]:.3g} m"
    raise BadInput(f"person {int(traj.id[k])} at frame {int(traj.frame[k])} is at ({traj.x[k]:.6g}, {traj.y[k]:.6g}) "
                   f"m, {off[k]:.3g} m outside where the others walk ({where}): the video would have to cover it",
                   "drop that row (a tracking error?) or pass --geometry with the scene's walkable area")


def check_two_frames(n_frames: int, span: float, p: SynthParams) -> None:
    """BadInput where the video would have fewer than two frames (span: s from the first to the last frame)."""
    if n_frames >= 2:
        return
    if p.fps is not None and span > 0:
        raise BadInput(f"the video at --fps {p.fps:g} would have a single frame (the trajectories last {span:.3g} s)",
                       f"raise --fps above {1.0 / span:.3g}, or pass a longer --duration")
    raise BadInput("the trajectories span a single frame", "a video needs at least two frames")


def open_video_writer(path: Path, fps: float, view: View) -> cv2.VideoWriter:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), (view.width, view.height))
    if not vw.isOpened():
        raise BadInput(f"cannot write the video {path} (OpenCV has no mp4v encoder here)",
                       "install opencv-python-headless with FFmpeg")
    return vw


def synthesize(traj_m: Trajectories, geometry: SceneGeometry | None, p: SynthParams, out_dir: Path, *,
               source_name: str = "", source_sha: str = "", show_progress: bool = True) -> dict:
    """Render a scene into out_dir (see OUTPUTS). Returns a summary for the manifest."""
    traj_m = window(traj_m, p.start, p.duration)
    span = float(traj_m.frame.max()) / traj_m.fps  # s from the first to the last frame rendered
    if p.fps is not None:
        traj_m = resample(traj_m, p.fps)
    fps = traj_m.fps
    view = scene_view(traj_m, geometry, p)
    traj_px = view.trajectories(traj_m)
    idx = frame_index(traj_px)
    check_two_frames(idx.n_frames, span, p)
    if idx.n_frames > MAX_FRAMES:
        raise BadInput(f"{idx.n_frames} frames is too long a video", "pass --duration")
    renderer = Renderer(traj_px, view, geometry, seed=p.seed)
    grid = truth_grid(width=view.width, height=view.height, dx_px=p.dx)
    gridder = TruthGridder(grid, width=view.width, height=view.height, px_per_m=view.px_per_m, fps=fps)
    rng = np.random.default_rng(p.seed + 2)
    params = asdict(p)
    video = open_video_writer(out_dir / VIDEO, fps, view)
    bar = progress("frames") if show_progress else contextlib.nullcontext()
    try:
        with FlowWriter(out_dir / FLOW_TRUTH, height=view.height, width=view.width, fps=fps, method="truth",
                        params=params, source_sha=source_sha, source_name=source_name, with_mask=True,
                        extra_attrs={"px_per_m": view.px_per_m,
                                     N.H5_ATTR_WORLD_TO_PX: view.transform.to_attr()}) as flow_out, bar:
            task = bar.add_task(f"synth {source_name}", total=idx.n_frames) if show_progress else None
            for i in range(idx.n_frames):
                rows = idx.rows(i)
                img, own = renderer.frame(rows)
                video.write(apply_camera(img, p.camera, rng))
                if i < idx.n_frames - 1:
                    d = idx.disp[rows]
                    flow = pixel_flow(own.owner, d)
                    flow_out.append(flow, time=i / fps, frame=i, dt=1.0 / fps, mask=own.mask)
                    gridder.add(mask=own.mask, flow=flow,
                                positions=np.stack((traj_px.x[rows], traj_px.y[rows]), axis=-1),
                                velocities=np.stack((traj_px.vx[rows], traj_px.vy[rows]), axis=-1))
                if task is not None:
                    bar.advance(task)
    finally:
        video.release()
    geom_wkt = geometry.to_text() if geometry is not None else ""
    ds = gridder.dataset(time=np.arange(idx.n_frames - 1) / fps, source=source_name, params=params,
                         attrs={"view": json.dumps(view.to_dict()), N.ATTR_GEOMETRY_WKT: geom_wkt,
                                N.ATTR_WORLD_TO_PX: view.transform.to_attr(),
                                "camera": p.camera, "n_people": traj_px.n_people})
    write_fields(ds, out_dir / TRUTH)
    write_transform(out_dir / VIDEO, view.transform)
    note = (f"crowdflow synth of {source_name}: top-down view, {view.px_per_m:g} px/m, image origin (top-left) "
            f"at x={view.origin[0]:g} m, y={view.origin[1]:g} m; y_px = (y_top - y_m) * px_per_m")
    write_juelich_text(traj_m, out_dir / TRAJ_M, comment=note)
    write_pixel_csv(traj_px, out_dir / TRAJ_PX)
    return {"frames": idx.n_frames, "people": traj_px.n_people, "width": view.width, "height": view.height,
            "fps": fps, "px_per_m": view.px_per_m, "grid": grid.to_dict()}
