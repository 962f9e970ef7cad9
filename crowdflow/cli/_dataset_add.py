"""`crowdflow datasets add NAME --video clip.mp4 ...`: a user's video as a dataset config in the user config folder.

With a scene (metres) and a scale, the video's top-down world-to-pixel transform is written beside it
(`clip.world_to_px.json`, unless one is there), so extract and grid carry it to the fields and
`train --dataset NAME` places the walls on the video's pixels.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import shapely

from crowdflow.errors import BadInput, require_file
from crowdflow.ui import say


def _scene_text(scene: Path, *, px_per_m: float | None, videos: list[Path],
                sizes: list[tuple[int, int]]) -> tuple[str, list]:
    """The scene file's text, checked: it parses, and it lies on every video at the scale (or its transform); and
    the (video, WorldToPixel) transforms to write beside the videos that have none (`write_transforms`, once
    every check has passed: a failed add left one that later adds took their scale from)."""
    from crowdflow.io.geometry import (WorldToPixel, check_not_in_pixels, parse_lines, read_text, read_transform,
                                       transform_path)

    require_file(scene, "scene file", "pass `name: WKT` lines in metres to --scene")
    text = read_text(scene, what="a text file of WKT lines")
    geom = parse_lines(text, source=str(scene))
    pending = []
    for v, (w, h) in zip(videos, sizes):
        beside = transform_path(v)
        if beside.is_file():
            t = read_transform(beside)
            say(f"{'':<9}{v.name}: its scene is placed with {beside.name}")
        elif px_per_m is None:
            raise BadInput(f"--scene needs the video's scale: {v.name} has no --px-per-m and no {beside.name}",
                           "pass --px-per-m (a top-down camera), or write the transform beside the video")
        else:
            t = WorldToPixel.top_down(px_per_m, (0.0, h / px_per_m))  # world origin at the bottom-left pixel
        walk = t.apply(geom.walkable_area())
        frame = shapely.box(0, 0, w, h)
        if walk.intersection(frame).area < 0.25 * min(walk.area, frame.area):
            raise BadInput(f"the scene's walkable area lies mostly outside {v.name} ({w} x {h} px at the scale)",
                           "give its coordinates in metres from the video's bottom-left corner, or fix --px-per-m")
        check_not_in_pixels(walk, frame, t.px_per_m, what=f"the scene {Path(scene).name}", view_name=f"{v.name}")
        if not beside.is_file():
            pending.append((v, t))
    return text, pending


def interior_cells(new, video: str, width: int, height: int):
    """The dataset with cells that leave eval an interior: eval cuts --boundary-cells (3) off each side, and a grid
    of 2 * 3 cells or fewer each way has none (the add wrote the config, and `eval --dataset` failed after train).
    Default cells (`NewVideoDataset.cell_px`: 0.5 m, else 20 px) too coarse for the video become the largest that
    leave 7 each way (said on a line); a --dx too coarse is a BadInput."""
    from crowdflow.evaluate.metrics import BOUNDARY_CELLS
    from crowdflow.io.grid import GridSpec

    dx, need = new.cell_px, 2 * BOUNDARY_CELLS + 1
    grid = GridSpec.covering(x0=0.0, y0=0.0, width=width, height=height, dx=min(dx, max(width, height)))
    if min(grid.nx, grid.ny) >= need:
        return new
    fits = math.floor(10 * min(width, height) / need) / 10  # a tenth of a px that gives `need` cells, or more
    metres = (lambda d: f" ({d / new.px_per_m:.3g} m)" if new.px_per_m else "")
    if new.dx is None:
        say(f"{'':<9}[yellow]cells of {fits:g} px{metres(fits)}: the default {dx:g} px{metres(dx)} grid {video} "
            f"({width} x {height} px) into {grid.nx} x {grid.ny}, no interior once eval cuts {BOUNDARY_CELLS} boundary "
            "cells off each side[/]")
        return dataclasses.replace(new, dx=fits)
    raise BadInput(f"--dx {dx:g}{metres(dx)} grids {video} ({width} x {height} px) into {grid.nx} x {grid.ny} cells: "
                   f"no interior once eval cuts its {BOUNDARY_CELLS} boundary cells off each side",
                   f"pass --dx {fits:g} or less (px; at least {need} cells each way), or leave --dx out")


def check_distinct_contents(videos: list[Path]) -> None:
    """BadInput where two --video files hold the same bytes (a copy, a hard link): the same frames would weigh
    twice in training, recorded as one file split in time. Only files of one size are hashed."""
    from crowdflow.cache.hashing import hash_file

    by_size: dict[int, list[Path]] = {}
    for v in videos:
        by_size.setdefault(v.stat().st_size, []).append(v)  # probed: a readable file
    for same in (group for group in by_size.values() if len(group) > 1):
        first: dict[str, Path] = {}
        for v in same:
            other = first.setdefault(hash_file(v), v)
            if other is not v:
                raise BadInput(f"--video {v} holds the same bytes as --video {other}", "list each video once")


def short_test_split(video: Path, n_frames: int, rate: float, horizon: float) -> str | None:
    """The line to say where the video's test split (its last 20 % in time, as the config splits it) holds no start
    with `horizon` s after it: eval --dataset then scores a shorter horizon, and train may fit no output map, where
    the add said only 'next: crowdflow train'. The fields hold a frame per flow pair: n_frames - 2 at extract's
    default stride."""
    from crowdflow.learn.splits import split_frames

    fields = n_frames - 2
    if fields < 3:
        return None  # check_frames and extract say what is wrong with so short a video
    test = split_frames(fields, (0.6, 0.2, 0.2))[2]
    held, steps = test.stop - test.start, int(round(horizon * rate))
    if steps + 1 <= held:
        return None
    return (f"{'':<9}[yellow]--horizon {horizon:g} s is {steps} frames, and {video.name}'s test split (its last 20 %) "
            f"holds {held}: eval --dataset scores {(held - 1) / rate:.3g} s at most (--horizon "
            f"{(held - 1) / rate:.3g} fits; a longer video holds more)[/]")


def write_transforms(pending: list) -> list[Path]:
    """Write each (video, WorldToPixel) transform beside its video; the files written (removed again where one
    cannot be written)."""
    from crowdflow.io.geometry import transform_path, write_transform

    written: list[Path] = []
    for v, t in pending:
        try:
            write_transform(v, t)
        except OSError as exc:
            remove(written)
            raise BadInput(f"cannot write {transform_path(v)} ({exc.strerror or exc})",
                           "put the video in a folder you can write") from None
        written.append(transform_path(v))
    return written


def remove(paths: list[Path]) -> None:
    for p in paths:
        p.unlink(missing_ok=True)


def _scales_beside(videos: list[Path]) -> dict[Path, float]:
    """The scale (px per m) of the world_to_px.json beside each video that has one."""
    from crowdflow.io.geometry import read_transform, transform_path

    return {v: read_transform(transform_path(v)).px_per_m for v in videos if transform_path(v).is_file()}


def _scale_beside(videos: list[Path]) -> float | None:
    """The one scale (px per m) the transforms beside every video give, or None."""
    scales = _scales_beside(videos)
    one = {round(s, 9) for s in scales.values()}
    return one.pop() if len(scales) == len(videos) and len(one) == 1 else None


def check_scale_beside(videos: list[Path], px_per_m: float) -> None:
    """BadInput where a video's world_to_px.json gives another scale than --px-per-m: grid refuses that
    contradiction, so the dataset would fail at its first train (the config was written, exit 0)."""
    import math

    from crowdflow.io.geometry import transform_path

    for v, own in _scales_beside(videos).items():
        if not math.isclose(own, px_per_m, rel_tol=1e-6):
            raise BadInput(f"--px-per-m {px_per_m:g} contradicts {transform_path(v).name} beside {v.name} "
                           f"({own:g} px/m)",
                           f"pass --px-per-m {own:.10g}, or drop it: the scale is read from the file; for another "
                           f"scale remove {transform_path(v)} (an earlier `datasets add --px-per-m` writes it)")


def add_video_dataset(name: str, *, videos: list[Path], fps: float | None, px_per_m: float | None,
                      scene: Path | None, radius: float | None, horizon: float, body_force: str, description: str,
                      replace: bool, dx: float | None = None) -> None:
    """Check the videos and options, write the config, and say where it went and how to use it."""
    from crowdflow.datasets import NewVideoDataset, check_new_dataset, user_dataset_path, write_user_dataset
    from crowdflow.flow.video import check_frame_rate, check_frames, probe
    from crowdflow.io.geometry import parse_lines

    videos = [Path(v).expanduser() for v in videos]
    seen: dict[Path, Path] = {}
    for v in videos:  # the same frames twice would weigh them twice in training (train refuses such --fields)
        first = seen.setdefault(v.resolve(), v)
        if first is not v:
            raise BadInput(f"--video {v} is given twice" + ("" if first == v else f" (also as {first})"),
                           "list each video once")
    new = NewVideoDataset(name=name, videos=tuple(videos), fps=fps, px_per_m=px_per_m, particle_radius=radius, dx=dx,
                          horizon=horizon, body_force=body_force, description=description,
                          geometry="" if scene is not None else None)  # every option checked before any file
    infos = [probe(v) for v in videos]  # an unreadable video is one line
    check_distinct_contents(videos)  # after the options and probes: it hashes videos of one size whole
    sizes = {(i.width, i.height) for i in infos}
    if len(sizes) > 1:  # their fields would lie on different grids: train failed after extracting and gridding all
        shown = ", ".join(f"{v.name} {i.width} x {i.height}" for v, i in zip(videos, infos))
        raise BadInput(f"the videos of one dataset need one frame size; they are {shown} px",
                       "make a dataset of each camera's videos (or rescale them to one size)")
    notes: list[str | None] = []
    for v, info in zip(videos, infos):
        if radius is not None and 2 * radius > min(info.width, info.height):  # a person wider than the frame
            raise BadInput(f"--radius {radius:g} px makes a person wider than {v.name}'s {info.width} x "
                           f"{info.height} px frames", "give a person's radius in the video's pixels, e.g. --radius 8")
        check_frames(info)
        check_frame_rate(info)  # extract refuses a video without a sensible rate: no --fps stands in for it
        if fps is not None and abs(fps - info.fps) > 0.01 * info.fps:  # it was recorded, warned, and never applied
            raise BadInput(f"--fps {fps:g} contradicts the {info.fps:g} fps {v.name} says: extract times its "
                           "frames by the video's own clock", f"drop --fps (or pass --fps {info.fps:g})")
        length = info.n_frames / info.fps  # 0 where the container does not say
        if length > 0 and horizon >= length:
            example = min(2.0, float(f"{0.2 * length:.1g}"))  # a fifth of the video: 0.01 s of a 0.05 s one
            raise BadInput(f"--horizon {horizon:g} s is not shorter than {v.name} ({length:.3g} s): no forecast "
                           "of it could be checked",
                           f"give a horizon shorter than the video, e.g. --horizon {example:g}")
        rate = info.fps
        if horizon < 1.0 / rate:  # no frame to forecast: eval of it refused every start
            raise BadInput(f"--horizon {horizon:g} s is shorter than one frame of {v.name} ({1 / rate:.3g} s at "
                           f"{rate:g} fps)",
                           f"give a horizon of at least one frame, e.g. --horizon {min(2.0, 10 / rate):g}")
        notes.append(short_test_split(v, info.n_frames, rate, horizon))  # said once the config is written
    if px_per_m is not None:
        check_scale_beside(videos, px_per_m)
    if px_per_m is None:
        scale = _scale_beside(videos)
        if scale is not None:
            say(f"{'':<9}scale {scale:g} px/m from the world_to_px.json beside the video(s)")
            new = dataclasses.replace(new, px_per_m=scale)
            px_per_m = scale
    pending: list = []
    if scene is not None:
        text, pending = _scene_text(Path(scene), px_per_m=px_per_m, videos=videos,
                                    sizes=[(i.width, i.height) for i in infos])
        if body_force == "goal" and not parse_lines(text, source=str(scene)).exits:
            raise BadInput(f"--body-force goal needs an exit in {scene}", "add an `exit: POLYGON ((...))` line")
        new = dataclasses.replace(new, geometry=text)
    new = interior_cells(new, videos[0].name, infos[0].width, infos[0].height)
    text = check_new_dataset(new, replace_existing=replace)  # before any file is written
    written = write_transforms(pending)
    try:
        ds = write_user_dataset(new, replace_existing=replace)
    except BadInput:
        path = user_dataset_path(new.name)
        if not (path.is_file() and path.read_text(encoding="utf-8") == text):  # a config written stays whole
            remove(written)
        raise
    for path in written:
        say(f"{'':<9}wrote {path} (top-down, {px_per_m:g} px/m)")
    n = sum(i.n_frames for i in infos)
    say(f"dataset  {ds.name}  -> {ds.path}")
    say(f"{'':<9}{len(videos)} video(s), {n} frames, radius {ds.particle_radius:g} px, {ds.dx:g} px cells, "
        f"splits {ds.splits.describe()}"
        + (f", {ds.px_per_m:g} px/m" if ds.px_per_m else ", uncalibrated px"))
    for note in dict.fromkeys(n for n in notes if n):
        say(note)
    say(f"{'':<9}next: crowdflow train --dataset {ds.name}; crowdflow eval --dataset {ds.name}")
