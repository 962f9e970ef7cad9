"""Training data from fields: clips of observed frames as tensors, frames dropped at random.

A clip starts at an observed frame (the people are sampled there) and runs `length` frames on;
its target is the observed grid velocity of those frames, and `keep` says which frames count
(missing ones - NaN in the fields or dropped with `--drop-frames` - drop out of the loss: the
model is continuous in time, so nothing else changes).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.flow.view import out_of_view
from crowdflow.learn.sampling import reference_mass
from crowdflow.io.grid import GridSpec


@dataclass
class FieldSeries:
    """One fields file as tensors.

    Attributes:
        fields: the Dataset (for sampling).
        grid: its grid.
        time: [T] s.
        velocity: [T, ny, nx, 2] observed (u, v), NaN replaced by 0.
        valid: [T] bool, frames that are observed (finite and not dropped).
        ref_mass: typical full-cell mass (for the occupied-cell threshold).
        label: where it came from.
        seen: [ny, nx] bool, the cells a pixel of the camera reaches (a tilted camera's ground grid,
            `crowdflow.flow.view`), or None where every cell is seen: the loss leaves the others out.
    """

    fields: xr.Dataset
    grid: GridSpec
    time: torch.Tensor
    velocity: torch.Tensor
    valid: torch.Tensor
    ref_mass: float
    label: str = ""
    seen: torch.Tensor | None = None

    @property
    def n(self) -> int:
        return int(self.time.shape[0])

    @property
    def frame_dt(self) -> float:
        """Seconds between frames: the median time step; a single frame's is its file's frame rate
        (crowdflow.io.framerate, a BadInput where the file has none), never an assumed 1 s."""
        if self.n > 1:
            return float(torch.diff(self.time).median())
        from crowdflow.io.framerate import frame_interval

        return frame_interval(self.fields, where=self.label or None)


def series_from_fields(ds: xr.Dataset, *, label: str = "", drop_frames: float = 0.0, seed: int = 0) -> FieldSeries:
    """Tensors of a fields Dataset; `drop_frames` of its frames (at random, by seed) marked missing."""
    if not 0.0 <= drop_frames < 1.0:
        raise BadInput(f"--drop-frames {drop_frames} must be in [0, 1)", "e.g. --drop-frames 0.5")
    u = np.asarray(ds[N.VAR_U].values, dtype=np.float32)
    v = np.asarray(ds[N.VAR_V].values, dtype=np.float32)
    vel = np.stack((u, v), axis=-1)
    valid = np.isfinite(vel).reshape(len(vel), -1).any(-1)
    if drop_frames > 0:
        rng = np.random.default_rng(seed)
        drop = rng.random(len(vel)) < drop_frames
        valid &= ~drop
    unseen = out_of_view(ds)  # a tilted camera's cells beyond its footprint: zeros, no crowd's velocity
    return FieldSeries(fields=ds, grid=grid_of(ds), time=torch.as_tensor(np.array(ds[N.DIM_TIME].values), dtype=torch.float64),
                       velocity=torch.as_tensor(np.nan_to_num(vel)), valid=torch.as_tensor(valid),
                       ref_mass=reference_mass(ds), label=label,
                       seen=None if unseen is None else torch.from_numpy(~unseen))


def moving_frames(ds: xr.Dataset) -> np.ndarray:
    """The indices of a fields Dataset's frames with some finite, non-zero velocity (what `velocity_scale` counts)."""
    u = np.nan_to_num(np.asarray(ds[N.VAR_U].values, dtype=np.float64))
    v = np.nan_to_num(np.asarray(ds[N.VAR_V].values, dtype=np.float64))
    return np.flatnonzero(((u**2 + v**2) > 0).reshape(len(u), -1).any(-1))


def velocity_scale(series: list[FieldSeries]) -> float:
    """RMS speed over occupied nodes of the training fields (space units s-1)."""
    tot, cnt = 0.0, 0
    for s in series:
        sp2 = (s.velocity**2).sum(-1)
        occ = sp2 > 0
        tot += float(sp2[occ].sum())
        cnt += int(occ.sum())
    if cnt == 0:
        raise BadInput("the training fields hold no motion (every velocity is 0 or missing)",
                       "train on fields of a moving crowd")
    return float(np.sqrt(tot / cnt))


@dataclass(frozen=True)
class Clip:
    """A clip: series index, start frame, and the frames after it that it predicts."""

    series: int
    start: int
    frames: tuple[int, ...]


def clips_of(series: list[FieldSeries], length: int, *, stride: int = 1) -> list[Clip]:
    """Every clip of `length` frames whose start frame is observed and which has an observed target."""
    out = []
    for k, s in enumerate(series):
        for start in range(0, s.n - 1, stride):
            frames = tuple(range(start + 1, min(start + 1 + length, s.n)))
            if len(frames) < 1 or not bool(s.valid[start]):
                continue
            if not bool(s.valid[list(frames)].any()):
                continue
            out.append(Clip(k, start, frames))
    return out


def mean_velocity(fields: list[xr.Dataset]) -> np.ndarray:
    """[ny, nx, 2] the mean observed (u, v) per cell over every frame of the fields (one grid), 0 where a
    cell is never observed: the `mean-field` baseline, and the scene's mean of the linear output map
    (`crowdflow.learn.correction`)."""
    total = count = 0
    for ds in fields:
        v = np.stack((ds[N.VAR_U].values, ds[N.VAR_V].values), axis=-1).astype(np.float64)
        seen = np.isfinite(v)
        total = total + np.where(seen, v, 0.0).sum(axis=0)
        count = count + seen.sum(axis=0)
    return np.where(count > 0, total / np.maximum(count, 1), 0.0)


def observed_mean(series: list[FieldSeries]) -> np.ndarray:
    """[ny, nx, 2] `mean_velocity` over the frames of the series that count (dropped frames left out)."""
    return mean_velocity([s.fields.isel({N.DIM_TIME: np.flatnonzero(s.valid.numpy())}) for s in series])


def mean_speed(series: list[FieldSeries]) -> np.ndarray:
    """[ny, nx] mean speed per cell over the observed frames of the series (space units s-1)."""
    tot, cnt = 0.0, 0
    for s in series:
        keep = s.valid.numpy()
        tot = tot + np.sqrt((s.velocity.numpy()[keep] ** 2).sum(-1)).sum(0)
        cnt += int(keep.sum())
    return np.asarray(tot, dtype=np.float64) / max(cnt, 1)
