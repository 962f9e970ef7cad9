"""Batched evaluation: all start frames in one call give what one start at a time gives; fits are cached."""

from __future__ import annotations

import numpy as np
import pytest

from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import make_baseline
from crowdflow.evaluate.run import evaluate_predictors, predict_starts

from tests.test_baselines import tiny_scene


def _times(ds, starts, steps):
    t = ds.time.values
    idx = np.asarray(starts)[:, None] + 1 + np.arange(steps)[None]
    return t[idx] - t[np.asarray(starts)][:, None]


def _fitted(name, ds):
    if name == "simvp":
        from crowdflow.evaluate.simvp import SimVP, SimVPConfig

        p = SimVP(SimVPConfig(channels=4, hidden=8, epochs=1, max_seconds=20))
    else:
        p = make_baseline(name)
    p.fit([ds.isel(time=slice(0, 50))], [ds.isel(time=slice(50, 60))])
    return p


@pytest.mark.parametrize("name", ["persistence", "damped", "constant-acceleration", "mean-field", "simvp", "fluid"])
def test_predict_starts_equals_predict_per_start(name):
    ds = tiny_scene(90)
    ds["u"] = ds["u"] + 0.05 * np.random.default_rng(0).normal(size=ds["u"].shape)  # nodes differ per frame
    p = _fitted(name, ds)
    starts = np.array([60, 61, 67, 75])
    times = _times(ds, starts, 13)
    times[1] *= 0.9  # one start between frames: damped interpolates its lag, simvp takes the nearest frame
    batched = p.predict_starts(ds, starts, times, trials=2)
    one = np.stack([p.predict(ds, int(s), times[i], trials=2, seed=int(s)) for i, s in enumerate(starts)])  # eval: seed + s
    assert batched.shape == (4, 2, 13, ds.sizes["y"], ds.sizes["x"], 2)
    np.testing.assert_allclose(batched, one, rtol=1e-5, atol=1e-6)


class _PerStart:
    """A predictor without predict_starts: the per-start path."""

    def __init__(self, inner):
        self.inner = inner
        self.name, self.n_params, self.n_input_frames, self.stochastic = (
            inner.name, inner.n_params, inner.n_input_frames, inner.stochastic)

    def predict(self, *a, **kw):
        return self.inner.predict(*a, **kw)


def test_evaluate_predictors_in_batches_equals_one_start_at_a_time(monkeypatch):
    import crowdflow.evaluate.run as R

    ds = tiny_scene(90)
    ds["u"] = ds["u"] + 0.05 * np.random.default_rng(1).normal(size=ds["u"].shape)
    preds = [_fitted(n, ds) for n in ("persistence", "damped", "constant-acceleration", "mean-field")]
    starts = np.arange(60, 80, 3)
    rows = evaluate_predictors(preds, fields=ds, starts=starts, steps=8, trials=1)
    monkeypatch.setattr(R, "BATCH_VALUES", 1)  # batches of one start
    monkeypatch.setattr(R, "PREDICT_VALUES", 1)
    ref = evaluate_predictors([_PerStart(p) for p in preds], fields=ds, starts=starts, steps=8, trials=1)
    inner = M.interior_mask(ds.sizes["y"], ds.sizes["x"])
    for row, want, p in zip(rows, ref, preds):
        for m in ("errvel", "errvel_occupied"):
            np.testing.assert_allclose(row.errors[m].sums, want.errors[m].sums, rtol=1e-6)
            np.testing.assert_array_equal(row.errors[m].counts, want.errors[m].counts)
        # and against the plain per-rollout definition
        total = np.zeros(8)
        for s in starts:
            sl = slice(s + 1, s + 9)
            pred = p.predict(ds, int(s), ds.time.values[sl] - ds.time.values[s])
            total += M.compute_frame_sums(predicted=pred, truth=M.velocity_of(ds, sl), region=inner)[0][0]
        np.testing.assert_allclose(row.errors["errvel"].sums[0], total, rtol=1e-6)


def test_predict_starts_falls_back_to_predict_with_seed_per_start():
    ds = tiny_scene(40)
    p = _PerStart(make_baseline("persistence"))
    starts = np.array([10, 12])
    out = predict_starts(p, ds, starts, _times(ds, starts, 3), 1, 0)
    assert out.shape == (2, 1, 3, ds.sizes["y"], ds.sizes["x"], 2)
    np.testing.assert_allclose(out[1, 0, 0], M.velocity_of(ds, slice(12, 13))[0], rtol=1e-6)


def _fresh(name):
    if name == "simvp":
        from crowdflow.evaluate.simvp import SimVP, SimVPConfig

        return SimVP(SimVPConfig(channels=4, hidden=8, epochs=1, max_seconds=20))
    return make_baseline(name)


@pytest.mark.parametrize("name", ["damped", "mean-field", "simvp"])
def test_a_second_fit_on_the_same_training_fields_is_found_in_the_store(tmp_path, name):
    from crowdflow.cache.store import Store
    from crowdflow.evaluate.fitted import fit_cached

    ds = tiny_scene(90)
    store = Store(tmp_path)
    train, val = [ds.isel(time=slice(0, 50))], [ds.isel(time=slice(50, 60))]
    p1, p2 = _fresh(name), _fresh(name)
    assert fit_cached(p1, train, val, store=store) is False
    assert fit_cached(p2, train, val, store=store) is True
    times = _times(ds, np.array([70]), 12)[0]
    np.testing.assert_allclose(p2.predict(ds, 70, times), p1.predict(ds, 70, times), rtol=1e-6)
    assert fit_cached(_fresh(name), [ds.isel(time=slice(0, 40))], val, store=store) is False  # other frames


def test_a_fitted_fluid_is_found_in_the_store_and_predicts_the_same(tmp_path):
    from crowdflow.cache.store import Store
    from crowdflow.evaluate.baselines import Fluid
    from crowdflow.evaluate.fitted import fit_cached

    ds = tiny_scene(40)
    train, val = [ds.isel(time=slice(0, 24))], [ds.isel(time=slice(24, 32))]
    fitted = []
    for _ in range(2):
        p = Fluid()
        p.EPS_FACTORS, p.VAL_STARTS, p.VAL_HORIZON_S = (0.1, 1.0), 2, 0.3
        fitted.append((p, fit_cached(p, train, val, store=Store(tmp_path))))
    (a, found_a), (b, found_b) = fitted
    assert (found_a, found_b) == (False, True)
    assert b.eps_factor == a.eps_factor and b.search == a.search
    times = _times(ds, np.array([32]), 4)[0]
    np.testing.assert_allclose(b.predict(ds, 32, times), a.predict(ds, 32, times), rtol=1e-6)


def _flow_scene(tmp_path, n=24):
    """A flow.h5 of random pixel flow with a crowd mask and NaN pixels, and its fields.nc (top-down px)."""
    from crowdflow.flow.gridding import GridParams, grid_flow
    from crowdflow.io.flowfile import write_flow

    rng = np.random.default_rng(2)
    flow = rng.normal(size=(n, 40, 48, 2)).astype(np.float32)
    mask = (rng.random((n, 40, 48)) < 0.5).astype(np.uint8)
    write_flow(tmp_path / "clean.h5", flow, time=np.arange(n) / 10.0, fps=10.0, mask=mask)
    grid_flow(tmp_path / "clean.h5", tmp_path / "m.nc", GridParams(dx=4.0, mask="none"), show_progress=False)
    flow[rng.random((n, 40, 48)) < 0.05] = np.nan  # pixels the truth leaves out
    write_flow(tmp_path / "f.h5", flow, time=np.arange(n) / 10.0, fps=10.0, mask=mask)
    return tmp_path / "f.h5", tmp_path / "m.nc"


def test_true_flow_reduced_ahead_on_a_thread_is_what_stats_reduces_itself(tmp_path, monkeypatch):
    import crowdflow.evaluate.run as R
    from crowdflow.io.fields import open_fields
    from crowdflow.io.flowfile import open_flow

    flow_path, fields_path = _flow_scene(tmp_path)
    fields = open_fields(fields_path)
    frames = fields["frame"].values[3:20]
    with open_flow(flow_path) as flow:
        want = R.FlowTruth.open(flow, fields, cut=1).stats(frames)
        truth = R.FlowTruth.open(flow, fields, cut=1)
        one_frame = truth._bytes_per_frame()
        monkeypatch.setattr(R, "AHEAD_BYTES", 5 * one_frame)  # five frames ahead, the rest by stats itself
        truth.ahead(frames)
        assert truth.pending is not None
        truth._collect()
        assert len(truth.cache) == 5
        got = truth.stats(frames)
    for w, g in zip(want[:2], got[:2]):  # the same sums up to float32 rounding (5 + 12 frames against 16 + 1 at once)
        np.testing.assert_allclose(w.gram, g.gram, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(w.proj, g.proj, rtol=1e-6, atol=1e-6)
        np.testing.assert_allclose(w.energy, g.energy, rtol=1e-6, atol=1e-6)
        np.testing.assert_array_equal(w.count, g.count)
    np.testing.assert_array_equal(want[2], got[2])


def test_an_error_reading_the_flow_ahead_is_raised_where_the_stats_are_asked_for(tmp_path, monkeypatch):
    import crowdflow.evaluate.run as R
    from crowdflow.io.fields import open_fields
    from crowdflow.io.flowfile import open_flow

    flow_path, fields_path = _flow_scene(tmp_path)
    fields = open_fields(fields_path)
    with open_flow(flow_path) as flow:
        truth = R.FlowTruth.open(flow, fields, cut=1)

        def broken(field_frames):
            raise OSError("flow chunk unreadable")
        monkeypatch.setattr(truth, "frames", broken)
        truth.ahead(fields["frame"].values[2:6])  # no error here: it happens on the thread
        with pytest.raises(OSError, match="unreadable"):
            truth.stats(fields["frame"].values[2:6])
