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

import shapely
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.geometry import SceneGeometry, WorldToPixel, parse_lines
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import CENTRIPETAL, GOAL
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


def dataset_scene(name: str, fields: xr.Dataset, *, where: str = "the fields") -> SceneGeometry | None:
    """The dataset's scene in the fields' space units (None where the dataset has no geometry).

    BadInput for an unknown dataset, or fields the geometry cannot be placed on.
    """
    from crowdflow.datasets import load_dataset

    ds = load_dataset(name)
    text = ds.geometry_text()
    if not text:
        return None
    geom = parse_lines(text, source=f"dataset '{name}' geometry")
    forces = _body_forces(ds.body_force)
    if GOAL in forces and not geom.exits:
        raise BadInput(f"dataset '{name}' uses the goal force but its geometry has no exit",
                       "add an `exit: POLYGON ((...))` line to its geometry")
    units = fields.attrs.get(N.ATTR_SPACE_UNITS, "px")
    if units == "px":
        geom = geom.transformed(fields_transform(fields, dataset=name, where=where))
    elif units != "m":
        raise BadInput(f"{where} are in '{units}': dataset '{name}' geometry cannot be placed",
                       "use fields in px or m")
    centre = None
    if CENTRIPETAL in forces:
        c = geom.walkable.centroid
        centre = (float(c.x), float(c.y))
    scene = geom.replace(body_forces=forces, centre=centre, name=name)
    check_overlap(scene, fields, where=where)
    return scene


def check_overlap(scene: SceneGeometry, fields: xr.Dataset, *, where: str) -> None:
    """BadInput where the walkable area misses the fields' grid (geometry of another place)."""
    from crowdflow.io.fields import grid_of

    g = grid_of(fields)
    box = shapely.box(g.x0, g.y0, g.x0 + g.nx * g.dx, g.y0 + g.ny * g.dx)
    walk = scene.walkable_area()
    if walk.intersection(box).area < 0.25 * min(walk.area, box.area):
        raise BadInput(f"dataset '{scene.name}' walkable area lies mostly outside the grid of {where}",
                       "train on fields of that dataset, or without --dataset")


def build_scene(scene: SceneGeometry | None, grid: GridSpec, *, device=None, dtype=torch.float32) -> Scene:
    """The engine's scene on `grid` (no walls where scene is None); goal direction along walkable paths."""
    return Scene.from_geometry(grid, scene, goal="path", dtype=dtype, device=device)
