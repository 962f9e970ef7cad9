"""The one interface every field predictor implements: CrowdMPM variants and baselines alike.

`eval` runs every predictor on the same split through this protocol, so a new baseline or model
variant is one class. Velocities are in the fields' units (px s-1 or m s-1); times in seconds.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Protocol, runtime_checkable

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N


@runtime_checkable
class Predictor(Protocol):
    """Predicts future velocity fields from observed ones.

    Attributes:
        name: the row name in tables (`persistence`, `crowd-active`, ...).
        n_params: number of learned parameters (0 for a fixed rule).
        n_input_frames: how many observed frames a prediction needs (1 for CrowdMPM).
        stochastic: whether trials differ.

    Optional: `predict_mass(fields, start, times, *, trials, seed)` -> (velocity as `predict`,
    mass [trials, T, ny, nx]) and `person_radius` (space units), for a predictor that predicts
    where the people are (a trained CrowdMPM); the danger forecast uses its mass.
    """

    name: str
    n_params: int
    n_input_frames: int
    stochastic: bool

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        """Learn from training fields (each a fields.nc Dataset, possibly a time slice)."""

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        """Roll out from the observed frame index `start`.

        Args:
            fields: observed fields (u, v, mass on (time, y, x)); only frames <= start may be used.
            start: index along `time` of the last observed frame.
            times: [T] seconds after fields.time[start] at which to predict (> 0).
            trials: number of stochastic trials.
            seed: random seed (same seed, same result).

        Returns:
            [trials, T, ny, nx, 2] predicted (u, v).
        """
        ...


_WORKERS = [1]  # threads a predictor's batched rollouts may use now (`rollout_workers`)


@contextmanager
def rollout_workers(n: int):
    """Inside the block, a predictor's batched engine rollouts may run on n threads
    (`crowdflow.learn.predict.rollout_starts`; the result is the same for any n)."""
    before = _WORKERS[0]
    _WORKERS[0] = max(1, int(n))
    try:
        yield
    finally:
        _WORKERS[0] = before


def workers_now() -> int:
    """The threads `rollout_workers` lets batched rollouts use now (1 outside it)."""
    return _WORKERS[0]


def check_start(fields: xr.Dataset, start: int, n_input_frames: int, name: str) -> None:
    """A BadInput where `start` leaves fewer than n_input_frames observed frames."""
    n = fields.sizes[N.DIM_TIME]
    if not 0 <= start < n:
        raise BadInput(f"start frame {start} is outside the fields' {n} frames", "pick a start in range")
    if start + 1 < n_input_frames:
        raise BadInput(f"{name} needs {n_input_frames} observed frames, start frame {start} has {start + 1}",
                       f"start at frame {n_input_frames - 1} or later")


def check_starts(fields: xr.Dataset, starts, n_input_frames: int, name: str) -> np.ndarray:
    """`check_start` for every start of a batch; returns the starts as an int array [S]."""
    starts = np.asarray(starts, dtype=int).reshape(-1)
    for s in starts:
        check_start(fields, int(s), n_input_frames, name)
    return starts


def repeat_trials(pred: np.ndarray, trials: int) -> np.ndarray:
    """[T, ny, nx, 2] -> [trials, T, ny, nx, 2] float32 (deterministic predictors)."""
    return np.broadcast_to(pred.astype(np.float32), (max(1, trials), *pred.shape)).copy()


def repeat_starts(pred: np.ndarray, trials: int) -> np.ndarray:
    """[S, T, ny, nx, 2] -> [S, trials, T, ny, nx, 2] float32 (deterministic predictors)."""
    p = pred.astype(np.float32)[:, None]
    return np.broadcast_to(p, (p.shape[0], max(1, trials), *p.shape[2:])).copy()


class FromStarts:
    """`predict` of one start as `predict_starts` of that start alone, for predictors whose work is batched."""

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        """-> [trials, T, ny, nx, 2]."""
        return self.predict_starts(fields, np.array([start]), np.asarray(times)[None], trials=trials,  # type: ignore
                                   seed=seed)[0]
