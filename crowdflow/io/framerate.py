"""The one frame-rate reader of crowdflow's artifacts: fields.nc, prediction.nc, analysis.nc, flow.h5.

Rule, the same for every artifact:
1. the `fps` attribute, where it is a finite number > 0;
2. else (the one fallback) 1 / the median step of the time axis (s), where there are two or
   more times and that step is finite and > 0;
3. else a BadInput that names the artifact and says how to fix it.

A frame rate is never guessed: no artifact is read at an assumed 1, 10 or 25 fps.

`check_fps_matches_time` refuses a fields file whose `fps` attribute contradicts its time axis (eval counts
horizons by the attribute, train and predict step by the time axis): the attribute must match, within
FPS_RTOL, 1 / the median step or 1 / the smallest step (fields with dropped frames or gaps).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np

from crowdflow.errors import BadInput
from crowdflow.io import names as N


def fps_from(attrs: Mapping[str, Any], times: Any, *, where: str = "the fields") -> float:
    """Frames per second from an attribute mapping and a time axis [T] (s), by the rule above."""
    fps = _attribute_fps(attrs)
    if not math.isnan(fps):
        return fps
    t = np.asarray(times if times is not None else [], dtype=float).ravel()
    if t.size > 1:
        step = float(np.median(np.diff(t)))
        if math.isfinite(step) and step > 0:
            return 1.0 / step
    verb = "have" if where.startswith("the fields") else "has"  # "the fields has no frame rate"
    raise BadInput(f"{where} {verb} no frame rate (no '{N.ATTR_FPS}' attribute > 0 and no time step)",
                   f"set the '{N.ATTR_FPS}' attribute, or write them again with crowdflow")


FPS_RTOL = 0.02  # the rounding allowed between the fps attribute and the time axis's rate (fps 29.97, float32 times)


def _attribute_fps(attrs: Mapping[str, Any]) -> float:
    """The `fps` attribute as a finite number > 0, else NaN."""
    raw = attrs.get(N.ATTR_FPS)
    try:
        fps = float(raw) if raw is not None else math.nan
    except (TypeError, ValueError):
        return math.nan
    return fps if math.isfinite(fps) and fps > 0 else math.nan


def check_fps_matches_time(attrs: Mapping[str, Any], times: Any, *, where: str) -> None:
    """BadInput where the `fps` attribute is not the rate of the time axis [T] (s): `WHERE: attribute fps = 10 but
    its time axis steps 0.04 s (25 fps)`. Nothing to compare (no attribute, fewer than two times) passes, and
    neither does a forecast (`start_frame`): its fps is its source's, its times those asked for (`predict --times`)."""
    if N.ATTR_START_FRAME in attrs:
        return
    fps = _attribute_fps(attrs)
    steps = np.diff(np.asarray(times if times is not None else [], dtype=float).ravel())
    steps = steps[np.isfinite(steps) & (steps > 0)]
    if math.isnan(fps) or steps.size == 0:
        return
    median = float(np.median(steps))
    if any(abs(fps * step - 1.0) <= FPS_RTOL for step in (median, float(steps.min()))):
        return
    raise BadInput(f"{where}: attribute {N.ATTR_FPS} = {fps:g} but its time axis steps {median:.4g} s "
                   f"({1.0 / median:.4g} fps)", f"fix one of them (set {N.ATTR_FPS} = {1.0 / median:.4g}, "
                   f"or write the times {1.0 / fps:.4g} s apart)")


def frame_rate(source: Any, *, where: str | None = None) -> float:
    """Frames per second of an xarray Dataset (fields / prediction / analysis) or a FlowFile.

    Args:
        source: an `xarray.Dataset` with a `time` coordinate, or anything with `attrs` and `time`
            (a `crowdflow.io.flowfile.FlowFile`).
        where: how to name the source in the error (default: its `source` attribute or "the fields").
    """
    attrs = getattr(source, "attrs", {}) or {}
    times = None
    if hasattr(source, "coords") and N.DIM_TIME in getattr(source, "coords", {}):
        times = source[N.DIM_TIME].values
    elif hasattr(source, "time"):
        times = source.time
    name = where or (f"{getattr(source, 'path')}" if getattr(source, "path", None) else "the fields")
    return fps_from(attrs, times, where=name)


def frame_interval(source: Any, *, where: str | None = None) -> float:
    """Seconds between frames, 1 / `frame_rate`."""
    return 1.0 / frame_rate(source, where=where)


def first_out_of_order(values: Any) -> int | None:
    """The index of the first value [n] that is not finite or not above the one before it, else None (a flow's or a
    fields file's frame numbers, which must increase with time)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    bad = ~np.isfinite(v)
    bad[1:] |= ~(np.diff(v) > 0)
    return int(np.flatnonzero(bad)[0]) if bad.any() else None
