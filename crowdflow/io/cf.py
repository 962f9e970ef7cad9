"""CF metadata of crowdflow's netCDF files: unit strings UDUNITS accepts, standard names, time.

Space is in metres or in image pixels. UDUNITS has no pixel, so pixel quantities carry the
dimensionless units a pixel count has (`1` for a position, `s-1` for a velocity in px per second,
`s-2` for a px^2 s-2 stress) and say "pixels" in their `long_name`; crowdflow itself keeps reading
the dataset's `space_units` attribute (`px` or `m`). Metre coordinates carry CF's
`projection_x_coordinate` / `projection_y_coordinate`; velocities have no CF name that fits a crowd,
so they carry none.

Time is seconds since a reference (`TIME_UNITS`): a video's clock time is not known, so the
reference is a placeholder epoch and the values are seconds from the start of the recording.
`decode_time` reads that, the plain `s` of files written before, and any CF time of other tools
(`days since ...`, datetimes, timedeltas) into float seconds.
"""

from __future__ import annotations

import re

import numpy as np

from crowdflow.errors import BadInput

TIME_REFERENCE = "1970-01-01 00:00:00"
TIME_UNITS = f"seconds since {TIME_REFERENCE}"
TIME_CALENDAR = "standard"
LENGTH_UNITS = {"m": "m", "px": "1"}  # crowdflow space units -> CF units of a length
STANDARD_NAMES = {"x": "projection_x_coordinate", "y": "projection_y_coordinate"}  # where in metres

_SECONDS = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "msec": 1e-3,
            "millisecond": 1e-3, "milliseconds": 1e-3, "us": 1e-6, "microsecond": 1e-6, "microseconds": 1e-6,
            "min": 60.0, "minute": 60.0, "minutes": 60.0, "h": 3600.0, "hr": 3600.0, "hour": 3600.0,
            "hours": 3600.0, "d": 86400.0, "day": 86400.0, "days": 86400.0}


def length_units(space_units: str) -> str:
    """CF units of a position in crowdflow's space units (`m` or `px`)."""
    return LENGTH_UNITS.get(space_units, space_units)


def velocity_units(space_units: str) -> str:
    """CF units of a velocity: `m s-1`, or `s-1` for pixels per second."""
    return "m s-1" if space_units == "m" else "s-1" if space_units == "px" else f"{space_units} s-1"


def area_units(space_units: str) -> str:
    """CF units of an area, such as a cell's P2G mass (its people's ground area, or its count of pixels): `m2`, or
    `1` for a pixel count."""
    return "m2" if space_units == "m" else "1" if space_units == "px" else f"{space_units}2"


def stress_units(space_units: str) -> str:
    """CF units of the 2D crowd stress (mass = area at density 1): `m2 s-2`, or `s-2` for px2 s-2."""
    return "m2 s-2" if space_units == "m" else "s-2" if space_units == "px" else f"{space_units}2 s-2"


def unit_words(space_units: str) -> str:
    return "metres" if space_units == "m" else "pixels" if space_units == "px" else space_units


def coordinate_attrs(axis: str, space_units: str, *, up: bool = False) -> dict:
    """Attributes of the x or y coordinate (cell centres); up: y points up (a ground frame like a floor plan's)."""
    direction = "right" if axis == "x" else "up" if up else "down"
    attrs = {"units": length_units(space_units), "axis": axis.upper(),
             "long_name": f"cell centre {axis} ({direction}), in {unit_words(space_units)}"}
    if space_units == "m":
        attrs["standard_name"] = STANDARD_NAMES[axis]
    return attrs


def time_attrs(long_name: str = "time of the first frame of the pair", reference: str = TIME_REFERENCE) -> dict:
    since = ", seconds from the start of the recording" if reference == TIME_REFERENCE else ""
    return {"units": f"seconds since {reference}", "calendar": TIME_CALENDAR, "standard_name": "time",
            "axis": "T", "long_name": f"{long_name}{since}"}


_KINDS = {"u": "velocity", "v": "velocity", "u_people": "velocity", "v_people": "velocity", "u_std": "velocity",
          "v_std": "velocity", "u_trial": "velocity", "v_trial": "velocity", "speed": "velocity",
          "x": "length", "y": "length", "stress": "stress", "mass": "area", "mass_trial": "area"}


def kind_of(name: str) -> str:
    """`velocity`, `length`, `stress` or `area` for the variables whose pixel units UDUNITS cannot say, else ""."""
    return _KINDS.get(name, "")


def display_units(units: str, space_units: str, *, kind: str = "") -> str:
    """The unit to print or label a map with: `px s-1` where the CF string of a pixel quantity is `s-1`."""
    if space_units != "px":
        return units
    return {"velocity": "px s-1", "length": "px", "stress": "px2 s-2", "area": "px2"}.get(kind, units)


# --- reading the time axis --------------------------------------------------------------------

def _parse_time_units(units: str, where: str) -> tuple[float, str | None]:
    """(seconds per unit, reference or None) of `UNIT [since REF]`."""
    m = re.fullmatch(r"\s*([A-Za-z]+)\s*(?:since\s+(.+?))?\s*", units or "")
    if m is None or m.group(1).lower() not in _SECONDS:
        raise BadInput(f"{where}: time has units '{units}', not a time unit crowdflow reads",
                       "give time the units 's' or 'seconds since 2020-01-01 00:00:00' (or days, hours, ...)")
    return _SECONDS[m.group(1).lower()], m.group(2)


def decode_time(values: np.ndarray, attrs: dict, *, where: str) -> tuple[np.ndarray, str | None]:
    """Float seconds [T] of a time axis, and its reference (None where it has none).

    values: as read without decoding (numbers with `attrs['units']`) or as xarray decoded them
    (datetime64: seconds since the first; timedelta64: seconds). Numbers of a reference unit stay
    seconds since that reference (crowdflow's own files: seconds from the start of the recording).
    """
    v = np.asarray(values)
    if np.issubdtype(v.dtype, np.datetime64):
        ref = v[0] if v.size else np.datetime64("1970-01-01")
        secs = (v - ref) / np.timedelta64(1, "ns") * 1e-9
        return secs.astype(np.float64), str(np.datetime_as_string(ref, unit="auto")).replace("T", " ")
    if np.issubdtype(v.dtype, np.timedelta64):
        return (v / np.timedelta64(1, "ns") * 1e-9).astype(np.float64), None
    if not np.issubdtype(v.dtype, np.number):
        raise BadInput(f"{where}: time holds {v.dtype} values, not numbers or dates", "write time in seconds")
    units = attrs.get("units")
    if units is None:
        raise BadInput(f"{where}: time has no units", "give the time coordinate units 's' (seconds)")
    scale, ref = _parse_time_units(str(units), where)
    return v.astype(np.float64) * scale, ref
