"""Any CF velocity grid (a PIV export written by plain xarray, no crowdflow attributes) through
`analyze`, `eval` and `train`; what cannot be read is one line naming the fix."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io.fields import grid_of, open_fields

runner = CliRunner()
A, B, C = 0.3, -0.1, 0.2  # u = A x + C y, v = B y (x, y in m): divergence A + B, curl dv/dx - du/dy = -C


def piv_export(path, *, n=40, names=("U", "V"), standard=("x_velocity", "y_velocity"), mm=False, irregular=False,
               dy=0.25, extra_velocity=False):
    """A PIV-style grid: float32, y stored top to bottom descending, time as datetimes, velocities named by
    standard_name only; metres (or mm) on the coordinates and velocities."""
    x = 0.25 * np.arange(12) + 1.125
    if irregular:
        x[5:] += 0.05
    y = (dy * np.arange(10) + 0.625)[::-1]  # descending, as an image-row-first export
    t = pd.date_range("2024-05-01 12:00:00", periods=n, freq="100ms")
    k = 1.0 + 0.01 * np.arange(n)[:, None, None]
    yy, xx = np.meshgrid(y, x, indexing="ij")
    u = (k * (A * xx + C * yy)).astype("f4")
    v = (k * (B * yy) * np.ones_like(xx)).astype("f4")
    f = 1000.0 if mm else 1.0
    unit = "mm" if mm else "m"
    ds = xr.Dataset(
        {names[0]: (("time", "y", "x"), u * f, {"standard_name": standard[0], "units": f"{unit}/s"}),
         names[1]: (("time", "y", "x"), v * f, {"standard_name": standard[1], "units": f"{unit} s-1"})},
        coords={"time": t, "y": ("y", (y * f).astype("f4"), {"units": unit, "axis": "Y"}),
                "x": ("x", (x * f).astype("f4"), {"units": unit, "axis": "X"})},
        attrs={"title": "PIV export"})
    if extra_velocity:
        ds["W"] = (("time", "y", "x"), u * 0, {"standard_name": "sea_water_x_velocity"})
    ds.to_netcdf(path)
    return path


def test_a_foreign_grid_reads_as_fields_in_metres(tmp_path):
    for mm in (False, True):
        ds = open_fields(piv_export(tmp_path / f"piv{mm}.nc", mm=mm))
        g = grid_of(ds)
        assert (g.nx, g.ny) == (12, 10) and np.allclose([g.x0, g.y0, g.dx], [1.0, 0.5, 0.25], atol=1e-5)
        assert ds.attrs["space_units"] == "m" and ds.attrs["fps"] == pytest.approx(10.0)
        np.testing.assert_allclose(ds.time.values, np.arange(40) / 10, atol=1e-9)
        assert (np.diff(ds.y.values) > 0).all()  # turned over: rows run with y
        yy, xx = np.meshgrid(ds.y.values, ds.x.values, indexing="ij")
        np.testing.assert_allclose(ds.u.values[0], A * xx + C * yy, rtol=1e-4, atol=1e-5)
        assert float(ds.mass.sum()) == 40 * 120  # every finite cell occupied with mass 1


def test_analyze_a_foreign_grid_end_to_end(tmp_path):
    f = piv_export(tmp_path / "foreign.nc")
    res = runner.invoke(app, ["analyze", "divergence", str(f), "-o", str(tmp_path / "d"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    text = " ".join(res.output.split())
    assert "foreign.nc: a CF grid without crowdflow's attributes" in text and "mass 1" in text and "10 fps" in text
    out = xr.open_dataset(tmp_path / "d" / "analysis.nc", decode_times=False)
    k = 1.0 + 0.01 * np.arange(40)[:, None, None]
    inner = out.divergence.values[:, 1:-1, 1:-1]
    np.testing.assert_allclose(inner, np.broadcast_to(k * (A + B), inner.shape), rtol=1e-3)
    assert out.time.attrs["units"] == "seconds since 2024-05-01 12:00:00"  # the export's own reference
    out.close()
    res = runner.invoke(app, ["analyze", "curl", str(f), "-o", str(tmp_path / "r"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    with xr.open_dataset(tmp_path / "r" / "analysis.nc") as out:
        inner = out.curl.values[:, 1:-1, 1:-1]
        np.testing.assert_allclose(inner, np.broadcast_to(k * -C, inner.shape), rtol=1e-3)  # the sign survives


def test_eval_and_train_on_a_foreign_grid(tmp_path):
    f = piv_export(tmp_path / "foreign.nc", mm=True)
    res = runner.invoke(app, ["eval", "--fields", str(f), "--baselines", "persistence,mean-field", "--horizon",
                              "0.3s", "--trials", "1", "--json", str(tmp_path / "m.json"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    rep = json.loads((tmp_path / "m.json").read_text())
    pers = next(r for r in rep["rows"] if r["name"] == "persistence")
    assert np.isfinite(pers["errvel"]["mean"]) and pers["errvel"]["mean"] > 0  # the field grows 1 % a frame
    assert rep["units"]["errvel"] == "(m s-1)^2"
    res = runner.invoke(app, ["train", "--fields", str(f), "--model", "fluid", "--epochs", "1", "--clip", "0.2s",
                              "--clips-per-epoch", "1", "-o", str(tmp_path / "model.pt"),
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 0, res.output
    assert (tmp_path / "model.pt").is_file()


@pytest.mark.parametrize("kw,message", [
    ({"irregular": True}, "coordinate x is not regularly spaced"),
    ({"dy": 0.3}, "not square"),
    ({"names": ("A", "B"), "standard": ("speed_a", "speed_b")}, "cannot tell the velocity components u and v among"),
    ({"extra_velocity": True}, "rename them u and v"),
])
def test_a_foreign_grid_that_cannot_be_read_is_one_line(tmp_path, kw, message):
    f = piv_export(tmp_path / "bad.nc", **kw)
    with pytest.raises(BadInput, match=message):
        open_fields(f)
    res = runner.invoke(app, ["analyze", "divergence", str(f), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and sum(ln.startswith("error:") for ln in res.output.splitlines()) == 1, res.output
    assert "Traceback" not in res.output


def test_crowdflows_own_pixel_fields_without_their_attributes_read_as_before(tmp_path):
    """grid writes px coordinates with units '1' (px is no UDUNITS unit) and px s-1 as 's-1': with the global
    attributes gone the file was refused as having no length unit."""
    from crowdflow.io.fields import make_fields, write_fields
    from crowdflow.io.grid import GridSpec

    grid = GridSpec(x0=0.0, y0=0.0, dx=20.0, nx=6, ny=5)
    u = np.random.default_rng(0).normal(size=(4, 5, 6))
    own = make_fields(grid=grid, time=np.arange(4) / 25, fps=25, space_units="px", u=u, v=-u, mass=np.ones_like(u))
    write_fields(own, tmp_path / "own.nc")
    bare = xr.open_dataset(tmp_path / "own.nc", decode_times=False).load()
    bare.attrs = {}
    bare.to_netcdf(tmp_path / "bare.nc")
    a, b = open_fields(tmp_path / "own.nc"), open_fields(tmp_path / "bare.nc")
    assert grid_of(b) == grid_of(a) and b.attrs["space_units"] == "px"
    np.testing.assert_allclose(b["u"].values, a["u"].values)
