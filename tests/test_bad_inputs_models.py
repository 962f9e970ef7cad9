"""Bad inputs of train, predict, analyze, simulate, bench and pipelines that a sweep found crashing or misread.

The promise of tests/test_bad_inputs.py (one `error:` line, exit 2, no traceback, nothing new in the cache or
at -o), and the refusals that were wrong: an obstacle edit checked against the scene's own head count where
--people replaced it, a bench that left a model out without a word.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io.fields import write_fields
from tests.test_bad_inputs import run_case
from tests.test_train import GRID, drifting_blob

runner = CliRunner()


def _fields(path: Path, **attrs) -> Path:
    ds = drifting_blob(30)
    ds.attrs.update(attrs)
    write_fields(ds, path)
    return path


def test_a_radius_too_wide_for_the_grid_to_sample_people_is_one_line(tmp_path):
    """12 x 10 cells of 1: a radius of 2 makes people 4 across, a third of the grid (it sampled nobody and crashed in
    torch's max() of no tiles, exit 1)."""
    f = _fields(tmp_path / "f.nc")
    res = run_case(tmp_path, ["train", "--fields", str(f), "--epochs", "1", "--clip", "0.2s", "--radius", "2"])
    assert "--radius 2 makes a person 4 across, more than 1/4 of the fields' grid (12 across" in res.output, res.output


@pytest.mark.parametrize("value, shown", [("abc", "'abc'"), (0.0, "0"), (-20.0, "-20"), (np.nan, "nan"),
                                          (np.inf, "inf"), (1e308, "1e+308")])
@pytest.mark.parametrize("command", ["train", "analyze"])
def test_a_fields_scale_that_is_no_cameras_is_one_line(tmp_path, value, shown, command):
    """px_per_m = 'abc' or 1e308 crashed train, predict and analyze (exit 1); -20 and nan were blamed on a
    --radius never given; 0 trained with a default radius while predict read the camera's."""
    f = _fields(tmp_path / "f.nc", px_per_m=value)
    args = (["train", "--fields", str(f), "--epochs", "1", "--clip", "0.2s"] if command == "train"
            else ["analyze", "pressure", str(f)])
    res = run_case(tmp_path, args)
    assert f"attribute px_per_m = {shown} is not an image's scale (1e-06 to 1e+09 px per metre)" in res.output, \
        res.output


def test_train_on_the_same_fields_twice_trains_on_them_once(tmp_path, monkeypatch):
    import crowdflow.stages as stages

    f = _fields(tmp_path / "f.nc")
    seen = {}

    def run(spec, given, params, **kw):
        seen["fields"] = given["fields"]
        raise BadInput("stop here")

    monkeypatch.setattr(stages, "run", run)
    res = runner.invoke(app, ["train", "--fields", str(f), "--fields", str(f), "--epochs", "1"])
    assert seen["fields"] == [f] and "the same fields as an earlier input, trained on once" in res.output


def test_an_alarm_or_danger_density_no_crowd_reaches_is_refused():
    from crowdflow.analysis.danger import check_alarm, parse_thresholds

    with pytest.raises(BadInput, match=r"--alarm '1e308' is above 20 persons per m\^2"):
        check_alarm("1e308")  # matplotlib's overflow warnings, then a map no cell could ever light
    with pytest.raises(BadInput, match=r"--danger '25' is above 20 persons per m\^2"):
        parse_thresholds("5,25", option="--danger")
    assert check_alarm(6) == 6.0


SIM = ["simulate", "--scene", "bottleneck", "--duration", "0.2s", "--no-video"]


def test_an_obstacle_edit_is_checked_against_the_people_asked_for(tmp_path):
    """--people 30 beside a pillar was refused as the scene's own 170 people in the space left (17 persons/m^2)."""
    res = runner.invoke(app, SIM + ["--people", "30", "--add-obstacle", "POINT (3.5 4)", "--radius", "3",
                                    "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "sim")])
    assert res.exit_code == 0, res.output
    too_many = run_case(tmp_path, SIM + ["--people", "300", "--add-obstacle", "POINT (3.5 4)", "--radius", "3"])
    assert "--people 300 puts 30 persons/m^2" in too_many.output, too_many.output


def test_a_pillar_wider_than_the_scene_is_one_line(tmp_path):
    res = run_case(tmp_path, SIM + ["--add-obstacle", "POINT (3.5 4)", "--radius", "1e308"])
    assert "--radius 1e+308 m is wider than scene bottleneck" in res.output and "warn" not in res.output.lower()


def test_a_density_that_places_nobody_says_so(tmp_path):
    res = run_case(tmp_path, SIM + ["--density", "0.001"])
    assert "its spawn areas at the density asked for and its entrances place no one" in res.output, res.output


@pytest.mark.parametrize("body, says", [
    ('[[stage]]\nname = "simulate"\nscene = "bottleneck"\nvideo = false\nexit_width = "0m"\n',
     "stage 'simulate': exit_width = 0.0 must be a positive width in metres; e.g. exit_width = \"2m\""),
    ('[[stage]]\nname = "train"\nfields = 5\n', "stage 'train': fields = 5: input 5 is not a path"),
])
def test_a_pipelines_check_names_its_file_stage_and_key(tmp_path, body, says):
    """A check made as the stage is prepared said the CLI's flag (--exit-width 0.0), and a number as an input path
    named neither its key nor its stage."""
    p = tmp_path / "p.toml"
    p.write_text(body)
    res = run_case(tmp_path, ["run", str(p)], out=False)
    assert f"{p}: {says}" in res.output.replace("\n", ""), res.output


def test_bench_says_which_model_it_leaves_out_and_why(tmp_path):
    from crowdflow.bench.models import _models_on
    from tests.test_train import small_training

    small_training(tmp_path, 1)  # a model on the 12 x 10 grid of 1
    other = drifting_blob(30, grid=GRID.__class__(x0=0.0, y0=0.0, dx=2.0, nx=6, ny=5))
    said: list[str] = []
    assert _models_on(other, (tmp_path / "model.pt",), scene="demo", report=said.append) == []
    assert said and "left out[/] --model" in said[0], said
    assert "trained on a 12 x 10 grid of 1 m cells, the scene's is 6 x 5 of 2 m" in said[0], said
    here = drifting_blob(30)
    assert len(_models_on(here, (tmp_path / "model.pt",), scene="demo", report=said.append)) == 1


def test_bench_names_the_caches_models_by_key_not_as_a_users_model(tmp_path):
    """`bench --quick` said `left out --model /cache/train/..../model.pt` for cached models the user never passed,
    one line each: they are `cached model KEY skipped`, one line per reason."""
    import shutil

    from crowdflow.bench.models import _models_on
    from tests.test_train import small_training

    small_training(tmp_path, 1)
    keys = ("ab12cd34" + "0" * 24, "ef56ab78" + "0" * 24)
    paths = []
    for key in keys:
        (tmp_path / "train" / key).mkdir(parents=True)
        paths.append(Path(shutil.copy(tmp_path / "model.pt", tmp_path / "train" / key / "model.pt")))
    other = drifting_blob(30, grid=GRID.__class__(x0=0.0, y0=0.0, dx=2.0, nx=6, ny=5))
    said: list[str] = []
    assert _models_on(other, tuple(paths), scene="demo", report=said.append, cached=True) == []
    assert len(said) == 1 and "--model" not in said[0], said
    assert "cached models ab12cd34, ef56ab78 [yellow]skipped[/] on demo: trained on a 12 x 10 grid of 1 m" in said[0]


def test_bench_says_a_px_model_on_the_scenes_grid_in_metres_needs_metre_fields():
    """The demo's own model (14 x 14 cells of 20 px at 40 px per m) on the demo scene (14 x 14 of 0.5 m) was told to
    'bench a model trained on it', which it is, in px: it says how to train one in metres."""
    from types import SimpleNamespace

    from crowdflow.bench.models import _off_grid
    from crowdflow.io.grid import GridSpec

    ck = SimpleNamespace(grid=GridSpec(x0=0.0, y0=0.0, dx=20.0, nx=14, ny=14), px_per_m=40.0,
                         scales=SimpleNamespace(space_units="px"))
    why = _off_grid(ck, GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=14, ny=14), "m")
    assert "its 20 px cells are 0.5 m at 40 px per m" in why and "--px-per-m 40 --dx 0.5" in why, why
    ck.px_per_m = 12.0
    assert "bench a model trained on it" in _off_grid(ck, GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=14, ny=14), "m")


@pytest.mark.parametrize("args, says", [
    (["--set", ""], "--set '' is empty"),  # taken as no setting, where `--set ,` was refused
    (["--add-obstacle", "POINT (3.5 4 1)"], "has a z coordinate: the scene is a floor plan in x, y"),  # z dropped
])
def test_simulate_refuses_an_empty_setting_and_a_third_coordinate(tmp_path, args, says):
    res = run_case(tmp_path, SIM + args)
    assert says in res.output, res.output


def test_a_pipeline_says_which_earlier_stage_is_not_chained_into_the_next(tmp_path):
    p = tmp_path / "p.toml"
    p.write_text('[[stage]]\nname = "simulate"\nscene = "bottleneck"\npeople = 10\nduration = "0.5s"\nvideo = false\n'
                 '[[stage]]\nname = "analyze"\nquantity = "stress"\n')
    res = run_case(tmp_path, ["run", str(p)], out=False)
    assert "stage 'analyze' takes its fields from a 'grid' stage before it in the pipeline ('simulate' before it is " \
        "not chained into it)" in res.output.replace("\n", ""), res.output


@pytest.mark.parametrize("command, out, says", [
    ("grid", "x.h5", "names a .h5 file; grid writes fields.nc (a .nc file)"),
    ("analyze", "x.nc", "names a .nc file; analyze's -o is a folder"),  # it made a folder named x.nc
])
def test_an_output_named_as_another_kind_of_file_is_refused(tmp_path, command, out, says):
    from crowdflow.io.flowfile import write_flow

    if command == "grid":
        write_flow(tmp_path / "f.h5", np.full((4, 32, 32, 2), 0.1, np.float32), time=np.arange(4) / 10.0, fps=10.0)
        args = ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--dx", "8"]
    else:
        args = ["analyze", "divergence", str(_fields(tmp_path / "f.nc"))]
    res = run_case(tmp_path, [*args, "-o", str(tmp_path / out)], out=False, outs=(tmp_path / out,))
    assert says in res.output, res.output
    fine = runner.invoke(app, [*args, "-o", str(tmp_path / "result.fields"), "--cache-dir", str(tmp_path / "c")])
    assert fine.exit_code == 0, fine.output  # a suffix of no known kind is the user's choice


@pytest.mark.parametrize("peak, warned", [(86.0, True), (14.06, False)])  # a timed obstacle on a standing crowd; the
def test_simulate_warns_of_a_density_beyond_standing_room(monkeypatch, peak, warned):  # juelich scene's real peak
    from crowdflow.sim import whatif

    said: list[str] = []
    monkeypatch.setattr(whatif, "warn", said.append)
    pk = {"value": peak, "x": 3.5, "y": 4.0, "time": 1.1}
    whatif.print_summary({"scene": "bottleneck", "exits": [], "peak_density": pk,
                          "peak_stress": {"value": 1.0, "x": None, "y": None, "time": None}, "stress_units": "m2 s-2"})
    assert bool(said) == warned and (not said or "86 persons/m^2 at (3.5, 4) m, 1.10 s is more than twice" in said[0])


def test_predict_refuses_fields_at_another_scale_given_as_world_to_px(tmp_path):
    """A model of fields whose scale came as world_to_px (what grid writes) recorded none, so fields at another
    scale predicted with exit 0. Another cell size at the same scale predicts (tests/test_predict.py)."""
    from crowdflow.io.fields import make_fields
    from crowdflow.io.grid import GridSpec
    from crowdflow.learn.checkpoint import load_checkpoint

    def px_fields(path: Path, *, px_per_m: float, dx: float) -> Path:
        blob = drifting_blob(30)
        grid = GridSpec(x0=0.0, y0=0.0, dx=dx, nx=GRID.nx, ny=GRID.ny)
        ds = make_fields(grid=grid, time=blob["time"].values, fps=10, space_units="px", u=blob["u"].values,
                         v=blob["v"].values, mass=blob["mass"].values)
        ds.attrs["world_to_px"] = [px_per_m, 0.0, 0.0, -px_per_m, 0.0, 10.0 * px_per_m]
        write_fields(ds, path)
        return path

    trained = px_fields(tmp_path / "f40.nc", px_per_m=40.0, dx=1.0)
    res = runner.invoke(app, ["train", "--fields", str(trained), "--epochs", "1", "--clip", "0.2s", "--radius", "0.3",
                              "--clips-per-epoch", "1", "--cache-dir", str(tmp_path / "c"), "-o",
                              str(tmp_path / "m.pt")])
    assert res.exit_code == 0, res.output
    assert load_checkpoint(tmp_path / "m.pt").px_per_m == 40.0
    other = px_fields(tmp_path / "f20.nc", px_per_m=20.0, dx=1.0)
    res = run_case(tmp_path, ["predict", "--model", str(tmp_path / "m.pt"), "--fields", str(other), "--start", "1s",
                              "--horizon", "0.2s", "--trials", "1"])
    assert "at 40 px per m, the fields are at 20" in " ".join(res.output.split()), res.output


def test_a_cell_never_measured_is_said_as_such_by_train_and_predict(tmp_path):
    """A cell NaN in every frame: train trained on it (exit 0), and predict said "the start frame has NaN
    velocities; pass another --start", which no start could satisfy; eval alone said what it is."""
    clean = _fields(tmp_path / "f.nc")
    res = runner.invoke(app, ["train", "--fields", str(clean), "--epochs", "1", "--clip", "0.2s", "--clips-per-epoch",
                              "1", "--cache-dir", str(tmp_path / "c"), "-o", str(tmp_path / "m.pt")])
    assert res.exit_code == 0, res.output
    ds = drifting_blob(30)
    ds["u"].values[:, 3, 3] = np.nan
    write_fields(ds, tmp_path / "hole.nc")
    says = "hole.nc: variable u has no finite value in any frame in 1 cell(s)"
    for args in (["train", "--fields", str(tmp_path / "hole.nc"), "--epochs", "1", "--clip", "0.2s"],
                 ["predict", "--model", str(tmp_path / "m.pt"), "--fields", str(tmp_path / "hole.nc"), "--start", "1s",
                  "--horizon", "0.2s", "--trials", "1"]):
        res = run_case(tmp_path, args)
        assert says in res.output, res.output


def test_train_select_checks_its_o_before_the_ladder_trains(tmp_path):
    """`train --select -o` was placed after all five rungs had trained: an -o in a missing folder failed then."""
    f = _fields(tmp_path / "f.nc")
    res = run_case(tmp_path, ["train", "--select", "--fields", str(f), "--epochs", "1", "--clip", "0.2s", "-o",
                              str(tmp_path / "nowhere" / "m.pt")], out=False)
    assert "folder" in res.output and "does not exist" in res.output and "computed" not in res.output, res.output


def test_train_threads_beyond_the_machine_is_one_line(tmp_path):
    """threads = 100000 crashed loading the profiler ("failed to map segment from shared object", exit 1)."""
    write_fields(drifting_blob(30), tmp_path / "f.nc")
    (tmp_path / "p.toml").write_text('[[stage]]\nname = "train"\nfields = "f.nc"\nmodel = "fluid"\nepochs = 1\n'
                                     'threads = 100000\n')
    r = CliRunner().invoke(app, ["run", str(tmp_path / "p.toml"), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 2 and "100000 must be from 1 to" in r.output and "unexpectedly" not in r.output, r.output


def test_fields_whose_split_leaves_no_validation_frame_are_refused(tmp_path):
    """3 frames: 'val nan Errvel nan', 'best epoch 1: val loss inf', and a model cached and written, exit 0."""
    write_fields(drifting_blob(3), tmp_path / "three.nc")
    r = CliRunner().invoke(app, ["train", "--fields", str(tmp_path / "three.nc"), "--model", "fluid", "--epochs",
                                 "1", "-o", str(tmp_path / "m.pt"), "--cache-dir", str(tmp_path / "c")])
    assert r.exit_code == 2 and "leaves no validation frames" in r.output, r.output
    assert not (tmp_path / "m.pt").exists()


def test_the_default_radius_is_a_persons_at_the_cameras_scale(tmp_path):
    """grid writes the camera's world_to_px, not px_per_m: 10 px stood for 0.5 m at 20 px/m."""
    from crowdflow.io import names as N
    from crowdflow.learn.inputs import default_radius

    from crowdflow.io.fields import make_fields

    blob = drifting_blob(10)
    ds = make_fields(grid=GRID, time=blob.time.values, fps=10.0, space_units="px", u=blob.u.values,
                     v=blob.v.values, mass=blob.mass.values,
                     attrs={N.ATTR_WORLD_TO_PX: [20.0, 0.0, 0.0, -20.0, 0.0, 140.0]})
    write_fields(ds, tmp_path / "px.nc")
    assert default_radius([tmp_path / "px.nc"]) == pytest.approx(4.0)
