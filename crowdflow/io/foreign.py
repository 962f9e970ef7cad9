"""Any CF velocity grid as fields: a PIV export or another tool's netCDF, without crowdflow's attributes.

`adapt(ds, where)` turns u and v on (time, y, x) with coordinate units into crowdflow's layout:
- dimensions found by name (`x`, `y`, `time` / `t`), by `axis` (X, Y, T) or by standard name;
- velocities named `u`, `v`, else found by a CF standard name (`*x_velocity`, `x_wind`,
  `eastward_*`; `*y_velocity`, `y_wind`, `northward_*`) or a common name (`vx`, `velocity_x`, ...)
  where exactly one variable fits each;
- origin and cell size from the x, y coordinates (regular, square cells; sorted ascending, so a
  y that runs down the file is turned over), space units from their `units` (m, cm, mm, km: metres;
  px / pixel: pixels), velocities converted to the same unit per second;
- the frame rate from the time step; without `mass` and `occupancy`, every cell with a finite
  velocity is occupied with mass 1.
What was derived is returned as notes for one status line. crowdflow's own files pass unchanged.
"""

from __future__ import annotations

import re

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import cf
from crowdflow.io import names as N

_LENGTH = {"m": ("m", 1.0), "meter": ("m", 1.0), "metre": ("m", 1.0), "meters": ("m", 1.0),
           "metres": ("m", 1.0), "cm": ("m", 1e-2), "mm": ("m", 1e-3), "km": ("m", 1e3),
           "px": ("px", 1.0), "pixel": ("px", 1.0), "pixels": ("px", 1.0), "pix": ("px", 1.0)}
_AXES = {N.DIM_X: ("X", ("x",), ("projection_x_coordinate", "grid_longitude")),
         N.DIM_Y: ("Y", ("y",), ("projection_y_coordinate", "grid_latitude")),
         N.DIM_TIME: ("T", ("time", "t"), ("time",))}
_VEL_NAMES = {N.VAR_U: ("u", "vx", "ux", "u_x", "velocity_x", "x_velocity", "vel_x", "velx"),
              N.VAR_V: ("v", "vy", "uy", "v_y", "velocity_y", "y_velocity", "vel_y", "vely")}
REGULAR_RTOL = 1e-3  # spacing may differ by this fraction of a cell (float32 coordinates)


def is_foreign(ds: xr.Dataset) -> bool:
    """Whether a Dataset lacks crowdflow's grid attributes (dx and origin)."""
    return N.ATTR_DX not in ds.attrs or N.ATTR_ORIGIN not in ds.attrs


def _dim_for(ds: xr.Dataset, role: str, where: str) -> str:
    axis, names, standard = _AXES[role]
    if role in ds.dims:
        return role
    found = [d for d in ds.dims if str(d).lower() in names
             or (d in ds.variables and (str(ds[d].attrs.get("axis", "")).upper() == axis
                                        or ds[d].attrs.get("standard_name") in standard))]
    if len(found) != 1:
        dims = ", ".join(map(str, ds.dims)) or "none"
        raise BadInput(f"{where}: no single {role} dimension among ({dims})",
                       f"name the dimensions time, y, x (or give their coordinates axis = T, Y, X)")
    return str(found[0])


def velocity_component(da: xr.DataArray) -> str | None:
    """`u` or `v` where a variable's standard name or name says it is that velocity component, else None."""
    sn = str(da.attrs.get("standard_name", "")).lower()
    name = str(da.name).lower()
    if sn.endswith("x_velocity") or sn.endswith("x_wind") or sn.startswith("eastward_"):
        return N.VAR_U
    if sn.endswith("y_velocity") or sn.endswith("y_wind") or sn.startswith("northward_"):
        return N.VAR_V
    for comp, names in _VEL_NAMES.items():
        if name in names:
            return comp
    return None


def _velocity_names(ds: xr.Dataset, where: str) -> dict[str, str]:
    """{found name: u or v} for the renames that make u and v."""
    if N.VAR_U in ds.data_vars and N.VAR_V in ds.data_vars:
        return {}
    picks: dict[str, list[str]] = {N.VAR_U: [], N.VAR_V: []}
    for name, da in ds.data_vars.items():
        comp = velocity_component(da)
        if comp is not None:
            picks[comp].append(str(name))
    if any(len(v) != 1 for v in picks.values()):
        found = ", ".join(f"{n} ({ds[n].attrs.get('standard_name', 'no standard_name')})" for n in ds.data_vars)
        raise BadInput(f"{where}: cannot tell the velocity components u and v among its variables: {found or 'none'}",
                       "rename them u and v (xarray: ds.rename({'U': 'u', 'V': 'v'})) or give them the "
                       "standard_name x_velocity / y_velocity")
    return {v[0]: k for k, v in picks.items() if v[0] != k}


def _length(units: object, what: str, where: str, long_name: object = "") -> tuple[str, float]:
    key = str(units).strip().lower() if units is not None else ""
    if key == "1" and "pixel" in str(long_name).lower():  # crowdflow's own: px is no UDUNITS unit, so grid writes 1
        return "px", 1.0
    if key not in _LENGTH:
        raise BadInput(f"{where}: coordinate {what} has units '{units}', not a length crowdflow reads",
                       "give x and y the units m (or cm, mm, km) or px")
    return _LENGTH[key]


def _velocity_scale(units: object, space: str, scale: float, where: str, var: str) -> float:
    """Factor to the space units per second; a velocity without units is taken per second."""
    if units is None:
        return scale
    if space == "px" and str(units).strip() == cf.velocity_units("px"):  # crowdflow's own px s-1, written s-1
        return scale
    m = re.fullmatch(r"\s*([A-Za-z]+)\s*(?:/\s*s|\s*[ .*]\s*s\s*\^?\s*-1|\s*s-1)\s*", str(units))
    if m is None or m.group(1).lower() not in _LENGTH:
        raise BadInput(f"{where}: variable {var} has units '{units}', not a velocity crowdflow reads",
                       "give u and v the units m s-1 (or px s-1)")
    vspace, vscale = _LENGTH[m.group(1).lower()]
    if vspace != space:
        raise BadInput(f"{where}: variable {var} is in {units} but x and y in {cf.unit_words(space)}",
                       "write velocities and coordinates in the same length unit")
    return vscale


def _spacing(values: np.ndarray, what: str, where: str) -> float:
    if values.size < 2:
        raise BadInput(f"{where}: coordinate {what} has {values.size} value(s); a grid needs two or more",
                       "pass a grid of at least 2 x 2 cells")
    steps = np.diff(values)
    d = float(np.median(steps))
    if not (d > 0 and np.allclose(steps, d, rtol=REGULAR_RTOL, atol=0)):
        raise BadInput(f"{where}: coordinate {what} is not regularly spaced (steps {steps.min():g} to "
                       f"{steps.max():g})", "regrid onto a regular grid of square cells first")
    return d


def adapt(ds: xr.Dataset, where: str) -> tuple[xr.Dataset, list[str]]:
    """crowdflow's fields layout of a foreign CF grid (see the module docstring); (dataset, notes)."""
    if not is_foreign(ds):
        return ds, []
    renames = {_dim_for(ds, r, where): r for r in (N.DIM_TIME, N.DIM_Y, N.DIM_X)}
    renames.update(_velocity_names(ds, where))
    ds = ds.rename({k: v for k, v in renames.items() if k != v})
    for var in (N.VAR_U, N.VAR_V):
        if set(ds[var].dims) != {N.DIM_TIME, N.DIM_Y, N.DIM_X}:
            raise BadInput(f"{where}: variable {var} has dims {ds[var].dims}, expected (time, y, x)",
                           "pass velocities on (time, y, x)")
    for c in (N.DIM_X, N.DIM_Y):
        if c not in ds.coords:
            raise BadInput(f"{where}: no {c} coordinate: the grid's position and cell size are unknown",
                           f"add the {c} coordinate (cell centres, with units)")
    ds = ds.sortby([N.DIM_Y, N.DIM_X]).transpose(N.DIM_TIME, N.DIM_Y, N.DIM_X, ...)
    space, scale = _length(ds[N.DIM_X].attrs.get("units"), "x", where, ds[N.DIM_X].attrs.get("long_name", ""))
    yspace, yscale = _length(ds[N.DIM_Y].attrs.get("units"), "y", where, ds[N.DIM_Y].attrs.get("long_name", ""))
    if (yspace, yscale) != (space, scale):
        raise BadInput(f"{where}: x and y have different units", "write both coordinates in one length unit")
    x = ds[N.DIM_X].values.astype(np.float64) * scale
    y = ds[N.DIM_Y].values.astype(np.float64) * scale
    dx, dy = _spacing(x, "x", where), _spacing(y, "y", where)
    if abs(dx - dy) > REGULAR_RTOL * dx:
        raise BadInput(f"{where}: cells are {dx:g} x {dy:g} {space}, not square", "regrid onto square cells first")
    notes = [f"{dx:g} {space} cells from its x, y coordinates"]
    out = ds.assign_coords({N.DIM_X: (N.DIM_X, x, cf.coordinate_attrs("x", space)),
                            N.DIM_Y: (N.DIM_Y, y, cf.coordinate_attrs("y", space))})
    for var in (N.VAR_U, N.VAR_V):
        k = _velocity_scale(ds[var].attrs.get("units"), space, scale, where, var)
        out[var] = (ds[var].dims, (ds[var].values * k).astype("f4"),  # values: x, y were rescaled above
                    {"long_name": f"{'x' if var == N.VAR_U else 'y'} velocity, in {cf.unit_words(space)} per second",
                     "units": cf.velocity_units(space)})
    if "units" not in ds[N.VAR_U].attrs:
        notes.append(f"u, v without units taken as {space} s-1")
    if N.COORD_FRAME not in out.coords:
        out = out.assign_coords({N.COORD_FRAME: (N.DIM_TIME, np.arange(out.sizes[N.DIM_TIME]))})
    if N.VAR_MASS not in out.data_vars and N.VAR_OCCUPANCY not in out.data_vars:
        finite = np.isfinite(out[N.VAR_U].values) & np.isfinite(out[N.VAR_V].values)
        out[N.VAR_MASS] = ((N.DIM_TIME, N.DIM_Y, N.DIM_X), finite.astype("f4"),
                           {"long_name": "1 where the velocity is finite (no mass in the file)", "units": "1"})
        notes.append("no mass: every cell with a finite velocity is occupied with mass 1")
    out.attrs = {**ds.attrs, N.ATTR_CONVENTIONS: ds.attrs.get(N.ATTR_CONVENTIONS, N.CONVENTIONS),
                 N.ATTR_DX: dx, N.ATTR_ORIGIN: [float(x[0] - dx / 2), float(y[0] - dx / 2)],
                 N.ATTR_SPACE_UNITS: space, N.ATTR_UNITS: f"{space} s-1",
                 N.ATTR_SOURCE: str(ds.attrs.get(N.ATTR_SOURCE, "")) or where, N.ATTR_MASK: "none"}
    return out, notes
