"""Where and when each quantity of an analysis peaks, as rows and as a rich table."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import xarray as xr
from rich.table import Table

from crowdflow.io import cf
from crowdflow.io import names as N


@dataclass(frozen=True, kw_only=True)
class Peak:
    """One extreme of a quantity.

    Attributes:
        name: variable name; kind: "max" or "min".
        value: the extreme value (units); units: its unit.
        time: s; frame: frame index; x, y: cell centre (space units).
        over_threshold: fraction of the (time, cell) samples with a value above the danger threshold (None
            without one).
        first_over: first time (s) the threshold was exceeded (None if never or without one).
    """

    name: str
    kind: str
    value: float
    units: str
    time: float
    frame: int
    x: float
    y: float
    threshold: float | None = None
    over_threshold: float | None = None
    first_over: float | None = None


def _extreme(da: xr.DataArray, kind: str) -> tuple[float, int]:
    arr = da.values
    if not np.isfinite(arr).any():
        return float("nan"), -1
    flat = np.nanargmax(arr) if kind == "max" else np.nanargmin(arr)
    return float(arr.reshape(-1)[flat]), int(flat)


def compute_peaks(ds: xr.Dataset, *, thresholds: dict[str, float] | None = None) -> list[Peak]:
    """The maximum (and, for signed quantities, the minimum) of each analysed variable.

    Args:
        ds: analysis Dataset, variables on (time, y, x) with `units` attributes.
        thresholds: variable name -> danger level (per unit of the variable).
    """
    thresholds = thresholds or {}
    peaks = []
    for name, da in ds.data_vars.items():
        if da.dims != (N.DIM_TIME, N.DIM_Y, N.DIM_X):
            continue
        signed = bool(da.attrs.get("signed", 0))
        for kind in (("max", "min") if signed else ("max",)):
            value, flat = _extreme(da, kind)
            if flat < 0:
                continue
            t, j, i = np.unravel_index(flat, da.shape)
            thr = thresholds.get(name)
            over = first = None
            if thr is not None:
                above = np.nan_to_num(da.values, nan=-np.inf) > thr
                over = float(above.sum() / max(int(np.isfinite(da.values).sum()), 1))  # of the cells with a value
                hit = np.flatnonzero(above.any(axis=(1, 2)))
                first = float(ds[N.DIM_TIME].values[hit[0]]) if hit.size else None
            frame = int(ds[N.COORD_FRAME].values[t]) if N.COORD_FRAME in ds.coords else int(t)
            units = cf.display_units(str(da.attrs.get("units", "")), str(ds.attrs.get(N.ATTR_SPACE_UNITS, "")),
                                     kind=cf.kind_of(str(name)))
            peaks.append(Peak(name=name, kind=kind, value=value, units=units,
                              time=float(ds[N.DIM_TIME].values[t]), frame=frame,
                              x=float(ds[N.DIM_X].values[i]), y=float(ds[N.DIM_Y].values[j]),
                              threshold=thr, over_threshold=over, first_over=first))
    return peaks


def peaks_table(peaks: list[Peak], *, space_units: str = "", title: str = "peaks") -> Table:
    """A rich table: quantity and extreme, value, where, when, and how much lies above the danger level."""
    table = Table(title=title)
    for col in ("quantity", "value", f"where (x, y){' ' + space_units if space_units else ''}", "when",
                "above danger level"):
        table.add_column(col, justify="left")
    for p in peaks:
        danger = ""
        if p.threshold is not None:
            danger = f"> {p.threshold:g}: {100 * (p.over_threshold or 0.0):.1f} % of samples"
            danger += f", first at {p.first_over:.2f} s" if p.first_over is not None else ", never"
        table.add_row(f"{p.name} {p.kind}", f"{p.value:.4g} {p.units}", f"({p.x:.4g}, {p.y:.4g})",
                      f"{p.time:.2f} s" + (f" (frame {p.frame})" if p.frame >= 0 else " (predicted)"), danger)
    return table
