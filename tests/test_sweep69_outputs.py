"""Sweep 69/80: options that changed nothing or overrode what a file carries, and outputs placed half or stale.

Each refused case is one `error:` line, exit 2, no traceback and nothing new in the cache (`run_case`).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import write_fields
from tests.test_bad_inputs import run_case
from tests.test_train import drifting_blob

runner = CliRunner()


# --- analyze density: what the file's own density reads ------------------------------------------

def _prediction(path: Path, *, radius: float = 0.3) -> Path:
    """A file read as a prediction (start_frame, model, mass): its density is mass over pi r_p^2."""
    ds = drifting_blob(6).assign_attrs(start_frame=2, model="full", particle_radius=radius)
    write_fields(ds, path)
    return path


def _own_density(path: Path) -> Path:
    """Fields that carry their own density, as simulate writes them."""
    ds = drifting_blob(6)
    write_fields(ds.assign(density=ds["mass"] * 2.0), path)
    return path


@pytest.mark.parametrize("make, option, says", [
    (_prediction, ["--radius", "1"], "--radius 1 contradicts the model's particle radius (0.3)"),
    (_prediction, ["--body-area", "0.2"], "--body-area is not used for density: p.nc is a prediction"),
    (_own_density, ["--body-area", "0.2"], "--body-area is not used for density: p.nc carries its own density"),
    (_own_density, ["--cells"], "--cells is not used for density: p.nc carries its own density"),
])
def test_a_density_option_the_file_makes_unused_or_contradicts_is_refused(tmp_path, make, option, says):
    """--radius overrode a prediction's particle radius (18.9 m-2 for 3.28); --body-area and --cells changed
    nothing where the density is the file's own, each a cache entry of its own with exit 0."""
    f = make(tmp_path / "p.nc")
    res = run_case(tmp_path, ["analyze", "density", str(f), *option])
    assert says in " ".join(res.output.split()), res.output


def test_the_predictions_own_radius_is_the_same_entry_and_a_pipeline_refuses_another(tmp_path):
    f = _prediction(tmp_path / "p.nc")
    cache = ["--cache-dir", str(tmp_path / "c")]
    plain = runner.invoke(app, ["analyze", "density", str(f), *cache])
    same = runner.invoke(app, ["analyze", "density", str(f), "--radius", "0.3", *cache])
    assert plain.exit_code == same.exit_code == 0, plain.output + same.output
    assert len(list((tmp_path / "c").glob("analyze/*/*/"))) == 1
    toml = tmp_path / "p.toml"
    toml.write_text(f'[[stage]]\nname = "analyze"\nquantity = "pressure"\nfields = "{f}"\nradius = 2\n')
    res = run_case(tmp_path, ["run", str(toml)], out=False)
    assert "radius = 2 contradicts the model's particle radius" in " ".join(res.output.split()), res.output


# --- simulate: --radius of polygons, --seed of a crowd the trajectories give ----------------------

SIM = ["simulate", "--scene", "evacuation", "--duration", "1s", "--no-video"]
SQUARE = "POLYGON ((3 3, 4 3, 4 4, 3 4, 3 3))"


@pytest.mark.parametrize("extra, says", [
    (["--add-obstacle", SQUARE, "--radius", "2"], "--radius sizes the pillars of --add-obstacle \"POINT (x y)\", "
                                                  "and every obstacle added is a polygon"),
    (["--event", f"add-obstacle@0.5 {SQUARE} radius=2"], "an add-obstacle event of a Polygon does not use radius"),
])
def test_a_radius_no_point_obstacle_takes_is_refused(tmp_path, extra, says):
    """A polygon keeps its shape: --radius 2 ran the unedited obstacle, exit 0, in a cache entry of its own."""
    res = run_case(tmp_path, SIM + extra)
    assert says in " ".join(res.output.split()), res.output


def test_a_seed_with_start_from_is_refused(tmp_path):
    """The seed draws only the spawn areas' positions: every person of --start-from starts from the file, and the
    run with --seed 7 was the run without it, to the byte."""
    traj = tmp_path / "t.txt"
    traj.write_text("# framerate: 10\n1 0 1 3\n1 1 1.1 3\n2 0 2 3\n2 1 2.1 3\n")
    res = run_case(tmp_path, SIM + ["--start-from", str(traj), "--seed", "7"])
    assert "--seed 7 draws the people's initial positions, and --start-from gives everyone's" in res.output


# --- predict -o PRED.nc: the files beside it --------------------------------------------------------

@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("trained")
    write_fields(drifting_blob(30), d / "f.nc")
    res = runner.invoke(app, ["train", "--fields", str(d / "f.nc"), "--model", "fluid", "--epochs", "1",
                              "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "1", "--cache-dir",
                              str(d / "c"), "-o", str(d / "model.pt")])
    assert res.exit_code == 0, res.output
    return {"fields": d / "f.nc", "model": d / "model.pt"}


def _predict(trained, cache: Path | None, *extra: str) -> list[str]:
    return ["predict", "--model", str(trained["model"]), "--fields", str(trained["fields"]), "--horizon", "0.3s",
            "--trials", "1", *(["--cache-dir", str(cache)] if cache else []), *extra]


def test_a_folder_where_predict_writes_beside_its_output_is_refused_before_computing(trained, tmp_path):
    """A folder at PRED.alarm.png was found only after pred.nc, its trajectories and alarm.nc were placed."""
    out = tmp_path / "al"
    (out / "pr.alarm.png").mkdir(parents=True)
    res = run_case(tmp_path, _predict(trained, None, "--start", "2s", "--alarm", "5", "-o", str(out / "pr.nc")),
                   out=False, outs=[out / "pr.nc", out / "pr.trajectories.csv", out / "pr.alarm.nc"])
    assert f"{out / 'pr.alarm.png'} is a folder, where this command writes its alarm.png" in res.output, res.output
    assert sorted(p.name for p in out.iterdir()) == ["pr.alarm.png"]


def test_the_files_an_earlier_predict_wrote_beside_and_this_one_does_not_are_removed(trained, tmp_path):
    """--alarm (or --flow), then not: pr.alarm.nc and pr.alarm.png of the first run stayed beside the new pr.nc
    (the fields of a video's flow take --flow too, and its pr.flow_pred.h5 stayed alike). A user's own file, and
    another prediction's, stay."""
    out = tmp_path / "al"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    first = runner.invoke(app, _predict(trained, tmp_path / "c", "--start", "2s", "--alarm", "5", "-o",
                                        str(out / "pr.nc")))
    other = runner.invoke(app, _predict(trained, tmp_path / "c", "--start", "2s", "--alarm", "5", "-o",
                                        str(out / "other.nc")))
    assert first.exit_code == other.exit_code == 0, first.output + other.output
    assert {"pr.alarm.nc", "pr.alarm.png"} <= {p.name for p in out.iterdir()}
    again = runner.invoke(app, _predict(trained, tmp_path / "c", "--start", "2.5s", "-o", str(out / "pr.nc")))
    assert again.exit_code == 0, again.output
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == [
        "notes.txt", "other.alarm.nc", "other.alarm.png", "other.nc", "other.trajectories.csv", "pr.nc",
        "pr.trajectories.csv"]
    assert "pr.alarm.nc, pr.alarm.png of its last run removed" in " ".join(again.output.split())


# --- simulate --start-from: who enters within the run, and a file that is no trajectory text --------

def test_people_first_seen_after_the_end_of_the_run_are_left_out_in_one_line(tmp_path):
    """Person 2, first seen at 50 s, was '1 entering' of a 1 s run and summary.json's entering: 1."""
    import json

    late = tmp_path / "late.txt"
    late.write_text("# framerate: 10\n# id frame x/m y/m\n1 0 1 3\n2 500 3 3\n")
    res = runner.invoke(app, SIM + ["--start-from", str(late), "--cache-dir", str(tmp_path / "c"), "-o",
                                    str(tmp_path / "o")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "1 people, 1 s" in text and "entering" not in text.split("people out")[0], res.output
    assert "left out 1 of the 2 people of --start-from: first seen at or after the end of the 1 s run" in text
    assert json.loads((tmp_path / "o" / "summary.json").read_text())["entering"] == 0
    late.write_text("# framerate: 10\n# id frame x/m y/m\n1 0 -50 3\n2 500 3 3\n")  # the one inside comes too late
    res = run_case(tmp_path, SIM + ["--start-from", str(late)])
    assert "nobody of the trajectories is seen inside scene evacuation before the end of the 1 s run" in res.output


def test_a_netcdf_given_as_start_from_is_named_not_a_codec_error(tmp_path):
    """synth's truth.nc as --start-from said "'utf-8' codec can't decode byte 0x89 in position 0"."""
    nc = tmp_path / "truth.nc"
    write_fields(drifting_blob(2), nc)
    res = run_case(tmp_path, SIM + ["--start-from", str(nc)])
    text = " ".join(res.output.split())
    assert "truth.nc is an HDF5 / netCDF-4 file, not a trajectory text file" in text and "codec" not in text
    assert "synth writes trajectories_m.txt" in text
