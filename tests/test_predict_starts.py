"""A trained CrowdMPM predicts many start frames in batched engine calls: what one start at a time gives."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowdflow.io.fields import open_fields
from tests.test_eval_models import crowd_fields


def _checkpoint(path, grid, variant: str):
    """An untrained model of `variant`; its CVAE's last decoder layer random, so trials differ."""
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant

    torch.manual_seed(0)
    model = CrowdMPM(load_variant(variant), DataScales(radius=0.2, velocity_scale=0.3, space_units="m",
                                                       frame_dt=0.1))
    if model.cvae is not None:
        with torch.no_grad():
            last = model.cvae.decoders[-1]
            last.weight.normal_(0.0, 0.3)
            last.bias.normal_(0.0, 0.3)
    save_checkpoint(Checkpoint(variant=model.variant, scales=model.scales, grid=grid, dataset="test",
                               weights=model.state_dict()), path)


@pytest.mark.parametrize("variant", ["fluid", "full"])
def test_batched_starts_equal_one_start_at_a_time(tmp_path, variant, one_torch_thread):

    from crowdflow.evaluate.trained import TrainedModel

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, variant)
    ds = open_fields(tmp_path / "f.nc").load()  # time in seconds (a plain open decodes the CF epoch)
    p = TrainedModel(tmp_path / "model.pt")
    starts = np.array([12, 15, 16, 22])
    times = np.tile(np.arange(1, 6) * 0.1, (len(starts), 1))
    batched = p.predict_starts(ds, starts, times, trials=2, seed=3)
    one = np.stack([p.predict(ds, int(s), times[i], trials=2, seed=3 + int(s)) for i, s in enumerate(starts)])
    assert batched.shape == (4, 2, 5, grid.ny, grid.nx, 2)
    np.testing.assert_allclose(batched, one, rtol=1e-4, atol=1e-5)
    _, mass = p.predict_starts_mass(ds, starts[:2], times[:2], trials=2, seed=3)  # the danger forecast's mass
    one_mass = np.stack([p.predict_mass(ds, int(s), times[i], trials=2, seed=3 + int(s))[1] for i, s in
                         enumerate(starts[:2])])
    np.testing.assert_allclose(mass, one_mass, rtol=1e-4, atol=1e-5)
    if p.stochastic:  # the comparison covers the CVAE's draws: trials and starts differ
        assert np.abs(batched[:, 0] - batched[:, 1]).max() > 1e-3
    assert np.abs(batched[0] - batched[3]).max() > 1e-3


def test_batched_starts_in_several_calls_equal_one_call(tmp_path, one_torch_thread):

    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import rollout_starts

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, "full")
    ds = open_fields(tmp_path / "f.nc").load()  # time in seconds (a plain open decodes the CF epoch)
    ck = load_checkpoint(tmp_path / "model.pt")
    starts = np.array([12, 20, 30])
    times = np.tile(np.arange(1, 4) * 0.1, (3, 1))
    whole, _, live = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts)
    parts, _, _ = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts, tiles=2)
    np.testing.assert_allclose(parts, whole, rtol=1e-4, atol=1e-5)
    assert live.all()


def test_rollouts_on_two_threads_are_exactly_those_in_turn(tmp_path, monkeypatch, one_torch_thread):
    # the starts go in the same parts whatever the workers, each part its own model and scene, so a
    # second thread changes when the work is done, never the result (nor the order of the starts)
    import crowdflow.learn.predict as P
    from crowdflow.learn.checkpoint import load_checkpoint

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, "full")
    ds = open_fields(tmp_path / "f.nc").load()
    ck = load_checkpoint(tmp_path / "model.pt")
    monkeypatch.setattr(P, "MIN_PART", 2)
    starts = np.array([12, 14, 17, 20, 24, 30])
    times = np.tile(np.arange(1, 4) * 0.1, (len(starts), 1))
    in_turn = P.rollout_starts(ck, ds, starts, times, trials=2, seeds=starts, first_s=0.05, persons=True)
    threads = P.rollout_starts(ck, ds, starts, times, trials=2, seeds=starts, first_s=0.05, persons=True, workers=2)
    assert len(in_turn) == len(threads) == 5
    for a, b in zip(in_turn, threads):
        np.testing.assert_array_equal(a, b)
    one = P.rollout_part(ck, ds, starts[3:], times[3:], trials=2, seeds=starts[3:], first_s=0.05, persons=True)
    for a, b in zip(in_turn, one):  # the second part is the second half's own rollouts
        np.testing.assert_array_equal(a[3:], b)
    assert np.abs(in_turn[0][0] - in_turn[0][3]).max() > 1e-3


def test_each_copy_of_a_tiled_scene_gets_the_cfl_bound_of_its_own_people():
    from crowdflow.io.grid import GridSpec
    from crowdflow.learn.batch import stack
    from crowdflow.mpm.cfl import stable_dt, stable_dt_tiles
    from crowdflow.mpm.params import MaterialParams
    from crowdflow.mpm.scene import Scene
    from crowdflow.mpm.state import ParticleState

    scene = Scene.build(GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=8, ny=6))
    gen = torch.Generator().manual_seed(0)
    states = [ParticleState.create(torch.rand(n, 2, generator=gen) * 5 + 0.5,
                                   v=torch.randn(n, 2, generator=gen) * speed, radius=r)
              for n, speed, r in ((7, 1.0, 0.2), (5, 4.0, 0.1), (9, 0.5, 0.3))]
    both = stack(states)
    eps = torch.rand(both.n, generator=gen) * 3 + 1  # per particle, like NN_eps
    p = MaterialParams.uniform(eps=1.0, k=0.5, r_a=0.1, r_b=0.3)
    own = stable_dt_tiles(both, scene.tiled(3), p.replace(eps=eps), cfl=0.3)
    cut = np.cumsum([0] + [s.n for s in states])
    alone = [stable_dt(s, scene, p.replace(eps=eps[cut[b]:cut[b + 1]]), cfl=0.3) for b, s in enumerate(states)]
    assert own == pytest.approx(alone, rel=1e-12)
    assert len(set(own)) == 3  # the copies' bounds differ: the check can tell them apart
    assert stable_dt(both, scene.tiled(3), p.replace(eps=eps), cfl=0.3) <= min(own) + 1e-15


def test_a_copys_substeps_are_those_of_its_run_alone_at_the_edge_of_a_bound():
    from crowdflow.learn.batch import stack
    from crowdflow.mpm.cfl import stable_dt, stable_dt_tiles, substeps
    from crowdflow.mpm.testing import bench_case

    state, scene, p = bench_case(20, per_cell=1.0)
    p = p.replace(goal_weight=0.3, goal_tau=0.02, terms=())  # the goal bound 0.6 * 0.02 / 0.3 = 0.04 s: one frame
    alone = substeps(0.04, stable_dt(state, scene, p))
    own = [substeps(0.04, d) for d in stable_dt_tiles(stack([state, state]), scene.tiled(2), p)]
    assert own == [alone, alone] == [1, 1]


def test_the_density_forecast_reads_the_persons_and_the_dynamics_do_not(tmp_path, one_torch_thread):
    """People standing for a fifth of a person each (occupancy 0.157) move exactly as one person each would:
    the velocities are the same, and the persons' mass is a fifth of the particles' at every time."""
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.predict import rollout_starts, rollout_trials

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    _checkpoint(tmp_path / "model.pt", grid, "full")
    ds = open_fields(tmp_path / "f.nc").load()
    ck = load_checkpoint(tmp_path / "model.pt")
    starts = np.array([12, 20])
    times = np.tile(np.arange(1, 6) * 0.1, (len(starts), 1))
    plain = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts, persons=True)
    ds["occupancy"] = (ds["u"].dims, np.full(ds["u"].shape, 0.05 * np.pi, np.float32))
    thin = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts, persons=True)
    material = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts)
    np.testing.assert_array_equal(thin[0], material[0])
    np.testing.assert_allclose(thin[1], 0.2 * material[1], rtol=1e-5, atol=1e-6)
    np.testing.assert_array_equal(plain[1], material[1])  # the same people stand where they stood: only n_p changed
    vel, mass, _ = rollout_trials(ck, ds, 20, times[0], trials=2, seed=20, persons=True)
    np.testing.assert_allclose(mass, thin[1][1], rtol=1e-4, atol=1e-5)  # one start alone: the same persons


def test_a_residual_that_adds_nothing_is_skipped_only_without_gradients(tmp_path, monkeypatch, one_torch_thread):
    """A CVAE whose output layer is still zero (kept before the residual stage) gives exactly zero: rollouts skip
    its decoders and give the very same fields; with gradients on (training) it stays, so its last layer learns."""
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.predict import rollout_starts
    from crowdflow.learn.variants import load_variant
    from crowdflow.nn.cvae import ResidualCVAE

    model = CrowdMPM(load_variant("full"), DataScales(radius=0.2, velocity_scale=0.3, space_units="m", frame_dt=0.1))
    assert model.cvae.inert
    assert len(model.grid_forces(residual=True, generator=None)) == 2  # alignment and the residual, for training
    with torch.no_grad():
        assert len(model.grid_forces(residual=True, generator=None)) == 1
    with torch.no_grad():
        model.cvae.decoders[-1].bias.fill_(0.1)
        assert not model.cvae.inert and len(model.grid_forces(residual=True, generator=None)) == 2

    grid = crowd_fields(tmp_path / "f.nc", n=40)
    from crowdflow.learn.checkpoint import Checkpoint, save_checkpoint
    torch.manual_seed(0)
    plain = CrowdMPM(load_variant("full"), DataScales(radius=0.2, velocity_scale=0.3, space_units="m", frame_dt=0.1))
    save_checkpoint(Checkpoint(variant=plain.variant, scales=plain.scales, grid=grid, dataset="test",
                               weights=plain.state_dict()), tmp_path / "model.pt")
    ds = open_fields(tmp_path / "f.nc").load()
    ck = load_checkpoint(tmp_path / "model.pt")
    starts = np.array([12, 20])
    times = np.tile(np.arange(1, 6) * 0.1, (len(starts), 1))
    calls = []
    real_sample = ResidualCVAE.sample
    monkeypatch.setattr(ResidualCVAE, "sample", lambda self, *a, **k: calls.append(1) or real_sample(self, *a, **k))
    skipped = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts)
    assert not calls
    monkeypatch.setattr(ResidualCVAE, "inert", property(lambda self: False))
    kept = rollout_starts(ck, ds, starts, times, trials=2, seeds=starts)
    assert calls  # the decoders ran, and added exactly nothing
    for a, b in zip(skipped, kept):
        np.testing.assert_array_equal(a, b)
