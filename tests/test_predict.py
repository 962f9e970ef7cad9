"""Prediction: from one frame to any times, reproducible for a seed, trials, trajectories; bad inputs."""

from __future__ import annotations

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import write_fields
from crowdflow.learn.predict import prediction_times
from crowdflow.io.grid import GridSpec
from tests.test_train import drifting_blob


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    d = tmp_path_factory.mktemp("pred")
    write_fields(drifting_blob(30), d / "f.nc")
    runner = CliRunner()
    res = runner.invoke(app, ["train", "--fields", str(d / "f.nc"), "--model", "full", "--epochs", "2",
                              "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "2", "--cache-dir",
                              str(d / "cache"), "-o", str(d / "model.pt")])
    assert res.exit_code == 0, res.output
    return d


def predict(d, *extra):
    return CliRunner().invoke(app, ["predict", "--model", str(d / "model.pt"), "--fields", str(d / "f.nc"),
                                    "--cache-dir", str(d / "cache"), *extra])


def test_times_are_continuous():
    assert np.allclose(prediction_times(horizon="0.25s", times=None, frame_dt=0.1), [0.1, 0.2, 0.25])
    assert np.allclose(prediction_times(horizon=None, times="0.33s,0.05", frame_dt=0.1), [0.05, 0.33])


def test_predict_writes_trials_mean_spread_and_trajectories_reproducibly(trained, tmp_path):
    out1, out2 = tmp_path / "a.nc", tmp_path / "b.nc"
    r1 = predict(trained, "--start", "1.0", "--times", "0.05s,0.3s", "--trials", "3", "--seed", "5", "-o", str(out1))
    assert r1.exit_code == 0, r1.output
    r2 = predict(trained, "--start", "1.0", "--times", "0.05s,0.3s", "--trials", "3", "--seed", "5", "--force",
                 "-o", str(out2))
    assert r2.exit_code == 0 and "computed" in r2.output
    a, b = xr.open_dataset(out1, decode_times=False).load(), xr.open_dataset(out2).load()
    assert np.allclose(a.time.values, [1.05, 1.3]) and a.time.attrs["units"].startswith("seconds since")
    assert (b.time.values - np.datetime64("1970-01-01")) / np.timedelta64(1, "ms") == pytest.approx([1050, 1300])
    assert a.u_trial.shape == (3, 2, 10, 12)
    np.testing.assert_array_equal(a.u_trial.values, b.u_trial.values)
    assert np.allclose(a.u.values, a.u_trial.values.mean(0), atol=1e-6)
    assert np.isfinite(a.u.values).all() and (a.u_std.values >= 0).all()
    assert a.u.values.max() > 0.3  # the crowd still moves right
    entry = next((trained / "cache" / "predict").rglob("trajectories.csv"))
    rows = np.loadtxt(entry, delimiter=",", skiprows=1)
    assert rows.shape[1] == 5 and set(np.unique(rows[:, 0])) == {0, 1, 2}


def test_a_prediction_keeps_which_way_its_fields_y_points(trained, tmp_path):
    """prediction.nc dropped y_axis (simulate's fields: y up), so its coordinate and maps said y down."""
    from crowdflow.analysis.render import y_is_up

    ds = xr.open_dataset(trained / "f.nc").load()
    ds.attrs["y_axis"] = "up"
    ds.to_netcdf(tmp_path / "up.nc")
    r = CliRunner().invoke(app, ["predict", "--model", str(trained / "model.pt"), "--fields", str(tmp_path / "up.nc"),
                                 "--start", "1", "--horizon", "0.2s", "--trials", "1", "--cache-dir",
                                 str(trained / "cache"), "-o", str(tmp_path / "p.nc")])
    assert r.exit_code == 0, r.output
    assert y_is_up(xr.open_dataset(tmp_path / "p.nc").attrs)


def test_a_start_between_frames_says_which_frame_it_starts_from(trained, tmp_path):
    """The line said "start 1.013s" while the forecast started from the frame at 1 s (prediction.nc's start_time)."""
    r = predict(trained, "--start", "1.013s", "--horizon", "0.2s", "--trials", "1", "-o", str(tmp_path / "p.nc"))
    assert r.exit_code == 0, r.output
    start = xr.open_dataset(tmp_path / "p.nc").attrs["start_time"]
    assert start == pytest.approx(1.0)
    assert f"start {start:g} s (the frame nearest --start 1.013s)" in r.output, r.output


@pytest.mark.parametrize("args, message", [
    (["--start", "99s"], "outside the video"),
    (["--start", "1", "--horizon", "0s"], "--horizon '0s' must be > 0 seconds"),
    (["--start", "1", "--horizon", "-1s"], "must be > 0"),
    (["--start", "1", "--times", "abc"], "not a duration"),
    (["--start", "1", "--times", "1e7s"], "frame intervals ahead, more than the limit"),  # it blamed eps and k
    (["--start", "1", "--times", "1e9s"], "is 1e+09 s, longer than any recording"),
    (["--start", "1", "--times", "0.2s", "--horizon", "1s"], "--times 0.2s and --horizon 1s both say when"),
    (["--start", "1", "--trials", "100000"], "--trials 100000 must be from 1 to 1000"),  # minutes without a bar
])
def test_bad_inputs_are_one_line(trained, args, message):
    r = predict(trained, *args)
    assert r.exit_code == 2, r.output
    assert message in r.output and "Traceback" not in r.output


def test_a_model_predicts_on_fields_of_another_grid(trained, tmp_path):
    other = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=24, ny=20)
    write_fields(drifting_blob(10, grid=other), tmp_path / "g.nc")
    r = CliRunner().invoke(app, ["predict", "--model", str(trained / "model.pt"), "--fields", str(tmp_path / "g.nc"),
                                 "--horizon", "0.2s", "--trials", "1", "-o", str(tmp_path / "p.nc"),
                                 "--cache-dir", str(trained / "cache")])
    assert r.exit_code == 0, r.output
    pred = xr.open_dataset(tmp_path / "p.nc")
    assert (pred.sizes["y"], pred.sizes["x"]) == (20, 24)


def test_predicted_flow_has_the_flow_h5_layout(tmp_path):
    from crowdflow.io.flowfile import open_flow
    from tests.test_train import drifting_blob
    grid = GridSpec(x0=0.0, y0=0.0, dx=10.0, nx=12, ny=10)
    ds = drifting_blob(30, speed=40.0, grid=grid)
    ds.attrs.update({"space_units": "px", "units": "px s-1", "pixel_size": 1.0, "frame_width": 120.0,
                     "frame_height": 100.0})
    write_fields(ds, tmp_path / "f.nc")
    runner = CliRunner()
    common = ["--cache-dir", str(tmp_path / "cache")]
    r = runner.invoke(app, ["train", "--fields", str(tmp_path / "f.nc"), "--model", "fluid", "--epochs", "1",
                            "--radius", "3", "--clip", "0.2s", "--clips-per-epoch", "1", "-o",
                            str(tmp_path / "m.pt"), *common])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["predict", "--model", str(tmp_path / "m.pt"), "--fields", str(tmp_path / "f.nc"),
                            "--start", "1", "--horizon", "0.3s", "--flow", "--trials", "2", *common])
    assert r.exit_code == 0, r.output
    path = next((tmp_path / "cache" / "predict").rglob("flow_pred.h5"))
    flow = open_flow(path)
    pred = xr.open_dataset(next((tmp_path / "cache" / "predict").rglob("prediction.nc"))).load()
    assert (flow.n, flow.height, flow.width) == (3, 100, 120)
    arr = np.stack([flow.read(i) for i in range(flow.n)])
    # G2P of the grid prediction, in px per frame: where the crowd moves right, so does the flow
    assert np.nanmax(arr[..., 0]) == pytest.approx(pred.u.values.max() / 10.0, rel=0.2)
    assert "trial" not in pred.dims  # a deterministic model writes no per-trial copies
    # at uneven times the pairs are numbered by their video frame: the file was refused as 1 fps against 10
    r = runner.invoke(app, ["predict", "--model", str(tmp_path / "m.pt"), "--fields", str(tmp_path / "f.nc"),
                            "--start", "1", "--times", "0.1,0.4", "--flow", "--trials", "1", *common])
    assert r.exit_code == 0, r.output
    second = [q for q in (tmp_path / "cache" / "predict").rglob("flow_pred.h5") if q != path]
    with open_flow(second[0]) as uneven:
        assert list(uneven.frame) == [0, 3]


def test_a_trained_crowdmpm_is_a_predictor_like_any_baseline(tmp_path):
    from crowdflow.evaluate.predictor import Predictor
    from crowdflow.evaluate.trained import TrainedModel
    from crowdflow.learn.checkpoint import save_checkpoint
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import TrainOptions, train
    from crowdflow.learn.variants import load_variant
    from tests.test_train import drifting_blob
    ds = drifting_blob(30)
    ck = train(load_variant("fluid"), [series_from_fields(ds.isel(time=slice(0, 18)))],
               [series_from_fields(ds.isel(time=slice(18, 24)))],
               opts=TrainOptions(radius=0.3, epochs=1, clip_s=0.2, clips_per_epoch=1))
    save_checkpoint(ck, tmp_path / "model.pt")
    p = TrainedModel(tmp_path / "model.pt")
    assert isinstance(p, Predictor) and p.n_params == 1 and not p.stochastic
    out = p.predict(ds, 20, np.array([0.1, 0.25]), trials=2, seed=1)
    assert out.shape == (2, 2, 10, 12, 2) and np.isfinite(out).all()
    np.testing.assert_array_equal(out, p.predict(ds, 20, np.array([0.1, 0.25]), trials=2, seed=1))