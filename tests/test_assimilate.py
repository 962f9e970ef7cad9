"""State estimation from the K observed frames before a start: a known state from its own P2G history."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields
from crowdflow.learn.assimilate import assimilation_of, estimate_state, nudge, settle
from crowdflow.learn.model import CrowdMPM, DataScales, observe, rollout
from crowdflow.learn.variants import load_variant
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

R = 0.25
DT = 0.1


def history(grid: GridSpec, block: tuple[float, float, float, float], *, frames: int = 14, seed: int = 0):
    """A crowd at the radius' density in `block` (x0, x1, y0, y1) with a smooth velocity, rolled out by
    the fluid model: (model, scene, fields of its P2G at every frame, the state at every frame)."""
    rng = np.random.default_rng(seed)
    x0, x1, y0, y1 = block
    xs, ys = np.meshgrid(np.arange(x0, x1, 2 * R) + R, np.arange(y0, y1, 2 * R) + R)
    x = np.stack((xs.ravel(), ys.ravel()), -1) + rng.uniform(-0.1, 0.1, (xs.size, 2))
    v = np.stack((1.0 + 0.3 * np.sin(x[:, 1]), 0.3 * np.cos(x[:, 0] / 2)), -1)
    state = ParticleState.create(torch.tensor(x, dtype=torch.float32), torch.tensor(v, dtype=torch.float32), radius=R)
    model = CrowdMPM(load_variant("fluid"), DataScales(radius=R, velocity_scale=1.0, frame_dt=DT, space_units="m"))
    scene = Scene.build(grid)
    times = DT * np.arange(1, frames)
    with torch.no_grad():
        out = rollout(model, state, scene, torch.tensor(times, dtype=torch.float64), residual=False)
    v0, m0 = observe(state, grid)
    vel = torch.cat((v0[None], out.velocity)).numpy()
    mass = torch.cat((m0[None], out.mass)).numpy()
    ds = make_fields(grid=grid, time=np.concatenate(([0.0], times)), fps=1 / DT, space_units="m",
                     u=vel[..., 0], v=vel[..., 1], mass=mass)
    return model, scene, ds, vel


def first_frames(model, scene, ds, vel, state, end: int, n: int = 3) -> np.ndarray:
    """[n] mean squared error of the rollout from `state` at frames end + 1 .. end + n."""
    t = ds.time.values
    with torch.no_grad():
        out = rollout(model, state, scene, torch.tensor(t[end + 1:end + 1 + n], dtype=torch.float64), residual=False)
    return ((out.velocity.numpy() - vel[end + 1:end + 1 + n]) ** 2).sum(-1).mean((1, 2))


def test_estimate_reproduces_a_known_state_from_its_own_p2g_history(one_torch_thread):
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=24, ny=16)
    model, scene, ds, vel = history(grid, (4, 16, 4, 12))
    end = 11
    est = estimate_state(model, ds, scene, end_frame=end, k=10, gain=0.5)
    assert est.t == pytest.approx(ds.time.values[end])
    v_est, m_est = observe(est, grid)
    scale = float((vel[end] ** 2).sum(-1).mean())
    err = float(((v_est.numpy() - vel[end]) ** 2).sum(-1).mean())
    assert err < 0.05 * scale  # the end frame's field, within 5 % of its mean square (the crowd's edge)
    # the people: as many as there are, with the velocities they have (G2P of the observed field at them)
    true_n = 24 * 16  # 12 x 8 m at one person per (2 r)^2
    assert abs(est.n - true_n) <= 0.05 * true_n
    obs = torch.as_tensor(vel[end], dtype=torch.float32)
    from crowdflow.mpm.transfer import g2p, stencil
    inner = (est.x[:, 0] > 6) & (est.x[:, 0] < 16) & (est.x[:, 1] > 5) & (est.x[:, 1] < 11)
    v_at = g2p(stencil(est.x, grid), obs.reshape(-1, 2))
    assert float(((est.v - v_at)[inner] ** 2).sum(-1).mean()) < 0.01 * scale
    # the window carries the history: later frames beat a start sampled from the end frame alone
    one = estimate_state(model, ds, scene, end_frame=end, k=1)
    assert first_frames(model, scene, ds, vel, est, end)[1:].mean() < first_frames(model, scene, ds, vel, one, end)[1:].mean()


@pytest.mark.parametrize("nx, ny, block", [
    (16, 12, (0, 16, 0, 12)),  # a crowd that fills the view: the start state is all the model needs to get right
    (24, 16, (4, 16, 4, 12)),  # a crowd block that moves into empty cells: its edges are part of the forecast
], ids=["fills-the-view", "with-edges"])
def test_first_frame_error_is_no_larger_than_persistence(one_torch_thread, nx, ny, block):
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=nx, ny=ny)
    model, scene, ds, vel = history(grid, block)
    end = 11
    persistence = ((vel[end + 1] - vel[end]) ** 2).sum(-1).mean()
    est = estimate_state(model, ds, scene, end_frame=end, k=10, gain=0.5)
    assert first_frames(model, scene, ds, vel, est, end, n=1)[0] <= persistence


def test_observe_with_C_reproduces_an_affine_field_exactly():
    grid = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=12, ny=10)
    rng = np.random.default_rng(3)
    x = torch.tensor(rng.uniform([0.5, 0.5], [5.5, 4.5], (300, 2)), dtype=torch.float64)  # irregular, ~2.4 per cell
    a = torch.tensor([0.7, -0.2], dtype=torch.float64)
    B = torch.tensor([[0.3, -1.1], [0.8, 0.4]], dtype=torch.float64)  # d v_a / d x_b
    state = ParticleState.create(x, a + x @ B.T, radius=0.1, dtype=torch.float64)
    state = state.replace(C=B.expand(300, 2, 2).clone())
    v, m = observe(state, grid)
    nodes = torch.stack(torch.meshgrid(torch.arange(12) * 0.5 + 0.25, torch.arange(10) * 0.5 + 0.25, indexing="xy"), -1)
    exact = a + nodes.to(torch.float64) @ B.T  # [ny, nx, 2]
    covered = m > 0
    assert int(covered.sum()) > 80
    assert float((v - exact)[covered].abs().max()) < 1e-9
    # without C the same people give a field off the affine one (their mean position, not the node's)
    pic, _ = observe(state.replace(C=torch.zeros_like(state.C)), grid)
    assert float((pic - exact)[covered].abs().max()) > 1e-2


def test_settle_makes_one_force_free_step_give_back_the_frame(one_torch_thread):
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=16, ny=12)
    model, scene, ds, vel = history(grid, (0, 16, 0, 12))
    end = 11
    est = estimate_state(model, ds, scene, end_frame=end, k=10, gain=0.5)
    from crowdflow.learn.assimilate import free_step
    obs = torch.as_tensor(vel[end], dtype=torch.float32)
    misfit = lambda s: float(((free_step(model, s, scene, DT) - obs) ** 2).sum(-1).mean())  # noqa: E731
    settled = settle(model, est, obs, scene, DT, iterations=3)
    assert misfit(settled) < 0.5 * misfit(est)
    assert settle(model, est, obs, scene, DT, iterations=0) is est


def test_nudge_moves_the_field_towards_the_observation():
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=8, ny=8)
    xs, ys = np.meshgrid(np.arange(2, 6, 0.5) + 0.25, np.arange(2, 6, 0.5) + 0.25)
    x = torch.tensor(np.stack((xs.ravel(), ys.ravel()), -1), dtype=torch.float32)
    state = ParticleState.create(x, torch.zeros_like(x), radius=R)
    target = torch.zeros(8, 8, 2)
    target[..., 0] = 1.0
    before = float(((observe(state, grid)[0] - target)[2:6, 2:6] ** 2).sum(-1).mean())
    half = nudge(state, target, grid, gain=0.5)
    full = nudge(state, target, grid, gain=1.0, iterations=3)
    e_half = float(((observe(half, grid)[0] - target)[2:6, 2:6] ** 2).sum(-1).mean())
    e_full = float(((observe(full, grid)[0] - target)[2:6, 2:6] ** 2).sum(-1).mean())
    assert e_full < e_half < before
    assert torch.equal(nudge(state, target, grid, gain=0.0).v, state.v)


def test_bad_window_and_gain_are_bad_input():
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=8, ny=8)
    model, scene, ds, _ = history(grid, (2, 6, 2, 6), frames=3)
    with pytest.raises(BadInput, match="window"):
        estimate_state(model, ds, scene, end_frame=2, k=0)
    with pytest.raises(BadInput, match="gain"):
        estimate_state(model, ds, scene, end_frame=2, gain=1.5)
    with pytest.raises(BadInput, match="outside"):
        estimate_state(model, ds, scene, end_frame=9)
    assert assimilation_of({}).k == 10 and assimilation_of({"assimilation": {"k": 4, "gain": 0.3}}).gain == 0.3
    with pytest.raises(BadInput, match="settle"):
        estimate_state(model, ds, scene, end_frame=2, settle_iterations=-1)


def test_states_estimated_together_are_each_starts_own(one_torch_thread):
    """estimate_states runs the windows of many starts as copies of the scene: each start's people
    are the ones estimate_state gives it alone, whatever else is in the batch (a short window at the
    video's start, a frame that shows nobody, a window through that frame)."""
    from crowdflow.learn.assimilate import estimate_states
    from crowdflow.learn.sampling import reference_mass

    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=24, ny=16)
    model, scene, ds, _ = history(grid, (4, 16, 4, 12), frames=22)
    ds = ds.copy(deep=True)
    ds["mass"].values[15] = 0.0  # frame 15 shows nobody: everyone leaves there, others join after it
    ends = np.array([19, 3, 11, 15, 12, 20])
    seeds = np.array([5, 1, 2, 3, 4, 0])
    refs = [reference_mass(ds.isel(time=slice(0, e + 1))) for e in ends]
    together = estimate_states(model, ds, scene, end_frames=ends, seeds=seeds, ref_masses=refs, k=10, gain=0.5)
    for e, s, r, got in zip(ends, seeds, refs, together):
        alone = estimate_state(model, ds, scene, end_frame=int(e), k=10, gain=0.5, seed=int(s), ref_mass=r)
        assert got.n == alone.n and got.tile is None
        assert got.t == pytest.approx(alone.t)
        for name in ("x", "v", "C", "J", "mass"):
            np.testing.assert_allclose(getattr(got, name).numpy(), getattr(alone, name).numpy(), rtol=1e-5, atol=1e-5)
        assert torch.equal(got.entry_time <= got.t, alone.entry_time <= alone.t)
    assert together[3].n == 0 and together[0].n > 0
    assert together[2].n != together[4].n or not torch.allclose(together[2].x, together[4].x)  # the starts differ
