"""The start's innovation carried into the forecast: the least-squares factors, their use in predict and
eval (batched and one start at a time alike), the checkpoint round trip, and the fit after training."""

from __future__ import annotations

import numpy as np
import pytest

from crowdflow.io.fields import open_fields
from crowdflow.learn.correction import Correction, least_squares_factors, spread_starts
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


def test_a_factor_of_one_at_the_lag_turns_the_first_frame_into_the_observed_one(tmp_path, one_torch_thread):
    """F(dt) = P(dt) + 1 * (v_obs(t0) - P(dt)) = v_obs(t0), in predict and in eval's batched rows alike;
    later frames move by a(tau) times the same innovation."""
    from crowdflow.evaluate.trained import TrainedModel
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
    from crowdflow.learn.sampling import grid_velocities

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, "crowd")
    ds = open_fields(tmp_path / "f.nc").load()
    starts = np.array([12, 20])
    times = np.tile(np.arange(1, 5) * 0.1, (2, 1))
    plain = TrainedModel(tmp_path / "model.pt").predict_starts(ds, starts, times, seed=3)
    ck = load_checkpoint(tmp_path / "model.pt")
    ck.correction = Correction(lag_s=0.1, times_s=(0.1, 0.4), factors=(1.0, 0.25)).to_dict()
    save_checkpoint(ck, tmp_path / "model.pt")
    p = TrainedModel(tmp_path / "model.pt")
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
    assert all(0.0 <= a <= 1.5 for a in c.factors) and max(c.factors) > 0
    none = train(load_variant("fluid"), [tr], [va], opts=TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2))
    assert none.innovation is None
