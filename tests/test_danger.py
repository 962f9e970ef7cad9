"""The danger forecast: precision / recall of cells above a density threshold, the alarm map."""

from __future__ import annotations

import json

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.analysis.danger import (DENSITY_PERSISTENCE, DangerScorer, advect_density, alarm_dataset,
                                       density_scale, mass_to_density, parse_thresholds)
from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.evaluate.baselines import Persistence
from crowdflow.evaluate.run import evaluate_predictors
from crowdflow.io.fields import make_fields, write_fields
from crowdflow.io.grid import GridSpec

runner = CliRunner()
NY, NX, CUT = 10, 12, 2


def scene(density: np.ndarray, *, u: float = 0.0) -> xr.Dataset:
    """Fields in metres (1 m cells, 10 fps) carrying their own density [n, NY, NX]."""
    n = density.shape[0]
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=NX, ny=NY)
    vel = np.full(density.shape, u)
    return make_fields(grid=grid, time=np.arange(n) / 10, fps=10.0, space_units="m", u=vel, v=np.zeros_like(vel),
                       mass=density, density=density)


def static_crowd(n: int = 30) -> np.ndarray:
    rho = np.full((n, NY, NX), 2.0)
    rho[:, 4:7, 4:8] = 6.5  # 12 interior cells above 5 and 6
    return rho


def score(ds: xr.Dataset, predictors, *, steps: int = 10, thresholds=(5.0, 6.0)) -> dict:
    sc = DangerScorer(thresholds=thresholds)
    for p in predictors:
        p.fit([ds], [])
    evaluate_predictors(predictors, fields=ds, starts=np.arange(5, ds.sizes["time"] - steps), steps=steps,
                        trials=1, cut=CUT, scorers=[sc])
    return sc.section()


def at(section: dict, name: str, thr: str = "5", h: str = "1") -> dict:
    row = next(r for r in section["rows"] if r["name"] == name)
    return row["density"][thr][h]


def test_persistence_of_a_static_crowd_is_perfect():
    sec = score(scene(static_crowd()), [Persistence()])
    assert sec["status"] == "ok" and sec["horizons_s"] == [0.5, 1.0]
    for name in (DENSITY_PERSISTENCE, "persistence"):  # held density; density carried by zero velocity
        for thr in ("5", "6"):
            r = at(sec, name, thr)
            assert (r["precision"], r["recall"]) == (1.0, 1.0) and r["tp"] == 12 * 15 and r["fn"] == 0
    assert sec["observed_cells"]["density"]["5"]["1"] == 12 * 15


def rising() -> np.ndarray:
    rho = np.full((30, NY, NX), 2.0)
    rho[22:, 4:7, 4:8] = 7.0  # above the thresholds from frame 22 on, after every start frame
    return rho


def test_a_crowd_that_grows_dense_later_is_missed_by_persistence():
    sec = score(scene(rising()), [])
    r = at(sec, DENSITY_PERSISTENCE, "5", "1")  # starts 5..19; starts 12..19 see it at 1 s
    assert r["recall"] == 0.0 and r["tp"] == 0 and r["fn"] == 8 * 12
    assert r["precision"] is None  # nothing predicted above the threshold: n/a, not 0 or 1


def test_no_dense_cells_anywhere_is_n_a_not_zero_or_one():
    sec = score(scene(np.full((30, NY, NX), 2.0)), [Persistence()])
    r = at(sec, DENSITY_PERSISTENCE)
    assert r["precision"] is None and r["recall"] is None and r["tp"] == r["fp"] == r["fn"] == 0


def test_a_predictor_with_mass_is_scored_on_its_own_people():
    class Oracle(Persistence):
        """Predicts the true density through its mass (particles of radius 0.5 m)."""

        name = "oracle"
        person_radius = 0.5

        def predict_mass(self, fields, start, times, *, trials=1, seed=0):
            vel = self.predict(fields, start, times, trials=trials, seed=seed)
            idx = start + np.rint(np.asarray(times) * 10).astype(int)
            mass = fields["density"].values[idx] * np.pi * self.person_radius ** 2  # persons m-2 -> crowd area
            return vel, np.broadcast_to(mass, (trials, *mass.shape))

    sec = score(scene(rising()), [Oracle()])
    r = at(sec, "oracle")
    assert (r["precision"], r["recall"]) == (1.0, 1.0)
    assert "own people" in next(x for x in sec["rows"] if x["name"] == "oracle")["density_from"]


def test_advection_carries_a_blob_at_the_flow_speed_and_keeps_its_people():
    rho0 = np.zeros((1, NY, 30))
    rho0[0, 4:6, 5:8] = 6.0
    vel = np.zeros((1, 20, NY, 30, 2))
    vel[..., 0] = 2.0  # m s-1 to the right, 1 m cells
    times = (np.arange(1, 21) / 10.0)[None]
    out = advect_density(rho0, vel[:, 0], vel, times, dx=1.0)
    assert np.allclose(out.sum(axis=(2, 3)), rho0.sum())  # conservative
    xs = np.arange(30) + 0.5
    centre = (out[0, -1].sum(axis=0) * xs).sum() / out[0, -1].sum()
    assert centre == pytest.approx(6.5 + 2.0 * 2.0, abs=0.3)  # started at x = 6.5 m, 2 s at 2 m/s


def test_a_rollout_advected_in_a_batch_is_the_one_advected_alone():
    """Each rollout takes the sub-steps of its own speed: a fast one beside it changes nothing (eval's
    danger counts do not depend on how its start frames are batched)."""
    rng = np.random.default_rng(3)
    rho0 = rng.uniform(0.0, 6.0, (3, NY, 30))
    vel = rng.normal(0.0, 1.0, (3, 6, NY, 30, 2))
    vel[1] *= 8.0  # many more sub-steps than the others
    times = np.tile(np.arange(1, 7) / 10.0, (3, 1))
    times[2] *= 0.5
    both = advect_density(rho0, vel[:, 0], vel, times, dx=1.0)
    for b in range(3):
        alone = advect_density(rho0[b:b + 1], vel[b:b + 1, 0], vel[b:b + 1], times[b:b + 1], dx=1.0)
        np.testing.assert_allclose(both[b], alone[0], rtol=1e-12, atol=1e-12)
    assert np.abs(both[0] - both[2]).max() > 1e-3


@pytest.mark.parametrize("bad", ["-5", "abc", "nan", "5,0", "inf"])
def test_a_bad_threshold_is_one_bad_input(bad):
    with pytest.raises(BadInput, match="--danger .* must be a positive number"):
        parse_thresholds(bad)
    res = runner.invoke(app, ["eval", "--danger", bad, "--fields", "nowhere.nc"])
    assert res.exit_code == 2 and "--danger" in res.output and "Traceback" not in res.output
    assert len(res.output.strip().splitlines()) <= 2


def test_thresholds_parse_and_none_turns_the_forecast_off():
    assert parse_thresholds("6, 5") == (5.0, 6.0) and parse_thresholds("none") == ()
    with pytest.raises(BadInput, match="--alarm"):
        parse_thresholds("none", option="--alarm", allow_none=False)


def test_px_fields_without_a_scale_have_no_density():
    ds = scene(static_crowd()).assign_attrs(space_units="px")
    scale, why = density_scale(ds)
    assert scale is None and "pixel scale" in why
    scale, _ = density_scale(ds.assign_attrs(world_to_px=[40.0, 0.0, 0.0, -40.0, 0.0, 400.0]))
    assert scale.px_per_m == pytest.approx(40.0) and scale.radius == pytest.approx(8.0)  # 0.2 m


def test_eval_report_carries_the_danger_section(tmp_path):
    write_fields(scene(static_crowd(60), u=0.0), tmp_path / "f.nc")
    res = runner.invoke(app, ["eval", "--fields", str(tmp_path / "f.nc"), "--baselines", "persistence,mean-field",
                              "--horizon", "1s", "--trials", "1", "--cache-dir", str(tmp_path / "c"),
                              "--json", str(tmp_path / "m.json")])
    assert res.exit_code == 0, res.output
    assert "danger forecast" in res.output and DENSITY_PERSISTENCE in res.output
    d = json.loads((tmp_path / "m.json").read_text())["danger"]
    assert d["status"] == "ok" and d["density_thresholds"] == [5.0, 6.0] and d["pressure_threshold"] == 0.02
    names = [r["name"] for r in d["rows"]]
    assert names[0] == DENSITY_PERSISTENCE and {"persistence", "mean-field"} <= set(names)
    assert at(d, "persistence", "6", "1")["recall"] == 1.0


def test_eval_without_a_pixel_scale_skips_the_danger_section_in_one_line(tmp_path):
    from tests.test_eval import scene as wave

    f, _ = wave(tmp_path)
    res = runner.invoke(app, ["eval", "--fields", str(f), "--baselines", "persistence", "--horizon", "500ms",
                              "--trials", "1", "--cache-dir", str(tmp_path / "c"), "--json", str(tmp_path / "m.json")])
    assert res.exit_code == 0, res.output
    d = json.loads((tmp_path / "m.json").read_text())["danger"]
    assert d["status"] == "skipped" and "pixel scale" in d["reason"]
    assert sum("forecast skipped" in line for line in res.output.splitlines()) == 1


def test_alarm_map_holds_the_cells_above_the_threshold_of_the_predicted_density():
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=NX, ny=NY)
    mass = np.random.default_rng(0).uniform(0.0, 2.0, (3, 2, NY, NX))  # [trial, time, y, x]
    pred = make_fields(grid=grid, time=np.array([0.1, 0.2]), fps=10.0, space_units="m", u=mass[0] * 0,
                       v=mass[0] * 0, mass=mass.mean(0))
    pred["mass_trial"] = (("trial", "time", "y", "x"), mass.astype("f4"))
    scale, _ = density_scale(pred)
    ds = alarm_dataset(pred, threshold=5.0, radius=0.3, scale=scale)
    rho = mass_to_density(mass.mean(0), dx=1.0, radius=0.3, scale=scale)
    assert 0 < ds["alarm"].values.sum() < ds["alarm"].size
    np.testing.assert_array_equal(ds["alarm"].values, rho > 5.0)
    share = (mass_to_density(mass, dx=1.0, radius=0.3, scale=scale) > 5.0).mean(0)
    np.testing.assert_allclose(ds["alarm_share"].values, share)


def test_predict_alarm_writes_the_alarm_map(tmp_path):
    from tests.test_train import drifting_blob

    write_fields(drifting_blob(30), tmp_path / "f.nc")
    res = runner.invoke(app, ["train", "--fields", str(tmp_path / "f.nc"), "--model", "fluid", "--epochs", "1",
                              "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "1", "--cache-dir",
                              str(tmp_path / "c"), "-o", str(tmp_path / "model.pt")])
    assert res.exit_code == 0, res.output
    base = ["predict", "--model", str(tmp_path / "model.pt"), "--fields", str(tmp_path / "f.nc"), "--start", "2s",
            "--horizon", "0.3s", "--trials", "1", "--cache-dir", str(tmp_path / "c")]
    bad = runner.invoke(app, [*base, "--alarm", "-1"])
    assert bad.exit_code == 2 and "--alarm" in bad.output
    res = runner.invoke(app, [*base, "--alarm", "1", "-o", str(tmp_path / "pred.nc")])
    assert res.exit_code == 0, res.output
    alarm = xr.open_dataset(tmp_path / "pred.alarm.nc")
    pred = xr.open_dataset(tmp_path / "pred.nc")
    scale, _ = density_scale(pred)
    rho = mass_to_density(pred["mass"].values, dx=1.0, radius=0.3, scale=scale)
    np.testing.assert_array_equal(alarm["alarm"].values, rho > 1.0)
    assert alarm["alarm"].sizes["time"] == 3 and 0 < int(alarm["alarm"].sum()) < alarm["alarm"].size
    assert (tmp_path / "pred.alarm.png").read_bytes()[:4] == b"\x89PNG"


def test_analyze_density_of_a_prediction_counts_its_people(tmp_path):
    """A prediction.nc's mass is its people's (pi r_p^2 each): `analyze density` of it is the alarm's density, from
    the particle radius the prediction carries. It was refused as fields "gridded every pixel" (predict writes no
    mask); a prediction of an earlier release, without the radius, asks for --radius in one line."""
    from tests.test_train import drifting_blob

    write_fields(drifting_blob(30), tmp_path / "f.nc")
    res = runner.invoke(app, ["train", "--fields", str(tmp_path / "f.nc"), "--model", "fluid", "--epochs", "1",
                              "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "1", "--cache-dir",
                              str(tmp_path / "c"), "-o", str(tmp_path / "model.pt")])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["predict", "--model", str(tmp_path / "model.pt"), "--fields", str(tmp_path / "f.nc"),
                              "--start", "2s", "--horizon", "0.3s", "--trials", "1", "--cache-dir",
                              str(tmp_path / "c"), "-o", str(tmp_path / "pred.nc")])
    assert res.exit_code == 0, res.output
    pred = xr.open_dataset(tmp_path / "pred.nc").load()
    assert pred.attrs["particle_radius"] == pytest.approx(0.3)
    res = runner.invoke(app, ["analyze", "density", str(tmp_path / "pred.nc"), "--cells", "--cache-dir",
                              str(tmp_path / "c"), "-o", str(tmp_path / "an")])
    assert res.exit_code == 0, res.output
    scale, _ = density_scale(pred)
    rho = mass_to_density(pred["mass"].values, dx=1.0, radius=0.3, scale=scale)
    assert rho.max() > 1.0
    np.testing.assert_allclose(xr.open_dataset(tmp_path / "an" / "analysis.nc")["density"].values, rho, rtol=1e-5)
    old = pred.copy()
    del old.attrs["particle_radius"]
    old.to_netcdf(tmp_path / "old.nc")
    res = runner.invoke(app, ["analyze", "density", str(tmp_path / "old.nc"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "--radius" in res.output and "Traceback" not in res.output, res.output
    assert len(res.output.strip().splitlines()) == 1, res.output


def test_the_pressure_neighbourhood_and_the_body_radius_are_not_one_constant():
    """analyze's pressure neighbourhood (1 m) once took the body radius (0.2 m) of an import of the same name."""
    from crowdflow.analysis.pressure import PRESSURE_RADIUS_M
    from crowdflow.analysis.quantities import PERSON_RADIUS_M, AnalysisOptions
    from crowdflow.datasets import DEFAULT_RADIUS_M
    from crowdflow.stages.analyze import Params

    assert AnalysisOptions().pressure_radius_m == Params().pressure_radius_m == PRESSURE_RADIUS_M == 1.0
    assert PERSON_RADIUS_M == DEFAULT_RADIUS_M == 0.2
