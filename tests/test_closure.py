"""The closure network of `crowdflow.learn.closure`: untrained it is the people's field; fitted it learns a
misfit no linear form carries; it applies alike batched and one start at a time, on a larger grid than it
was fitted on, round-trips through model.pt, and a damaged one is one line; training keeps it or the linear
correction by held-out validation starts."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from crowdflow.learn.closure import (LAG_HEADS, PER_LAG, Closure, ClosureConfig, ClosureNet, features, fit_closure,
                                     mirror_axes, mirrored, network, output_map_from_dict)
from crowdflow.learn.correction import FitData, forecast_error, select_and_fit

TIMES = (0.1, 0.2, 0.3)


FORMS = [(LAG_HEADS, True), (LAG_HEADS, False), (PER_LAG, False)]  # (form, lag embedding) a release fits or loads
FORM_IDS = ["lag-heads-embedded", "lag-heads", "per-lag"]


def _closure(history: int = 10, hidden: int = 8, depth: int = 1, seed: int = 0, zero: bool = True,
             form: str = PER_LAG, embed: bool = False) -> Closure:
    torch.manual_seed(seed)
    net = network(form, history=history, hidden=hidden, depth=depth, lag_embedding=embed)
    if not zero:
        for p in [*net.out.parameters(), *(net.embed.parameters() if embed else ())]:
            torch.nn.init.normal_(p, std=0.1)
    return Closure(lag_s=0.1, times_s=TIMES, history=history, velocity_scale=2.0, mass_ref=1.0, hidden=hidden,
                   depth=depth, form=form, lag_embedding=embed,
                   state={k: v.clone() for k, v in net.state_dict().items()})


def _inputs(rng, s: int = 3, ny: int = 9, nx: int = 7):
    velocity = rng.normal(size=(s, len(TIMES), ny, nx, 2)).astype(np.float32)
    mass = rng.random(size=velocity.shape[:-1]).astype(np.float32)
    first = rng.normal(size=(s, ny, nx, 2)).astype(np.float32)
    frames = rng.normal(size=(s, 10, ny, nx, 2)).astype(np.float32)
    return velocity, mass, first, frames


@pytest.mark.parametrize("form,embed", FORMS, ids=FORM_IDS)
def test_an_untrained_closure_is_the_peoples_field(form, embed):
    velocity, mass, first, frames = _inputs(np.random.default_rng(0))
    out = _closure(form=form, embed=embed).apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
    np.testing.assert_array_equal(out, velocity)


@pytest.mark.parametrize("form,embed", FORMS, ids=FORM_IDS)
def test_a_closure_applies_alike_batched_one_start_at_a_time_and_on_a_larger_grid(form, embed, monkeypatch):
    import crowdflow.learn.closure as closure_module

    rng = np.random.default_rng(1)
    c = _closure(zero=False, form=form, embed=embed)
    velocity, mass, first, frames = _inputs(rng)
    batched = c.apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
    assert np.abs(batched - velocity).max() > 1e-3  # it does something
    for i in range(len(velocity)):  # one start, trials as a leading axis of its own
        one = c.apply(velocity[i:i + 1], first[i:i + 1], frames[i], np.asarray(TIMES), mass=mass[i:i + 1])
        np.testing.assert_allclose(one[0], batched[i], rtol=1e-5, atol=1e-5)
    big = _inputs(rng, s=2, ny=20, nx=15)  # convolutions only: any grid in the same units
    assert c.apply(big[0], big[2], big[3], np.asarray(TIMES), mass=big[1]).shape == big[0].shape
    again = output_map_from_dict(c.to_dict())
    assert isinstance(again, Closure) and again.form == form and again.lag_embedding == embed
    np.testing.assert_array_equal(again.apply(velocity, first, frames, np.asarray(TIMES), mass=mass), batched)
    monkeypatch.setattr(closure_module, "APPLY_FRAMES", 1)  # one start per network call: the same
    np.testing.assert_allclose(c.apply(velocity, first, frames, np.asarray(TIMES), mass=mass), batched,
                               rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("embed", [True, False], ids=["embedded", "plain"])
def test_the_lag_heads_read_each_lag_of_a_start_as_the_whole_network_would(embed):
    """One lag's misfit depends on its own lead channels only: the lags of a start are independent frames."""
    rng = np.random.default_rng(11)
    c = _closure(zero=False, form=LAG_HEADS, embed=embed)
    velocity, mass, first, frames = _inputs(rng)
    both = c.apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
    changed = velocity.copy()
    changed[:, 2] += 1.0  # the people's forecast at the last lag only
    again = c.apply(changed, first, frames, np.asarray(TIMES), mass=mass)
    np.testing.assert_allclose(again[:, :2], both[:, :2], atol=1e-6)
    assert np.abs(again[:, 2] - both[:, 2]).max() > 1e-3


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


@pytest.mark.parametrize("form,embed", FORMS, ids=FORM_IDS)
def test_the_closure_learns_a_misfit_no_linear_form_carries(form, embed, one_torch_thread):
    rng = np.random.default_rng(2)
    train, held = _fit_data(rng, 32), _fit_data(rng, 8)
    net = fit_closure(train, lag_s=0.1, times_s=TIMES, cfg=ClosureConfig(
        form=form, lag_embedding=embed, hidden=16, depth=1, epochs=30, lags_per_start=3, batch=16, lr=5e-3))
    assert net.form == form and net.lag_embedding == embed
    linear = select_and_fit(train, lag_s=0.1, times_s=TIMES)
    net_err, lin_err = forecast_error(net, held), forecast_error(linear, held)
    zero = float((held.target[:, :, 3:-3, 3:-3] ** 2).mean()) / 2.0  # forecast_error of F = P
    assert lin_err > 0.9 * zero  # the linear forms find nothing to carry
    assert net_err < 0.3 * zero  # the network does


@pytest.mark.parametrize("axis", ["x", "y"])
def test_a_mirrored_sample_is_the_sample_of_the_crowds_mirror_image(axis):
    """The fit's reflection of a sample (`mirrored`) is what the features and targets of the reflected crowd are:
    the fields flipped in space and their velocity component across the mirror negated, nothing else."""
    rng = np.random.default_rng(13)
    velocity, mass, first, frames = _inputs(rng)
    target = rng.normal(size=velocity.shape).astype(np.float32)
    space, comp = (-2, 0) if axis == "x" else (-3, 1)  # the [..., ny, nx, 2] layout of the data

    def reflect(a, vector=True):
        a = np.flip(a, axis=space if vector else space + 1).copy()
        if vector:
            a[..., comp] *= -1
        return a

    def inputs(v, m, f, h, y):
        fe = features(v, m, f, h, np.asarray(TIMES), scale=2.0, mass_ref=1.0, horizon_s=TIMES[-1])
        return (torch.from_numpy(fe.base), torch.from_numpy(fe.lead),
                torch.from_numpy(((y - v).transpose(0, 1, 4, 2, 3) / 2.0).astype(np.float32)))

    plain = inputs(velocity, mass, first, frames, target)
    image = inputs(reflect(velocity), reflect(mass, vector=False), reflect(first), reflect(frames), reflect(target))
    which = torch.tensor([True, False, True])
    for t, want, lagged in zip(plain, image, (False, True, True)):
        got = mirrored(t, which, axis, lagged)
        torch.testing.assert_close(got[which], want[which])
        torch.testing.assert_close(got[~which], t[~which])


@pytest.mark.parametrize("axes", [("x",), ("y",), ("x", "y")], ids=["x", "y", "xy"])
def test_a_closure_fitted_on_mirror_images_corrects_a_mirror_image_as_its_mirror_image(axes):
    """With the axes its fit reflected samples across, the closure of a crowd's mirror image is the mirror image of
    its closure (it averages the network over the images); without them, an untrained net's output is not."""
    rng = np.random.default_rng(15)
    velocity, mass, first, frames = _inputs(rng)

    def reflect(a, axis, vector=True):
        space, comp = (-2, 0) if axis == "x" else (-3, 1)
        a = np.flip(a, axis=space if vector else space + 1).copy()
        if vector:
            a[..., comp] *= -1
        return a

    plain = _closure(zero=False)
    mirrored_fit = dataclasses.replace(plain, mirror=axes)
    for c, equivariant in ((mirrored_fit, True), (plain, False)):
        out = c.apply(velocity, first, frames, np.asarray(TIMES), mass=mass)
        for axis in axes:
            image = c.apply(reflect(velocity, axis), reflect(first, axis), reflect(frames, axis), np.asarray(TIMES),
                            mass=reflect(mass, axis, vector=False))
            if equivariant:
                np.testing.assert_allclose(image, reflect(out, axis), rtol=1e-5, atol=1e-5)
            else:
                assert np.abs(image - reflect(out, axis)).max() > 1e-3
    again = output_map_from_dict(mirrored_fit.to_dict())
    assert again.mirror == axes
    np.testing.assert_array_equal(again.apply(velocity, first, frames, np.asarray(TIMES), mass=mass),
                                  mirrored_fit.apply(velocity, first, frames, np.asarray(TIMES), mass=mass))
    old = {k: v for k, v in plain.to_dict().items() if k != "mirror"}  # a closure fitted before: no images
    assert output_map_from_dict(old).mirror == ()
    with pytest.raises(ValueError, match="mirror axes"):
        output_map_from_dict({**plain.to_dict(), "mirror": ["z"]})


def test_the_fit_records_the_axes_it_mirrored_across(one_torch_thread):
    train = _fit_data(np.random.default_rng(16), 24)
    for mirror, axes in (("x", ("x",)), ("", ())):
        net = fit_closure(train, lag_s=0.1, times_s=TIMES, cfg=ClosureConfig(hidden=8, depth=1, epochs=1,
                                                                              mirror=mirror))
        assert net.mirror == axes


@pytest.mark.parametrize("mean,axes", [((0.1, 3.0), ("x",)), ((-2.0, 0.3), ("y",)), ((2.0, 1.5), ()), ((0, 0), ())],
                         ids=["along-y", "along-x", "diagonal", "standing"])
def test_the_fit_mirrors_across_the_mean_flow_only(mean, axes):
    """A reflection that keeps the mean flow is a crowd the closure should also correct; one that turns the flow
    round is not, so AUTO reflects across the axis the mean flow runs along and not where it runs along neither."""
    rng = np.random.default_rng(14)
    target = np.asarray(mean, np.float32) + 0.5 * rng.normal(size=(6, 3, 12, 10, 2)).astype(np.float32)
    data = FitData(velocity=np.zeros_like(target), mass=np.ones(target.shape[:-1], np.float32),
                   first=np.zeros_like(target[:, 0]), first_mass=np.ones((6, 12, 10), np.float32), target=target,
                   observed=np.ones((6, 3), dtype=bool), history=np.zeros((6, 10, 12, 10, 2), np.float32))
    assert mirror_axes("auto", data) == axes
    assert mirror_axes("xy", data) == ("x", "y") and mirror_axes("", data) == ()
    with pytest.raises(ValueError, match="mirror 'z'"):
        mirror_axes("z", data)


def test_the_lag_embedding_lets_each_lag_read_its_own_frame_of_the_history(one_torch_thread):
    """Lag i's misfit is another observed frame h_k(i) for each lag: one network serves every lag, and without the
    embedding a lag can tell its head which frame to read only through its lead channels."""
    rng = np.random.default_rng(12)

    def data(s):
        history = rng.normal(size=(s, 10, 16, 16, 2)).astype(np.float32)
        target = history[:, [2, 7, 4]]  # [S, 3 lags, ny, nx, 2]
        return FitData(velocity=np.zeros_like(target), mass=np.ones(target.shape[:-1], np.float32),
                       first=np.zeros_like(history[:, 0]), first_mass=np.ones((s, 16, 16), np.float32),
                       target=target, observed=np.ones((s, 3), dtype=bool), history=history)
    train, held = data(32), data(8)
    cfg = ClosureConfig(hidden=16, depth=1, epochs=20, lags_per_start=3, lags_per_sample=3, batch=12, lr=5e-3,
                        window_ratio=0.0)
    err = {embed: forecast_error(fit_closure(train, lag_s=0.1, times_s=TIMES,
                                             cfg=dataclasses.replace(cfg, lag_embedding=embed)), held)
           for embed in (True, False)}
    zero = forecast_error(_closure(), held)
    assert err[True] < 0.5 * err[False] and err[True] < 0.25 * zero, (err, zero)


def test_a_lag_heads_closure_fitted_before_the_lag_embedding_loads_without_it():
    d = _closure(zero=False, form=LAG_HEADS).to_dict()
    d.pop("lag_embedding")  # the previous release's model.pt
    old = output_map_from_dict(d)
    assert old.form == LAG_HEADS and not old.lag_embedding and old.net.embed is None
    velocity, mass, first, frames = _inputs(np.random.default_rng(13))
    np.testing.assert_array_equal(old.apply(velocity, first, frames, np.asarray(TIMES), mass=mass),
                                  _closure(zero=False, form=LAG_HEADS).apply(velocity, first, frames,
                                                                            np.asarray(TIMES), mass=mass))


def _short_closure(zero: bool = True) -> Closure:
    """A closure to TIMES[1] (the shorter band of `ClosureBands`)."""
    return dataclasses.replace(_closure(zero=zero, form=LAG_HEADS, embed=True, seed=5), times_s=TIMES[:2])


def test_closure_bands_forecast_each_lag_by_the_part_of_its_band():
    from crowdflow.learn.closure import ClosureBands

    short, long = _short_closure(zero=False), _closure(zero=False, form=LAG_HEADS, embed=True)
    bands = ClosureBands(parts=(short, long))
    assert (bands.lag_s, bands.history, bands.times_s, bands.horizon_s) == (0.1, 10, TIMES, TIMES[-1])
    velocity, mass, first, frames = _inputs(np.random.default_rng(14))
    times = np.asarray(TIMES)
    out = bands.apply(velocity, first, frames, times, mass=mass)
    np.testing.assert_array_equal(out[:, :2], short.apply(velocity[:, :2], first, frames, times[:2], mass=mass[:, :2]))
    np.testing.assert_array_equal(out[:, 2:], long.apply(velocity[:, 2:], first, frames, times[2:], mass=mass[:, 2:]))
    assert np.abs(out[:, :2] - long.apply(velocity, first, frames, times, mass=mass)[:, :2]).max() > 1e-3
    assert list(bands.part_of([0.05, 0.1, 0.2, 0.2000001, 0.3, 9.0])) == [0, 0, 0, 1, 1, 1]  # beyond: the last part
    again = output_map_from_dict(bands.to_dict())
    assert isinstance(again, ClosureBands) and [c.horizon_s for c in again.parts] == [TIMES[1], TIMES[2]]
    np.testing.assert_array_equal(again.apply(velocity, first, frames, times, mass=mass), out)
    untrained = ClosureBands(parts=(_short_closure(), _closure(form=LAG_HEADS, embed=True)))
    np.testing.assert_array_equal(untrained.apply(velocity, first, frames, times, mass=mass), velocity)


def test_the_fit_gives_a_closure_per_band_shorter_than_the_horizon(one_torch_thread):
    from crowdflow.learn.closure import ClosureBands, fit_closure_bands

    train = _fit_data(np.random.default_rng(15), 16)
    cfg = ClosureConfig(hidden=8, depth=1, epochs=2, lags_per_start=3, batch=16, window_ratio=0.0)
    notes = []
    bands = fit_closure_bands(train, lag_s=0.1, times_s=TIMES, cfg=dataclasses.replace(cfg, bands_s=(0.2, 0.25)),
                              log=notes.append)
    assert isinstance(bands, ClosureBands) and [c.times_s for c in bands.parts] == [TIMES[:2], TIMES]
    assert notes[0].startswith("closure to 0.2 s epoch 1/2") and notes[-1].startswith("closure to 0.3 s epoch 2/2")
    for one_band in ((), (0.3,), (5.0,)):  # none shorter than the horizon: the one closure
        c = fit_closure_bands(train, lag_s=0.1, times_s=TIMES, cfg=dataclasses.replace(cfg, bands_s=one_band))
        assert isinstance(c, Closure) and c.times_s == TIMES


def test_a_fit_within_a_time_budget_runs_the_epochs_that_fit_it_and_says_so(one_torch_thread):
    from crowdflow.learn.closure import epochs_within, fit_closure_bands

    assert [epochs_within(s, 10.0, 24) for s in (0.0, 25.0, 240.0, 1e6)] == [1, 2, 24, 24]
    train = _fit_data(np.random.default_rng(16), 16)
    cfg = ClosureConfig(hidden=8, depth=1, epochs=5, lags_per_start=3, batch=16, window_ratio=0.0, bands_s=(0.2,))
    notes = []
    bands = fit_closure_bands(train, lag_s=0.1, times_s=TIMES, cfg=cfg, log=notes.append, seconds=0.0)
    assert [n.split(":")[0] for n in notes] == ["closure to 0.2 s epoch 1/5", "closure to 0.2 s",
                                                "closure to 0.3 s epoch 1/5", "closure to 0.3 s"]
    assert "1 of 5 epochs fit its 0 s of the time budget" in notes[1] and len(bands.parts) == 2
    unbounded = fit_closure(train, lag_s=0.1, times_s=TIMES, cfg=cfg)  # no budget: every epoch, as before
    again = fit_closure(train, lag_s=0.1, times_s=TIMES, cfg=cfg, seconds=1e6)
    for k, v in unbounded.state.items():
        torch.testing.assert_close(again.state[k], v)


def test_a_damaged_closure_in_model_pt_is_one_line(tmp_path):
    from crowdflow.errors import BadInput
    from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
    from tests.test_eval_models import crowd_fields
    from tests.test_predict_starts import _checkpoint

    grid = crowd_fields(tmp_path / "f.nc", n=12)
    _checkpoint(tmp_path / "model.pt", grid, "fluid")
    ck = load_checkpoint(tmp_path / "model.pt")
    bands_backwards = {"design": "bands", "parts": [_closure().to_dict(), _short_closure().to_dict()]}
    for damage in ({"hidden": 12}, {"design": "bands"}, bands_backwards, {"form": "per-frame"}):
        # weights of an 8-channel network; bands without parts, or out of order; a form none knows
        ck.correction = {**_closure().to_dict(), **damage}
        save_checkpoint(ck, tmp_path / "model.pt")
        with pytest.raises(BadInput, match="missing or damaged field") as err:
            load_checkpoint(tmp_path / "model.pt")
        assert "\n" not in str(err.value)
    assert "unknown closure form 'per-frame'" in str(err.value)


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
    work: list[tuple] = []
    opts = TrainOptions(epochs=1, radius=0.2, clips_per_epoch=2, correction_horizon_s=0.3,
                        closure=ClosureConfig(hidden=8, depth=1, epochs=2, lags_per_start=2, min_starts=4, min_cells=0))
    ck = train(load_variant("fluid"), [tr], [va], opts=opts, on_note=notes.append,
               on_work=lambda *w: work.append(w))
    c = ck.innovation
    assert c is not None and "held-out validation starts" in c.selection
    assert f" {40 - 10 - 3 + 1} windows of the training fields" in c.selection  # 10 frames before a start, 3 after
    # the progress bar's phases, each to its end: rollouts of the validation and training starts, the two epochs
    ends = {what: (done, total, unit) for what, done, total, unit in work}
    assert list(ends) == ["output map: validation rollouts", "closure: training rollouts", "closure epoch 1/2",
                          "closure epoch 2/2"]
    assert all(done == total > 0 for done, total, _ in ends.values())
    assert [u for _, _, u in ends.values()] == ["starts", "starts", "samples", "samples"]
    assert any(n.startswith("closure epoch 2/2") for n in notes) and notes[-1].startswith("output map: kept ")
    assert output_map_from_dict(c.to_dict()).selection == c.selection
    banded = dataclasses.replace(opts, closure=dataclasses.replace(opts.closure, bands_s=(0.2,)))
    work.clear()
    c = train(load_variant("fluid"), [tr], [va], opts=banded, on_work=lambda *w: work.append(w)).innovation
    epochs = list(dict.fromkeys(w[0] for w in work if "epoch" in w[0]))  # each band's two epochs, the shorter first
    assert epochs == ["closure to 0.2 s epoch 1/2", "closure to 0.2 s epoch 2/2", "closure to 0.3 s epoch 1/2",
                      "closure to 0.3 s epoch 2/2"]
    assert "held-out validation starts" in c.selection
    assert output_map_from_dict(c.to_dict()).selection == c.selection  # the bands or the linear form, as kept
    hurried = dataclasses.replace(opts, time_budget_s=1e-3)  # no time for even the closure's fewest rollouts
    notes.clear()
    c = train(load_variant("fluid"), [tr], [va], opts=hurried, on_note=notes.append).innovation
    assert notes[0] == "time budget: 0.0005 s of 0.001 s for the people, the rest for the output map"
    assert any("the time budget leaves no time for 4 rollouts" in n for n in notes) and "held-out" not in c.selection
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


def test_an_epoch_samples_each_starts_observed_lags_once_in_whole_samples_and_windows_in_ratio():
    from crowdflow.learn.closure import ROLLOUT, WINDOW, _epoch_samples

    observed = np.ones((5, 12), dtype=bool)
    observed[1, 3:] = False  # three observed lags: all of them, topped up to a whole sample with its own
    observed[2] = False  # nothing observed: no sample
    s = _epoch_samples(np.random.default_rng(0), observed, per_start=8, per_sample=4, ratio=2.0, n_windows=7)
    roll, win = s.source == ROLLOUT, s.source == WINDOW
    assert s.lags.shape[1] == 4 and roll.sum() == 2 + 1 + 2 + 2 and win.sum() == 2 * roll.sum()
    for b in (0, 3, 4):
        lags = s.lags[roll & (s.index == b)].ravel()
        assert len(lags) == 8 and len(set(lags)) == 8  # per_start distinct lags
    assert set(s.lags[roll & (s.index == 1)].ravel()) == {0, 1, 2} and 2 not in s.index[roll]
    assert all(len(set(row)) == 4 for row in s.lags[win]) and s.index[win].max() < 7
    one = _epoch_samples(np.random.default_rng(0), observed, per_start=8, per_sample=1, ratio=0.0, n_windows=7)
    assert len(one) == 8 * 3 + 3 and not (one.source == WINDOW).any()  # the per-lag form: a sample per lag


def _drifting_fields(rng, n: int, ny: int = 16, nx: int = 16):
    """Velocity fields of a random pattern that moves one cell along y per frame (dt 0.1 s), as a Dataset."""
    from crowdflow.io.fields import GridSpec, make_fields

    z = rng.normal(size=(n + ny, nx, 2)).astype(np.float32)
    frames = np.stack([z[n - t:n - t + ny] for t in range(n)])  # frame t is z shifted by t cells
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=nx, ny=ny)
    return make_fields(grid=grid, time=np.arange(n) * 0.1, fps=10.0, space_units="m", u=frames[..., 0],
                       v=frames[..., 1], mass=np.ones(frames.shape[:-1], np.float32))


def _persistence_starts(ds, starts) -> FitData:
    """Rollouts whose people's forecast is the last observed frame at every lag, from `starts` of ds."""
    from crowdflow.learn.predict import observed_history
    from crowdflow.learn.sampling import grid_velocities

    history = observed_history(ds, np.asarray(starts), 10).astype(np.float32)
    frames = np.asarray(starts)[:, None] + 1 + np.arange(len(TIMES))[None]
    target = grid_velocities(ds, frames.ravel()).reshape(len(starts), len(TIMES), *history.shape[2:]).astype(np.float32)
    velocity = np.repeat(history[:, :1], len(TIMES), axis=1)
    return FitData(velocity=velocity, mass=np.ones(target.shape[:-1], np.float32), first=history[:, 0],
                   first_mass=np.ones(history[:, 0].shape[:-1], np.float32), target=target,
                   observed=np.ones(target.shape[:2], dtype=bool), history=history)


def test_a_window_is_the_features_of_a_persistence_rollout_from_its_start():
    from crowdflow.learn.closure import LEAD_CHANNELS, features, observation_windows

    ds = _drifting_fields(np.random.default_rng(5), 30)
    windows = observation_windows([ds], history=10, steps=3, scale=2.0, shape=(16, 16), frame_dt=0.1)
    assert len(windows) == 30 - 10 - 3 + 1 and windows.starts[0, 1] == 9
    assert observation_windows([ds], history=10, steps=3, scale=2.0, shape=(16, 15), frame_dt=0.1) is None
    assert observation_windows([ds], history=10, steps=3, scale=2.0, shape=(16, 16), frame_dt=0.2) is None
    w = np.array([0, 5, 17])
    t = np.array([[2, 0], [0, 1], [1, 2]])  # two lags of each window
    base, lead, y, seen = windows.batch(w, t, history=10, tau=np.asarray(TIMES) / TIMES[-1])
    data = _persistence_starts(ds, windows.starts[w, 1])
    data = dataclasses.replace(data, mass=np.zeros_like(data.mass), first=data.history[:, 0])  # r = 0, no mass
    want_base, want_lead = features(data.velocity, data.mass, data.first, data.history, np.asarray(TIMES), scale=2.0,
                                    mass_ref=1.0, horizon_s=TIMES[-1]).starts(np.arange(3), t)
    assert lead.shape == (3, 2, LEAD_CHANNELS, 16, 16) and base.shape == (3, 2 * 10 + 2, 16, 16)
    np.testing.assert_allclose(base.numpy(), want_base.numpy(), atol=1e-6)
    source = LEAD_CHANNELS - 1  # the last channel: 0 for a window, 1 for the people's forecast
    assert np.all(want_lead[:, :, source].numpy() == 1) and np.all(lead[:, :, source].numpy() == 0)
    np.testing.assert_allclose(lead[:, :, :source].numpy(), want_lead[:, :, :source].numpy(), atol=1e-6)
    rows = np.arange(3)[:, None]
    want = (data.target[rows, t] - data.velocity[rows, t]).transpose(0, 1, 4, 2, 3) / 2.0
    np.testing.assert_allclose(y.numpy(), want, atol=1e-6)
    assert seen.shape == (3, 2) and seen.all()


def test_windows_of_the_training_fields_teach_the_closure_what_few_rollouts_cannot(one_torch_thread):
    from crowdflow.learn.closure import observation_windows

    rng = np.random.default_rng(6)
    train_ds, held_ds = _drifting_fields(rng, 200), _drifting_fields(rng, 60)
    few, held = _persistence_starts(train_ds, [20, 120]), _persistence_starts(held_ds, np.arange(10, 50, 4))
    cfg = ClosureConfig(hidden=16, depth=1, epochs=12, lags_per_start=3, batch=16, lr=5e-3, window_ratio=40.0)

    def windows_of(scale):
        return observation_windows([train_ds], history=10, steps=3, scale=scale, shape=(16, 16), frame_dt=0.1)

    alone = fit_closure(few, lag_s=0.1, times_s=TIMES, cfg=cfg)
    with_windows = fit_closure(few, lag_s=0.1, times_s=TIMES, cfg=cfg, windows_of=windows_of)
    assert alone.n_windows == 0 and with_windows.n_windows == 200 - 10 - 3 + 1
    zero = forecast_error(_closure(), held)  # persistence: an untrained closure is the people's field
    assert forecast_error(with_windows, held) < 0.5 * zero
    assert forecast_error(with_windows, held) < 0.5 * forecast_error(alone, held)
    again = output_map_from_dict(with_windows.to_dict())
    assert again.lead == with_windows.lead and again.n_windows == with_windows.n_windows


def test_a_closure_fitted_before_windows_still_loads_and_applies():
    from crowdflow.learn.closure import LEGACY_LEAD_CHANNELS

    torch.manual_seed(0)
    net = ClosureNet(10, 8, 1, LEGACY_LEAD_CHANNELS)  # no source channel
    for p in net.out.parameters():
        torch.nn.init.normal_(p, std=0.1)
    d = {k: v for k, v in _closure().to_dict().items()
         if k not in ("lead", "n_windows", "form", "head_depth", "lag_embedding")}  # an older model.pt's
    d["state"] = {k: v.clone() for k, v in net.state_dict().items()}
    old = output_map_from_dict(d)
    assert old.lead == LEGACY_LEAD_CHANNELS and old.form == PER_LAG
    velocity, mass, first, frames = _inputs(np.random.default_rng(7))
    assert np.abs(old.apply(velocity, first, frames, np.asarray(TIMES), mass=mass) - velocity).max() > 1e-3


def test_windows_of_a_long_video_are_evenly_spread_blocks_within_the_memory_budget():
    from crowdflow.learn.closure import observation_windows, window_spans

    assert window_spans(100, need=13, budget=200) == [slice(0, 100)]
    spans = window_spans(10_000, need=13, budget=1_000)
    assert sum(s.stop - s.start for s in spans) <= 1_000 and len(spans) > 1
    assert spans[0].start == 0 and spans[-1].stop == 10_000  # from the first frame to the last
    assert all(s.stop - s.start >= 4 * 13 for s in spans)
    ds = _drifting_fields(np.random.default_rng(8), 400)
    cut = observation_windows([ds], history=10, steps=3, scale=1.0, shape=(16, 16), frame_dt=0.1,
                              max_values=200 * 2 * 16 * 16)
    assert sum(len(f) for f in cut.frames) <= 200 and len(cut.frames) > 1
    every = observation_windows([ds], history=10, steps=3, scale=1.0, shape=(16, 16), frame_dt=0.1)
    assert len(cut) < len(every)
    last = window_spans(400, need=13, budget=200)[-1]  # the last block: a window there is that window of the file
    w = len(cut) - 1
    f, t0 = cut.starts[w]
    assert f == len(cut.frames) - 1
    same = int(np.flatnonzero(every.starts[:, 1] == t0 + last.start)[0])
    tau = np.asarray(TIMES) / TIMES[-1]
    for a, b in zip(cut.batch(np.array([w]), np.array([[2, 0]]), history=10, tau=tau),
                    every.batch(np.array([same]), np.array([[2, 0]]), history=10, tau=tau)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_the_closure_learns_nothing_from_the_cells_a_tilted_camera_never_sees(one_torch_thread):
    """Its loss is the misfit over the interior cells each start's camera sees: what the frames say beyond the
    footprint (zeros, or anything) leaves the fitted network as it is, and a start seen whole fits as before."""
    rng = np.random.default_rng(5)
    data = _fit_data(rng, 8)
    seen = np.ones(data.target.shape[:1] + data.target.shape[2:4], bool)
    seen[:, :, 15:] = False
    cfg = ClosureConfig(form=LAG_HEADS, hidden=8, depth=1, epochs=2, lags_per_start=3, batch=8, lr=5e-3, mirror="x")
    other = data.target.copy()
    other[:, :, :, 15:] = 40.0 * rng.normal(size=other[:, :, :, 15:].shape)  # anything where nothing is seen

    def fitted(d: FitData) -> dict:
        return fit_closure(d, lag_s=0.1, times_s=TIMES, cfg=cfg).state

    a = fitted(dataclasses.replace(data, seen=seen))
    b = fitted(dataclasses.replace(data, seen=seen, target=other))
    blind = fitted(dataclasses.replace(data, target=other))
    for name in a:
        torch.testing.assert_close(a[name], b[name])
    assert any(not torch.allclose(a[n], blind[n]) for n in a)
    whole, before = fitted(dataclasses.replace(data, seen=np.ones_like(seen))), fitted(data)
    for name in whole:
        torch.testing.assert_close(whole[name], before[name])


@pytest.mark.parametrize("flip", [False, True], ids=["as-seen", "mirrored"])
def test_a_window_beyond_a_tilted_cameras_footprint_is_no_misfit(flip):
    """The windows of the training fields have the same unseen cells as its rollouts: what the frames after a
    window's start say there (targets only) leaves its loss as it is, its mirror image too."""
    from crowdflow.learn.closure import LEAD_CHANNELS, WINDOW, Features, Samples, Seen, Windows, _sample_loss, network
    from crowdflow.learn.correction import interior_mask

    ny, nx, k = 16, 20, 10
    rng = np.random.default_rng(0)
    seen = np.ones((ny, nx), bool)
    seen[:, 15:] = False
    frames = rng.normal(size=(20, 2, ny, nx)).astype(np.float32)
    other = frames.copy()
    other[11:14, :, :, 15:] = 40.0  # the frames after the start, beyond the footprint
    torch.manual_seed(0)
    net = network(LAG_HEADS, history=k, hidden=8, depth=1)
    part = Samples(np.array([WINDOW, WINDOW]), np.array([0, 0]), np.array([[0, 1, 2], [0, 1, 2]]))
    none = Features(base=np.zeros((1, 2 * k + 2, ny, nx), np.float32),
                    lead=np.zeros((1, 3, LEAD_CHANNELS, ny, nx), np.float32))
    inner = interior_mask(ny, nx)

    def loss(f: np.ndarray, cells: tuple) -> float:
        windows = Windows(frames=(f,), observed=(np.ones(20, bool),), starts=np.array([[0, 10]]), seen=cells)
        with torch.no_grad():
            return float(_sample_loss(net, part, none, np.zeros((1, 3, 2, ny, nx), np.float32), np.ones((1, 3), bool),
                                      windows, history=k, tau=np.array([1 / 3, 2 / 3, 1], np.float32),
                                      mask=torch.from_numpy(inner).float(), lag_weights=torch.ones(3),
                                      flips={"x": torch.tensor([False, flip])},
                                      seen=Seen(rollouts=np.ones((1, ny, nx), bool), interior=inner) if cells
                                      else None))

    assert loss(frames, (seen,)) == loss(other, (seen,))
    assert loss(frames, ()) != loss(other, ())
