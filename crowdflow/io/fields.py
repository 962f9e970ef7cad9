"""`fields.nc`: Eulerian velocity fields (xarray + netCDF4, CF-1.12 style).

Dims (`time`, `y`, `x`); variables `u`, `v` (velocity, px s-1 or m s-1), `mass` (P2G weight sum),
`occupancy` (fraction of crowd pixels per cell, where a mask was used), optional `density`
(persons m-2) and ground-truth extras; coords `x`, `y` (cell centres), `time` (s) with `frame`
beside it; attributes `dx`, `fps`, `units`, `space_units`, `source`, `mask` and the stage
parameters as JSON. Every name comes from `crowdflow.io.names`.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow import __version__
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.grid import GridSpec

_VAR_META = {
    N.VAR_U: ("x velocity", "velocity"),
    N.VAR_V: ("y velocity", "velocity"),
    N.VAR_U_PEOPLE: ("x velocity of the people (P2G of their own velocities)", "velocity"),
    N.VAR_V_PEOPLE: ("y velocity of the people (P2G of their own velocities)", "velocity"),
    N.VAR_U_STD: ("spread of x velocity over trials", "velocity"),
    N.VAR_V_STD: ("spread of y velocity over trials", "velocity"),
    N.VAR_MASS: ("P2G weight sum", "1"),
    N.VAR_MASS_PEOPLE: ("P2G weight sum of the people", "1"),
    N.VAR_OCCUPANCY: ("fraction of crowd pixels per cell", "1"),
    N.VAR_DENSITY: ("crowd density", "m-2"),
}


def velocity_units(space_units: str) -> str:
    return f"{space_units} s-1"


def make_fields(*, grid: GridSpec, time: np.ndarray, frame: np.ndarray | None = None, fps: float,
                space_units: str = "px", source: str = "", params: dict[str, Any] | None = None,
                mask: str = "none", attrs: dict[str, Any] | None = None,
                **variables: np.ndarray) -> xr.Dataset:
    """Build a fields Dataset from [time, y, x] arrays named as in `crowdflow.io.names`."""
    time = np.asarray(time, dtype="f8")
    frame = np.arange(len(time)) if frame is None else np.asarray(frame)
    data_vars = {}
    for name, arr in variables.items():
        if arr is None:
            continue
        arr = np.asarray(arr, dtype="f4")
        if arr.shape != (len(time), grid.ny, grid.nx):
            raise ValueError(f"{name} has shape {arr.shape}, expected {(len(time), grid.ny, grid.nx)}")
        long_name, kind = _VAR_META.get(name, (name, "1"))
        units = velocity_units(space_units) if kind == "velocity" else kind
        data_vars[name] = ((N.DIM_TIME, N.DIM_Y, N.DIM_X), arr, {"long_name": long_name, "units": units})
    coords = {
        N.DIM_TIME: (N.DIM_TIME, time, {"units": "s", "long_name": "time of the first frame of the pair",
                                        "axis": "T"}),
        N.COORD_FRAME: (N.DIM_TIME, frame.astype("i8"), {"long_name": "frame index"}),
        N.DIM_Y: (N.DIM_Y, grid.y_centres(), {"units": space_units, "long_name": "cell centre y (down)", "axis": "Y"}),
        N.DIM_X: (N.DIM_X, grid.x_centres(), {"units": space_units, "long_name": "cell centre x (right)", "axis": "X"}),
    }
    ds_attrs = {
        N.ATTR_CONVENTIONS: N.CONVENTIONS, N.ATTR_DX: float(grid.dx), N.ATTR_FPS: float(fps),
        N.ATTR_UNITS: velocity_units(space_units), N.ATTR_SPACE_UNITS: space_units,
        N.ATTR_ORIGIN: [float(grid.x0), float(grid.y0)], N.ATTR_SOURCE: source, N.ATTR_MASK: mask,
        N.ATTR_PARAMS: json.dumps(params or {}, sort_keys=True), N.ATTR_VERSION: __version__,
    }
    ds_attrs.update(attrs or {})
    return xr.Dataset(data_vars, coords=coords, attrs=ds_attrs)


def write_fields(ds: xr.Dataset, path: Path) -> None:
    """Write a fields Dataset to netCDF4 (zlib-compressed), via a temporary file and os.replace."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    enc = {name: {"zlib": True, "complevel": 1} for name in ds.data_vars}
    try:
        ds.to_netcdf(tmp, engine="netcdf4", encoding=enc)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def grid_of(ds: xr.Dataset) -> GridSpec:
    """The GridSpec a fields Dataset is on."""
    dx = float(ds.attrs[N.ATTR_DX])
    x0, y0 = (float(v) for v in np.atleast_1d(ds.attrs[N.ATTR_ORIGIN]))
    return GridSpec(x0=x0, y0=y0, dx=dx, nx=ds.sizes[N.DIM_X], ny=ds.sizes[N.DIM_Y])


def open_fields(path: Path, *, require: tuple[str, ...] = (N.VAR_U, N.VAR_V)) -> xr.Dataset:
    """Open and validate a fields.nc (loaded into memory); another layout is a BadInput."""
    path = Path(path)
    if not path.is_file():
        raise BadInput(f"fields file not found: {path}", "run `crowdflow grid` to make one")
    hint = "pass a fields.nc written by `crowdflow grid` (dims time, y, x; variables u, v)"
    try:
        ds = xr.open_dataset(path, engine="netcdf4").load()
    except Exception as exc:  # netCDF4 raises OSError, ValueError, RuntimeError...
        raise BadInput(f"{path} is not a readable netCDF file ({type(exc).__name__}: {exc})", hint) from exc
    ds.close()
    missing = [v for v in require if v not in ds.data_vars]
    if missing:
        raise BadInput(f"{path} has no variable(s) {', '.join(missing)}", hint)
    for v in require:
        if ds[v].dims != (N.DIM_TIME, N.DIM_Y, N.DIM_X):
            raise BadInput(f"{path}: variable {v} has dims {ds[v].dims}, expected (time, y, x)", hint)
    for a in (N.ATTR_DX, N.ATTR_ORIGIN):
        if a not in ds.attrs:
            raise BadInput(f"{path} lacks the attribute '{a}'", hint)
    if ds.sizes[N.DIM_TIME] == 0:
        raise BadInput(f"{path} holds no time steps", "grid a flow file with at least one frame")
    return ds
