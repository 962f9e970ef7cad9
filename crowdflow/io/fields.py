"""`fields.nc`: Eulerian velocity fields (xarray + netCDF4, CF-1.12 style).

Dims (`time`, `y`, `x`); variables `u`, `v` (velocity, px s-1 or m s-1), `mass` (P2G weight sum),
`occupancy` (fraction of crowd pixels per cell, where a mask was used), `body` (fraction of the cell
the persons' bodies cover, where extract's mask marked them), optional `density`
(persons m-2) and ground-truth extras; coords `x`, `y` (cell centres), `time` (s) with `frame`
beside it; attributes `dx`, `fps`, `units`, `space_units`, `source`, `mask` and the stage
parameters as JSON. Every name comes from `crowdflow.io.names`; unit strings, standard names and
the time reference are CF's (`crowdflow.io.cf`), and a foreign CF grid is read through
`crowdflow.io.foreign`.
"""

from __future__ import annotations

import json
import math
import re
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow import __version__
from crowdflow.errors import BadInput, require_file
from crowdflow.io import cf
from crowdflow.io import names as N
from crowdflow.io.framerate import check_fps_matches_time, first_out_of_order
from crowdflow.io.grid import GridSpec
from crowdflow.io.interrupt import deferred_interrupt
from crowdflow.limits import SCALE_RANGE

_VAR_META = {
    N.VAR_U: ("x velocity", "velocity"),
    N.VAR_V: ("y velocity", "velocity"),
    N.VAR_U_PEOPLE: ("x velocity of the people (P2G of their own velocities)", "velocity"),
    N.VAR_V_PEOPLE: ("y velocity of the people (P2G of their own velocities)", "velocity"),
    N.VAR_U_STD: ("spread of x velocity over trials", "velocity"),
    N.VAR_V_STD: ("spread of y velocity over trials", "velocity"),
    N.VAR_MASS: ("P2G weight sum", "area"),  # m2 of ground on a metre grid (the crowd pixels' or people's area)
    N.VAR_MASS_PEOPLE: ("P2G weight sum of the people", "1"),
    N.VAR_OCCUPANCY: ("fraction of crowd pixels per cell", "1"),
    N.VAR_BODY: ("fraction of the cell covered by persons' bodies", "1"),
    N.VAR_DENSITY: ("crowd density (persons per square metre)", "m-2"),
}
_SAID: set[tuple[str, float]] = set()  # foreign grids whose status line was shown (path, mtime)


def velocity_units(space_units: str) -> str:
    """The dataset's `units` attribute (`px s-1`, `m s-1`); variables carry CF's (`crowdflow.io.cf`)."""
    return f"{space_units} s-1"


def ground_mirrors_image(attrs: dict[str, Any]) -> bool:
    """Whether fields with these attributes are on the ground (m) through an `image_to_ground` homography that
    turns the image's x right, y down frame over (`Calibration.mirrors` at the frame's centre, where
    `frame_width` / `frame_height` say, else at the image origin): their y then points up, as on a floor plan. A
    producer that knows says so itself (`y_axis`: `simulate` runs its scenes' floor plans y up)."""
    if N.ATTR_Y_AXIS in attrs:
        return str(attrs[N.ATTR_Y_AXIS]) == "up"
    if str(attrs.get(N.ATTR_SPACE_UNITS, "px")) != "m" or N.ATTR_IMAGE_TO_GROUND not in attrs:
        return False
    from crowdflow.io.calibration import Calibration

    cal = Calibration(np.asarray(attrs[N.ATTR_IMAGE_TO_GROUND], dtype=np.float64).reshape(3, 3), kind="matrix")
    return cal.mirrors(float(attrs.get("frame_width", 0.0)), float(attrs.get("frame_height", 0.0)))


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
        if kind == "velocity":
            long_name, kind = f"{long_name}, in {cf.unit_words(space_units)} per second", cf.velocity_units(space_units)
        elif kind == "area":  # it said "1" on metre grids, whose masses are square metres
            long_name, kind = f"{long_name}, in square {cf.unit_words(space_units)}", cf.area_units(space_units)
        data_vars[name] = ((N.DIM_TIME, N.DIM_Y, N.DIM_X), arr, {"long_name": long_name, "units": kind})
    y_up = ground_mirrors_image({**(attrs or {}), N.ATTR_SPACE_UNITS: space_units})
    coords = {
        N.DIM_TIME: (N.DIM_TIME, time, cf.time_attrs()),
        N.COORD_FRAME: (N.DIM_TIME, frame.astype("i8"), {"long_name": "frame index"}),
        N.DIM_Y: (N.DIM_Y, grid.y_centres(), cf.coordinate_attrs("y", space_units, up=y_up)),
        N.DIM_X: (N.DIM_X, grid.x_centres(), cf.coordinate_attrs("x", space_units)),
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
    path = Path(path).absolute()  # netCDF-C expands a leading ~ itself, where Python writes ./~/...
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    enc = {name: {"zlib": True, "complevel": 1} for name in ds.data_vars}
    try:
        with deferred_interrupt():  # a Ctrl-C inside xarray's locked write hung its close for good
            ds.to_netcdf(tmp, engine="netcdf4", encoding=enc)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


@dataclass(frozen=True)
class FieldsPeek:
    """What a prepare step checks of a fields file without loading it (`peek_fields`).

    Attributes:
        attrs: the global attributes; variables: the data variables' names;
        last_frame: the largest `frame` coordinate (None without one or without time steps).
    """

    attrs: dict[str, Any]
    variables: frozenset[str]
    last_frame: int | None


def peek_fields(path: Path) -> FieldsPeek | None:
    """The attributes, variable names and last frame of a fields file, read lazily; None where it cannot be read
    (the stage's own `open_fields` then says why, in one line)."""
    try:  # absolute: netCDF-C expands a leading ~ itself
        with xr.open_dataset(Path(path).absolute(), decode_times=False, decode_timedelta=False) as ds:
            frames = ds[N.COORD_FRAME].values if N.COORD_FRAME in ds.coords else np.zeros(0)
            return FieldsPeek(attrs=dict(ds.attrs), variables=frozenset(map(str, ds.data_vars)),
                              last_frame=int(frames.max()) if frames.size else None)
    except Exception:  # noqa: BLE001 - netCDF4 raises OSError, ValueError, RuntimeError...
        return None


def grid_of(ds: xr.Dataset) -> GridSpec:
    """The GridSpec a fields Dataset is on."""
    dx = float(ds.attrs[N.ATTR_DX])
    x0, y0 = (float(v) for v in np.atleast_1d(ds.attrs[N.ATTR_ORIGIN]))
    return GridSpec(x0=x0, y0=y0, dx=dx, nx=ds.sizes[N.DIM_X], ny=ds.sizes[N.DIM_Y])


MODEL_VARIABLES = (N.VAR_U, N.VAR_V, N.VAR_MASS)  # what a CrowdMPM model reads: the people sit on the mass


def check_same_units(named: list[tuple[str, xr.Dataset]], *, what: str) -> None:
    """BadInput where fields that are read together (fitted on one, scored on another) are in other space units."""
    units = {name: str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px")) for name, ds in named}
    if len(set(units.values())) > 1:
        listed = ", ".join(f"{n} in {u}" for n, u in units.items())
        raise BadInput(f"{what} mix space units: {listed}", "grid them all in px or all on the ground plane (m)")


def open_fields(path: Path, *, require: tuple[str, ...] = (N.VAR_U, N.VAR_V)) -> xr.Dataset:
    """Open and validate a fields.nc (loaded into memory); another layout is a BadInput.

    Any CF velocity grid is accepted (`crowdflow.io.foreign`: what was derived is said on one
    status line); time is float seconds (`crowdflow.io.cf.decode_time`) whatever the file wrote.
    """
    path = require_file(path, "fields file", "run `crowdflow grid` to make one")
    hint = f"pass a fields.nc written by `crowdflow grid` (dims time, y, x; variables {', '.join(require) or 'u, v'})"
    from crowdflow.io.kinds import check_fields_file

    check_fields_file(path)  # before netCDF4, which crashes on a flow.h5
    try:
        # absolute: netCDF-C expands a leading ~ itself, so a file named ./~/f.nc would be looked for in $HOME
        ds = xr.open_dataset(path.absolute(), engine="netcdf4", decode_times=False, decode_timedelta=False).load()
    except Exception as exc:  # netCDF4 raises OSError, ValueError, RuntimeError...
        raise BadInput(f"{path} is not a readable netCDF file ({type(exc).__name__}: {exc})", hint) from exc
    ds.close()
    ds = _normalise(ds, path, require)
    missing = [v for v in require if v not in ds.data_vars]
    if missing:
        raise BadInput(f"{path} has no variable(s) {', '.join(missing)}", hint)
    for v in require:
        if ds[v].dims != (N.DIM_TIME, N.DIM_Y, N.DIM_X):
            raise BadInput(f"{path}: variable {v} has dims {ds[v].dims}, expected (time, y, x)", hint)
    for a in (N.ATTR_DX, N.ATTR_ORIGIN):
        if a not in ds.attrs:
            raise BadInput(f"{path} lacks the attribute '{a}'", hint)
    try:
        dx = float(ds.attrs[N.ATTR_DX])
    except (TypeError, ValueError):
        dx = float("nan")
    if not (math.isfinite(dx) and dx > 0):
        raw = ds.attrs[N.ATTR_DX]
        shown = f"{float(raw):g}" if isinstance(raw, (int, float, np.number)) else repr(raw)
        raise BadInput(f"{path}: its cell size {N.ATTR_DX} = {shown} is not a positive number", hint)
    empty = [d for d in (N.DIM_Y, N.DIM_X) if ds.sizes.get(d, 1) == 0]
    if empty:
        raise BadInput(f"{path}: its grid has 0 cells along {' and '.join(empty)}",
                       "grid a region that holds cells (a --roi inside the frame)")
    if N.DIM_TIME not in ds.sizes:
        raise BadInput(f"{path} has no '{N.DIM_TIME}' dimension", hint)
    if ds.sizes[N.DIM_TIME] == 0:
        raise BadInput(f"{path} holds no time steps", "grid a flow file with at least one frame")
    check_coordinates(ds, path, dx)
    check_attributes(ds.attrs, path)
    check_fps_matches_time(ds.attrs, ds[N.DIM_TIME].values, where=path.name)
    check_values(ds, path, require)
    return ds


LENGTH_WORDS = {"px": "px", "pixel": "px", "pixels": "px", "s-1": "px", "m": "m", "meter": "m", "meters": "m",
                "metre": "m", "metres": "m"}  # the length of a velocity `units` (CF writes px s-1 as s-1)


def check_attributes(attrs, path: Path) -> None:
    """BadInput where the velocity `units` names another length than `space_units` (a file of `units =
    "furlongs"` was read in px s-1 without a word); any spelling of the same one passes (m s-1, m/s, m.s-1).
    An `fps` that is no frame rate is left to the time axis (`crowdflow.io.framerate`). A `px_per_m` must be a
    scale (SCALE_RANGE): `'abc'`, 0, -20 or 1e308 crashed train, predict and analyze or were blamed on a
    --radius never given. A `world_to_px` must be six finite numbers of a camera (`WorldToPixel.from_attr`):
    `'abc'` crashed predict and eval."""
    check_px_per_m(attrs, path)
    if N.ATTR_WORLD_TO_PX in attrs:
        from crowdflow.io.geometry import WorldToPixel

        WorldToPixel.from_attr(attrs[N.ATTR_WORLD_TO_PX], where=str(path))
    units = attrs.get(N.ATTR_UNITS)
    if units is None or N.ATTR_SPACE_UNITS not in attrs:
        return
    space = str(attrs[N.ATTR_SPACE_UNITS])
    head = re.split(r"[\s/.*^]", str(units).strip().lower(), maxsplit=1)[0]
    length = LENGTH_WORDS.get("s-1" if str(units).strip() == "s-1" else head)
    if length != space:
        want = velocity_units(space)
        raise BadInput(f"{path}: attribute {N.ATTR_UNITS} = {units!r} contradicts {N.ATTR_SPACE_UNITS} = "
                       f"{space!r} (velocities in {want})",
                       f"set {N.ATTR_UNITS} = '{want}', or the space units the velocities are in")


def check_px_per_m(attrs, path: Path) -> None:
    """BadInput where the `px_per_m` attribute is there but is no camera's scale (not a number, not finite, or
    outside SCALE_RANGE, what `grid --px-per-m` accepts); a missing one passes (the fields then carry no scale)."""
    if N.ATTR_PX_PER_M not in attrs:
        return
    raw = attrs[N.ATTR_PX_PER_M]
    try:
        ppm = float(np.asarray(raw).item())
    except (TypeError, ValueError):
        ppm = math.nan
    lo, hi = SCALE_RANGE
    if not lo <= ppm <= hi:  # NaN fails too
        shown = f"{ppm:g}" if math.isfinite(ppm) or isinstance(raw, (int, float, np.number)) else repr(raw)
        raise BadInput(f"{path}: attribute {N.ATTR_PX_PER_M} = {shown} is not an image's scale ({lo:g} to {hi:g} px "
                       "per metre)", f"set {N.ATTR_PX_PER_M} to the video's pixels per metre, or delete the attribute")


COORD_RTOL = 1e-3  # a cell centre may sit this fraction of a cell off its place (float32 coordinates)


def _sorted_ascending(ds: xr.Dataset) -> xr.Dataset:
    """x and y sorted ascending, every variable with them (a y that runs down the file, a reversed x):
    the velocities keep their sign, which is along the coordinate's direction."""
    turn = [c for c in (N.DIM_X, N.DIM_Y) if c in ds.coords and ds[c].dims == (c,) and ds.sizes[c] > 1
            and not (np.diff(np.asarray(ds[c].values, dtype=float)) > 0).all()]
    return ds.sortby(turn) if turn else ds


def check_coordinates(ds: xr.Dataset, path: Path, dx: float) -> None:
    """BadInput where the x or y cell centres are not regularly spaced, are spaced other than the `dx`
    attribute says, or do not start where the `origin` attribute puts the first cell."""
    try:
        origin = [float(v) for v in np.atleast_1d(ds.attrs.get(N.ATTR_ORIGIN))]
    except (TypeError, ValueError):
        origin = []
    if len(origin) != 2 or not all(math.isfinite(v) for v in origin):
        raise BadInput(f"{path}: its attribute {N.ATTR_ORIGIN}={ds.attrs.get(N.ATTR_ORIGIN)!r} is not two numbers "
                       "(x0, y0)",
                       "write origin as the grid's top-left corner [x0, y0]")
    for c, o in zip((N.DIM_X, N.DIM_Y), origin):
        if c in ds.coords and ds[c].dims == (c,):
            _check_axis(np.asarray(ds[c].values, dtype=float), c, o, dx, path)


def _check_axis(v: np.ndarray, c: str, origin: float, dx: float, path: Path) -> None:
    fix = f"write {N.ATTR_DX} and {N.ATTR_ORIGIN} to match the {c} coordinate, or drop both to read the grid from it"
    steps = np.diff(v)
    if steps.size and not np.allclose(steps, steps[0], rtol=0, atol=COORD_RTOL * abs(steps[0])):
        raise BadInput(f"{path}: coordinate {c} is not regularly spaced (steps {steps.min():g} to {steps.max():g})",
                       "regrid onto a regular grid of square cells first")
    if steps.size and abs(steps[0] - dx) > COORD_RTOL * dx:
        raise BadInput(f"{path}: coordinate {c} is spaced {steps[0]:g} apart but its attribute {N.ATTR_DX} is {dx:g}",
                       fix)
    first = origin + dx / 2
    if v.size and not abs(v[0] - first) <= COORD_RTOL * dx:
        raise BadInput(f"{path}: coordinate {c} starts at {v[0]:g} but the attribute {N.ATTR_ORIGIN} puts the first "
                       f"cell centre at {first:g}", fix)


def _normalise(ds: xr.Dataset, path: Path, require: tuple[str, ...]) -> xr.Dataset:
    """A foreign grid in crowdflow's layout (when it has velocities), and time in float seconds."""
    from crowdflow.io import foreign

    notes: list[str] = []
    has_velocity = any(foreign.velocity_component(da) for da in ds.data_vars.values())
    if foreign.is_foreign(ds) and (require or has_velocity):
        ds, notes = foreign.adapt(ds, path.name)
    ds = _sorted_ascending(ds)
    if N.DIM_TIME in ds.coords and N.DIM_TIME in ds.sizes:  # a scalar time is no series (open_fields says so)
        t = ds[N.DIM_TIME]
        secs, ref = cf.decode_time(t.values, dict(t.attrs), where=path.name)
        if not np.isfinite(secs).all():  # said to be "not increasing", which sorting does not mend
            k = int(np.flatnonzero(~np.isfinite(secs))[0])
            raise BadInput(f"{path.name}: time is {secs[k]} at index {k}", "give every time step a finite time")
        if secs.size > 1 and not (np.diff(secs) > 0).all():
            raise BadInput(f"{path.name}: time does not increase", "sort the file by time and drop repeated times")
        attrs = {**t.attrs, **cf.time_attrs(str(t.attrs.get("long_name", "time")).split(",")[0],
                                            ref or cf.TIME_REFERENCE)}
        if "calendar" in t.attrs:
            attrs["calendar"] = t.attrs["calendar"]
        ds = ds.assign_coords({N.DIM_TIME: (N.DIM_TIME, secs, attrs)})
    if N.COORD_FRAME in ds.coords and ds[N.COORD_FRAME].ndim == 1 and ds[N.COORD_FRAME].size > 1:
        frames = np.asarray(ds[N.COORD_FRAME].values, dtype=np.float64)
        frames = frames[~(frames < 0)]  # -1: no video frame (a prediction's future); NaN stays, to be named
        k = first_out_of_order(frames)  # analyze named frame 0 for every peak
        if k is not None:
            after = f" after {frames[k - 1]:g}" if k else ""
            raise BadInput(f"{path.name}: its frame coordinate does not increase with time (index {k}: frame "
                           f"{frames[k]:g}{after})",
                           "number the frames as the video's, in time order, or drop the frame coordinate")
    if notes:
        if N.ATTR_FPS not in ds.attrs and ds.sizes.get(N.DIM_TIME, 0) > 1:
            ds.attrs[N.ATTR_FPS] = float(1.0 / np.median(np.diff(ds[N.DIM_TIME].values)))
            notes.append(f"{ds.attrs[N.ATTR_FPS]:.4g} fps from its time step")
        key = (str(path.resolve()), path.stat().st_mtime)
        if key not in _SAID:
            _SAID.add(key)
            from crowdflow.ui import say

            say(f"{'fields':<9}{path.name}: a CF grid without crowdflow's attributes: " + "; ".join(notes))
    return ds


def _check_nan_weights(ds: xr.Dataset, path: Path, name: str, a: np.ndarray) -> None:
    """BadInput where a weight of the cells (mass, occupancy, body share) is NaN everywhere, or NaN in cells
    whose velocity is finite: every analysis would drop those cells as empty (crowdflow's grid writes a
    finite weight in every cell, NaN velocities only in frames that could not be computed)."""
    nan = np.isnan(a)
    if not nan.any():
        return
    if a.size and nan.all():
        raise BadInput(f"{path}: variable {name} holds no finite value (it is NaN everywhere)",
                       f"grid the flow again with `crowdflow grid`, or drop {name} from the file")
    if N.VAR_U in ds.data_vars and ds[N.VAR_U].shape == a.shape:
        bad = int((nan & np.isfinite(np.asarray(ds[N.VAR_U].values, dtype=float))).sum())
        if bad:
            raise BadInput(f"{path}: variable {name} is NaN in {bad} cells whose velocity is finite",
                           f"grid the flow again with `crowdflow grid`, or write 0 where {name} is unknown")


MAX_SPEED = 1e6  # space units (px or m) per second: far beyond any crowd, in any unit


def _check_speed(ds: xr.Dataset, path: Path, v: str) -> None:
    """BadInput where a velocity reaches an absurd speed (a wrong unit, a float overflow): the engine
    would find no stable step, an analysis only numbers of that size."""
    a = np.abs(np.asarray(ds[v].values, dtype=float))
    peak = float(np.nanmax(a)) if a.size and np.isfinite(a).any() else 0.0
    if peak > MAX_SPEED:
        units = velocity_units(str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px")))
        raise BadInput(f"{path}: variable {v} reaches {peak:.3g} {units}, beyond any crowd's speed "
                       f"(at most {MAX_SPEED:g} {units})",
                       "check the file's velocity units, or grid the flow again with `crowdflow grid`")


MIN_MODEL_CELLS = 3  # a model or a score needs cells inside the boundary on each axis


def check_cells_ever_finite(ds: xr.Dataset, name: str, variables=(N.VAR_U, N.VAR_V, N.VAR_MASS)) -> None:
    """BadInput where a cell of the grid has no finite value of u, v or mass in any frame (outside a PIV export's
    measured region): every start would hold NaN there, and train, predict and eval each refused it otherwise."""
    for var in variables:
        if var not in ds.data_vars:
            continue
        never = ~np.isfinite(np.asarray(ds[var].values)).reshape(ds.sizes[N.DIM_TIME], -1).any(axis=0)
        if never.any():
            raise BadInput(f"{name}: variable {var} has no finite value in any frame in {int(never.sum())} cell(s) "
                           "(outside the measured region?)",
                           "crop the grid to the cells that have velocities, or fill those cells with 0")


def check_model_grid(ds: xr.Dataset, path: Path, *, what: str) -> None:
    """BadInput where the grid has fewer than MIN_MODEL_CELLS cells along x or y: too small to model or score; or
    where the file is a forecast (`predict`'s prediction.nc), not observed fields."""
    if N.ATTR_START_FRAME in ds.attrs and N.ATTR_MODEL in ds.attrs:
        raise BadInput(f"{path} is a prediction of model '{ds.attrs[N.ATTR_MODEL]}', not observed fields: a model "
                       f"cannot {what} its own forecasts", "pass a fields.nc from `crowdflow grid`")
    nx, ny = int(ds.sizes.get(N.DIM_X, 0)), int(ds.sizes.get(N.DIM_Y, 0))
    if min(nx, ny) < MIN_MODEL_CELLS:
        n = MIN_MODEL_CELLS
        raise BadInput(f"{path}: its grid of {nx} x {ny} cells is too small to {what} (at least {n} x {n} cells)",
                       "grid a larger region or a smaller --dx")


def check_values(ds: xr.Dataset, path: Path, names: tuple[str, ...]) -> None:
    """BadInput where a required variable holds +-inf or no finite value, or the mass is all zero.

    NaN frames are allowed (frames that could not be computed); infinite velocities or a crowd of
    zero mass everywhere would only give inf or empty results downstream.
    """
    for v in names:
        a = np.asarray(ds[v].values)
        if np.isinf(a).any():
            raise BadInput(f"{path}: variable {v} holds infinite values",
                           "grid the flow again (a zero time step makes infinite velocities)")
        if a.size and not np.isfinite(a).any():
            raise BadInput(f"{path}: variable {v} holds no finite value (every frame is NaN)",
                           "grid a flow whose frames could be computed")
    for v in (N.VAR_U, N.VAR_V):
        if v in names:
            _check_speed(ds, path, v)
    for v in (N.VAR_OCCUPANCY, N.VAR_BODY):  # shares of a cell: NaN where not computed, never infinite or negative
        if v in ds.data_vars:
            a = np.asarray(ds[v].values, dtype=float)
            if np.isinf(a).any() or (a < 0).any():
                raise BadInput(f"{path}: variable {v} holds infinite or negative values",
                               "grid the flow again with `crowdflow grid`")
            _check_nan_weights(ds, path, v, a)
    if N.VAR_MASS in ds.data_vars and N.VAR_U in names:
        m = np.asarray(ds[N.VAR_MASS].values, dtype=float)
        if np.isinf(m).any() or (m < 0).any():
            raise BadInput(f"{path}: variable {N.VAR_MASS} holds infinite or negative values",
                           "grid the flow again with `crowdflow grid`")
        _check_nan_weights(ds, path, N.VAR_MASS, m)
        if not (np.nansum(m) > 0):
            raise BadInput(f"{path}: the mass is zero everywhere (no crowd was gridded)",
                           "grid with --mask none, or check the crowd mask and the --roi")
