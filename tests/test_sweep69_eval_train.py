"""Bad inputs of `eval` and `train` a sweep found running with exit 0 (or refused late): one clear line, in a
pipeline as on the command line (the promise of tests/test_bad_inputs.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.test_bad_inputs import _fields, run_case

runner = CliRunner()
EVAL = ["--horizon", "0.5s", "--trials", "1", "--stride", "5", "--danger", "none"]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("files")
    return {"dir": d, "fields": _fields(d / "f.nc")}


def _says(res, text: str) -> None:
    assert text in res.output, res.output


def _pipeline(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(body)
    return p


def test_a_pipelines_eval_refuses_a_dataset_beside_its_fields(tmp_path, files):
    """The CLI refuses --dataset with --fields; a pipeline mixed the demo's scale and walls into the file's eval."""
    p = _pipeline(tmp_path, f'[[stage]]\nname = "eval"\nfields = "{files["fields"]}"\ndataset = "demo"\n'
                            'baselines = "persistence"\ntrials = 1\nstride = 5\nhorizon = "0.5s"\ndanger = "none"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), 'dataset = "demo" and fields = "f.nc" both name what')


def test_eval_refuses_baselines_fitted_on_the_test_file(tmp_path, files):
    """`--train-fields` of the test file fitted mean-field on the frames it was scored on: it came first, exit 0."""
    res = run_case(tmp_path, ["eval", "--fields", str(files["fields"]), "--train-fields", str(files["fields"]),
                              "--baselines", "mean-field,persistence", *EVAL], out=False)
    _says(res, "the training fields f.nc hold the velocities of the test fields f.nc")


def test_baselines_that_fit_nothing_may_name_the_test_file_as_training_fields(tmp_path, files):
    """persistence fits nothing: `--train-fields F --fields F --baselines persistence` was refused as fitted on the
    frames it is scored on (review, helper-75)."""
    from crowdflow.cli.main import app

    res = runner.invoke(app, ["eval", "--fields", str(files["fields"]), "--train-fields", str(files["fields"]),
                              "--baselines", "persistence", *EVAL, "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0 and "would be fitted on the frames" not in res.output, res.output


def test_a_pipelines_eval_refuses_validation_fields_of_the_test_velocities(tmp_path, files):
    """A copy of the test file (other bytes, the same u and v) as the validation fields, in a pipeline."""
    _copy(files["fields"], tmp_path / "copy.nc")
    other = _fields(tmp_path / "other.nc", u_value=0.5)
    p = _pipeline(tmp_path, f'[[stage]]\nname = "eval"\nfields = "{files["fields"]}"\ntrain_fields = ["{other}"]\n'
                            f'val_fields = ["{tmp_path / "copy.nc"}"]\nbaselines = "mean-field"\ntrials = 1\n'
                            'stride = 5\nhorizon = "0.5s"\ndanger = "none"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), "the validation fields copy.nc hold the velocities of the "
                                                          "test fields f.nc")


def _copy(src: Path, dst: Path) -> Path:
    """The same fields saved again: other bytes, the same u and v."""
    import xarray as xr

    with xr.open_dataset(src) as ds:
        ds.load().assign_attrs(note="a copy").to_netcdf(dst)
    return dst


@pytest.mark.parametrize("copy", [False, True])
def test_a_pipelines_train_refuses_one_file_as_training_and_validation(tmp_path, files, copy):
    """fields = [a, a], roles = ["train", "val"] chose the best epoch on the training frames, exit 0."""
    second = _copy(files["fields"], tmp_path / "copy.nc") if copy else files["fields"]
    p = _pipeline(tmp_path, f'[[stage]]\nname = "train"\nfields = ["{files["fields"]}", "{second}"]\n'
                            'roles = ["train", "val"]\nepochs = 1\nclips_per_epoch = 1\n')
    says = "f.nc (train) and copy.nc (val) hold the same fields" if copy else "f.nc is both a train and a val file"
    _says(run_case(tmp_path, ["run", str(p)], out=False), says)


def _fields_at(path: Path, px_per_m: float) -> Path:
    """Fields in px of an 84 px camera at px_per_m (the demo's walls can be placed on them at 12 px/m)."""
    import numpy as np

    from crowdflow.io.fields import make_fields, write_fields
    from crowdflow.io.grid import GridSpec

    g, n = GridSpec(x0=0.0, y0=0.0, dx=8.0, nx=11, ny=11), 30
    yy, xx = np.meshgrid(g.y_centres(), g.x_centres(), indexing="ij")
    blob = np.stack([((xx - 30 - 0.5 * t) ** 2 + (yy - 30) ** 2) < 300 for t in range(n)])
    write_fields(make_fields(grid=g, time=np.arange(n) / 10, fps=10, u=3.0 * blob, v=np.zeros(blob.shape),
                             mass=2.0 * blob, attrs={"world_to_px": np.array([px_per_m, 0, 0, -px_per_m, 0, 84.0])}),
                 path)
    return path


def test_train_names_fields_of_another_scale_than_the_datasets_before_its_chain(tmp_path, monkeypatch):
    """`train --dataset demo --fields f.nc` at 12 px/m was refused only after the demo's synth, extract and grid."""
    import crowdflow.stages.chain as chain

    def chain_ran(*a, **k):
        raise AssertionError("the dataset's synth, extract and grid ran before --fields was checked")
    monkeypatch.setattr(chain, "dataset_grids", chain_ran)
    f = _fields_at(tmp_path / "px12.nc", 12.0)
    res = run_case(tmp_path, ["train", "--dataset", "demo", "--fields", str(f), "--epochs", "1"])
    _says(res, "px12.nc (12 px/m) and the videos of dataset 'demo' (40 px/m) place its geometry differently")


@pytest.mark.parametrize("args, says", [
    (["--baselines", "none", "--drop-frames", "0.5"], "--baselines 'none' fits none: it has no effect"),
    (["--baselines", "persistence", "--drop-frames", "0.5"], "--baselines 'persistence' fits nothing"),
])
def test_eval_refuses_drop_frames_with_no_baseline_to_refit(tmp_path, files, args, says):
    """A robustness row 'drop-frames 0.5 (training) | -' with nothing refitted, exit 0."""
    _says(run_case(tmp_path, ["eval", "--fields", str(files["fields"]), *EVAL, *args], out=False), says)


def test_eval_refuses_a_pressure_threshold_with_the_danger_forecast_off(tmp_path, files):
    res = run_case(tmp_path, ["eval", "--fields", str(files["fields"]), *EVAL, "--baselines", "persistence",
                              "--danger-pressure", "0.5"], out=False)
    _says(res, "--danger-pressure 0.5 is the danger forecast's threshold, and --danger 'none' turns the forecast off")


def test_a_pipelines_eval_says_its_keys_that_have_no_effect(tmp_path, files):
    p = _pipeline(tmp_path, f'[[stage]]\nname = "eval"\nfields = "{files["fields"]}"\nbaselines = "none"\n'
                            'drop_frames = 0.5\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), 'drop_frames = 0.5 refits the baselines on fewer training '
                                                          'frames, and baselines = "none" fits none')


def test_eval_of_fields_without_a_model_says_it_scores_the_baselines_alone(tmp_path, files):
    """The help promised the latest train artifact; `--fields F` alone quietly scored the baselines only."""
    from crowdflow.cli.main import app

    res = runner.invoke(app, ["eval", "--fields", str(files["fields"]), *EVAL, "--baselines", "persistence",
                              "--cache-dir", str(tmp_path / "cache")])
    assert res.exit_code == 0, res.output
    _says(res, "no --model beside --fields: the baselines alone")
    helped = runner.invoke(app, ["eval", "--help"], env={"COLUMNS": "200"}).output
    assert "with --fields none" in helped, helped
