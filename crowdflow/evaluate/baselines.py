"""Baselines that every model must beat, as `Predictor`s: fixed rules and the mean field.

- `persistence`: the last observed field, held.
- `constant-acceleration`: v(t) = v_s + t a, a = (v_s - v_(s-1)) / (t_s - t_(s-1)), the
  acceleration of the last two observed frames, per node.
- `damped`: damped persistence, an AR(1) forecast: the last observed field times a factor
  per horizon, phi(h) = sum <v(t+h), v(t)> / sum <v(t), v(t)> over every pair of training frames
  h apart (least squares, pooled over nodes and training files; linear in h between frames).
- `mean-field`: the time-mean velocity field of the training frames, per node (in a
  bottleneck the flow is nearly stationary, so this is a strong baseline); on another grid,
  the training mean under each cell centre (0 outside the training grid).
- `regression` (the last frames and the scene's mean by least squares per lag), `fluid` (the paper's
  BaselineI) and `simvp` live in their own modules; `make_baseline` builds any of them by name.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput, CrowdflowError
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.io.framerate import frame_interval, frame_rate
from crowdflow.evaluate.metrics import velocity_of
from crowdflow.evaluate.predictor import (FromStarts, check_start, check_starts, repeat_starts, repeat_trials,
                                          workers_now)
from crowdflow.limits import torch_threads
from crowdflow.evaluate.predictor import Predictor


class Persistence(FromStarts):
    """The last observed field, held for every future time."""

    name = "persistence"
    n_params = 0
    n_input_frames = 1
    stochastic = False

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        """Nothing to learn."""

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start at once: starts [S], times [S, T] -> [S, trials, T, ny, nx, 2]."""
        starts = check_starts(fields, starts, self.n_input_frames, self.name)
        last = velocity_of(fields, starts).astype(np.float32)  # [S, ny, nx, 2]
        return repeat_starts(np.broadcast_to(last[:, None], (len(starts), times.shape[1], *last.shape[1:])), trials)


class ConstantAcceleration(FromStarts):
    """The velocity extrapolated linearly in time from the last two observed frames, per node."""

    name = "constant-acceleration"
    n_params = 0
    n_input_frames = 2
    stochastic = False

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        """Nothing to learn."""

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start at once: starts [S], times [S, T] -> [S, trials, T, ny, nx, 2]."""
        starts = check_starts(fields, starts, self.n_input_frames, self.name)
        t = fields[N.DIM_TIME].values
        gap = (t[starts] - t[starts - 1]).astype(np.float64)
        if not (gap > 0).all():
            s = int(starts[np.argmin(gap > 0)])
            raise BadInput(f"frames {s - 1} and {s} have the same time", "fix the fields' time axis")
        last, before = velocity_of(fields, starts), velocity_of(fields, starts - 1)  # [S, ny, nx, 2]
        accel = (last - before) / gap[:, None, None, None]
        tt = np.asarray(times, dtype=np.float64)[:, :, None, None, None]
        return repeat_starts(last[:, None] + tt * accel[:, None], trials)


class DampedPersistence(FromStarts):
    """The last observed field shrunk by a factor per horizon fitted on the training frames (AR(1)).

    phi(h) for a lag of h frames minimises sum_t |v(t+h) - phi v(t)|^2 over the training pairs:
    phi(h) = sum <v(t+h), v(t)> / sum <v(t), v(t)> (nodes and components pooled, NaN nodes left
    out); phi(0) = 1 and times between frames interpolate linearly in the lag. Every lag of the
    training runs is fitted at once (the numerators are autocorrelations, by FFT in time); beyond
    the longest run, the longest lag's factor.
    """

    name = "damped"
    n_input_frames = 1
    stochastic = False

    def __init__(self) -> None:
        self.fps: float | None = None
        self.phi = np.ones(1)  # [L] phi(0..L-1)
        self.used: set[int] = set()  # lags > 0 predictions asked for (n_params)

    @property
    def n_params(self) -> int:
        return len(self.used)

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        if not train:
            raise BadInput("damped needs training frames", "give a training split with at least two frames")
        runs = [np.nan_to_num(velocity_of(ds, slice(None))).reshape(ds.sizes[N.DIM_TIME], -1) for ds in train]
        if max(len(v) for v in runs) < 2:
            raise BadInput("damped needs at least two consecutive training frames", "give a longer training split")
        self.fps = frame_rate(train[0])
        n = max(len(v) for v in runs)
        num, den = np.zeros(n), np.zeros(n)
        for v in runs:
            num[:len(v)] += _autocorrelation(v)
            energy = np.concatenate(([0.0], np.cumsum((v * v).sum(axis=1))))  # [T + 1]: frames < t
            den[:len(v)] += energy[len(v) - np.arange(len(v))]  # pairs (t, t + h), t < T - h
        phi = np.ones(n)
        for h in range(1, n):  # no pair that far apart (all-zero frames): the previous lag's factor
            phi[h] = num[h] / den[h] if den[h] > 0 else phi[h - 1]
        self.phi = phi
        self.used = set()

    def fit_params(self) -> dict:
        return {"version": 1}

    def fit_state(self) -> dict:
        return {"fps": float(self.fps), "phi": torch_tensor(self.phi)}

    def load_fit_state(self, state: dict) -> None:
        self.fps = float(state["fps"])
        self.phi = state["phi"].numpy().astype(np.float64)
        self.used = set()

    def factor(self, lag: int) -> float:
        """phi(lag) for a lag in training frames (the longest fitted lag beyond the training length)."""
        if lag > 0:
            self.used.add(int(lag))
        return float(self.phi[min(int(lag), len(self.phi) - 1)])

    def _factors(self, times: np.ndarray) -> np.ndarray:
        lag = np.asarray(times, dtype=np.float64) * self.fps  # in training frames
        lo = np.floor(lag).astype(int)
        w = lag - lo
        last = len(self.phi) - 1
        self.used.update(int(k) for k in np.unique(np.concatenate((lo.ravel(), lo[w > 0] + 1))) if k > 0)
        return (1 - w) * self.phi[np.minimum(lo, last)] + np.where(w > 0, w * self.phi[np.minimum(lo + 1, last)], 0.0)

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start at once: starts [S], times [S, T] -> [S, trials, T, ny, nx, 2]."""
        if self.fps is None:
            raise BadInput("damped was not fitted", "call fit(train, val) first")
        starts = check_starts(fields, starts, self.n_input_frames, self.name)
        last = velocity_of(fields, starts)  # [S, ny, nx, 2]
        phi = self._factors(times)  # [S, T]
        return repeat_starts(phi[:, :, None, None, None] * last[:, None], trials)


def _autocorrelation(v: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """[T, K] -> [T]: entry h is sum_t <v(t + h), v(t)> (by FFT in time, K in chunks)."""
    t = len(v)
    n = 1 << int(np.ceil(np.log2(2 * t)))
    power = np.zeros(n // 2 + 1)
    for k in range(0, v.shape[1], chunk):
        f = np.fft.rfft(v[:, k:k + chunk], n=n, axis=0)
        power += (f.real ** 2 + f.imag ** 2).sum(axis=1)
    return np.fft.irfft(power, n=n)[:t]


def torch_tensor(a: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(a))


class MeanField:
    """The time-mean velocity of the training frames, per node: the same for every start."""

    name = "mean-field"
    n_input_frames = 0
    stochastic = False

    def __init__(self) -> None:
        self.mean: np.ndarray | None = None  # [ny, nx, 2], fields' units

    @property
    def n_params(self) -> int:
        return 0 if self.mean is None else int(self.mean.size)

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        if not train:
            raise BadInput("mean-field needs training frames", "give a training split with at least one frame")
        shapes = {(ds.sizes[N.DIM_Y], ds.sizes[N.DIM_X]) for ds in train}
        if len(shapes) > 1:
            raise BadInput(f"mean-field needs training fields on one grid, got shapes {sorted(shapes)}",
                           "grid every training run at the same region and spacing")
        self.grid = grid_of(train[0])
        from crowdflow.learn.data import mean_velocity

        self.mean = mean_velocity(train)

    def fit_params(self) -> dict:
        return {"version": 1}

    def fit_state(self) -> dict:
        g = self.grid
        return {"mean": torch_tensor(self.mean), "grid": [float(g.x0), float(g.y0), float(g.dx), int(g.nx), int(g.ny)]}

    def load_fit_state(self, state: dict) -> None:
        from crowdflow.io.grid import GridSpec

        x0, y0, dx, nx, ny = state["grid"]
        self.grid = GridSpec(x0=float(x0), y0=float(y0), dx=float(dx), nx=int(nx), ny=int(ny))
        self.mean = state["mean"].numpy()

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start at once: starts [S], times [S, T] -> [S, trials, T, ny, nx, 2]."""
        one = self.predict(fields, int(starts[0]), times[0], trials=trials)  # the same for every start
        return np.broadcast_to(one[None], (len(starts), *one.shape)).copy()

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        if self.mean is None:
            raise BadInput("mean-field was not fitted", "call fit(train, val) first")
        shape = (fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
        mean = self.mean if self.mean.shape == shape else self._on(grid_of(fields))
        return repeat_trials(np.broadcast_to(mean, (len(times), *shape)), trials)

    def _on(self, grid) -> np.ndarray:
        """The training mean under each cell centre of another grid (0 outside the training grid)."""
        from crowdflow.learn.checkpoint import resample_cells

        check_covered(self.grid, grid, what=self.name)
        out = [resample_cells(self.mean[..., c], self.grid, grid, fill=0.0) for c in range(2)]
        return np.stack(out, axis=-1)


MIN_COVER = 0.5  # share of the scored grid's cells a baseline fitted on another grid must cover


def check_covered(fitted, scored, *, what: str) -> None:
    """BadInput where a baseline fitted per cell on the grid `fitted` covers under MIN_COVER of the cells
    of the grid `scored` it predicts on (0 outside would be scored, not the baseline)."""
    from crowdflow.learn.checkpoint import describe, resample_cells

    share = float(resample_cells(np.ones((fitted.ny, fitted.nx)), fitted, scored, fill=0.0).mean())
    if share < MIN_COVER:
        raise BadInput(f"{what} fits on training fields of {describe(fitted)} but would score fields of "
                       f"{describe(scored)}: it covers {share:.0%} of their cells",
                       f"pass --train-fields gridded on the test fields' region and --dx, or drop {what} "
                       "from --baselines")


def _simvp() -> Predictor:
    from crowdflow.evaluate.simvp import SimVP

    return SimVP()


class Fluid:
    """BaselineI: a weakly compressible fluid MPM (eq. 8-9) with one global eps, by grid search.

    The engine and the `fluid` variant of the ablation ladder (configs/models/fluid.toml) with
    its learned scalar replaced by a grid search: each factor f of `EPS_FACTORS` sets
    eps = f eps0; the one with the lowest Errvel (interior nodes) over `VAL_STARTS` rollouts of
    `VAL_HORIZON_S` from evenly spaced frames of the validation split is kept.

    Args:
        radius: particle radius r_p (space units); default `RADIUS_CELLS` grid cells.
    """

    name = "fluid"
    n_input_frames = 1
    stochastic = False
    EPS_FACTORS = (0.01, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)
    VAL_STARTS = 4
    VAL_HORIZON_S = 1.0
    RADIUS_CELLS = 0.4

    def __init__(self, radius: float | None = None) -> None:
        self.radius = radius
        self.checkpoint = None
        self.search: dict[float, float] = {}
        self.n_params = 1

    def _checkpoint(self, train: list[xr.Dataset], factor: float):
        from crowdflow.learn.data import series_from_fields, velocity_scale
        from crowdflow.learn.model import DataScales

        grid = grid_of(train[0])
        scales = DataScales(radius=self.radius or self.RADIUS_CELLS * grid.dx,
                            velocity_scale=velocity_scale([series_from_fields(d) for d in train]),
                            space_units=str(train[0].attrs.get(N.ATTR_SPACE_UNITS, "px")),
                            frame_dt=frame_interval(train[0], where="the training fields"))
        return self._checkpoint_of(scales, grid, factor)

    @staticmethod
    def _checkpoint_of(scales, grid, factor: float):
        import torch

        from crowdflow.learn.checkpoint import Checkpoint
        from crowdflow.learn.model import CrowdMPM
        from crowdflow.learn.variants import load_variant

        model = CrowdMPM(load_variant("fluid"), scales)
        with torch.no_grad():
            model.log_eps.fill_(float(np.log(factor)))
        return Checkpoint(variant=model.variant, scales=scales, grid=grid, dataset="",
                          weights={k: v.detach().clone() for k, v in model.state_dict().items()})

    def fit_params(self) -> dict:
        return {"version": 1, "radius": self.radius, "eps_factors": list(self.EPS_FACTORS),
                "val_starts": self.VAL_STARTS, "val_horizon_s": self.VAL_HORIZON_S,
                "radius_cells": self.RADIUS_CELLS}

    def fit_state(self) -> dict:
        import dataclasses

        g = self.checkpoint.grid
        return {"eps_factor": float(self.eps_factor), "search": [[float(k), float(v)] for k, v in self.search.items()],
                "scales": dataclasses.asdict(self.checkpoint.scales),
                "grid": [float(g.x0), float(g.y0), float(g.dx), int(g.nx), int(g.ny)]}

    def load_fit_state(self, state: dict) -> None:
        from crowdflow.learn.model import DataScales
        from crowdflow.io.grid import GridSpec

        x0, y0, dx, nx, ny = state["grid"]
        grid = GridSpec(x0=float(x0), y0=float(y0), dx=float(dx), nx=int(nx), ny=int(ny))
        self.eps_factor = float(state["eps_factor"])
        self.search = {float(k): float(v) for k, v in state["search"]}
        self.checkpoint = self._checkpoint_of(DataScales(**state["scales"]), grid, self.eps_factor)

    def _rollout(self, ck, fields: xr.Dataset, start: int, times: np.ndarray, seed: int) -> np.ndarray:
        from crowdflow.learn.predict import rollout_trials

        with torch_threads(1):
            vel, _, _ = rollout_trials(ck, fields, start, np.asarray(times, dtype=float), trials=1, seed=seed)
        return vel[0]

    def _rollouts(self, ck, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, seeds: np.ndarray):
        """[S, T, ny, nx, 2] rollouts from starts [S] (seeded seeds [S]) in batched engine calls, and
        [S] bool: the start frame shows a crowd (else its rollout is zeros)."""
        from crowdflow.learn.predict import rollout_starts

        with torch_threads(1):
            vel, _, live = rollout_starts(ck, fields, starts, np.asarray(times, dtype=float), trials=1,
                                          seeds=seeds, workers=workers_now())
        return vel[:, 0], live

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start (start s seeded seed + s) in batched engine calls: [S, trials, T, ny, nx, 2]."""
        if self.checkpoint is None:
            raise BadInput("fluid was not fitted", "call fit(train, val) first")
        starts = check_starts(fields, starts, self.n_input_frames, self.name)
        return repeat_starts(self._rollouts(self.checkpoint, fields, starts, times, seed + starts)[0], trials)

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        from crowdflow.evaluate.metrics import compute_errvel

        if not train:
            raise BadInput("fluid needs training frames", "give a training split")
        search_on = val[0] if val and val[0].sizes[N.DIM_TIME] > 1 else train[-1]
        t = search_on[N.DIM_TIME].values
        fps = frame_rate(search_on, where="the validation fields")
        steps = max(1, min(int(round(self.VAL_HORIZON_S * fps)), len(t) - 1))
        starts = np.unique(np.linspace(0, len(t) - 1 - steps, self.VAL_STARTS).astype(int))
        best = (np.inf, 1.0)
        idx = starts[:, None] + 1 + np.arange(steps)[None]  # [S, steps] predicted frames
        for f in self.EPS_FACTORS:
            ck = self._checkpoint(train, f)
            try:  # every start in batched engine calls
                preds, live = self._rollouts(ck, search_on, starts, t[idx] - t[starts][:, None],
                                             seeds=np.zeros_like(starts))
            except CrowdflowError:  # the fluid blew up at this eps from some start: each start alone
                preds, live = None, None
            errs = []
            for i, s in enumerate(starts):
                sl = slice(s + 1, s + 1 + steps)
                if preds is not None:
                    if not live[i]:  # no crowd in that frame
                        continue
                    pred = preds[i]
                else:
                    try:
                        pred = self._rollout(ck, search_on, int(s), t[sl] - t[s], seed=0)
                    except CrowdflowError:  # no crowd in that frame, or the fluid blew up at this eps
                        continue
                err, _ = compute_errvel(predicted=pred[None], truth=velocity_of(search_on, sl))
                errs.append(err[0, -1])
            score = float(np.mean(errs)) if errs and np.isfinite(errs).all() else np.inf
            self.search[f] = score
            if score < best[0]:
                best = (score, f)
        self.checkpoint = self._checkpoint(train, best[1])
        self.eps_factor = best[1]

    def predict(self, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                seed: int = 0) -> np.ndarray:
        if self.checkpoint is None:
            raise BadInput("fluid was not fitted", "call fit(train, val) first")
        check_start(fields, start, self.n_input_frames, self.name)
        try:
            pred = self._rollout(self.checkpoint, fields, start, times, seed)
        except BadInput as exc:
            if "no crowd" not in exc.message:
                raise
            pred = np.zeros((len(times), fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2))
        return repeat_trials(pred, trials)


def _fluid() -> Predictor:
    return Fluid()


def _regression() -> Predictor:
    from crowdflow.evaluate.regression import Regression

    return Regression()


BASELINES: dict[str, Callable[[], Predictor]] = {
    "persistence": Persistence,
    "damped": DampedPersistence,
    "constant-acceleration": ConstantAcceleration,
    "mean-field": MeanField,
    "fluid": _fluid,
    "regression": _regression,
    "simvp": _simvp,
}
UNFITTED = ("persistence", "constant-acceleration")  # fit nothing: the same forecasts whatever the training frames
DEFAULT_BASELINES = ("persistence", "damped", "constant-acceleration", "mean-field", "regression", "fluid", "simvp")


def parse_baselines(spec: str | None) -> list[str]:
    """`persistence,mean-field` -> names; `all` or None -> every baseline; `none` -> []."""
    if spec is not None and not spec.strip():
        raise BadInput("--baselines is empty", "name the baselines (e.g. --baselines persistence,mean-field), "
                       "'all' or 'none'")
    if spec is None or spec.strip() == "all":
        return list(DEFAULT_BASELINES)
    if spec.strip() == "none":
        return []
    names = [s.strip() for s in spec.split(",") if s.strip()]
    if not names:  # `--baselines ,` ran as `none`
        raise BadInput(f"--baselines {spec!r} names no baseline",
                       "name them (e.g. --baselines persistence,mean-field), 'all' or 'none'")
    bad = [n for n in names if n not in BASELINES]
    if bad:
        raise BadInput(f"unknown baseline(s) {', '.join(bad)}",
                       f"choose from {', '.join(BASELINES)} (comma-separated), 'all' or 'none'")
    return list(dict.fromkeys(names))


def make_baseline(name: str) -> Predictor:
    """A fresh, unfitted baseline by name."""
    if name not in BASELINES:
        raise BadInput(f"unknown baseline {name!r}", f"choose from {', '.join(BASELINES)}")
    return BASELINES[name]()
