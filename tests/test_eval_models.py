"""Trained CrowdMPM variants as rows of `crowdflow eval`, explicit or the latest train artifact."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from typer.testing import CliRunner

from crowdflow.cache import Stage, default_store, run_stage
from crowdflow.cache.stage import FileInput
from crowdflow.cli.main import app
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.grid import GridSpec

runner = CliRunner()


def crowd_fields(path, n=40, fps=10.0, units="m"):
    """A slow uniform drift (0.3 m/s, breathing in time) of a dense crowd filling a 5 x 4 m room."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=10, ny=8)
    t = np.arange(n) / fps
    u = np.full((n, 8, 10), 0.3, np.float32) * (1 + 0.2 * np.sin(t))[:, None, None]
    ds = make_fields(grid=grid, time=t, fps=fps, space_units=units, u=u, v=np.zeros_like(u),
                     mass=np.full_like(u, 6.0))
    write_fields(ds, path)
    return grid


def fluid_checkpoint(path, grid):
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant

    model = CrowdMPM(load_variant("fluid"), DataScales(radius=0.2, velocity_scale=0.3, space_units="m",
                                                       frame_dt=0.1))
    save_checkpoint(Checkpoint(variant=model.variant, scales=model.scales, grid=grid, dataset="test",
                               weights=model.state_dict()), path)


def test_explicit_models_are_rows_with_distinct_names(tmp_path):
    grid = crowd_fields(tmp_path / "f.nc")
    for k in ("a", "b"):
        (tmp_path / k).mkdir()
        fluid_checkpoint(tmp_path / k / "model.pt", grid)
    res = runner.invoke(app, ["eval", "--fields", str(tmp_path / "f.nc"), "--model", str(tmp_path / "a/model.pt"),
                              "--model", str(tmp_path / "b/model.pt"), "--baselines", "persistence",
                              "--horizon", "0.3s", "--trials", "2", "--json", str(tmp_path / "m.json"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    rows = json.loads((tmp_path / "m.json").read_text())["rows"]
    assert [r["name"] for r in rows] == ["fluid (a)", "fluid (b)", "persistence"]
    assert rows[0]["n_params"] == 1 and rows[0]["n_input_frames"] == 10  # the assimilation window
    assert rows[0]["errvel"]["mean"] == pytest.approx(rows[1]["errvel"]["mean"])  # same weights, same seed


def test_bare_eval_takes_the_latest_train_artifact_and_its_fields(tmp_path):
    grid = crowd_fields(tmp_path / "f.nc")
    fluid_checkpoint(tmp_path / "model.pt", grid)
    store = default_store(tmp_path / "c")

    def fake_train(ctx):
        shutil.copyfile(tmp_path / "model.pt", ctx.output("model.pt"))

    run_stage(Stage(name="train", version=1, fn=fake_train, outputs=("model.pt",)),
              inputs={"fields": [FileInput(tmp_path / "f.nc")]}, params={"model": "fluid"}, store=store,
              label="fluid on f.nc")
    res = runner.invoke(app, ["eval", "--horizon", "0.3s", "--baselines", "mean-field", "--trials", "1",
                              "--json", str(tmp_path / "m.json"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert "<- train" in res.output and "f.nc" in res.output
    names = [r["name"] for r in json.loads((tmp_path / "m.json").read_text())["rows"]]
    assert names == ["fluid", "mean-field"]


def test_model_on_fields_in_other_units_is_one_line(tmp_path):
    crowd_fields(tmp_path / "f.nc", units="px")
    fluid_checkpoint(tmp_path / "model.pt", GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=10, ny=8))
    res = runner.invoke(app, ["eval", "--fields", str(tmp_path / "f.nc"), "--model", str(tmp_path / "model.pt"),
                              "--baselines", "none", "--horizon", "0.3s", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "trained on fields in m, the fields are in px" in res.output
    assert f"the model {tmp_path / 'model.pt'} was trained" in res.output  # of several --model, the one at fault


def trained_record(path, fractions=(0.6, 0.2, 0.2)):
    """A split record saying the model was trained on fields `path` split in time by `fractions`."""
    from crowdflow.cache.hashing import hash_file
    from crowdflow.io.fields import open_fields
    from crowdflow.learn.splits import time_record

    n = open_fields(path).sizes["time"]
    return time_record([(path.name, hash_file(path), n)], fractions).to_dict()


def test_eval_refuses_to_score_a_model_on_frames_it_trained_on(tmp_path):
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint

    grid = crowd_fields(tmp_path / "f.nc")
    fluid_checkpoint(tmp_path / "model.pt", grid)
    ck = load_checkpoint(tmp_path / "model.pt")
    ck.split = trained_record(tmp_path / "f.nc")
    save_checkpoint(ck, tmp_path / "model.pt")
    args = ["eval", "--fields", str(tmp_path / "f.nc"), "--model", str(tmp_path / "model.pt"), "--baselines",
            "persistence", "--horizon", "0.3s", "--trials", "1", "--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, [*args, "--split", "0.3,0.2,0.5"])
    assert res.exit_code == 2, res.output
    assert "trained on frames 0..23 of f.nc" in res.output and "--split 0.6,0.2,0.2" in res.output
    res = runner.invoke(app, [*args, "--json", str(tmp_path / "m.json")])  # default: the model's own split
    assert res.exit_code == 0, res.output
    assert json.loads((tmp_path / "m.json").read_text())["split"]["test"] == [32, 40]


@pytest.mark.parametrize("edit", ["attribute", "float64", "time-shift"])
def test_eval_knows_a_resaved_copy_of_the_training_fields(tmp_path, edit):
    """The record matched the file's bytes only: a copy with one attribute changed, in float64 or with its times
    shifted was scored on the model's own training frames, exit 0."""
    import xarray as xr

    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
    from crowdflow.learn.inputs import split_record

    grid = crowd_fields(tmp_path / "f.nc")
    fluid_checkpoint(tmp_path / "model.pt", grid)
    ck = load_checkpoint(tmp_path / "model.pt")
    ck.split = split_record([tmp_path / "f.nc"]).to_dict()
    save_checkpoint(ck, tmp_path / "model.pt")
    ds = xr.open_dataset(tmp_path / "f.nc", decode_times=False).load()
    if edit == "attribute":
        ds.attrs["comment"] = "re-saved"
    elif edit == "float64":
        ds = ds.astype("float64")
    else:
        ds = ds.assign_coords(time=ds["time"] + 100.0)
    ds.to_netcdf(tmp_path / "copy.nc")
    res = runner.invoke(app, ["eval", "--fields", str(tmp_path / "copy.nc"), "--model", str(tmp_path / "model.pt"),
                              "--baselines", "persistence", "--horizon", "0.3s", "--trials", "1", "--split",
                              "0.3,0.2,0.5", "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "trained on frames 0..23 of f.nc" in res.output, res.output


def test_a_model_trained_on_one_grid_predicts_on_a_larger_one(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.evaluate.trained import TrainedModel
    from crowdflow.io.fields import make_fields

    grid = crowd_fields(tmp_path / "f.nc")
    fluid_checkpoint(tmp_path / "model.pt", grid)
    big = GridSpec(x0=-1.0, y0=0.5, dx=0.5, nx=16, ny=11)  # another size and origin, same units
    t = np.arange(12) / 10.0
    u = np.full((12, 11, 16), 0.3, np.float32)
    fields = make_fields(grid=big, time=t, fps=10.0, space_units="m", u=u, v=np.zeros_like(u),
                         mass=np.full_like(u, 6.0))
    m = TrainedModel(tmp_path / "model.pt")
    pred = m.predict(fields, 2, np.array([0.1, 0.2]))
    assert pred.shape == (1, 2, 11, 16, 2) and np.isfinite(pred).all()
    assert abs(pred[0, 0, 3:-3, 3:-3, 0].mean() - 0.3) < 0.1  # the drift carries over
    in_px = make_fields(grid=big, time=t, fps=10.0, space_units="px", u=u, v=np.zeros_like(u),
                        mass=np.full_like(u, 6.0))
    with pytest.raises(BadInput, match="trained on fields in m, the fields are in px"):
        m.predict(in_px, 2, np.array([0.1]))


def test_a_split_of_whole_files_fits_on_train_runs_and_pools_the_test_runs(tmp_path):
    from crowdflow.evaluate.run import EvalData, EvalOptions, run_evaluation
    from crowdflow.io.fields import open_fields

    for k in range(4):
        crowd_fields(tmp_path / f"r{k}.nc", n=30 + 5 * k)
    runs = [open_fields(tmp_path / f"r{k}.nc") for k in range(4)]
    data = EvalData(tests=runs[2:], names=["r2.nc", "r3.nc"], train_fields=runs[:1], val_fields=runs[1:2])
    rep = run_evaluation(fields=data, options=EvalOptions(horizon_s=0.5, trials=1, cut=1,
                                                          baselines=("persistence", "damped", "mean-field")))
    assert rep["split"]["kind"] == "files" and rep["split"]["test"] == [[0, 40], [0, 45]]
    assert rep["n_starts"] == (40 - 5) + (45 - 5)  # every start of both test runs, pooled
    assert rep["report_horizons_s"] == [0.5]
    assert {r["name"] for r in rep["rows"]} == {"persistence", "damped", "mean-field"}

