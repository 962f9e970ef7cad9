"""CF metadata of every netCDF crowdflow writes: unit strings a real UDUNITS parser accepts, standard
names where CF has one, a time with a reference; files written before still load."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields, write_fields
from crowdflow.io.flowfile import write_flow
from crowdflow.io.grid import GridSpec
from tests.test_train import drifting_blob

cf_units = pytest.importorskip("cf_units")
runner = CliRunner()
CF_STANDARD_NAMES = {"projection_x_coordinate": "m", "projection_y_coordinate": "m", "time": None}


def _ok(res):
    assert res.exit_code == 0, res.output
    return res


@pytest.fixture(scope="module")
def outputs(tmp_path_factory) -> dict[str, Path]:
    """One of every netCDF output: grid (px), synth's truth, simulate (m), predict, every analysis."""
    d = tmp_path_factory.mktemp("cf")
    cache = ["--cache-dir", str(d / "c")]
    out: dict[str, Path] = {}
    write_flow(d / "flow.h5", np.full((4, 48, 64, 2), 0.5, np.float32), time=np.arange(4) / 10, fps=10)
    _ok(runner.invoke(app, ["grid", str(d / "flow.h5"), "--mask", "none", "--dx", "8", "-o", str(d / "grid.nc"),
                            *cache]))
    out["grid"] = d / "grid.nc"
    _ok(runner.invoke(app, ["synth", "demo", "--duration", "0.4", "--px-per-m", "20", "-o", str(d / "synth"), *cache]))
    out["truth"] = d / "synth" / "truth.nc"
    _ok(runner.invoke(app, ["simulate", "--scene", "bottleneck", "--people", "8", "--duration", "1s", "--no-video",
                            "-o", str(d / "sim"), *cache]))
    out["simulate"] = d / "sim" / "fields.nc"
    write_fields(drifting_blob(30), d / "blob.nc")
    _ok(runner.invoke(app, ["train", "--fields", str(d / "blob.nc"), "--model", "full", "--epochs", "1", "--radius",
                            "0.3", "--clip", "0.2s", "--clips-per-epoch", "1", "-o", str(d / "model.pt"), *cache]))
    _ok(runner.invoke(app, ["predict", "--model", str(d / "model.pt"), "--fields", str(d / "blob.nc"), "--horizon",
                            "0.2s", "--trials", "2", "-o", str(d / "prediction.nc"), *cache]))
    out["prediction"] = d / "prediction.nc"
    for q in ("divergence", "curl", "speed", "density", "pressure", "stress"):
        _ok(runner.invoke(app, ["analyze", q, str(out["simulate"]), "-o", str(d / q), *cache]))
        out[f"analysis-{q}"] = d / q / "analysis.nc"
    _ok(runner.invoke(app, ["analyze", "speed", str(out["grid"]), "-o", str(d / "speed-px"), *cache]))
    out["analysis-speed-px"] = d / "speed-px" / "analysis.nc"
    return out


KINDS = ["grid", "truth", "simulate", "prediction", "analysis-divergence", "analysis-curl", "analysis-speed",
         "analysis-density", "analysis-pressure", "analysis-stress", "analysis-speed-px"]


@pytest.mark.parametrize("kind", KINDS)
def test_every_units_attribute_parses_with_udunits(outputs, kind):
    ds = xr.open_dataset(outputs[kind], decode_times=False)
    try:
        with_units = [name for name, var in ds.variables.items() if "units" in var.attrs]
        assert {N.DIM_TIME, N.DIM_X, N.DIM_Y, N.VAR_U if kind in KINDS[:4] else N.DIM_X} <= set(with_units)
        for name in with_units:
            units = ds[name].attrs["units"]
            try:
                unit = cf_units.Unit(units)
            except ValueError as exc:
                raise AssertionError(f"{kind}: {name} has units {units!r} that UDUNITS rejects") from exc
            if name == N.DIM_TIME:
                assert unit.is_time_reference(), f"{kind}: time units {units!r} have no reference"
            sn = ds[name].attrs.get("standard_name")
            if sn is not None:
                assert sn in CF_STANDARD_NAMES, f"{kind}: {name} has standard_name {sn!r}, not one CF defines here"
                want = CF_STANDARD_NAMES[sn]
                assert want is None or unit.is_convertible(cf_units.Unit(want)), f"{kind}: {name} {units!r} vs {sn}"
        assert all(ds[n].attrs.get("long_name") for n in with_units if n != N.COORD_FRAME)
    finally:
        ds.close()


def test_coordinates_in_metres_have_cf_standard_names_and_pixels_say_so(outputs):
    m = xr.open_dataset(outputs["simulate"])
    px = xr.open_dataset(outputs["grid"])
    try:
        assert m.x.attrs["standard_name"] == "projection_x_coordinate" and m.x.attrs["units"] == "m"
        assert m.y.attrs["standard_name"] == "projection_y_coordinate" and m.u.attrs["units"] == "m s-1"
        assert "standard_name" not in m.u.attrs  # no CF name fits a crowd's velocity
        assert "standard_name" not in px.x.attrs and px.x.attrs["units"] == "1" and "pixels" in px.x.attrs["long_name"]
        assert px.u.attrs["units"] == "s-1" and "pixels per second" in px.u.attrs["long_name"]
        assert m.stress.attrs["units"] == "m2 s-2"
        assert m.mass.attrs["units"] == "m2" and px.mass.attrs["units"] == "1"  # square metres; a count of pixels
        # a plain xarray open decodes time against its reference, as CF says
        assert np.issubdtype(m.time.dtype, np.datetime64)
    finally:
        m.close()
        px.close()


def test_crowdflow_reads_its_time_back_as_seconds(outputs):
    ds = open_fields(outputs["grid"])
    np.testing.assert_allclose(ds.time.values, np.arange(4) / 10)
    assert ds.time.dtype == np.float64 and ds.time.attrs["units"].startswith("seconds since")


def _old_style(path: Path, *, n: int = 6) -> Path:
    """A fields.nc as written before the CF units: px and `px s-1` units, time in plain `s`."""
    g = GridSpec(x0=0.0, y0=0.0, dx=4.0, nx=10, ny=8)
    t = np.arange(n) / 10
    xx = g.x_centres()[None, None, :]
    u = np.broadcast_to(0.5 * xx, (n, g.ny, g.nx)).astype("f4")
    ds = xr.Dataset(
        {"u": (("time", "y", "x"), u, {"long_name": "x velocity", "units": "px s-1"}),
         "v": (("time", "y", "x"), np.zeros_like(u), {"long_name": "y velocity", "units": "px s-1"}),
         "mass": (("time", "y", "x"), np.ones_like(u), {"long_name": "P2G weight sum", "units": "1"})},
        coords={"time": ("time", t, {"units": "s", "long_name": "time of the first frame of the pair", "axis": "T"}),
                "frame": ("time", np.arange(n), {"long_name": "frame index"}),
                "y": ("y", g.y_centres(), {"units": "px", "axis": "Y"}),
                "x": ("x", g.x_centres(), {"units": "px", "axis": "X"})},
        attrs={"Conventions": "CF-1.12", "dx": 4.0, "fps": 10.0, "units": "px s-1", "space_units": "px",
               "origin": [0.0, 0.0], "source": "old", "mask": "none", "crowdflow_params": "{}",
               "crowdflow_version": "0.1.0"})
    ds.to_netcdf(path, engine="netcdf4")
    return path


def test_fields_written_before_the_cf_units_still_load_and_analyse(tmp_path):
    path = _old_style(tmp_path / "old.nc")
    ds = open_fields(path)
    np.testing.assert_allclose(ds.time.values, np.arange(6) / 10)
    assert grid_of(ds) == GridSpec(x0=0.0, y0=0.0, dx=4.0, nx=10, ny=8) and ds.attrs["space_units"] == "px"
    res = _ok(runner.invoke(app, ["analyze", "divergence", str(path), "-o", str(tmp_path / "o"),
                                  "--cache-dir", str(tmp_path / "c")]))
    assert "a CF grid" not in res.output  # crowdflow's own: nothing to derive
    out = xr.open_dataset(tmp_path / "o" / "analysis.nc", decode_times=False)
    np.testing.assert_allclose(out.divergence.values, 0.5, atol=1e-5)  # du/dx of u = 0.5 x
    assert cf_units.Unit(out.time.attrs["units"]).is_time_reference()
    out.close()
