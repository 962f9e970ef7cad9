"""The one scene geometry (crowdflow.io.geometry): its three forms round-trip, the world-to-pixel
transform travels synth -> extract -> grid, path navigation is the engine's, and the layers hold."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch

from crowdflow.cache import Store
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import open_fields
from crowdflow.io.flowfile import open_flow
from crowdflow.io.geometry import (SceneGeometry, WorldToPixel, parse_lines, parse_wkt, read_transform,
                                   transform_path)
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.scene import Scene
from crowdflow.sim.scene_file import load_scene

ROOT = Path(__file__).resolve().parents[1]


def _same(a, b) -> bool:
    return a.symmetric_difference(b).area < 1e-9 if a.area > 0 else a.equals(b)


def test_wkt_lines_round_trip_with_holes_and_exits():
    text = ("walkable: POLYGON ((0 0, 6 0, 6 4, 0 4, 0 0))\n"
            "obstacle: POLYGON ((5 3, 5.5 3, 5.5 3.5, 5 3.5, 5 3))\n"
            "exit: POLYGON ((0 0, 0.3 0, 0.3 4, 0 4, 0 0))\n")
    g = parse_lines(text)
    assert g.walkable.area == pytest.approx(24 - 0.25) and len(g.exits) == 1
    back = parse_lines(g.to_text())
    assert _same(back.walkable, g.walkable) and _same(back.exits[0].area, g.exits[0].area)


def test_a_comment_after_a_shape_is_a_comment():
    """`exit: POLYGON (...) # door` was refused with a hint to write a POINT, which no scene line takes."""
    text = ("# hall 3\nwalkable: POLYGON ((0 0, 6 0, 6 4, 0 4, 0 0))   # the floor\n"
            "exit: POLYGON ((0 0, 0.3 0, 0.3 4, 0 4, 0 0)) # door\n")
    g = parse_lines(text)
    plain = parse_lines("walkable: POLYGON ((0 0, 6 0, 6 4, 0 4, 0 0))\n"
                        "exit: POLYGON ((0 0, 0.3 0, 0.3 4, 0 4, 0 0))\n")
    assert _same(g.walkable, plain.walkable) and len(g.exits) == 1 and _same(g.exits[0].area, plain.exits[0].area)


@pytest.mark.parametrize("name", ["bottleneck", "enclosed-push", "evacuation-pillar"])
def test_scene_file_geometry_round_trips_through_toml_and_dict(name):
    g = load_scene(name).geometry
    from_toml = SceneGeometry.from_table(tomllib.loads(g.to_toml())["geometry"], body_forces=g.body_forces,
                                         centre=g.centre, name=g.name)
    for h in (from_toml, SceneGeometry.from_dict(g.to_dict())):
        assert _same(h.walkable, g.walkable) and len(h.exits) == len(g.exits)
        assert [_same(a, b) for a, b in zip(g.obstacles, h.obstacles)] == [True] * len(g.obstacles)
        for e, f in zip(g.exits, h.exits):
            assert e.name == f.name and _same(e.area, f.area) and e.depth == f.depth
            assert (e.door is None) == (f.door is None) and (e.door is None or e.door.equals(f.door))
        assert (h.body_forces, h.centre) == (g.body_forces, g.centre)
        assert len(h.entrances) == len(g.entrances)
        for e, f in zip(g.entrances, h.entrances):
            assert _same(e.area, f.area) and (e.rate, e.velocity, e.start, e.stop) == (f.rate, f.velocity, f.start,
                                                                                           f.stop)


def test_a_checkpoint_scene_of_the_older_form_still_reads():
    old = {"walkable": "POLYGON ((0 0, 7 0, 7 5, 0 5, 0 0))", "exits": ["POLYGON ((3 0, 4 0, 4 -1, 3 -1, 3 0))"],
           "body_forces": ["goal"], "centre": None, "dataset": "demo"}
    g = SceneGeometry.from_dict(old)
    assert g.name == "demo" and g.body_forces == ("goal",) and g.exits[0].area.area == pytest.approx(1.0)


def test_bad_wkt_is_one_line_naming_the_shape():
    with pytest.raises(BadInput, match="--add-obstacle is not valid WKT"):
        parse_wkt("POLYGN ((0 0, 1 0, 1 1))", "--add-obstacle")
    with pytest.raises(BadInput, match="geometry: 'exit' is not valid WKT"):
        parse_lines("walkable: POLYGON ((0 0, 1 0, 1 1, 0 0))\nexit: POINT (")


def test_bare_wkt_lines_are_told_to_name_their_kind():
    # two bare polygons: which is the floor and which the pillar? "unknown shape 'polygon ((0 0, ...'" said neither
    with pytest.raises(BadInput, match=r"'POLYGON \(\(0 0, 9 0.*' is a WKT shape without a name"):
        parse_lines("POLYGON ((0 0, 9 0, 9 5, 0 5, 0 0))\nPOLYGON ((4 2, 5 2, 5 3, 4 3, 4 2))")
    with pytest.raises(BadInput, match="unknown shape 'wall'"):
        parse_lines("wall: POLYGON ((0 0, 1 0, 1 1, 0 0))")


def test_an_obstacle_off_the_floor_is_refused_not_dropped():
    floor = "walkable: POLYGON ((0 0, 9 0, 9 5, 0 5, 0 0))\n"
    with pytest.raises(BadInput, match=r"obstacle 2 lies outside the walkable area \(0, 0, 9, 5\)"):
        parse_lines(floor + "obstacle: POLYGON ((4 2, 5 2, 5 3, 4 3, 4 2))\n"
                    "obstacle: POLYGON ((400 200, 500 200, 500 300, 400 300, 400 200))")  # in cm, say
    g = parse_lines(floor + "obstacle: POLYGON ((8 4, 10 4, 10 6, 8 6, 8 4))")  # one overlapping the edge stays
    assert g.walkable.area == pytest.approx(45 - 1)
    with pytest.raises(BadInput, match=r"exit 1 lies outside the walkable area \(0, 0, 9, 5\)"):  # datasets add
        parse_lines(floor + "exit: POLYGON ((30 0, 40 0, 40 5, 30 5, 30 0))")  # and synth took it, exit 0


def test_world_to_pixel_is_the_synth_view_and_maps_shapes():
    from crowdflow.synth.view import View

    view = View.covering((0.0, 0.0, 7.0, 7.0), px_per_m=40.0)
    t = view.transform
    xy = np.array([[0.0, 7.0], [3.5, 2.0], [7.0, 0.0]])
    np.testing.assert_allclose(t.apply_xy(xy), view.to_px(xy))
    assert t.px_per_m == pytest.approx(40.0)
    g = parse_lines("walkable: POLYGON ((0 0, 7 0, 7 7, 0 7, 0 0))").transformed(t)
    assert g.walkable.bounds == (0.0, 0.0, 280.0, 280.0)
    assert WorldToPixel.from_attr(t.to_attr(), where="x") == t
    with pytest.raises(BadInput, match="not six finite numbers"):
        WorldToPixel.from_attr([1.0, 2.0], where="fields.nc")


def test_path_goal_goes_round_the_wall_the_straight_one_runs_into():
    """A room whose door is behind a wall: straight-line goal directions point into the wall."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=20, ny=20)
    room = shapely.box(0, 0, 10, 10).difference(shapely.box(0, 4.5, 8, 5.5))  # wall with a gap on the right
    goal = shapely.box(0, 9, 1, 10)
    kw = dict(walkable=room, goals=[goal], exits=[goal], body_forces=("goal",), dtype=torch.float64)
    straight = Scene.build(grid, **kw).goal_dir.reshape(20, 20, 2).numpy()
    path = Scene.build(grid, goal="path", **kw).goal_dir.reshape(20, 20, 2).numpy()
    j, i = 6, 2  # below the wall (y = 3.25 m, x = 1.25 m): the goal is straight up, the way is to the right
    assert straight[j, i, 1] > 0.9 and path[j, i, 0] > 0.9
    geo = SceneGeometry(walkable=room, exits=(), goals=(goal,), body_forces=("goal",))
    np.testing.assert_array_equal(Scene.from_geometry(grid, geo, dtype=torch.float64).goal_dir.numpy(),
                                  path.reshape(-1, 2))
    with pytest.raises(BadInput, match="unknown goal direction 'curvy'"):
        Scene.build(grid, goal="curvy", **kw)


def test_the_camera_travels_from_synth_through_extract_and_grid_to_the_dataset_scene(tmp_path):
    from crowdflow.learn.scene import dataset_scene
    from crowdflow.stages import extract, grid, run, synth

    store = Store(tmp_path / "c")
    s = run(synth.SPEC, {}, synth.Params(scene="demo", duration=0.4, quiet=True), store=store)
    video = s.output("video.mp4")
    t = read_transform(transform_path(video))
    assert t.to_attr() == [40.0, 0.0, 0.0, -40.0, 0.0, 280.0]  # the 7 x 7 m demo at 40 px/m, y up -> down
    assert list(open_fields(s.output("truth.nc")).attrs[N.ATTR_WORLD_TO_PX]) == t.to_attr()
    e = run(extract.SPEC, {"video": video}, extract.Params(), store=store)
    with open_flow(e.output("flow.h5")) as f:
        assert list(f.attrs[N.H5_ATTR_WORLD_TO_PX]) == t.to_attr()
    g = run(grid.SPEC, {"flow": e.entry}, grid.Params(dx=20), store=store)
    fields = open_fields(g.output("fields.nc"))
    assert list(fields.attrs[N.ATTR_WORLD_TO_PX]) == t.to_attr()
    scene = dataset_scene("demo", fields)
    assert scene.walkable.bounds == (0.0, 0.0, 280.0, 280.0) and scene.body_forces == ("goal",)
    del fields.attrs[N.ATTR_WORLD_TO_PX]  # fields of an older cache, or of an uncalibrated camera
    with pytest.raises(BadInput, match="no world_to_px attribute.*cannot be placed"):
        dataset_scene("demo", fields)


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
        elif isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
    return out


@pytest.mark.parametrize("module, banned", [
    ("crowdflow/mpm/scene.py", ("crowdflow.mpm.forces",)),
    ("crowdflow/learn/scene.py", ("crowdflow.sim", "crowdflow.synth")),
    ("crowdflow/datasets.py", ("crowdflow.synth",)),
    ("crowdflow/io/geometry.py", ("crowdflow.mpm", "crowdflow.sim", "crowdflow.synth", "crowdflow.learn")),
])
def test_the_geometry_layers_point_down(module, banned):
    bad = sorted(m for m in _imports(ROOT / module) if m.startswith(banned))
    assert not bad, f"{module} imports {bad}"
