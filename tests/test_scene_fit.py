"""A model's scene on fields of a wider view: refused where its walls would pile the crowd up, and
`predict --scene` gives the fields' own scene (a dataset, a WKT file in metres, or none)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import make_fields, open_fields, write_fields
from crowdflow.io.geometry import Exit, SceneGeometry
from crowdflow.io.grid import GridSpec
from crowdflow.learn.scene import crowd_outside

runner = CliRunner()
ROOM = SceneGeometry(walkable=shapely.box(0.0, 0.0, 5.0, 4.0),
                     exits=(Exit(name="exit0", area=shapely.box(4.5, 0.0, 5.0, 4.0)),),
                     body_forces=("goal",), name="room")


def crowd(path, grid: GridSpec, n: int = 16):
    """A dense crowd drifting right at 0.3 m/s over the whole grid, in metres."""
    t = np.arange(n) / 10.0
    u = np.full((n, grid.ny, grid.nx), 0.3, np.float32)
    write_fields(make_fields(grid=grid, time=t, fps=10.0, space_units="m", u=u, v=np.zeros_like(u),
                             mass=np.full_like(u, 6.0)), path)
    return open_fields(path)


ROOM_GRID = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=10, ny=8)  # the room's own 5 x 4 m
WIDE_GRID = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=20, ny=8)  # a view twice as wide: 10 x 4 m


@pytest.fixture(scope="module")
def scene_model(tmp_path_factory):
    """A fluid model trained in the room (its checkpoint keeps the scene), room and wide fields."""
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant

    d = tmp_path_factory.mktemp("scenefit")
    model = CrowdMPM(load_variant("fluid"), DataScales(radius=0.2, velocity_scale=0.3, space_units="m",
                                                       frame_dt=0.1))
    save_checkpoint(Checkpoint(variant=model.variant, scales=model.scales, grid=ROOM_GRID, dataset="room",
                               scene=ROOM, weights=model.state_dict()), d / "model.pt")
    crowd(d / "room.nc", ROOM_GRID)
    crowd(d / "wide.nc", WIDE_GRID)
    (d / "wide.wkt").write_text("walkable: POLYGON ((0 0, 10 0, 10 4, 0 4, 0 0))\n"
                                "exit: POLYGON ((9.5 0, 10 0, 10 4, 9.5 4, 9.5 0))\n")
    (d / "room.wkt").write_text(ROOM.to_text())
    return d


def predict(d, fields, *extra, out=None):
    return runner.invoke(app, ["predict", "--model", str(d / "model.pt"), "--fields", str(d / fields),
                               "--horizon", "0.3s", "--trials", "1", "--cache-dir", str(d / "cache"),
                               *(["-o", str(out)] if out else []), *extra])


def test_the_share_of_the_crowd_outside_a_scene_is_the_cells_beyond_its_walls(scene_model):
    assert crowd_outside(ROOM, open_fields(scene_model / "room.nc")) == 0.0
    # the wide view's right half lies beyond the room; its first column is within a cell of the wall
    assert crowd_outside(ROOM, open_fields(scene_model / "wide.nc")) == pytest.approx(9 / 20)


def test_a_wider_view_than_the_trained_scene_is_refused_before_anything_is_cached(scene_model):
    """Its people were sampled over the whole view and the room's walls stacked the right half's against
    the wall (on the demo: 279 of 488 people within 1 m of it), with exit 0."""
    r = predict(scene_model, "wide.nc")
    assert r.exit_code == 2, r.output
    assert ("45% of the crowd the fields show lies outside the walkable area of scene 'room', the one the model "
            "was trained in") in r.output and "--scene none" in r.output
    assert "Traceback" not in r.output
    assert not list((scene_model / "cache").rglob("prediction.nc"))


def test_eval_refuses_it_before_fitting_any_baseline(scene_model):
    r = runner.invoke(app, ["eval", "--model", str(scene_model / "model.pt"), "--fields",
                            str(scene_model / "wide.nc"), "--horizon", "0.3s", "--cache-dir",
                            str(scene_model / "cache")])
    assert r.exit_code == 2, r.output
    assert "the test fields wide.nc show lies outside" in r.output and "--dataset NAME" in r.output
    assert "fitted" not in r.output


def evaluate(d, fields, *extra):
    return runner.invoke(app, ["eval", "--model", str(d / "model.pt"), "--fields", str(d / fields), "--horizon",
                               "0.2s", "--trials", "1", "--baselines", "persistence", "--cache-dir",
                               str(d / "cache"), *extra])


def test_eval_scene_gives_the_test_fields_own_scene(scene_model, tmp_path):
    """The refusal's way out beside --fields: `--dataset NAME` could not be combined with them."""
    rows = {}
    for scene in (str(scene_model / "wide.wkt"), "none"):
        r = evaluate(scene_model, "wide.nc", "--scene", scene, "--json", str(tmp_path / "m.json"))
        assert r.exit_code == 0 and "eval     computed" in r.output, r.output
        rows[scene] = {row["name"]: row for row in json.loads((tmp_path / "m.json").read_text())["rows"]}
    assert rows["none"]["fluid"]["errvel"]["mean"] != rows[str(scene_model / "wide.wkt")]["fluid"]["errvel"]["mean"]
    r = evaluate(scene_model, "wide.nc", "--scene", "none")
    assert r.exit_code == 0 and "eval     cached" in r.output, r.output


@pytest.mark.parametrize("extra, message", [
    (("--scene", "{d}/room.wkt"), "of the crowd the test fields wide.nc show lies outside the walkable area of "
                                  "scene 'room'"),
    (("--scene", "nosuch"), "--scene nosuch: no dataset of that name, and no such file"),
])
def test_an_eval_scene_that_cannot_be_is_one_line_before_any_fit(scene_model, extra, message):
    r = evaluate(scene_model, "wide.nc", *(e.format(d=scene_model) for e in extra))
    assert r.exit_code == 2 and message in " ".join(r.output.split()), r.output
    assert "fitted" not in r.output and "Traceback" not in r.output


def test_an_eval_scene_beside_a_dataset_is_one_line(scene_model):
    from crowdflow.errors import BadInput
    from crowdflow.stages.eval import Params, check_given_scene

    with pytest.raises(BadInput, match="--scene none and --dataset demo both give the test fields' scene"):
        check_given_scene({"scene": "none", "models": [scene_model / "model.pt"],
                           "fields": [scene_model / "wide.nc"]}, Params(dataset="demo"))


def test_an_eval_scene_without_a_model_is_one_line(scene_model):
    r = runner.invoke(app, ["eval", "--fields", str(scene_model / "wide.nc"), "--horizon", "0.3s", "--baselines",
                            "persistence", "--scene", "none", "--cache-dir", str(scene_model / "cache")])
    assert r.exit_code == 2 and "the scene the trained models roll out in, and no model is evaluated" in r.output, \
        r.output


def test_predict_scene_gives_the_fields_own_scene(scene_model, tmp_path):
    r = predict(scene_model, "wide.nc", "--scene", str(scene_model / "wide.wkt"), out=tmp_path / "wkt.nc")
    assert r.exit_code == 0, r.output
    r = predict(scene_model, "wide.nc", "--scene", "none", out=tmp_path / "none.nc")
    assert r.exit_code == 0, r.output
    for name in ("wkt.nc", "none.nc"):  # the right half keeps its crowd, drifting right
        pred = xr.open_dataset(tmp_path / name).load()
        right = pred.sel(x=slice(6.0, 8.5))
        assert float(right.mass.isel(time=-1).mean()) > 0.5 * float(pred.mass.isel(time=-1).mean())
        assert float(right.u.isel(time=-1).mean()) > 0.1


def test_the_trained_scene_given_by_file_predicts_what_the_default_does(scene_model, tmp_path):
    a, b = tmp_path / "a.nc", tmp_path / "b.nc"
    assert predict(scene_model, "room.nc", out=a).exit_code == 0
    r = predict(scene_model, "room.nc", "--scene", str(scene_model / "room.wkt"), out=b)
    assert r.exit_code == 0 and "computed" in r.output, r.output  # its own cache entry
    np.testing.assert_array_equal(xr.open_dataset(a).u.values, xr.open_dataset(b).u.values)


@pytest.mark.parametrize("value, message", [
    ("nosuch", "--scene nosuch: no dataset of that name, and no such file"),
    ("hajj", "--scene hajj: dataset 'hajj' has no geometry"),
    ("missing.wkt", "geometry file not found"),
])
def test_a_scene_that_is_not_one_is_one_line(scene_model, value, message):
    r = predict(scene_model, "room.nc", "--scene", value)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_a_config_given_as_the_scene_is_named_for_what_it_is(scene_model, tmp_path):
    (tmp_path / "demo.toml").write_text('description = "a dataset config"\n')  # "unknown shape 'description = ...'"
    r = predict(scene_model, "room.nc", "--scene", str(tmp_path / "demo.toml"))
    assert r.exit_code == 2 and "is a .toml file, not a scene of `name: WKT` lines in metres" in r.output, r.output


def test_two_models_of_one_variant_get_names_of_their_own(tmp_path, monkeypatch):
    """A relative model.pt made the row "fluid ()", and two files of one folder had one name."""
    from pathlib import Path

    from crowdflow.evaluate.trained import TrainedModel, unique_names

    monkeypatch.chdir(tmp_path)
    models = []
    for path in (Path("model.pt"), tmp_path / "a.pt", tmp_path / "b.pt"):
        m = object.__new__(TrainedModel)
        m.name, m.path = "fluid", path
        models.append(m)
    names = [m.name for m in unique_names(models)]
    assert names == [f"fluid ({tmp_path.name[:8]})", "fluid (a.pt)", "fluid (b.pt)"]


def test_a_pipeline_reads_a_predict_scene_beside_its_file_and_keys_it_by_content(scene_model, tmp_path):
    """A path in a pipeline is relative to the file; the scene's content keys the prediction."""
    (tmp_path / "view.wkt").write_text((scene_model / "wide.wkt").read_text())
    pipe = tmp_path / "p.toml"
    pipe.write_text(f'[[stage]]\nname = "predict"\nmodel = "{scene_model / "model.pt"}"\n'
                    f'fields = "{scene_model / "wide.nc"}"\nscene = "view.wkt"\nhorizon = "0.3s"\ntrials = 1\n')
    cache = ["--cache-dir", str(tmp_path / "cache")]
    r = runner.invoke(app, ["run", str(pipe), *cache])
    assert r.exit_code == 0 and "predict  computed" in r.output, r.output
    assert "predict  cached" in runner.invoke(app, ["run", str(pipe), *cache]).output
    (tmp_path / "view.wkt").write_text("walkable: POLYGON ((0 0, 10 0, 10 4, 0 4, 0 0))\n")  # no exit: no goal
    r = runner.invoke(app, ["run", str(pipe), *cache])
    assert r.exit_code == 0 and "predict  computed" in r.output, r.output


def test_the_share_reads_y_the_fields_way_in_metres_and_in_pixels(tmp_path):
    """A crowd below the room's top wall is inside, one above it outside: in metres (y up) and on the
    pixels of a top-down camera (y down), placed through the fields' world_to_px."""
    from crowdflow.io.geometry import WorldToPixel
    from crowdflow.learn.scene import placed

    def rows(path, grid, low: bool, **attrs):
        t = np.arange(4) / 10.0
        mass = np.zeros((4, grid.ny, grid.nx), np.float32)
        half = grid.ny // 2
        (mass[:, :half] if low else mass[:, half:]).fill(6.0)  # rows 0..half-1 lie at the grid's lowest y
        write_fields(make_fields(grid=grid, time=t, fps=10.0, u=np.zeros_like(mass), v=np.zeros_like(mass),
                                 mass=mass, **attrs), path)
        return open_fields(path)

    tall = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=10, ny=16)  # 5 x 8 m, the room its lower half
    assert crowd_outside(ROOM, rows(tmp_path / "lo.nc", tall, True, space_units="m")) == 0.0
    assert crowd_outside(ROOM, rows(tmp_path / "hi.nc", tall, False, space_units="m")) == pytest.approx(7 / 8)
    # 20 px/m, the room's top-left corner (0, 4 m) at pixel (0, 0): the room fills rows y < 80 px
    camera = {"attrs": {"world_to_px": WorldToPixel.top_down(20.0, (0.0, 4.0)).to_attr()}}
    px = GridSpec(x0=0.0, y0=0.0, dx=10.0, nx=10, ny=16)
    for low, share in ((True, 0.0), (False, 7 / 8)):  # px rows 0..7 are the image's top: inside the room
        fields = rows(tmp_path / f"px{low}.nc", px, low, space_units="px", **camera)
        room = placed(ROOM, fields, forces=("goal",), name="room", what="scene room", where="the fields", given=True)
        assert crowd_outside(room, fields) == pytest.approx(share)


def test_a_scene_given_for_the_fields_is_not_refused_where_it_is_rolled_out(scene_model):
    """Training's correction fit and eval --dataset hand their dataset's scene to the shared setup,
    which refused one leaving 10 % of the crowd out after the whole training; only the trained-in scene
    is checked there (a named scene is checked where it is named)."""
    from crowdflow.errors import BadInput
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import setup

    ck, wide = load_checkpoint(scene_model / "model.pt"), open_fields(scene_model / "wide.nc")
    assert setup(ck, wide, scene_spec=ROOM).scene is not None
    with pytest.raises(BadInput, match="the one the model was trained in"):
        setup(ck, wide)


def test_a_named_scene_rolls_out_with_the_models_own_body_forces(scene_model, tmp_path):
    """A WKT file with an exit switched the goal force on for a model trained without one."""
    from crowdflow.learn.scene import named_scene

    wide, wkt = open_fields(scene_model / "wide.nc"), str(scene_model / "wide.wkt")
    assert named_scene(wkt, wide, trained=()).body_forces == ()
    assert named_scene(wkt, wide, trained=("goal",)).body_forces == ("goal",)
    (tmp_path / "room.wkt").write_text("walkable: POLYGON ((0 0, 10 0, 10 4, 0 4, 0 0))\n")  # no exit: no goal
    assert named_scene(str(tmp_path / "room.wkt"), wide, trained=("goal",)).body_forces == ()


def test_a_scene_that_misses_the_fields_says_the_predict_fix(scene_model, tmp_path):
    (tmp_path / "far.wkt").write_text("walkable: POLYGON ((100 100, 110 100, 110 104, 100 104, 100 100))\n")
    r = predict(scene_model, "wide.nc", "--scene", str(tmp_path / "far.wkt"))
    assert r.exit_code == 2, r.output
    assert "walkable area lies mostly outside the grid" in r.output and "--scene none" in r.output
    assert "without --dataset" not in r.output


def test_a_pipeline_scene_name_stays_a_name_beside_a_folder_of_that_name_and_on_a_cluster(scene_model, tmp_path):
    """`scene = "none"` became the path /.../none in a cluster's plan; `scene = "demo"` beside a folder
    demo/ (synth -o demo) was read as that folder."""
    from crowdflow.cluster.plan import plan

    (tmp_path / "none").mkdir()
    (tmp_path / "demo").write_text("a file of the dataset's name\n")
    pipe = tmp_path / "p.toml"
    pipe.write_text(f'[[stage]]\nname = "predict"\nmodel = "{scene_model / "model.pt"}"\n'
                    f'fields = "{scene_model / "wide.nc"}"\nscene = "none"\nhorizon = "0.3s"\ntrials = 1\n')
    r = runner.invoke(app, ["run", str(pipe), "--cache-dir", str(tmp_path / "cache")])
    assert r.exit_code == 0 and "predict  computed" in r.output, r.output
    (tmp_path / "none").rmdir()
    (tmp_path / "none").write_text("a file of that name\n")
    assert [t.inputs["scene"] for t in plan([pipe])] == ["none"]
    pipe.write_text(pipe.read_text().replace('scene = "none"', 'scene = "demo"'))
    r = runner.invoke(app, ["run", str(pipe), "--cache-dir", str(tmp_path / "cache")])
    assert r.exit_code == 2 and "walkable area of scene 'demo'" in r.output, r.output  # the dataset's, not the file


def test_the_training_videos_mean_flow_is_kept_out_of_another_scene(scene_model):
    """The output map's scene mean (the training video's own mean flow) pulled `--scene none` forecasts on
    fields of the training grid's size towards the training crowd's direction."""
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import in_scene

    ck, room = load_checkpoint(scene_model / "model.pt"), open_fields(scene_model / "room.nc")
    other = SceneGeometry(walkable=shapely.box(0.0, 0.0, 5.0, 4.0), name="room")  # the same walls, no exit
    assert in_scene(ck, room) and in_scene(ck, room, ROOM)  # eval --dataset of the training dataset
    assert not in_scene(ck, room, "none") and not in_scene(ck, room, other)
    assert not in_scene(ck, open_fields(scene_model / "wide.nc"))


def test_a_dataset_name_wins_over_a_file_of_that_name(scene_model, tmp_path, monkeypatch):
    """A file `demo` in the working folder replaced the dataset without a word."""
    import crowdflow.learn.scene as S

    monkeypatch.chdir(tmp_path)
    (tmp_path / "demo").write_text((scene_model / "wide.wkt").read_text())
    monkeypatch.setattr(S, "dataset_scene", lambda name, fields, **k: f"dataset {name}")
    assert S.named_scene("demo", open_fields(scene_model / "wide.nc"), trained=()) == "dataset demo"
    assert S.named_scene("./demo", open_fields(scene_model / "wide.nc"), trained=()).name == "demo"


def test_an_exit_off_the_walkable_area_is_one_line_and_one_out_of_view_is_not(scene_model, tmp_path):
    """The goal force pulled everyone towards an exit 40 m beyond the walls, with exit 0. An exit off the
    fields' grid on the walkable area (out of the camera's view, at 19 m of a 10 m view) is a real scene."""
    def scene(exit_x: float):
        (tmp_path / "s.wkt").write_text("walkable: POLYGON ((0 0, 20 0, 20 4, 0 4, 0 0))\n"
                                        f"exit: POLYGON (({exit_x} 0, {exit_x + 1} 0, {exit_x + 1} 4, {exit_x} 4, "
                                        f"{exit_x} 0))\n")
        return predict(scene_model, "wide.nc", "--scene", str(tmp_path / "s.wkt"))

    r = scene(50.0)
    assert r.exit_code == 2, r.output
    assert "exit 1 lies outside the walkable area (0, 0, 20, 4)" in r.output and "Traceback" not in r.output
    assert scene(19.0).exit_code == 0


def test_a_prediction_says_which_scene_it_rolled_out_in(scene_model, tmp_path):
    for extra, words in (((), "room (the one the model was trained in)"), (("--scene", "none"), "none (no walls)"),
                         (("--scene", str(scene_model / "room.wkt")), "room (given)")):
        r = predict(scene_model, "room.nc", *extra, out=tmp_path / "p.nc")
        assert r.exit_code == 0, r.output
        assert xr.open_dataset(tmp_path / "p.nc").attrs["scene"] == words


def test_a_wkt_file_with_a_byte_order_mark_reads_and_huge_coordinates_are_one_line(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.io.geometry import read_lines

    (tmp_path / "bom.wkt").write_bytes(b"\xef\xbb\xbfwalkable: POLYGON ((0 0, 5 0, 5 4, 0 4, 0 0))\n")
    assert read_lines(tmp_path / "bom.wkt").bounds() == (0.0, 0.0, 5.0, 4.0)  # "unknown shape '\ufeffwalkable'"
    (tmp_path / "huge.wkt").write_text("walkable: POLYGON ((0 0, 1e308 0, 1e308 4, 0 4, 0 0))\n")
    with pytest.raises(BadInput, match="coordinates up to 1e[+]308: not metres"):
        read_lines(tmp_path / "huge.wkt")


def test_a_fields_world_to_px_that_is_no_camera_is_one_line_where_fields_are_opened(scene_model, tmp_path):
    """`world_to_px = 'abc'` crashed predict and eval ("could not convert string to float")."""
    ds = open_fields(scene_model / "room.nc").load()
    ds.attrs.update(space_units="px", units="px s-1", world_to_px="abc")
    write_fields(ds, tmp_path / "bad.nc")
    r = predict(scene_model, "room.nc", "--scene", "none")
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["predict", "--model", str(scene_model / "model.pt"), "--fields", str(tmp_path / "bad.nc"),
                            "--horizon", "0.3s", "--cache-dir", str(tmp_path / "cache")])
    assert r.exit_code == 2, r.output
    assert "world_to_px = 'abc' is not six finite numbers" in r.output and "Traceback" not in r.output


def test_a_scene_written_in_pixels_is_refused_and_a_large_plan_in_metres_is_not(scene_model, tmp_path):
    """Walls traced on a video frame, in px, read as metres: the scene held the whole view with no wall in it and
    passed every overlap check, and its far exit drove the goal force (exit 0). Its span, about the fields'
    px per m times the view's, says so; a plan a few times larger than the view, in metres, still predicts."""
    with xr.open_dataset(scene_model / "wide.nc") as ds:
        ds = ds.load()
    ds.attrs["px_per_m"] = 40.0  # fields of a top-down camera at 40 px/m, gridded in metres
    write_fields(ds, tmp_path / "cam.nc")
    (tmp_path / "px.wkt").write_text("walkable: POLYGON ((0 0, 400 0, 400 160, 0 160, 0 0))\n"
                                     "exit: POLYGON ((380 0, 400 0, 400 160, 380 160, 380 0))\n")
    (tmp_path / "plan.wkt").write_text("walkable: POLYGON ((-20 -10, 30 -10, 30 14, -20 14, -20 -10))\n"
                                       "exit: POLYGON ((29.5 -10, 30 -10, 30 14, 29.5 14, 29.5 -10))\n")
    base = ["--model", str(scene_model / "model.pt"), "--fields", str(tmp_path / "cam.nc"), "--cache-dir",
            str(tmp_path / "c")]
    for command in (["predict", "--horizon", "0.3s", "--trials", "1"],
                    ["eval", "--horizon", "0.2s", "--trials", "1", "--baselines", "persistence", "--danger", "none"]):
        r = runner.invoke(app, [*command, *base, "--scene", str(tmp_path / "px.wkt")])
        assert r.exit_code == 2 and "Traceback" not in r.output, r.output
        said = " ".join(r.output.split())
        assert "spans 40 times the grid of" in said and "its coordinates look like pixels" in said
        assert "write the scene in metres (its coordinates / 40)" in said
    assert not (tmp_path / "c" / "predict").exists() and not (tmp_path / "c" / "eval").exists()
    (tmp_path / "street.wkt").write_text("walkable: POLYGON ((-200 -1, 200 -1, 200 5, -200 5, -200 -1))\n")
    for plan in ("plan.wkt", "street.wkt"):  # a few views across; 40 views long but 1.5 wide (px scale both axes)
        r = runner.invoke(app, ["predict", "--horizon", "0.3s", "--trials", "1", *base, "--scene",
                                str(tmp_path / plan)])
        assert r.exit_code == 0, r.output
