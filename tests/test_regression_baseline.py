"""The `regression` baseline: least squares per lag on the last frames and the scene's mean."""

from __future__ import annotations

import numpy as np
import pytest

from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import MeanField, Persistence, make_baseline
from crowdflow.evaluate.predictor import Predictor
from crowdflow.evaluate.regression import Regression
from crowdflow.io.fields import make_fields
from crowdflow.io.grid import GridSpec


def relaxing_scene(n: int = 400, *, rho: float = 0.9, ny: int = 8, nx: int = 9, fps: float = 10.0, seed: int = 0,
                   x0: float = 0.0):
    """A mean flow M plus an AR(1) anomaly a(t + 1) = rho a(t) + noise per node: v = M + a, whose best forecast
    at lag L is M + rho^L (v(t0) - M), a weight rho^L on the start frame and 1 - rho^L on the mean."""
    rng = np.random.default_rng(seed)
    grid = GridSpec(x0=x0, y0=0.0, dx=1.0, nx=nx, ny=ny)
    mean = np.stack([np.full((ny, nx), 1.0), np.linspace(-0.5, 0.5, nx)[None].repeat(ny, 0)], -1)
    a = np.zeros((n, ny, nx, 2))
    for t in range(1, n):
        a[t] = rho * a[t - 1] + 0.3 * rng.standard_normal((ny, nx, 2))
    v = mean + a
    return make_fields(grid=grid, time=np.arange(n) / fps, fps=fps, space_units="m", u=v[..., 0], v=v[..., 1],
                       mass=np.ones((n, ny, nx)))


def test_regression_recovers_the_relaxation_towards_the_scene_mean():
    ds = relaxing_scene()
    p = make_baseline("regression")
    assert isinstance(p, Regression) and isinstance(p, Predictor)
    p.fit([ds.isel(time=slice(0, 300))], [])
    for lag in (1, 3):  # weights on (v(t0), v(t0-1), v(t0-4), the recent mean, the scene mean)
        w = p.weights[lag]
        assert w[0] == pytest.approx(0.9 ** lag, abs=0.05) and w[4] == pytest.approx(1 - 0.9 ** lag, abs=0.1)
        assert abs(w[1]) < 0.06 and abs(w[2]) < 0.06
    mean_field = MeanField()
    mean_field.fit([ds.isel(time=slice(0, 300))], [])
    starts, lags = np.arange(310, 380, 5), np.arange(1, 21)
    truth = np.stack([M.velocity_of(ds, s + lags) for s in starts])  # [S, L, ny, nx, 2]
    best = np.stack([[p.mean + 0.9 ** k * (M.velocity_of(ds, slice(s, s + 1))[0] - p.mean) for k in lags]
                     for s in starts])  # the AR(1)'s own forecast around the training mean

    def err(pred):
        return float(((pred - truth) ** 2).mean())

    ours = err(p.predict_starts(ds, starts, np.tile(lags / 10.0, (len(starts), 1)))[:, 0])
    assert ours < 1.05 * err(best)
    assert ours < 0.9 * err(mean_field.predict_starts(ds, starts, np.tile(lags / 10.0, (len(starts), 1)))[:, 0])
    assert ours < 0.8 * err(Persistence().predict_starts(ds, starts, np.tile(lags / 10.0, (len(starts), 1)))[:, 0])


def test_lag_zero_is_the_start_frame_and_times_between_frames_interpolate():
    ds = relaxing_scene(n=200)
    p = Regression()
    p.fit([ds.isel(time=slice(0, 150))], [])
    one, two = p.predict(ds, 160, np.array([0.1, 0.2]))[0]
    half = p.predict(ds, 160, np.array([0.05]))[0, 0]
    start = M.velocity_of(ds, slice(160, 161))[0]
    np.testing.assert_allclose(half, 0.5 * (start + one), rtol=1e-5, atol=1e-6)
    far = p.predict(ds, 160, np.array([30.0, 40.0]))[0]  # beyond the fitted lags: the last lag's weights hold
    np.testing.assert_allclose(far[0], far[1], rtol=1e-6)
    assert not np.allclose(one, two)


def test_on_another_grid_or_after_several_runs_it_forecasts_without_the_scene_mean():
    train = relaxing_scene(n=300)
    p = Regression()
    p.fit([train], [])
    other = relaxing_scene(n=60, seed=3, x0=5.0)  # another place: the training scene's mean is not its own
    pred = p.predict(other, 40, np.array([0.5]))[0, 0]
    x = M.velocity_of(other, slice(0, 41))
    w = p.plain[5]  # (v(t0), v(t0-1), v(t0-4), the mean of the last 10)
    np.testing.assert_allclose(pred, w[0] * x[40] + w[1] * x[39] + w[2] * x[36] + w[3] * x[31:41].mean(0),
                               rtol=1e-4, atol=1e-5)
    two = Regression()
    two.fit([train, relaxing_scene(n=200, seed=5)], [])
    assert two.weights is None and two.mean is None and two.plain.shape[1] == 4


def test_its_fit_survives_the_cache_round_trip():
    ds = relaxing_scene(n=200)
    p = Regression()
    p.fit([ds.isel(time=slice(0, 150))], [])
    q = Regression()
    q.load_fit_state(p.fit_state())
    times = np.array([0.1, 0.35, 1.0])
    np.testing.assert_array_equal(p.predict(ds, 170, times), q.predict(ds, 170, times))
    assert q.n_params == p.n_params > 0


def test_fields_at_another_frame_rate_are_refused():
    """Its lags and frames back are the training fields' frames: at 16 fps they would mean other times."""
    from crowdflow.errors import BadInput

    p = Regression()
    p.fit([relaxing_scene(n=200, fps=25.0)], [])
    with pytest.raises(BadInput, match="fitted on fields at 25 fps and would score fields at 16 fps"):
        p.predict(relaxing_scene(n=60, fps=16.0), 40, np.array([0.5]))
