"""The `regression` baseline: a linear statistical forecast from the last observed frames and the scene's mean.

What a forecaster fits after damped persistence (an AR(1)): per lag tau after the start t0,

    F(tau) = a1 v(t0) + a2 v(t0 - dt) + a3 v(t0 - 4 dt) + a4 R + a5 M,

with R the mean of the last `RECENT_FRAMES` frames up to t0 (NaN as 0) and M the training frames' mean
field per node (the `mean-field` baseline). The five weights of each lag (in training frames) are
fitted by least squares over the training starts, pooled over nodes, components and files (NaN as
0); a lag between frames interpolates linearly (lag 0 is the start frame itself), beyond the longest
fitted lag (`MAX_LAG_S`) the longest one's weights hold. M enters by the rule of `full`'s output map
(`crowdflow.learn.predict.in_scene`): fitted on one training file and scored on its grid (the scene's own
mean where that file is the test video cut in time; the rule is the grid, not the video's identity);
elsewhere (several training runs, another grid) the same fit without M (four weights). Its lags and
frames back are training frames: fields at another frame rate are refused.

It is the yardstick for how much of a learned model's gain is linear statistics of the observed
history and the scene's mean: on the demo's test split (`crowdflow demo`) 5.33 / 6.75 / 7.69 (px/s)^2 at
0.5 / 1 / 2 s against `full`'s 5.24 / 6.75 / 7.81 and the mean field's 8.37 / 8.52 / 8.67; the same
regressors fitted on the test split itself (an oracle, not a predictor) 5.18 / 6.63 / 7.51.
"""

from __future__ import annotations

import numpy as np
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.evaluate.metrics import velocity_of
from crowdflow.evaluate.predictor import FromStarts, check_starts, repeat_starts
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.io.framerate import frame_rate

RECENT_FRAMES = 10  # R: the mean of the last 10 observed frames (what the SimVP-style row reads)
BACK = (1, 4)  # v(t0 - k dt) of these k besides v(t0)
MAX_LAG_S = 8.0  # s: lags fitted at most this far (longer horizons hold the last weights)
MAX_STARTS = 400  # fitting starts per training file (evenly spaced): the pooled sums need no more
FEATURES = ("v(t0)", *(f"v(t0-{k})" for k in BACK), f"mean of last {RECENT_FRAMES}", "scene mean")


def torch_tensor(a: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(a))


def features(v: np.ndarray, starts: np.ndarray, mean: np.ndarray | None) -> np.ndarray:
    """[S, F, K] float64 regressors of each start from frames v [T, K] (NaN as 0), F = 4, or 5 with the mean [K].

    The recent mean is over the window's frames (as many as there are before the start), NaN counted as 0; it
    reads only the windows of the starts, never the whole run."""
    count = np.minimum(starts + 1, RECENT_FRAMES)[:, None]  # the window's frames, fewer at the run's start
    recent = np.zeros((len(starts), v.shape[1]))
    for k in range(RECENT_FRAMES):  # one frame offset at a time: [S, K], never [S, window, K]
        recent += np.where((k < count), v[np.maximum(starts - k, 0)], 0.0)
    recent /= count
    cols = [v[starts], *(v[np.maximum(starts - k, 0)] for k in BACK), recent]
    if mean is not None:
        cols.append(np.broadcast_to(mean, recent.shape))
    return np.stack(cols, axis=1).astype(np.float64)


class Regression(FromStarts):
    """The linear forecast of the module docstring as a `Predictor` (deterministic, 10 input frames)."""

    name = "regression"
    n_input_frames = RECENT_FRAMES
    stochastic = False

    def __init__(self) -> None:
        self.fps: float | None = None
        self.weights: np.ndarray | None = None  # [L + 1, 5] with the scene mean, lag 0..L (lag 0: the start)
        self.plain: np.ndarray | None = None  # [L + 1, 4] without it
        self.mean: np.ndarray | None = None  # [ny, nx, 2] the scene mean, or None (several runs)
        self.grid = None

    @property
    def n_params(self) -> int:
        return 0 if self.plain is None else int(self.plain.size + (0 if self.weights is None else self.weights.size))

    def fit(self, train: list[xr.Dataset], val: list[xr.Dataset]) -> None:
        if not train:
            raise BadInput("regression needs training frames", "give a training split")
        runs = [np.nan_to_num(velocity_of(ds, slice(None)), copy=False).reshape(ds.sizes[N.DIM_TIME], -1)
                for ds in train]  # the fields' own float32: the fit casts only its sampled starts
        if max(len(v) for v in runs) < RECENT_FRAMES + 1:
            raise BadInput(f"regression needs runs of {RECENT_FRAMES + 1} training frames",
                           "give a longer training split")
        self.fps = frame_rate(train[0])
        self.grid = grid_of(train[0])
        one_scene = len(train) == 1
        self.mean = None
        if one_scene:
            from crowdflow.learn.data import mean_velocity

            self.mean = mean_velocity(train)
        lags = max(1, min(int(MAX_LAG_S * self.fps), max(len(v) for v in runs) - RECENT_FRAMES))
        self.plain = _fit(runs, None, lags)
        self.weights = _fit(runs, self.mean.reshape(-1), lags) if self.mean is not None else None

    def fit_params(self) -> dict:
        return {"version": 2, "features": list(FEATURES), "max_lag_s": MAX_LAG_S}

    def fit_state(self) -> dict:
        g = self.grid
        state = {"fps": float(self.fps), "plain": torch_tensor(self.plain),
                 "grid": [float(g.x0), float(g.y0), float(g.dx), int(g.nx), int(g.ny)]}
        if self.weights is not None:
            state.update(weights=torch_tensor(self.weights), mean=torch_tensor(self.mean))
        return state

    def load_fit_state(self, state: dict) -> None:
        from crowdflow.io.grid import GridSpec

        x0, y0, dx, nx, ny = state["grid"]
        self.grid = GridSpec(x0=float(x0), y0=float(y0), dx=float(dx), nx=int(nx), ny=int(ny))
        self.fps = float(state["fps"])
        self.plain = state["plain"].numpy().astype(np.float64)
        self.weights = state["weights"].numpy().astype(np.float64) if "weights" in state else None
        self.mean = state["mean"].numpy().astype(np.float64) if "mean" in state else None

    def predict_starts(self, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                       trials: int = 1, seed: int = 0) -> np.ndarray:
        """`predict` from every start at once: starts [S], times [S, T] -> [S, trials, T, ny, nx, 2]."""
        if self.plain is None:
            raise BadInput("regression was not fitted", "call fit(train, val) first")
        from crowdflow.learn.checkpoint import same_grid

        starts = check_starts(fields, starts, self.n_input_frames, self.name)
        rate = frame_rate(fields)
        if abs(rate - self.fps) > 1e-6 * self.fps:  # its frames back and its lags are counted in training frames
            raise BadInput(f"regression was fitted on fields at {self.fps:g} fps and would score fields at "
                           f"{rate:g} fps",
                           "grid the training and test fields at one frame rate, or drop regression from --baselines")
        shape = (fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X], 2)
        in_scene = self.weights is not None and same_grid(grid_of(fields), self.grid)
        w = self.weights if in_scene else self.plain
        first = int(max(0, starts.min() - RECENT_FRAMES))
        span = slice(first, int(starts.max()) + 1)
        v = np.nan_to_num(velocity_of(fields, span), copy=False).reshape(span.stop - first, -1)
        x = features(v, starts - first, self.mean.reshape(-1) if in_scene else None)  # [S, F, K]
        lag = np.asarray(times, dtype=np.float64) * self.fps  # [S, T] in training frames
        lo = np.clip(np.floor(lag).astype(int), 0, len(w) - 1)
        hi = np.clip(lo + 1, 0, len(w) - 1)
        frac = np.clip(lag - np.floor(lag), 0.0, 1.0)[..., None]
        coef = (1 - frac) * w[lo] + frac * w[hi]  # [S, T, F]
        pred = np.einsum("stf,sfk->stk", coef, x)
        return repeat_starts(pred.reshape(*pred.shape[:2], *shape), trials)


def _fit(runs: list[np.ndarray], mean: np.ndarray | None, lags: int) -> np.ndarray:
    """[lags + 1, F] least-squares weights per lag (row 0: the start frame itself, (1, 0, ...))."""
    n_feat = 2 + len(BACK) + (mean is not None)
    gram = np.zeros((lags + 1, n_feat, n_feat))
    rhs = np.zeros((lags + 1, n_feat))
    for v in runs:
        t = len(v)
        if t < RECENT_FRAMES + 1:
            continue
        all_starts = np.arange(RECENT_FRAMES - 1, t - 1)
        step = max(1, int(np.ceil(len(all_starts) / MAX_STARTS)))
        starts = all_starts[::step]
        x = features(v, starts, mean)  # [S, F, K]
        per_start = np.einsum("sfk,sgk->sfg", x, x)  # [S, F, F]
        cum = np.cumsum(per_start, axis=0)  # the starts are sorted: those a lag fits are a prefix of them
        for lag in range(1, lags + 1):
            n = int(np.searchsorted(starts, t - lag))  # starts s with s + lag < t
            if n == 0:
                break
            gram[lag] += cum[n - 1]
            rhs[lag] += np.einsum("sfk,sk->f", x[:n], v[starts[:n] + lag])
    w = np.zeros((lags + 1, n_feat))
    w[0, 0] = 1.0
    for lag in range(1, lags + 1):
        g = gram[lag] + 1e-9 * np.trace(gram[lag]) * np.eye(n_feat) / n_feat
        w[lag] = np.linalg.solve(g, rhs[lag]) if np.trace(gram[lag]) > 0 else w[lag - 1]
    return w
