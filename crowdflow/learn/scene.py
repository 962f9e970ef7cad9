"""A dataset's scene on the fields' grid: walls, exits and body force for training and prediction.

The dataset config holds the geometry in metres (world coordinates, y up; crowdflow.synth.scene)
and names the body force (`goal`, `centripetal`, `none`). Fields come in one of two spaces:

- metres (`space_units = "m"`, true fields of trajectories): the geometry applies as it is;
- pixels of a video `crowdflow synth` rendered from the dataset: the geometry goes through the
  same top-down view synth used (`crowdflow.synth.synthesize.scene_view`: the geometry's bounds
  plus the synth margin at the dataset's px_per_m). The fields record the video's frame size;
  a frame of another size means fields of another video, a BadInput (the walls cannot be placed).

`SceneSpec` is the geometry in the fields' units as WKT (kept in the checkpoint, so predict and
eval rebuild the very scene training used); `build_scene` rasterises it on a grid, with the goal
direction along walkable paths (crowdflow.sim.navigation.goal_field, the one simulate uses).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import shapely
import torch
import xarray as xr
from shapely import affinity

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.mpm.grid import GridSpec
from crowdflow.mpm.params import CENTRIPETAL, GOAL
from crowdflow.mpm.scene import Scene


@dataclass(frozen=True)
class SceneSpec:
    """The static scene in the fields' space units.

    Attributes:
        walkable: WKT of the walkable area (obstacles as holes).
        exits: WKT of the exits (people leave there; the goals of the goal force).
        body_forces: `goal` and / or `centripetal` (empty: none).
        centre: (x, y) of the centripetal force, or None.
        dataset: the dataset it came from.
    """

    walkable: str
    exits: tuple[str, ...] = ()
    body_forces: tuple[str, ...] = ()
    centre: tuple[float, float] | None = None
    dataset: str = ""

    def to_dict(self) -> dict:
        return {"walkable": self.walkable, "exits": list(self.exits), "body_forces": list(self.body_forces),
                "centre": None if self.centre is None else list(self.centre), "dataset": self.dataset}

    @classmethod
    def from_dict(cls, d: dict | None) -> SceneSpec | None:
        if not d:
            return None
        return cls(walkable=d["walkable"], exits=tuple(d.get("exits", ())), body_forces=tuple(d.get("body_forces", ())),
                   centre=None if d.get("centre") is None else tuple(d["centre"]), dataset=d.get("dataset", ""))

    def walkable_geometry(self):
        return shapely.from_wkt(self.walkable)


def _body_forces(name: str) -> tuple[str, ...]:
    return {"goal": (GOAL,), "centripetal": (CENTRIPETAL,)}.get(name, ())


def _synth_view(ds, geom, fields: xr.Dataset, where: str):
    """The view synth rendered the dataset with, checked against the fields' frame size."""
    from crowdflow.synth.synthesize import SynthParams, scene_view

    ppm = ds.synth.get("px_per_m", ds.px_per_m)
    if not ppm:
        raise BadInput(f"dataset '{ds.name}' has no px_per_m: its geometry (metres) cannot be placed on {where}",
                       "add px_per_m to its config, or train without --dataset")
    margin = float(ds.synth.get("margin", SynthParams.margin))
    view = scene_view(None, geom, SynthParams(px_per_m=float(ppm), margin=margin))
    fw, fh = fields.attrs.get("frame_width"), fields.attrs.get("frame_height")
    if fw is None or fh is None or (int(fw), int(fh)) != (view.width, view.height):
        got = "no frame size" if fw is None or fh is None else f"{int(fw)} x {int(fh)} px frames"
        raise BadInput(f"{where} ({got}) are not of the video synth renders for dataset '{ds.name}' "
                       f"({view.width} x {view.height} px): its walls cannot be placed",
                       f"train on fields of `crowdflow synth {ds.name}`, or without --dataset")
    return view


def _to_px(g, view):
    """Metres (y up) -> the view's px (y down): x' = (x - x0) s, y' = (y_top - y) s."""
    s = view.px_per_m
    return affinity.affine_transform(g, [s, 0.0, 0.0, -s, -view.origin[0] * s, view.origin[1] * s])


def dataset_scene(name: str, fields: xr.Dataset, *, where: str = "the fields") -> SceneSpec | None:
    """The dataset's scene in the fields' space units (None where the dataset has no geometry).

    BadInput for an unknown dataset, or fields the geometry cannot be placed on.
    """
    from crowdflow.datasets import load_dataset
    from crowdflow.synth.scene import parse_geometry

    ds = load_dataset(name)
    text = ds.geometry_text()
    if not text:
        return None
    geom = parse_geometry(text, source=f"dataset '{name}' geometry")
    units = fields.attrs.get(N.ATTR_SPACE_UNITS, "px")
    if units == "m":
        place = lambda g: g  # noqa: E731
    elif units == "px":
        if ds.trajectories is None:
            raise BadInput(f"dataset '{name}' has geometry in metres but {where} are in px of a camera video",
                           "train on fields in metres, or drop the dataset's geometry")
        view = _synth_view(ds, geom, fields, where)
        place = lambda g: _to_px(g, view)  # noqa: E731
    else:
        raise BadInput(f"{where} are in '{units}': dataset '{name}' geometry cannot be placed",
                       "use fields in px or m")
    walk = place(geom.walkable)
    forces = _body_forces(ds.body_force)
    if GOAL in forces and not geom.exits:
        raise BadInput(f"dataset '{name}' uses the goal force but its geometry has no exit",
                       "add an `exit: POLYGON ((...))` line to its geometry")
    centre = None
    if CENTRIPETAL in forces:
        c = walk.centroid
        centre = (float(c.x), float(c.y))
    spec = SceneSpec(walkable=walk.wkt, exits=tuple(place(e).wkt for e in geom.exits), body_forces=forces,
                     centre=centre, dataset=name)
    check_overlap(spec, fields, where=where)
    return spec


def check_overlap(spec: SceneSpec, fields: xr.Dataset, *, where: str) -> None:
    """BadInput where the walkable area misses the fields' grid (geometry of another place)."""
    from crowdflow.io.fields import grid_of

    g = grid_of(fields)
    box = shapely.box(g.x0, g.y0, g.x0 + g.nx * g.dx, g.y0 + g.ny * g.dx)
    walk = spec.walkable_geometry()
    if walk.intersection(box).area < 0.25 * min(walk.area, box.area):
        raise BadInput(f"dataset '{spec.dataset}' walkable area lies mostly outside the grid of {where}",
                       "train on fields of that dataset, or without --dataset")


def build_scene(spec: SceneSpec | None, grid: GridSpec, *, device=None, dtype=torch.float32) -> Scene:
    """The engine's scene on `grid` (no walls where spec is None); goal direction along walkable paths."""
    if spec is None:
        return Scene.build(grid, dtype=dtype, device=device)
    from crowdflow.sim.navigation import goal_field

    walk = spec.walkable_geometry()
    exits = [shapely.from_wkt(e) for e in spec.exits]
    goals = exits if GOAL in spec.body_forces else []
    scene = Scene.build(grid, walkable=walk, exits=exits, goals=goals, centre=spec.centre,
                        body_forces=spec.body_forces, dtype=dtype, device=device)
    if GOAL not in spec.body_forces:
        return scene
    g = goal_field(grid, walk, tuple(goals), scene.goal_dir.cpu().numpy())
    return dataclasses.replace(scene, goal_dir=torch.as_tensor(np.asarray(g), dtype=dtype, device=device))
