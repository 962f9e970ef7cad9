"""From a fields Dataset to an analysis Dataset of one quantity: the dispatch behind `crowdflow analyze`.

Every quantity is a [time, y, x] variable with its unit, a `signed` flag (diverging colour map)
and, where one applies, its danger threshold. Cells with no crowd (where the fields were
gridded with a crowd mask) are NaN, so the floor's zero velocity is not read as a crowd
stopping: derivatives at the crowd's edge are kept, empty floor is blank. So are the cells of a
tilted camera's ground grid beyond what it sees (`crowdflow.flow.view`), for every quantity.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import xarray as xr

from crowdflow.analysis.density import (DANGER_DENSITY, compute_density_from_bodies,
                                        compute_density_from_mass, compute_density_from_occupancy, voronoi_density)
from crowdflow.analysis.differential import compute_curl, compute_divergence, compute_speed
from crowdflow.analysis.pressure import DANGER_PRESSURE, PRESSURE_RADIUS_M, compute_crowd_pressure
from crowdflow.flow.view import out_of_view
from crowdflow.datasets import BODY_AREA_M2, DEFAULT_RADIUS_M
from crowdflow.errors import BadInput
from crowdflow.io import cf
from crowdflow.io import names as N
from crowdflow.io.fields import ground_mirrors_image
from crowdflow.io.geometry import own_px_per_m

QUANTITIES = ("divergence", "curl", "speed", "density", "pressure", "stress")
PERSON_RADIUS_M = DEFAULT_RADIUS_M  # the particle radius of fields in metres where none is given (as train)
EMPTY_OCCUPANCY = 0.05  # a cell with less crowd than this fraction is empty floor
EMPTY_MASS_FRACTION = 0.05  # without occupancy: less than this fraction of the largest cell mass


@dataclass(frozen=True, kw_only=True)
class AnalysisOptions:
    """Calibration and thresholds of an analysis.

    Attributes:
        radius: person (particle) radius in the fields' space units (20 px for the drill videos);
            needed for density from a crowd mask.
        px_per_m: pixels per metre, for fields in px (default: the fields' `px_per_m` attribute).
        density_threshold: persons m-2 above which a cell is outlined (5 by default).
        pressure_threshold: s-2 above which crowd pressure is outlined (0.02, Helbing et al. 2007).
        pressure_radius_m: R of the Gaussian neighbourhood of the velocity variance (m).
        voronoi: density from a crowd mask as PedPy's Voronoi density (`density.voronoi_density`),
            else the count per cell.
        body_area: the plan area of one body (m^2), for density from the bodies' share of each cell.
    """

    radius: float | None = None
    px_per_m: float | None = None
    density_threshold: float = DANGER_DENSITY
    pressure_threshold: float = DANGER_PRESSURE
    pressure_radius_m: float = PRESSURE_RADIUS_M
    voronoi: bool = True
    body_area: float = BODY_AREA_M2

    def to_params(self) -> dict:
        return {"radius": self.radius, "px_per_m": self.px_per_m, "density_threshold": self.density_threshold,
                "pressure_threshold": self.pressure_threshold, "pressure_radius_m": self.pressure_radius_m,
                "voronoi": self.voronoi, "body_area": self.body_area}


def check_quantity(name: str) -> str:
    if name not in QUANTITIES:
        raise BadInput(f"unknown quantity '{name}'", f"choose one of {', '.join(QUANTITIES)}")
    return name


def mean_over_trials(ds: xr.Dataset) -> xr.Dataset:
    """A prediction with stochastic trials is analysed through its mean over trials (`u`, `v` of
    prediction.nc already are that mean: the per-trial variables are then dropped)."""
    if N.DIM_TRIAL not in ds.dims:
        return ds
    if N.DIM_TRIAL not in ds[N.VAR_U].dims:
        return ds.drop_vars([n for n, da in ds.data_vars.items() if N.DIM_TRIAL in da.dims])
    return ds.mean(N.DIM_TRIAL, keep_attrs=True)


def space_units(ds: xr.Dataset) -> str:
    return str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px"))


def metres_per_unit(ds: xr.Dataset, opts: AnalysisOptions, *, needed_for: str) -> float:
    """Metres per space unit: 1 for fields in metres, 1 / px_per_m for pixels."""
    units = space_units(ds)
    if units == "m":
        return 1.0
    px_per_m = opts.px_per_m or own_px_per_m(ds.attrs)[0]
    if px_per_m is None or not (float(px_per_m) > 0 and math.isfinite(float(px_per_m))):
        raise BadInput(f"{needed_for} needs a pixel scale: the fields are in {units} and carry no {N.ATTR_PX_PER_M} "
                       f"or {N.ATTR_WORLD_TO_PX}", "pass --px-per-m (pixels per metre on the ground)")
    return 1.0 / float(px_per_m)


def is_forecast_of_people(ds: xr.Dataset) -> bool:
    """A prediction.nc of a CrowdMPM model: its `mass` is its people's P2G mass (pi r_p^2 per person), not pixels'."""
    return N.ATTR_START_FRAME in ds.attrs and N.ATTR_MODEL in ds.attrs and N.VAR_MASS in ds


def crowd_cells(ds: xr.Dataset) -> np.ndarray | None:
    """[time, y, x] bool, cells that hold crowd; None where every cell counts (no mask was used)."""
    if N.VAR_OCCUPANCY in ds:
        return np.nan_to_num(ds[N.VAR_OCCUPANCY].values) >= EMPTY_OCCUPANCY
    if N.VAR_DENSITY in ds:
        return np.nan_to_num(ds[N.VAR_DENSITY].values) > 0
    if (str(ds.attrs.get(N.ATTR_MASK, "none")) != "none" and N.VAR_MASS in ds) or is_forecast_of_people(ds):
        mass = np.nan_to_num(ds[N.VAR_MASS].values)
        top = float(mass.max(initial=0.0))
        return mass >= EMPTY_MASS_FRACTION * top if top > 0 else np.zeros(mass.shape, bool)
    return None


def compute_density(ds: xr.Dataset, opts: AnalysisOptions) -> np.ndarray:
    """Persons m-2 on (time, y, x): the fields' own density, else the bodies' share of each cell over a body's
    area, else calibrated occupancy or masked mass (as Voronoi density where `opts.voronoi`: the grid should then
    cover the floor around the area of interest, into which the cells of the people at a crowd's edge reach)."""
    if N.VAR_DENSITY in ds:
        return ds[N.VAR_DENSITY].values.astype(np.float64)
    if N.VAR_BODY in ds:
        rho = compute_density_from_bodies(body=np.nan_to_num(ds[N.VAR_BODY].values), body_area_m2=opts.body_area)
        return voronoi_density(rho) if opts.voronoi else rho
    if is_forecast_of_people(ds):
        return _forecast_density(ds, opts)
    hint = ("pass --radius (the person radius in the fields' units, e.g. 20 for 20 px) and a pixel scale, "
            "on fields gridded with a crowd mask (`crowdflow grid --mask ...`)")
    if opts.radius is None and space_units(ds) == "m":
        opts = replace(opts, radius=PERSON_RADIUS_M)
    if opts.radius is None:
        raise BadInput("density needs the person radius: the fields carry no density variable", hint)
    masked = str(ds.attrs.get(N.ATTR_MASK, "none")) != "none" and N.VAR_MASS in ds
    if N.VAR_OCCUPANCY not in ds and not masked:
        raise BadInput("density needs a crowd mask: these fields gridded every pixel, so their mass is the "
                       "floor's area, not the crowd's", hint)
    m_per_unit = metres_per_unit(ds, opts, needed_for="density")
    if N.VAR_OCCUPANCY in ds:
        rho = compute_density_from_occupancy(occupancy=ds[N.VAR_OCCUPANCY].values, radius_m=opts.radius * m_per_unit)
    else:
        rho = compute_density_from_mass(mass=ds[N.VAR_MASS].values, dx=float(ds.attrs[N.ATTR_DX]),
                                        radius=opts.radius, m_per_unit=m_per_unit)
    return voronoi_density(rho) if opts.voronoi else rho


def _forecast_density(ds: xr.Dataset, opts: AnalysisOptions) -> np.ndarray:
    """Persons m-2 of a prediction's people: their P2G mass over pi r_p^2 per cell area, r_p the model's particle
    radius (`particle_radius`, or --radius for a prediction written before it was kept), as `predict --alarm`."""
    radius = opts.radius if opts.radius is not None else ds.attrs.get(N.ATTR_PARTICLE_RADIUS)
    if radius is None:
        raise BadInput("the density of a prediction's people needs the model's particle radius, which this "
                       "prediction.nc does not carry (written by an earlier release)",
                       "pass --radius (the model's particle radius in the fields' units, e.g. 8 px), or predict again")
    rho = compute_density_from_mass(mass=np.nan_to_num(ds[N.VAR_MASS].values), dx=float(ds.attrs[N.ATTR_DX]),
                                    radius=float(radius), m_per_unit=metres_per_unit(ds, opts, needed_for="density"))
    return voronoi_density(rho) if opts.voronoi else rho


def _variable(values: np.ndarray, *, long_name: str, units: str, signed: bool,
              threshold: float | None = None) -> xr.Variable:
    attrs = {"long_name": long_name, "units": units, N.ATTR_SIGNED: int(signed)}
    if threshold is not None:
        attrs[N.ATTR_THRESHOLD] = float(threshold)
    return xr.Variable((N.DIM_TIME, N.DIM_Y, N.DIM_X), values.astype(np.float32), attrs)


def analyze_fields(ds: xr.Dataset, quantity: str, opts: AnalysisOptions,
                   stress: np.ndarray | None = None) -> xr.Dataset:
    """The analysis Dataset of one quantity of a fields (or prediction) Dataset.

    Args:
        ds: fields with u, v on (time, y, x) (a `trial` dimension is averaged out).
        quantity: one of QUANTITIES.
        opts: calibration and thresholds.
        stress: [time, y, x] stress of a model rollout on the fields' grid (for `stress`, where the
            fields do not carry one).
    """
    check_quantity(quantity)
    ds = mean_over_trials(ds)
    dx = float(ds.attrs[N.ATTR_DX])
    su = space_units(ds)
    u, v = ds[N.VAR_U].values.astype(np.float64), ds[N.VAR_V].values.astype(np.float64)
    out: dict[str, xr.Variable] = {}
    if quantity == "divergence":
        out[N.VAR_DIVERGENCE] = _variable(compute_divergence(u=u, v=v, dx=dx), units="s-1", signed=True,
                                          long_name="divergence of velocity (> 0 spreading, < 0 compressing)")
    elif quantity == "curl":
        y_up = ground_mirrors_image(ds.attrs)  # as the grid's y attribute, and as the maps draw it
        axes = "x right, y up" if y_up else "x right, y down"
        curl = _variable(compute_curl(u=u, v=v, dx=dx), units="s-1", signed=True,
                         long_name=f"curl of velocity dv/dx - du/dy ({axes})")
        # dv/dx - du/dy > 0 turns from x towards y: counter-clockwise with y up, clockwise with y down
        curl.attrs[N.ATTR_POSITIVE] = "counter-clockwise" if y_up else "clockwise"
        out[N.VAR_CURL] = curl
    elif quantity == "speed":
        out[N.VAR_SPEED] = _variable(compute_speed(u=u, v=v), units=cf.velocity_units(su), signed=False,
                                     long_name=f"speed, in {cf.unit_words(su)} per second")
    elif quantity == "density":
        out[N.VAR_DENSITY] = _variable(compute_density(ds, opts), units="m-2", signed=False,
                                       long_name="crowd density (persons per square metre)",
                                       threshold=opts.density_threshold)
    elif quantity == "pressure":
        rho = compute_density(ds, opts)
        m_per_unit = metres_per_unit(ds, opts, needed_for="crowd pressure")
        p = compute_crowd_pressure(u=u, v=v, density=rho, dx=dx, radius=opts.pressure_radius_m / m_per_unit,
                                   m_per_unit=m_per_unit)
        out[N.VAR_PRESSURE] = _variable(p, units="s-2", signed=False, threshold=opts.pressure_threshold,
                                        long_name="crowd pressure: density x local velocity variance "
                                                  "(Helbing et al. 2007)")
        out[N.VAR_DENSITY] = _variable(rho, units="m-2", signed=False, threshold=opts.density_threshold,
                                       long_name="crowd density (persons per square metre)")
    else:
        out[N.VAR_STRESS] = _stress_variable(ds, stress, su)
    crowd = crowd_cells(ds)
    if crowd is not None and quantity in ("divergence", "curl", "speed"):
        for name, var in out.items():
            out[name] = var.copy(data=np.where(crowd, var.values, np.nan).astype(np.float32))
    unseen = out_of_view(ds)  # a tilted camera's grid: the cells beyond its footprint are no observation
    if unseen is not None:
        for name, var in out.items():
            out[name] = var.copy(data=np.where(unseen, np.nan, var.values).astype(np.float32))
    coords = {name: ds.coords[name] for name in (N.DIM_TIME, N.COORD_FRAME, N.DIM_Y, N.DIM_X) if name in ds.coords}
    attrs = {k: ds.attrs[k] for k in (N.ATTR_CONVENTIONS, N.ATTR_DX, N.ATTR_FPS, N.ATTR_SPACE_UNITS, N.ATTR_ORIGIN,
                                      N.ATTR_SOURCE, N.ATTR_TITLE, N.ATTR_MASK, N.ATTR_PX_PER_M,
                                      N.ATTR_IMAGE_TO_GROUND, N.ATTR_CALIBRATION, N.ATTR_GEOMETRY_WKT,
                                      N.ATTR_Y_AXIS, N.ATTR_WORLD_TO_PX,  # which way the maps' y points
                                      N.ATTR_START_TIME, N.ATTR_START_FRAME,  # a forecast's, as it was
                                      "frame_width", "frame_height") if k in ds.attrs}  # the frame: maps' y axis
    attrs[N.ATTR_QUANTITY] = quantity
    return xr.Dataset(out, coords=coords, attrs=attrs)


def _stress_variable(ds: xr.Dataset, stress: np.ndarray | None, su: str) -> xr.Variable:
    if stress is None and N.VAR_STRESS in ds:
        da = ds[N.VAR_STRESS]
        return _variable(da.values.astype(np.float64), units=str(da.attrs.get("units", "")), signed=False,
                         long_name=str(da.attrs.get("long_name", "crowd-material stress")))
    if stress is None:
        raise BadInput("stress needs a model rollout: these fields carry no stress variable",
                       "pass --model model.pt (or analyse the fields.nc that `crowdflow simulate` wrote)")
    return _variable(stress, units=cf.stress_units(su), signed=False,
                     long_name=f"crowd-material stress of a model rollout (2D, mass = area at density 1, "
                               f"{cf.display_units(cf.stress_units(su), su, kind='stress')})")
