"""A fields file is read by its coordinates: a decreasing x or y is sorted, crowdflow's attributes must agree."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import xarray as xr
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.errors import BadInput
from crowdflow.io.fields import open_fields, write_fields
from tests.test_train import drifting_blob

runner = CliRunner()


def _blob() -> xr.Dataset:
    ds = drifting_blob(12)
    yy = ds["y"].values[None, :, None]
    ds["v"].values[...] = 0.1 * (yy - yy.mean()) * (ds["mass"].values > 0)  # a y velocity that depends on y
    return ds


def _analysis(tmp_path: Path, fields: Path, name: str) -> xr.Dataset:
    res = runner.invoke(app, ["analyze", "divergence", str(fields), "--cache-dir", str(tmp_path / "c"),
                              "-o", str(tmp_path / name)])
    assert res.exit_code == 0, res.output
    return xr.open_dataset(tmp_path / name / "analysis.nc").load()


@pytest.mark.parametrize("dim", ["x", "y"])
def test_a_reversed_coordinate_gives_the_same_analysis_as_the_original(tmp_path, dim):
    ds = _blob()
    write_fields(ds, tmp_path / "f.nc")
    write_fields(ds.isel({dim: slice(None, None, -1)}), tmp_path / "rev.nc")
    opened = open_fields(tmp_path / "rev.nc")
    assert (np.diff(opened[dim].values) > 0).all()
    np.testing.assert_array_equal(opened["u"].values, ds["u"].values)
    a, b = _analysis(tmp_path, tmp_path / "f.nc", "a"), _analysis(tmp_path, tmp_path / "rev.nc", "b")
    np.testing.assert_allclose(b["divergence"].values, a["divergence"].values, atol=1e-6)


def test_a_dx_attribute_that_contradicts_the_coordinates_is_refused_naming_both(tmp_path):
    ds = _blob()
    ds = ds.assign_coords(x=ds["x"].values * 3)
    write_fields(ds, tmp_path / "f.nc")
    with pytest.raises(BadInput, match=r"coordinate x is spaced 3 apart but its attribute dx is 1"):
        open_fields(tmp_path / "f.nc")


def test_an_origin_that_contradicts_the_coordinates_is_refused(tmp_path):
    ds = _blob()
    ds = ds.assign_coords(y=ds["y"].values + 5)
    write_fields(ds, tmp_path / "f.nc")
    with pytest.raises(BadInput, match=r"coordinate y starts at 5.5 but the attribute origin"):
        open_fields(tmp_path / "f.nc")
