"""The closure network of `crowdflow.learn.closure`: untrained it is the people's field; fitted it learns a
misfit no linear form carries; it applies alike batched and one start at a time, on a larger grid than it
was fitted on, round-trips through model.pt, and a damaged one is one line; training keeps it or the linear
correction by held-out validation starts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crowdflow.learn.closure import Closure, ClosureConfig, ClosureNet, fit_closure, output_map_from_dict
from crowdflow.learn.correction import FitData, forecast_error, select_and_fit

TIMES = (0.1, 0.2, 0.3)


def _closure(history: int = 10, hidden: int = 8, depth: int = 1, seed: int = 0, zero: bool = True) -> Closure:
    torch.manual_seed(seed)
    net = ClosureNet(history, hidden, depth)
    if not zero:
        for p in net.out.parameters():
            torch.nn.init.normal_(p, std=0.1)
    return Closure(lag_s=0.1, times_s=TIMES, history=history, velocity_scale=2.0, mass_ref=1.0, hidden=hidden,
                   depth=depth, state={k: v.clone() for k, v in net.state_dict().items()})


def _inputs(rng, s: int = 3, ny: int = 9, nx: int = 7):
    velocity = rng.normal(size=(s, len(TIMES), ny, nx, 2)).astype(np.float32)
    mass = rng.random(size=velocity.shape[:-1]).astype(np.float32)
    first = rng.normal(size=(s, ny, nx, 2)).astype(np.float32)
    frames = rng.normal(size=(s, 10, ny, nx, 2)).astype(np.float32)
    return velocity, mass, first, frames


def test_an_untrained_closure_is_the_peoples_field():
    velocity, mass, first, frames = _inputs(np.random.default_rng(0))
    out = _closure().apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
    np.testing.assert_array_equal(out, velocity)


def test_a_closure_applies_alike_batched_one_start_at_a_time_and_on_a_larger_grid():
    rng = np.random.default_rng(1)
    c = _closure(zero=False)
    velocity, mass, first, frames = _inputs(rng)
    batched = c.apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
    assert np.abs(batched - velocity).max() > 1e-3  # it does something
    for i in range(len(velocity)):  # one start, trials as a leading axis of its own
        one = c.apply(velocity[i:i + 1], first[i:i + 1], frames[i], np.asarray(TIMES), mass=mass[i:i + 1])
        np.testing.assert_allclose(one[0], batched[i], rtol=1e-5, atol=1e-5)
    big = _inputs(rng, s=2, ny=20, nx=15)  # convolutions only: any grid in the same units
    assert c.apply(big[0], big[2], big[3], np.asarray(TIMES), mass=big[1]).shape == big[0].shape
    again = output_map_from_dict(c.to_dict())
    assert isinstance(again, Closure)
    np.testing.assert_array_equal(again.apply(velocity, first, frames, np.asarray(TIMES), mass=mass), batched)


def _fit_data(rng, s: int, ny: int = 24, nx: int = 24) -> FitData:
    """People's forecasts P = 0 whose observed future is an even function of the history's sway:
    target_c(tau) = 2 (|h_3 - h_0| - E|h_3 - h_0|) tau / tau_max, uncorrelated with every linear regressor."""
    history = rng.normal(size=(s, 10, ny, nx, 2)).astype(np.float32)
    tau = np.asarray(TIMES) / TIMES[-1]
    target = 2.0 * (np.abs(history[:, 3] - history[:, 0]) - 2.0 / np.sqrt(np.pi))[:, None] * tau[None, :, None, None, None]
    target = (target + 0.05 * rng.normal(size=target.shape)).astype(np.float32)
    return FitData(velocity=np.zeros_like(target), mass=np.ones(target.shape[:-1], np.float32),
                   first=np.zeros(history[:, 0].shape, np.float32), first_mass=np.ones((s, ny, nx), np.float32),
                   target=target, observed=np.ones((s, len(TIMES)), dtype=bool), history=history)


def test_the_closure_learns_a_misfit_no_linear_form_carries(one_torch_thread):
    rng = np.random.default_rng(2)
    train, held = _fit_data(rng, 32), _fit_data(rng, 8)
    net = fit_closure(train, lag_s=0.1, times_s=TIMES,
                      cfg=ClosureConfig(hidden=16, depth=1, epochs=30, lags_per_start=3, batch=16, lr=5e-3))
    linear = select_and_fit(train, lag_s=0.1, times_s=TIMES)
    net_err, lin_err = forecast_error(net, held), forecast_error(linear, held)
    zero = float((held.target[:, :, 3:-3, 3:-3] ** 2).mean()) / 2.0  # forecast_error of F = P
    assert lin_err > 0.9 * zero  # the linear forms find nothing to carry
    assert net_err < 0.3 * zero  # the network does


def test_a_damaged_closure_in_model_pt_is_one_line(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
    from tests.test_eval_models import crowd_fields
    from tests.test_predict_starts import _checkpoint

    grid = crowd_fields(tmp_path / "f.nc", n=12)
    _checkpoint(tmp_path / "model.pt", grid, "fluid")
    ck = load_checkpoint(tmp_path / "model.pt")
    d = _closure().to_dict()
    d["hidden"] = 12  # weights of an 8-channel network
    ck.correction = d
    save_checkpoint(ck, tmp_path / "model.pt")
    with pytest.raises(BadInput, match="missing or damaged field"):
        load_checkpoint(tmp_path / "model.pt")


def test_predict_and_eval_apply_a_closure_alike(tmp_path, one_torch_thread):
    from tests.test_correction import _with_correction

    ds, starts, times, plain, p = _with_correction(tmp_path, _closure(zero=False), steps=3)
    assert isinstance(p.checkpoint.innovation, Closure)
    batched = p.predict_starts(ds, starts, times, seed=3)
    one = np.stack([p.predict(ds, int(s), times[i], seed=3 + int(s)) for i, s in enumerate(starts)])
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-4)
    assert np.abs(batched - plain).max() > 1e-3


def test_training_keeps_the_closure_or_the_linear_form_by_held_out_starts(tmp_path, one_torch_thread):
    from crowdflow.io.fields import open_fields
    from crowdflow.learn.data import series_from_fields
    from crowdflow.learn.train import TrainOptions, train
    from crowdflow.learn.variants import load_variant
    from tests.test_eval_models import crowd_fields

    crowd_fields(tmp_path / "f.nc", n=70)
    ds = open_fields(tmp_path / "f.nc").load()
    tr, va = series_from_fields(ds.isel(time=slice(0, 40))), series_from_fields(ds.isel(time=slice(40, 70)))
    notes: list[str] = []
    opts = TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2, correction_horizon_s=0.3,
                        closure=ClosureConfig(hidden=8, depth=1, epochs=2, lags_per_start=2, min_starts=4, min_cells=0))
    ck = train(load_variant("fluid"), [tr], [va], opts=opts, on_note=notes.append)
    c = ck.innovation
    assert c is not None and "held-out validation starts" in c.selection
    assert any(n.startswith("closure epoch 2/2") for n in notes) and notes[-1].startswith("output map: kept ")
    assert output_map_from_dict(c.to_dict()).selection == c.selection
    small = dataclasses.replace(opts, closure=dataclasses.replace(opts.closure, min_cells=10 ** 6))
    notes.clear()
    c = train(load_variant("fluid"), [tr], [va], opts=small, on_note=notes.append).innovation
    assert "held-out" not in c.selection and not any("closure epoch" in n for n in notes)  # too small a grid


def test_lags_the_peoples_field_misses_more_weigh_less():
    from crowdflow.learn.closure import lag_weights_of

    target = np.ones((4, 3, 2, 6, 6), np.float32) * np.array([1.0, 2.0, 4.0], np.float32)[None, :, None, None, None]
    observed = np.ones((4, 3), dtype=bool)
    mask = np.ones((6, 6))
    w1 = lag_weights_of(target, observed, mask, 1.0)
    e = np.array([1.0, 4.0, 16.0])
    np.testing.assert_allclose(w1, e.mean() / e, rtol=1e-6)
    np.testing.assert_allclose(lag_weights_of(target, observed, mask, 2.0), w1 ** 2, rtol=1e-6)
    np.testing.assert_array_equal(lag_weights_of(target, observed, mask, 0.0), np.ones(3))
    observed[:, 2] = False  # an unobserved lag: weight 1, the others as if it were not there
    np.testing.assert_allclose(lag_weights_of(target, observed, mask, 1.0), [2.5 / 1.0, 2.5 / 4.0, 1.0], rtol=1e-6)
