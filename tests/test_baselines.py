"""Baselines: each trains and predicts on a tiny scene; persistence of a stationary field scores 0."""

from __future__ import annotations

import numpy as np
import pytest

from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields
from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import (BASELINES, ConstantAcceleration, MeanField, Persistence, make_baseline,
                                       parse_baselines)
from crowdflow.evaluate.predictor import Predictor
from crowdflow.io.grid import GridSpec


def tiny_scene(n: int = 40, *, ny: int = 10, nx: int = 12, fps: float = 10.0, stationary: bool = False):
    """A swirl whose strength oscillates in time (or holds still), with mass on every node."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=nx, ny=ny)
    t = np.arange(n) / fps
    yy, xx = np.meshgrid(grid.y_centres() - ny / 2, grid.x_centres() - nx / 2, indexing="ij")
    amp = np.ones(n) if stationary else 1.0 + 0.5 * np.sin(2 * np.pi * 0.4 * t)
    u = -yy[None] * 0.2 * amp[:, None, None]
    v = xx[None] * 0.2 * amp[:, None, None]
    return make_fields(grid=grid, time=t, fps=fps, space_units="m", u=u, v=v, mass=np.ones_like(u))


def rollout_error(p: Predictor, ds, start: int, steps: int) -> float:
    times = ds.time.values[start + 1:start + 1 + steps] - ds.time.values[start]
    pred = p.predict(ds, start, times, trials=2, seed=1)
    assert pred.shape == (2, steps, ds.sizes["y"], ds.sizes["x"], 2)
    assert np.isfinite(pred).all()
    vel, _ = M.compute_errvel(predicted=pred, truth=M.velocity_of(ds, slice(start + 1, start + 1 + steps)))
    return float(vel[0, -1])


def test_persistence_of_a_stationary_field_scores_zero():
    ds = tiny_scene(stationary=True)
    p = Persistence()
    p.fit([ds.isel(time=slice(0, 20))], [])
    assert rollout_error(p, ds, 25, 10) == 0.0


def test_constant_acceleration_is_exact_on_linearly_accelerating_flow():
    ds = tiny_scene()
    ramp = 1.0 + ds.time.values[:, None, None]  # u grows linearly in time
    ds["u"] = ds["u"].copy(data=(ramp * 0.3).astype("f4").repeat(10, 1).repeat(12, 2))
    ds["v"] = ds["v"] * 0.0
    p = ConstantAcceleration()
    assert rollout_error(p, ds, 20, 10) == pytest.approx(0.0, abs=1e-9)
    assert rollout_error(Persistence(), ds, 20, 10) > 1e-3


def test_mean_field_predicts_the_training_mean_per_node():
    ds = tiny_scene()
    p = MeanField()
    train = ds.isel(time=slice(0, 25))
    p.fit([train], [])
    pred = p.predict(ds, 30, np.array([0.1, 0.2]))
    np.testing.assert_allclose(pred[0, 1, ..., 0], train.u.mean("time").values, rtol=1e-5)
    assert p.n_params == 10 * 12 * 2 and p.n_input_frames == 0


def test_mean_field_on_another_grid_takes_the_training_mean_under_each_cell():
    p = MeanField()
    small = tiny_scene(nx=8)
    p.fit([small], [])
    pred = p.predict(tiny_scene(nx=12), 5, np.array([0.1]))  # same origin and cells, 4 more columns
    np.testing.assert_allclose(pred[0, 0, :, :8, 0], small.u.mean("time").values, rtol=1e-5)
    assert (pred[0, 0, :, 8:] == 0).all()


def test_damped_persistence_recovers_the_decay_of_an_ar1_field():
    from crowdflow.evaluate.baselines import DampedPersistence

    ds = tiny_scene(stationary=True)
    decay = 0.97 ** np.arange(ds.sizes["time"])  # v(t + h) = 0.97^h v(t): phi(h) = 0.97^h exactly
    ds["u"] = ds["u"] * decay[:, None, None]
    ds["v"] = ds["v"] * decay[:, None, None]
    p = make_baseline("damped")
    assert isinstance(p, DampedPersistence)
    p.fit([ds.isel(time=slice(0, 20))], [])
    assert [p.factor(h) for h in (1, 2, 5)] == pytest.approx([0.97, 0.97 ** 2, 0.97 ** 5], rel=1e-4)
    assert rollout_error(p, ds, 25, 10) == pytest.approx(0.0, abs=1e-8)
    assert rollout_error(Persistence(), ds, 25, 10) > 1e-4
    half = p.predict(ds, 25, np.array([0.05]))[0, 0]  # half a frame: phi between 1 and 0.97
    np.testing.assert_allclose(half, 0.985 * M.velocity_of(ds, slice(25, 26))[0], rtol=1e-4)


def test_constant_acceleration_needs_two_frames():
    with pytest.raises(BadInput, match="needs 2 observed frames"):
        ConstantAcceleration().predict(tiny_scene(), 0, np.array([0.1]))


@pytest.mark.parametrize("name", ["persistence", "damped", "constant-acceleration", "mean-field"])
def test_each_rule_baseline_trains_and_predicts(name):
    ds = tiny_scene()
    p = make_baseline(name)
    assert isinstance(p, Predictor) and p.name == name
    p.fit([ds.isel(time=slice(0, 24))], [ds.isel(time=slice(24, 32))])
    assert rollout_error(p, ds, 32, 5) >= 0.0


def test_parse_baselines_names_the_valid_ones():
    assert parse_baselines("persistence, mean-field") == ["persistence", "mean-field"]
    assert parse_baselines("none") == []
    assert set(parse_baselines(None)) <= set(BASELINES)
    with pytest.raises(BadInput, match="oracle") as exc:
        parse_baselines("persistence,oracle")
    assert "choose from persistence" in exc.value.line()


def test_simvp_trains_and_predicts_on_a_tiny_scene():
    from crowdflow.evaluate.simvp import N_IN, SimVP, SimVPConfig

    ds = tiny_scene(80)
    p = SimVP(SimVPConfig(channels=4, hidden=8, epochs=3, max_seconds=20))
    p.fit([ds.isel(time=slice(0, 50))], [ds.isel(time=slice(50, 64))])
    assert p.n_params > 0 and p.n_input_frames == N_IN == 10
    assert p.log["epochs"] >= 1 and p.log["windows"] == 50 - 20 + 1
    err = rollout_error(p, ds, 64, 15)  # longer than one 10-frame block: rolls on its own output
    assert np.isfinite(err)
    with pytest.raises(BadInput, match="needs 10 observed frames"):
        p.predict(ds, 5, np.array([0.1]))


def test_simvp_cannot_train_across_dropped_frames():
    from crowdflow.evaluate.noise import drop_frames
    from crowdflow.evaluate.simvp import SimVP, SimVPConfig

    ds = drop_frames(tiny_scene(60), 0.7, seed=1)
    with pytest.raises(BadInput, match="evenly spaced training frames"):
        SimVP(SimVPConfig(epochs=1)).fit([ds], [])


def test_fluid_grid_search_picks_an_eps_and_predicts():
    from crowdflow.evaluate.baselines import Fluid

    ds = tiny_scene(40)
    p = Fluid()
    p.EPS_FACTORS = (0.1, 1.0, 10.0)
    p.VAL_STARTS = 2
    p.VAL_HORIZON_S = 0.3
    p.fit([ds.isel(time=slice(0, 24))], [ds.isel(time=slice(24, 32))])
    assert set(p.search) == {0.1, 1.0, 10.0}
    assert p.eps_factor == min(p.search, key=p.search.get)
    assert np.isfinite(rollout_error(p, ds, 32, 5))
