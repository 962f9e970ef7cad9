"""What the observed frames say about the forecast's error: the observation gain and the innovation
regression (least squares that recover known maps, a moving field kept moving), the older per-lag factor,
their use in predict and eval (batched and one start at a time alike), the checkpoint round trip, and
the fit after training."""

from __future__ import annotations

import dataclasses
import warnings

import numpy as np
import pytest

from crowdflow.io.fields import open_fields
from crowdflow.learn.correction import (INNOVATION, NEIGHBOURHOOD, Correction, FitData, fit_gains, select_and_fit, fit_regression, least_squares_factors,
                                       n_regressors, regressors, shifted, spread_starts)
from tests.test_eval_models import crowd_fields
from tests.test_predict_starts import _checkpoint


def test_least_squares_recovers_known_factors_and_skips_unobserved_lags():
    rng = np.random.default_rng(0)
    r = rng.normal(size=(30, 12, 14, 2))
    a_true = np.array([0.9, 0.6, 0.3, 0.0])
    noise = 0.05 * rng.normal(size=(30, 4, 12, 14, 2))
    error = a_true[None, :, None, None, None] * r[:, None] + noise
    observed = np.ones((30, 4), dtype=bool)
    a = least_squares_factors(error, r, observed)
    np.testing.assert_allclose(a, a_true, atol=0.01)
    error[:, 1] = 1e6  # frames that are not observed do not count
    observed[:, 1] = False
    a = least_squares_factors(error, r, observed)
    assert a[1] == 0.0 and abs(a[0] - 0.9) < 0.01
    assert least_squares_factors(-error[:, :1], r, observed[:, :1])[0] == 0.0  # clipped: no reversed observation


def test_factors_interpolate_in_time_and_hold_beyond_the_fitted_lags():
    c = Correction(lag_s=0.1, times_s=(0.1, 0.2, 0.4), factors=(1.0, 0.5, 0.1))
    np.testing.assert_allclose(c.factors_at(np.array([0.05, 0.1, 0.15, 0.3, 1.0])), [1.0, 1.0, 0.75, 0.3, 0.1])
    assert Correction.from_dict(c.to_dict()) == c and Correction.from_dict(None) is None
    assert list(spread_starts(100, first=9, steps=50, count=5)) == [9, 19, 29, 39, 49]
    assert spread_starts(20, first=9, steps=50, count=5).size == 0


def _with_correction(tmp_path, correction: Correction, *, steps: int):
    """(fields, starts [2], times [2, steps], the uncorrected rows, the predictor with `correction` in its model.pt)
    of a `crowd` model on crowd fields."""
    from crowdflow.evaluate.trained import TrainedModel
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, "crowd")
    ds = open_fields(tmp_path / "f.nc").load()
    starts = np.array([12, 20])
    times = np.tile(np.arange(1, steps + 1) * 0.1, (2, 1))
    plain = TrainedModel(tmp_path / "model.pt").predict_starts(ds, starts, times, seed=3)
    ck = load_checkpoint(tmp_path / "model.pt")
    ck.correction = correction.to_dict()
    save_checkpoint(ck, tmp_path / "model.pt")
    return ds, starts, times, plain, TrainedModel(tmp_path / "model.pt")


def test_a_factor_of_one_at_the_lag_turns_the_first_frame_into_the_observed_one(tmp_path, one_torch_thread):
    """F(dt) = P(dt) + 1 * (v_obs(t0) - P(dt)) = v_obs(t0), in predict and in eval's batched rows alike;
    later frames move by a(tau) times the same innovation."""
    from crowdflow.learn.sampling import grid_velocities

    ds, starts, times, plain, p = _with_correction(
        tmp_path, Correction(lag_s=0.1, times_s=(0.1, 0.4), factors=(1.0, 0.25)), steps=4)
    assert p.checkpoint.innovation.factors == (1.0, 0.25)
    batched = p.predict_starts(ds, starts, times, seed=3)
    one = np.stack([p.predict(ds, int(s), times[i], seed=3 + int(s)) for i, s in enumerate(starts)])
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-4)
    observed = grid_velocities(ds, starts)
    np.testing.assert_allclose(batched[:, 0, 0], observed, atol=1e-4)
    innovation = observed - plain[:, 0, 0]
    a = np.array([1.0, 0.75, 0.5, 0.25])
    np.testing.assert_allclose(batched[:, 0] - plain[:, 0], a[None, :, None, None, None] * innovation[:, None],
                               atol=1e-4)


def test_a_damaged_correction_is_one_line(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint

    grid = crowd_fields(tmp_path / "f.nc", n=12)
    _checkpoint(tmp_path / "model.pt", grid, "fluid")
    ck = load_checkpoint(tmp_path / "model.pt")
    ck.correction = {"lag_s": 0.1, "factors": [1.0]}  # no times
    save_checkpoint(ck, tmp_path / "model.pt")
    with pytest.raises(BadInput, match="missing or damaged field"):
        load_checkpoint(tmp_path / "model.pt")


def test_training_fits_the_factors_on_the_validation_frames(tmp_path, one_torch_thread):
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import TrainOptions, train
    from crowdflow.learn.variants import load_variant

    crowd_fields(tmp_path / "f.nc", n=60)
    ds = open_fields(tmp_path / "f.nc").load()
    tr, va = series_from_fields(ds.isel(time=slice(0, 30))), series_from_fields(ds.isel(time=slice(30, 60)))
    opts = TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2, correction_horizon_s=0.5)
    ck = train(load_variant("fluid"), [tr], [va], opts=opts)
    c = ck.innovation
    assert c is not None and c.lag_s == pytest.approx(tr.frame_dt) and c.n_starts > 0
    np.testing.assert_allclose(c.times_s, tr.frame_dt * np.arange(1, len(c.times_s) + 1))
    assert c.times_s[-1] == pytest.approx(0.5)
    assert c.selection.startswith("kept ") and c.weights.shape[:2] == (len(c.times_s), 2)
    assert np.isfinite(c.weights).all() and Correction.from_dict(c.to_dict()) == c
    none = train(load_variant("fluid"), [tr], [va], opts=TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2))
    assert none.innovation is None


def test_the_regression_recovers_known_weights_and_skips_unobserved_lags():
    rng = np.random.default_rng(1)
    r = rng.normal(size=(20, 12, 14, 2))
    frames = rng.normal(size=(20, 10, 12, 14, 2))
    x = regressors(r, frames, design=NEIGHBOURHOOD)
    assert x.shape == (20, 12, 14, 2, n_regressors(NEIGHBOURHOOD, 10)) == (20, 12, 14, 2, 58)
    w_true = rng.normal(size=(3, 2, 58)) * 0.3
    error = np.einsum("syxcj,tcj->styxc", x, w_true) + 0.01 * rng.normal(size=(20, 3, 12, 14, 2))
    observed = np.ones((20, 3), dtype=bool)
    np.testing.assert_allclose(fit_regression(error, x, observed, ridge=1e-9), w_true, atol=0.01)
    error[:5, 1] = 1e6  # frames that are not observed do not count
    observed[:5, 1] = False
    np.testing.assert_allclose(fit_regression(error, x, observed, ridge=1e-9)[1], w_true[1], atol=0.01)


def test_a_field_that_moves_keeps_moving():
    """Where the truth is the start's misfit moved by one cell per lag, the regression puts its weight on
    the innovation's shifted copies: the forecast moves the pattern the people's field left behind."""
    rng = np.random.default_rng(2)
    r = rng.normal(size=(30, 16, 12, 2))
    frames = np.zeros((30, 10, 16, 12, 2))
    error = np.stack([shifted(r, 1, 0), shifted(r, 2, 0)], axis=1)  # lag 1: one cell down in y, lag 2: two
    x = regressors(r, frames, design=NEIGHBOURHOOD)
    w = fit_regression(error, x, np.ones((30, 2), dtype=bool))
    offsets = [(dy, dx) for dy in range(-2, 3) for dx in range(-2, 3)]
    assert np.argmax(w[0, 0, :25]) == offsets.index((1, 0)) and w[0, 0, offsets.index((1, 0))] > 0.95
    assert np.argmax(w[1, 1, :25]) == offsets.index((2, 0)) and w[1, 1, offsets.index((2, 0))] > 0.95


def test_the_gain_recovers_a_known_curve():
    """Observed = g(m) P with g small in nearly empty cells: the fitted gain gives it back at its knots."""
    rng = np.random.default_rng(3)
    mass = rng.uniform(0, 100, size=(10, 4, 12, 14))
    p = rng.normal(size=(10, 4, 12, 14, 2))
    true = Correction(lag_s=0.1, times_s=(), factors=(), design=NEIGHBOURHOOD, history=10, mass_ref=90.0,
                      gains=(0.2, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.0, 1.0, 1.0))
    target = p * true.gain(mass)[..., None]
    mass_ref, gains = fit_gains(p, mass, target, np.ones((10, 4), dtype=bool), ridge=1e-9)
    fitted = dataclasses.replace(true, mass_ref=mass_ref, gains=gains)
    np.testing.assert_allclose(fitted.gain(mass), true.gain(mass), atol=0.01)  # its knots sit at its own m_ref


def test_a_regression_applies_alike_batched_and_one_start_at_a_time(tmp_path, one_torch_thread):
    from crowdflow.learn.predict import observed_history

    w = np.zeros((2, 2, 58))
    w[:, :, 25 + 2] = 0.5  # half of h_3 = v(t0 - 3 dt) - v(t0), every lag, both components
    ds, starts, times, plain, p = _with_correction(
        tmp_path, Correction(lag_s=0.1, times_s=(0.1, 0.3), factors=tuple(w.ravel()), design=NEIGHBOURHOOD,
                             history=10), steps=3)
    batched = p.predict_starts(ds, starts, times, seed=3)
    one = np.stack([p.predict(ds, int(s), times[i], seed=3 + int(s)) for i, s in enumerate(starts)])
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-4)
    h = observed_history(ds, starts, 10)  # [S, 10, ny, nx, 2]
    want = np.broadcast_to(0.5 * (h[:, 3] - h[:, 0])[:, None], batched[:, 0].shape)
    np.testing.assert_allclose(batched[:, 0] - plain[:, 0], want, atol=1e-4)


def test_a_regression_of_the_wrong_shape_is_refused():

    c = Correction(lag_s=0.1, times_s=(0.1, 0.2), factors=tuple(np.zeros(2 * 2 * 58)), design=NEIGHBOURHOOD,
                   history=10)
    assert Correction.from_dict(c.to_dict()) == c
    with pytest.raises(ValueError):
        Correction.from_dict({**c.to_dict(), "factors": [0.0] * 7})


def _fit_data(rng, truth, noise: float, s: int = 16) -> FitData:
    """Rollouts P = 0 from s starts whose observed future is truth(r) + noise, r the start frame's innovation."""
    history = rng.normal(size=(s, 10, 14, 12, 2))
    first = np.zeros((s, 14, 12, 2))
    target = truth(history[:, 0] - first) + noise * rng.normal(size=(s, 3, 14, 12, 2))
    return FitData(velocity=np.zeros_like(target), mass=np.ones(target.shape[:-1]), first=first,
                   first_mass=np.ones(first.shape[:-1]), target=target, observed=np.ones((s, 3), dtype=bool),
                   history=history)


def test_cross_validation_keeps_the_form_the_data_carry():
    """A misfit that moves is the regression's; a misfit that only fades, under heavy noise, the single factor's
    (58 weights a lag would fit the noise)."""
    rng = np.random.default_rng(4)
    moving = _fit_data(rng, lambda r: np.stack([shifted(r, k, 0) for k in (1, 2, 2)], axis=1), noise=0.1)
    c = select_and_fit(moving, lag_s=0.1, times_s=(0.1, 0.2, 0.3))
    assert c.design == NEIGHBOURHOOD and "kept neighbourhood" in c.selection
    fading = _fit_data(rng, lambda r: np.stack([0.8 * r, 0.5 * r, 0.2 * r], axis=1), noise=2.0, s=8)
    c = select_and_fit(fading, lag_s=0.1, times_s=(0.1, 0.2, 0.3))
    assert c.design == INNOVATION
    np.testing.assert_allclose(c.factors, [0.8, 0.5, 0.2], atol=0.2)  # 8 noisy starts


def _relaxing_data(rng, mean: np.ndarray, pull: tuple[float, ...], s: int = 16) -> FitData:
    """Rollouts P from s starts whose observed future is P + b(tau) (mean - P) + a little noise: a crowd that
    falls back into its scene's mean flow, which neither P nor the start's innovation carries."""
    t = len(pull)
    velocity = rng.normal(size=(s, t, 14, 12, 2))
    b = np.asarray(pull)[None, :, None, None, None]
    target = velocity + b * (mean - velocity) + 0.05 * rng.normal(size=velocity.shape)
    history = rng.normal(size=(s, 10, 14, 12, 2))  # a start frame that says nothing of the future
    return FitData(velocity=velocity, mass=np.ones(target.shape[:-1]), first=history[:, 0],  # r = 0 at the start
                   first_mass=np.ones(target.shape[:-1][:1] + target.shape[2:-1]), target=target,
                   observed=np.ones((s, t), dtype=bool), history=history)


def test_the_scene_mean_is_kept_where_the_crowd_falls_back_into_it_and_only_applied_in_its_scene():
    rng = np.random.default_rng(5)
    mean = rng.normal(size=(14, 12, 2))
    data = _relaxing_data(rng, mean, (0.2, 0.5, 0.8))
    c = select_and_fit(data, lag_s=0.1, times_s=(0.1, 0.2, 0.3), scene_mean=mean)
    assert "+ scene mean" in c.selection.split(" (")[0] and c.mean_shape == (14, 12)
    np.testing.assert_allclose(c.mean_factors, [0.2, 0.5, 0.8], atol=0.03)
    assert Correction.from_dict(c.to_dict()) == c
    args = (data.velocity, data.first, data.history[:, :c.history], np.asarray(c.times_s))
    kw = dict(mass=data.mass, first_mass=data.first_mass)
    outside, inside = c.apply(*args, **kw), c.apply(*args, **kw, in_scene=True)
    assert np.abs(inside - data.target).mean() < 0.5 * np.abs(outside - data.target).mean()
    np.testing.assert_allclose(outside, dataclasses.replace(c, mean_factors=()).apply(*args, **kw, in_scene=True))
    with pytest.raises(ValueError, match="scene mean"):  # another grid's forecast
        c.mean_on((10, 12))
    with pytest.raises(ValueError, match="scene mean"):
        Correction.from_dict({**c.to_dict(), "mean_shape": [14, 11]})
    # a crowd that does not fall back into the mean gets no pull towards it, whichever form the folds keep
    c = select_and_fit(_relaxing_data(rng, mean, (0.0, 0.0, 0.0)), lag_s=0.1, times_s=(0.1, 0.2, 0.3),
                       scene_mean=mean)
    assert "scene mean" in c.selection and max(c.mean_factors, default=0.0) < 0.02
    assert "scene mean" not in select_and_fit(data, lag_s=0.1, times_s=(0.1, 0.2, 0.3)).selection


def test_train_tries_the_scene_mean_on_one_video_only_and_predict_uses_it_on_its_grid_only(tmp_path):
    """One fields file cut in time is one scene: its training frames' mean is the scene's. Two files are two
    scenes (the runs of a corridor, say): no mean of theirs is another's, so none is tried."""
    from typer.testing import CliRunner

    from crowdflow.cli.main import app
    from crowdflow.io.fields import write_fields
    from crowdflow.io.grid import GridSpec
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import in_scene
    from tests.test_train import GRID, drifting_blob

    def video(n: int, speed: float):  # 300 frames: validation frames for the 4 s output map from many starts
        ds = drifting_blob(n, speed=speed)
        return ds.assign(u=ds.u.copy(data=np.where(ds.mass.values > 0, speed * (1 + 0.3 * np.sin(ds.time.values / 2))
                                                   [:, None, None], 0.0)))

    write_fields(video(300, 0.5), tmp_path / "a.nc")
    write_fields(video(300, 0.4), tmp_path / "b.nc")
    args = ["--model", "fluid", "--epochs", "1", "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "1",
            "--cache-dir", str(tmp_path / "c")]
    runner = CliRunner()
    for files, tried in (([tmp_path / "a.nc"], True), ([tmp_path / "a.nc", tmp_path / "b.nc"], False)):
        out = tmp_path / f"model{len(files)}.pt"
        res = runner.invoke(app, ["train", *[a for f in files for a in ("--fields", str(f))], *args, "-o", str(out)])
        assert res.exit_code == 0, res.output
        ck = load_checkpoint(out)
        assert ("scene mean" in ck.innovation.selection) is tried, ck.innovation.selection
    ds = open_fields(tmp_path / "a.nc")
    assert in_scene(ck, ds)
    wider = drifting_blob(10, grid=GridSpec(x0=GRID.x0, y0=GRID.y0, dx=GRID.dx, nx=GRID.nx + 2, ny=GRID.ny))
    assert not in_scene(ck, wider)


def test_the_recent_mean_is_each_cells_observed_mean_over_the_window_up_to_the_start():
    from crowdflow.learn.predict import recent_mean, recent_means
    from crowdflow.learn.correction import RECENT_WINDOWS_S

    rng = np.random.default_rng(6)
    ds = _fields(rng.normal(size=(40, 8, 10)), rng.normal(size=(40, 8, 10)), fps=10.0)
    u, v = ds.u.values.copy(), ds.v.values.copy()
    u[5:9, 2, 3] = v[5:9, 2, 3] = np.nan  # a cell not observed for a while
    u[:, 0, 0] = v[:, 0, 0] = np.nan  # one never observed
    ds = ds.assign(u=ds.u.copy(data=u), v=ds.v.copy(data=v))
    got = recent_mean(ds, [3, 20, 39], 2.0)  # 20 frames: the first start has only 4
    for i, s in enumerate([3, 20, 39]):
        window = np.stack([u, v], -1)[max(0, s - 19):s + 1]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # the never observed cell: a mean of nothing
            want = np.nan_to_num(np.nanmean(window.astype(np.float64), axis=0))
        np.testing.assert_allclose(got[i], want, atol=1e-6)
    assert np.all(got[:, 0, 0] == 0.0)
    assert recent_means(ds, [20]).shape == (1, len(RECENT_WINDOWS_S), 8, 10, 2)


def _fields(u, v, fps):
    from crowdflow.io.fields import make_fields
    from crowdflow.io.grid import GridSpec

    t = np.arange(len(u)) / fps
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=u.shape[2], ny=u.shape[1])
    return make_fields(grid=grid, time=t, fps=fps, space_units="m", u=u.astype(np.float32), v=v.astype(np.float32),
                       mass=np.ones_like(u, dtype=np.float32))


def test_a_crowd_that_falls_back_into_its_recent_mean_is_pulled_there_in_any_scene():
    from crowdflow.learn.correction import RECENT_WINDOWS_S

    rng = np.random.default_rng(7)
    recent = rng.normal(size=(16, len(RECENT_WINDOWS_S), 14, 12, 2))  # per start, its own recent mean flow
    data = _relaxing_data(rng, recent[:, -1, None], (0.3, 0.6, 0.7))
    data = dataclasses.replace(data, recent=recent)
    c = select_and_fit(data, lag_s=0.1, times_s=(0.1, 0.2, 0.3))
    assert c.recent_window_s == RECENT_WINDOWS_S[-1] and not c.mean_factors
    assert f"+ last {RECENT_WINDOWS_S[-1]:g} s mean" in c.selection.split(" (")[0]
    np.testing.assert_allclose(c.recent_factors, [0.3, 0.6, 0.7], atol=0.03)
    assert Correction.from_dict(c.to_dict()) == c
    args = (data.velocity, data.first, data.history[:, :c.history], np.asarray(c.times_s))
    pulled = c.apply(*args, mass=data.mass, first_mass=data.first_mass, recent=recent[:, -1])  # in_scene or not
    plain = dataclasses.replace(c, recent_factors=()).apply(*args, mass=data.mass, first_mass=data.first_mass)
    assert np.abs(pulled - data.target).mean() < 0.5 * np.abs(plain - data.target).mean()
    with pytest.raises(ValueError, match="pass recent="):
        c.apply(*args, mass=data.mass, first_mass=data.first_mass)


def test_a_recent_pull_applies_alike_in_predict_and_eval(tmp_path, one_torch_thread):
    from crowdflow.learn.predict import recent_mean

    ds, starts, times, plain, p = _with_correction(
        tmp_path, Correction(lag_s=0.1, times_s=(0.1, 0.3), factors=(0.0, 0.0), recent_window_s=2.0,
                             recent_factors=(0.5, 1.0)), steps=3)
    batched = p.predict_starts(ds, starts, times, seed=3)
    one = np.stack([p.predict(ds, int(s), times[i], seed=3 + int(s)) for i, s in enumerate(starts)])
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-4)
    r = recent_mean(ds, starts, 2.0)[:, None]  # [S, 1, ny, nx, 2]
    c = np.array([0.5, 0.75, 1.0])[None, :, None, None, None]
    np.testing.assert_allclose(batched[:, 0], plain[:, 0] + c * (r - plain[:, 0]), atol=1e-4)


def test_a_forecast_that_stays_where_the_start_frame_was_is_pulled_there():
    """The people's early dynamics can add more error than they carry: a start frame the crowd holds to at first
    (and lets go of later) is a pull of its own, d(tau) towards persistence."""
    rng = np.random.default_rng(8)
    velocity = rng.normal(size=(16, 3, 14, 12, 2))
    history = rng.normal(size=(16, 10, 14, 12, 2))
    d = np.array([0.9, 0.5, 0.2])[None, :, None, None, None]
    target = velocity + d * (history[:, :1] - velocity) + 0.05 * rng.normal(size=velocity.shape)
    data = FitData(velocity=velocity, mass=np.ones(target.shape[:-1]), first=velocity[:, 0],
                   first_mass=np.ones((16, 14, 12)), target=target, observed=np.ones((16, 3), dtype=bool),
                   history=history)
    c = select_and_fit(data, lag_s=0.1, times_s=(0.1, 0.2, 0.3))
    assert "+ start frame" in c.selection.split(" (")[0] and Correction.from_dict(c.to_dict()) == c
    f = c.apply(velocity, data.first, history[:, :c.history], np.asarray(c.times_s), mass=data.mass,
                first_mass=data.first_mass)
    assert np.abs(f - target).mean() < 0.1


def test_the_output_map_leaves_out_the_cells_a_tilted_camera_never_sees():
    """Beyond a tilted camera's footprint the observed frames are zeros while the people walk on: those cells asked
    the map to shrink every forecast. With FitData.seen every form is fitted and scored as on the seen cells alone
    (the same data cut to them), whatever the people do beyond."""
    from crowdflow.learn.correction import CANDIDATES, fit_candidate, forecast_error, pulled_candidates

    rng = np.random.default_rng(8)
    s, t, ny, nx, edge = 16, 3, 14, 20, 12  # columns from `edge` on are never seen
    history = rng.normal(size=(s, 10, ny, nx, 2))
    history[:, :, :, edge:] = 0.0  # what the camera shows there: nothing
    fade = np.array([0.8, 0.5, 0.2])[None, :, None, None, None]
    velocity = 0.3 * rng.normal(size=(s, t, ny, nx, 2))
    target = velocity + fade * history[:, :1] + 0.05 * rng.normal(size=velocity.shape)
    first = np.zeros_like(history[:, 0])
    mass = 1.0 + rng.random(target.shape[:-1])
    velocity[:, :, :, edge:], first[:, :, edge:], mass[..., edge:] = 30.0, 30.0, 5.0  # the people walk on there...
    target[:, :, :, edge:] = 0.0  # ... where the frames say zero
    seen = np.ones((s, ny, nx), bool)
    seen[:, :, edge:] = False
    full = FitData(velocity=velocity, mass=mass, first=first, first_mass=np.ones((s, ny, nx)), target=target,
                   observed=np.ones((s, t), bool), history=history)
    crop = edge + 3  # the cut data's interior is the seen interior (3 boundary cells off each side)
    cut = FitData(velocity=velocity[..., :crop, :], mass=mass[..., :crop], first=first[..., :crop, :],
                  first_mass=full.first_mass[..., :crop], target=target[..., :crop, :], observed=full.observed,
                  history=history[..., :crop, :])
    masked = dataclasses.replace(full, seen=seen)
    times = (0.1, 0.2, 0.3)
    for cand in pulled_candidates(CANDIDATES, scene_mean=False, recent=False):  # each fit: gain, factor, regression
        a, b = (fit_candidate(d, cand, lag_s=0.1, times_s=times).to_dict() for d in (masked, cut))
        for key in ("factors", "gains", "start_factors", "mass_ref"):
            np.testing.assert_allclose(a[key], b[key], rtol=1e-9, atol=1e-12, err_msg=f"{cand.label()}: {key}")
    on_seen, on_cut, blind = (select_and_fit(d, lag_s=0.1, times_s=times) for d in (masked, cut, full))
    assert on_seen.to_dict()["factors"] == pytest.approx(on_cut.to_dict()["factors"], rel=1e-9, abs=1e-12)
    assert forecast_error(on_seen, masked) == pytest.approx(forecast_error(on_cut, cut), rel=1e-9)
    assert forecast_error(on_seen, masked) < 0.5 * forecast_error(blind, masked)  # the map fitted on every cell
    assert masked.subset(np.arange(4)).seen.shape == (4, ny, nx)
    both = FitData.concatenate([masked.subset(np.arange(2)), full.subset(np.arange(2))])
    assert both.seen.shape == (4, ny, nx) and both.seen[2:].all()  # a file seen whole sees every cell


def test_a_selection_says_the_kept_form_and_a_few_runners_up_in_one_short_line():
    """The demo's train log listed every one of the 48 forms tried: one line of ~2,000 characters."""
    rng = np.random.default_rng(5)
    mean = rng.normal(size=(14, 12, 2))
    c = select_and_fit(_relaxing_data(rng, mean, (0.2, 0.5, 0.8)), lag_s=0.1, times_s=(0.1, 0.2, 0.3),
                       scene_mean=mean)
    assert c.selection.startswith("kept ") and len(c.selection) < 400, c.selection
    assert ("the lowest of 16: 4 forms, alone and pulled towards the scene mean, the start frame and their "
            "combinations; next: ") in c.selection
    assert c.selection.split("; next: ")[1].count("; ") == 2  # the next three, not all 15


def test_too_few_starts_to_choose_a_form_say_so():
    """With fewer than 4 validation starts the simplest form is kept: the log said "output map: " and nothing."""
    rng = np.random.default_rng(4)
    c = select_and_fit(_fit_data(rng, lambda r: np.stack([0.8 * r] * 3, axis=1), noise=0.1, s=2), lag_s=0.1,
                       times_s=(0.1, 0.2, 0.3))
    assert c.design == INNOVATION
    assert c.selection == "innovation alone (2 validation starts; 4 are needed to choose a form)"


def _trained_on_a_short_split(tmp_path, *, val_frames: int):
    """`fluid` trained one epoch on 30 frames and validated on the next `val_frames`, to a 4 s horizon: (the
    checkpoint, the notes train logged)."""
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import TrainOptions, train
    from crowdflow.learn.variants import load_variant

    crowd_fields(tmp_path / "f.nc", n=30 + val_frames)
    ds = open_fields(tmp_path / "f.nc").load()
    tr, va = series_from_fields(ds.isel(time=slice(0, 30))), series_from_fields(ds.isel(time=slice(30, None)))
    notes: list[str] = []
    ck = train(load_variant("fluid"), [tr], [va], opts=TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2,
                                                                    correction_horizon_s=4.0), on_note=notes.append)
    return ck, notes


def test_a_validation_split_too_short_for_a_start_says_the_map_is_dropped(tmp_path, one_torch_thread):
    """A 7 s scene's validation split (8 frames) holds no start: the map was dropped and the log said nothing."""
    ck, notes = _trained_on_a_short_split(tmp_path, val_frames=8)
    assert ck.innovation is None
    assert notes[-1] == ("output map: none (the validation split's 8 frames cannot hold one start: its state takes 10 "
                         "frames, its 4 s forecast at least one more)"), notes


def test_an_output_map_fitted_short_of_the_horizon_says_so(tmp_path, one_torch_thread):
    """A validation split of 16 frames holds forecasts to 0.6 s only: the map was fitted there, not to the 4 s
    horizon asked for, and the log said nothing (a forecast beyond holds the last lag's factors)."""
    ck, notes = _trained_on_a_short_split(tmp_path, val_frames=16)
    said = [n for n in notes if "not the 4 s horizon" in n]
    assert ck.innovation is not None and len(said) == 1, notes
    assert said[0].startswith("output map: fitted to ") and "the validation split holds no longer forecast" in said[0]
