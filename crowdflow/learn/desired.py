"""The goal force's desired speed from what the crowd did just before the start (`goal_speed = "observed"`).

A desired speed field taken from the training fields carries their scene into every other: trained
on the two unconstricted Juelich corridor runs and rolled out on the held-out run with the 0.95 m
exit, the people were driven at free-flow speed into the jam (full, Errvel (px/s)^2 at 0.5 / 1 / 2 /
4 s over 16 test starts: 64 / 86 / 108 / 123, persistence 74 / 98 / 105 / 113). The mean speed per
cell over the `WINDOW` observed frames up to the start, the history the state is estimated from
(`crowdflow.learn.assimilate`, the SimVP row's input), gave the same trained model 45 / 61 / 79 / 102
there: a queue keeps queueing and an open corridor keeps walking. Cells those frames do not show
(NaN) take the training field's speed.
"""

from __future__ import annotations

import numpy as np
import torch
import xarray as xr

from crowdflow.io import names as N

WINDOW = 10  # observed frames up to the start (the assimilation window's default K)


def recent_speed(fields: xr.Dataset, end: int, *, window: int = WINDOW) -> np.ndarray:
    """[ny, nx] mean |v| per cell over the frames end - window + 1 .. end (space units s-1).

    NaN where a cell's velocity is finite in fewer than half of those frames (not observed there).
    """
    lo = max(0, int(end) - window + 1)
    u = np.asarray(fields[N.VAR_U].values[lo:end + 1], dtype=np.float64)
    v = np.asarray(fields[N.VAR_V].values[lo:end + 1], dtype=np.float64)
    speed = np.hypot(u, v)
    seen = np.isfinite(speed)
    count = seen.sum(axis=0)
    mean = np.where(seen, speed, 0.0).sum(axis=0) / np.maximum(count, 1)
    return np.where(2 * count >= len(speed), mean, np.nan)


def start_speeds(variant, fields: xr.Dataset, ends) -> torch.Tensor | None:
    """[B, ny, nx] `recent_speed` at each start frame of `ends`, for a variant whose goal speed is
    observed (None for one whose desired speed is the training field's)."""
    from crowdflow.learn.variants import SPEED_OBSERVED

    if variant.goal_speed != SPEED_OBSERVED:
        return None
    return torch.as_tensor(np.stack([recent_speed(fields, int(e)) for e in ends]), dtype=torch.float32)
