"""A dataset's scene on the fields' grid: walls, exits and body force for training and prediction.

The dataset config holds the geometry in metres (world coordinates, y up; crowdflow.io.geometry)
and names the body force (`goal`, `centripetal`, `none`). Fields come in one of two spaces:

- metres (`space_units = "m"`, true fields of trajectories): the geometry applies as it is;
- pixels of a video: the geometry goes through the video's world-to-pixel transform, which the
  stage that knew the camera wrote into the fields' attributes (`world_to_px`: synth beside its
  video and in truth.nc, extract into flow.h5, grid into fields.nc). Fields without it (a camera
  video with no calibration, or caches made before the attribute existed) are a BadInput.

The scene is a `SceneGeometry` in the fields' units (kept in the checkpoint, so predict and eval
rebuild the very scene training used); `build_scene` rasterises it on a grid with the goal
direction along walkable paths (`Scene.from_geometry`, the one simulate uses).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import shapely
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.io.geometry import (SceneGeometry, WorldToPixel, check_not_in_pixels, own_px_per_m, parse_lines,
                                   read_lines)
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import CENTRIPETAL, GOAL
from crowdflow.mpm.navigation import walkable_cells
from crowdflow.mpm.scene import Scene


def _body_forces(name: str) -> tuple[str, ...]:
    return {"goal": (GOAL,), "centripetal": (CENTRIPETAL,)}.get(name, ())


def fields_transform(fields: xr.Dataset, *, dataset: str, where: str) -> WorldToPixel:
    """The world-to-pixel transform the fields carry, or BadInput naming the way out."""
    value = fields.attrs.get(N.ATTR_WORLD_TO_PX)
    if value is None:
        raise BadInput(f"{where} are not of the video synth renders for dataset '{dataset}' (no {N.ATTR_WORLD_TO_PX} "
                       f"attribute): its walls cannot be placed",
                       f"train on fields of `crowdflow synth {dataset}` (older caches: extract and grid again "
                       "with --force), or without --dataset")
    return WorldToPixel.from_attr(value, where=where)


TRAIN_HINT = "train on fields of that dataset, or without --dataset"
GIVEN_HINT = "give the fields' own scene (--scene NAME of a dataset, --scene FILE.wkt in metres, or --scene none)"


def dataset_scene(name: str, fields: xr.Dataset, *, where: str = "the fields",
                  forces: tuple[str, ...] | None = None) -> SceneGeometry | None:
    """The dataset's scene in the fields' space units (None where the dataset has no geometry).

    forces: None, the dataset's own body force (training); else the scene is one a user names for a
    model's prediction (`named_scene`) and rolls out with the model's own forces, said so in errors.

    BadInput for an unknown dataset, or fields the geometry cannot be placed on.
    """
    from crowdflow.datasets import load_dataset

    ds = load_dataset(name)
    text = ds.geometry_text()
    if not text:
        return None
    geom = parse_lines(text, source=f"dataset '{name}' geometry")
    given = forces is not None
    forces = model_forces(forces, geom) if given else _body_forces(ds.body_force)
    if GOAL in forces and not geom.exits:
        raise BadInput(f"dataset '{name}' uses the goal force but its geometry has no exit",
                       "add an `exit: POLYGON ((...))` line to its geometry")
    return placed(geom, fields, forces=forces, name=name, what=f"dataset '{name}'", where=where, given=given)


def model_forces(trained: tuple[str, ...], geom: SceneGeometry) -> tuple[str, ...]:
    """The body forces a model trained with, in a scene it is given: the goal only where the scene
    has exits or goals to head for (a model trained without a force never gets one)."""
    return tuple(f for f in trained if f != GOAL or geom.goal_areas())


def placed(geom: SceneGeometry, fields: xr.Dataset, *, forces: tuple[str, ...], name: str, what: str,
           where: str, given: bool = False) -> SceneGeometry:
    """A geometry in metres in the fields' space units (through their world-to-pixel transform where
    they are in px), with its body forces; BadInput where it cannot be placed or misses the grid.

    given: a scene a user names for a prediction (`named_scene`), not a training dataset's: the errors' fixes say so.
    """
    units = fields.attrs.get(N.ATTR_SPACE_UNITS, "px")
    if units == "px" and N.ATTR_WORLD_TO_PX not in fields.attrs and given:
        raise BadInput(f"{where} carry no {N.ATTR_WORLD_TO_PX} (the camera's ground transform): {what} in metres "
                       "cannot be placed on their pixels", "grid them with --calibration, or give --scene none")
    if units == "px":
        geom = geom.transformed(fields_transform(fields, dataset=name, where=where))
    elif units != "m":
        raise BadInput(f"{where} are in '{units}': {what} geometry cannot be placed", "use fields in px or m")
    centre = None
    if CENTRIPETAL in forces:
        c = geom.walkable.centroid
        centre = (float(c.x), float(c.y))
    scene = geom.replace(body_forces=forces, centre=centre, name=name)
    check_overlap(scene, fields, where=where, what=what, hint=GIVEN_HINT if given else TRAIN_HINT)
    check_exits_reachable(scene, what=what)
    return scene


def check_exits_reachable(scene: SceneGeometry, *, what: str) -> None:
    """BadInput for an exit or goal off the walkable area (coordinates of another place, or in other units):
    the goal force pulled everyone towards it, across the walls. One off the fields' grid but on the walkable
    area is an exit out of the camera's view, which people head for along a straight line."""
    walk = scene.walkable_area()
    named = [(f"exit '{e.name}'", e.area) for e in scene.exits] + [(f"goal {k + 1}", a) for k, a in
                                                                     enumerate(scene.goals)]
    for label, area in named:
        if not area.intersects(walk):
            raise BadInput(f"{what}: {label} lies outside its walkable area",
                           "an exit is a part of the walkable area; fix its coordinates (metres, y up)")


NO_SCENE = "none"  # `predict --scene none`: no walls, people wherever the fields show crowd


def trained_forces(ck) -> tuple[str, ...]:
    """The body forces a checkpoint's model was trained with (none without a scene): a scene named for other
    fields (`named_scene`) rolls out with these."""
    return tuple(ck.scene.body_forces) if ck.scene is not None else ()


def named_scene(value: str, fields: xr.Dataset, *, trained: tuple[str, ...],
                where: str = "the fields") -> SceneGeometry | str:
    """The scene a user names for fields (`predict --scene`): a dataset's (its name), a file of
    `name: WKT` lines in metres, or NO_SCENE for none. The body forces are `trained`, the model's own
    (`model_forces`): a scene changes the walls and exits a model rolls out in, not the model."""
    from crowdflow.datasets import dataset_names

    if value.strip().lower() == NO_SCENE:
        return NO_SCENE
    # a dataset's name wins over a file of that name in the working folder (`./demo` is the file)
    named = "/" not in value and not Path(value).suffix and value in dataset_names()
    if not named and (value.endswith(".wkt") or "/" in value or Path(value).is_file()):
        path = Path(value)
        if path.suffix.lower() in NOT_WKT:  # "unknown shape 'description = ...'" for a dataset's config
            raise BadInput(f"--scene {value} is a {path.suffix} file, not a scene of `name: WKT` lines in metres",
                           "give a .wkt file (`walkable: POLYGON ((...))` lines), a dataset's name, or none")
        geom = read_lines(path)
        return placed(geom, fields, forces=model_forces(trained, geom), name=path.stem, what=f"scene {path}",
                      where=where, given=True)
    if not named:
        raise BadInput(f"--scene {value}: no dataset of that name, and no such file",
                       f"give a dataset ({', '.join(dataset_names())}), a .wkt file of the scene in metres (y up), "
                       "or none")
    scene = dataset_scene(value, fields, where=where, forces=trained)
    if scene is None:
        raise BadInput(f"--scene {value}: dataset '{value}' has no geometry", "give a .wkt file of the scene, or none")
    return scene


NOT_WKT = (".toml", ".nc", ".h5", ".json", ".pt", ".csv", ".mp4", ".avi")  # files --scene is often given by mistake
OUTSIDE_SHARE = 0.1  # the largest share of the crowd a scene may leave outside its walkable area
SAMPLED_FRAMES = 200  # frames spread over a file that measure where its crowd is


def crowd_outside(scene: SceneGeometry, fields: xr.Dataset) -> float:
    """The share of the fields' crowd (occupancy, else mass, summed over up to SAMPLED_FRAMES frames
    spread over the file) in cells whose centres lie more than a cell outside the walkable area."""
    from crowdflow.io.fields import grid_of

    g = grid_of(fields)
    inside = walkable_cells(g, scene.walkable_area().buffer(g.dx))  # [ny, nx]
    var = N.VAR_OCCUPANCY if N.VAR_OCCUPANCY in fields else N.VAR_MASS
    step = -(-fields.sizes[N.DIM_TIME] // SAMPLED_FRAMES)  # ceil: at most SAMPLED_FRAMES frames
    frames = np.asarray(fields[var].isel({N.DIM_TIME: slice(None, None, step)}).values)
    crowd = np.nansum(np.maximum(frames, 0), axis=0, dtype=np.float64)  # [ny, nx]; NaN counts as none
    total = float(crowd.sum())
    return float(crowd[~inside].sum()) / total if total > 0 else 0.0


SCENE_HINT = ("give the fields' own scene (predict or eval --scene NAME, FILE.wkt or none; eval --dataset NAME), "
              "or use fields of that scene")


def check_crowd_inside(scene: SceneGeometry, fields: xr.Dataset, *, where: str, whose: str,
                       hint: str = SCENE_HINT) -> None:
    """BadInput where more than OUTSIDE_SHARE of the fields' crowd lies outside the scene: its walls
    would pile those people up on their far side (fields of a wider view than the scene's)."""
    share = crowd_outside(scene, fields)
    if share > OUTSIDE_SHARE:
        raise BadInput(f"{share:.0%} of the crowd {where} show lies outside the walkable area of {whose}", hint)


def check_overlap(scene: SceneGeometry, fields: xr.Dataset, *, where: str, what: str | None = None,
                  hint: str = TRAIN_HINT) -> None:
    """BadInput where the walkable area misses the fields' grid (geometry of another place); what: the
    scene in words (default its name), hint: the fix for the caller's command."""
    from crowdflow.io.fields import grid_of

    g = grid_of(fields)
    box = shapely.box(g.x0, g.y0, g.x0 + g.nx * g.dx, g.y0 + g.ny * g.dx)
    walk = scene.walkable_area()
    if walk.intersection(box).area < 0.25 * min(walk.area, box.area):
        what = what or (f"scene '{scene.name}'" if scene.name else "the scene")
        raise BadInput(f"{what}: its walkable area lies mostly outside the grid of {where}", hint)


def build_scene(scene: SceneGeometry | None, grid: GridSpec, *, device=None, dtype=torch.float32) -> Scene:
    """The engine's scene on `grid` (no walls where scene is None); goal direction along walkable paths."""
    return Scene.from_geometry(grid, scene, goal="path", dtype=dtype, device=device)


def frame_extent(fields: xr.Dataset, px_per_m: float | None) -> tuple[float, float] | None:
    """(width, height) of the video frame the fields were gridded from, in their space units (a --roi grid is a
    part of it), or None where they do not say."""
    try:
        w, h = float(fields.attrs["frame_width"]), float(fields.attrs["frame_height"])
    except (KeyError, TypeError, ValueError):
        return None
    if str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px")) == "m":
        return (w / px_per_m, h / px_per_m) if px_per_m else None
    return w, h


def check_fits(scene: SceneGeometry, fields: xr.Dataset, *, trained_in: bool, where: str = "the fields",
               hint: str = SCENE_HINT) -> None:
    """`check_overlap` and `check_crowd_inside` of a scene that a model rolls out in on these fields
    (trained_in: the scene is the one the model was trained in, not one given for the fields)."""
    check_overlap(scene, fields, where=where, hint=hint)
    if not trained_in:  # a scene given for the fields (predict / eval --scene): not one written in pixels
        g = grid_of(fields)
        ppm = own_px_per_m(fields.attrs)[0]
        check_not_in_pixels(scene.walkable_area(), shapely.box(g.x0, g.y0, g.x0 + g.nx * g.dx, g.y0 + g.ny * g.dx),
                            ppm, what=f"scene '{scene.name}'" if scene.name else "the scene",
                            view_name=f"the grid of {where}", extent=frame_extent(fields, ppm))
    whose = (f"scene '{scene.name}'" if scene.name else "the scene") + (
        ", the one the model was trained in" if trained_in else "")
    check_crowd_inside(scene, fields, where=where, whose=whose, hint=hint)
