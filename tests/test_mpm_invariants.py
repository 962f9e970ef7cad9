"""Physical invariants of the CrowdMPM step and its gradients."""

import shapely
import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.rollout import advance, rollout
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import step_full
from crowdflow.mpm.testing import crowd_params, random_crowd, room

OPEN = Scene.build(GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=12, ny=12))


def test_crowd_at_rest_with_no_forces_stays_at_rest():
    scene = room(8.0, goal=False)
    s = random_crowd(60, scene, speed=0.0)
    out = advance(s, scene, crowd_params(terms=()), 1.0).state
    assert torch.equal(out.x, s.x)
    assert torch.count_nonzero(out.v) == 0


def test_crowd_at_rest_at_rest_shape_stays_at_rest_under_stress():
    """J = 1 means no stress; people spaced beyond the comfort zone feel no repulsion."""
    xs, ys = torch.meshgrid(torch.arange(3.0, 9.0), torch.arange(3.0, 9.0), indexing="ij")
    s = ParticleState.create(torch.stack((xs.reshape(-1), ys.reshape(-1)), -1), radius=0.2)
    out = advance(s, OPEN, crowd_params(), 1.0).state
    assert torch.allclose(out.x, s.x) and torch.allclose(out.v, torch.zeros_like(out.v))


def test_uniform_motion_without_walls_stays_uniform():
    s = random_crowd(80, OPEN, speed=0.0, seed=1)
    s = s.replace(x=2.0 + s.x * 0.5, v=torch.tensor([0.4, -0.3]).expand(80, 2).clone())
    params = crowd_params(terms=("stress",))
    for _ in range(20):
        s, _ = step_full(s, OPEN, params, 0.05)
    assert torch.allclose(s.v, torch.tensor([0.4, -0.3]).expand_as(s.v), atol=1e-5)
    assert torch.allclose(s.J, torch.ones_like(s.J), atol=1e-5)


def test_mass_and_momentum_reach_the_grid_unchanged_without_forces():
    s = random_crowd(100, OPEN, seed=2)
    _, grid = step_full(s, OPEN, crowd_params(terms=()), 0.01)
    assert torch.allclose(grid.mass.sum(), s.mass.sum())
    assert torch.allclose(grid.momentum.sum((0, 1)), (s.mass[:, None] * s.v).sum(0), atol=1e-4)


def test_repulsion_conserves_momentum_between_people():
    s = random_crowd(200, OPEN, speed=0.0, seed=3)
    s = s.replace(x=4.0 + 0.2 * s.x)  # packed
    _, grid = step_full(s, OPEN, crowd_params(terms=("repulsion",)), 0.01)
    assert grid.momentum.abs().sum() > 0
    assert torch.allclose(grid.momentum.sum((0, 1)), torch.zeros(2), atol=1e-4)


def test_walls_are_never_crossed_by_a_crowd_driven_into_them():
    scene = room(6.0)
    s = random_crowd(150, scene, speed=3.0, seed=4)
    params = crowd_params(desired_speed=2.0)
    walk = scene.walkable
    for _ in range(30):
        s = advance(s, scene, params, 0.1).state
        assert shapely.contains_xy(walk, s.x[:, 0].numpy(), s.x[:, 1].numpy()).all()


def _tiny_problem():
    """8 particles on an 8 x 8 grid, float64, with stress, repulsion, a goal and walls."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=8, ny=8)
    scene = Scene.build(grid, walkable=shapely.box(0.5, 0.5, 7.5, 7.5), goals=[shapely.box(7.0, 0.5, 7.5, 7.5)],
                        body_forces=("goal",), dtype=torch.float64)
    g = torch.Generator().manual_seed(5)
    x = torch.tensor([[3.0, 3.0], [3.45, 3.1], [4.2, 3.9], [2.6, 4.3], [4.9, 4.6], [3.7, 5.2], [2.2, 2.4],
                      [5.4, 3.3]], dtype=torch.float64)
    v = 0.3 * torch.randn(8, 2, generator=g, dtype=torch.float64)
    s = ParticleState.create(x, v, radius=0.2, dtype=torch.float64)
    s = s.replace(J=torch.linspace(0.9, 1.1, 8, dtype=torch.float64))
    return scene, s


def test_float64_gradcheck_through_three_steps():
    scene, s0 = _tiny_problem()
    eps = torch.full((8,), 2.0, dtype=torch.float64, requires_grad=True)
    k = torch.full((8,), 0.05, dtype=torch.float64, requires_grad=True)
    v0 = s0.v.clone().requires_grad_(True)
    w = torch.tensor(0.03, dtype=torch.float64, requires_grad=True)

    def loss(eps, k, v0, w):
        params = MaterialParams(eps=eps, k=k, r_a=torch.tensor(0.15, dtype=torch.float64),
                                r_b=torch.tensor(0.4, dtype=torch.float64), goal_weight=w, desired_speed=1.0)
        s = s0.replace(v=v0)
        for _ in range(3):
            s, grid = step_full(s, scene, params, 0.01)
        return grid.velocity

    assert torch.autograd.gradcheck(loss, (eps, k, v0, w), eps=1e-6, atol=1e-5)


def test_gradients_reach_eps_k_velocities_and_weights_through_a_checkpointed_rollout():
    scene, s0 = _tiny_problem()
    target = torch.zeros(6, 8, 8, 2, dtype=torch.float64)

    def grads(checkpoint_frames):
        eps = torch.tensor(2.0, dtype=torch.float64, requires_grad=True)
        k = torch.tensor(0.05, dtype=torch.float64, requires_grad=True)
        w = torch.tensor(0.03, dtype=torch.float64, requires_grad=True)
        v0 = s0.v.clone().requires_grad_(True)
        params = MaterialParams(eps=eps, k=k, r_a=torch.tensor(0.15, dtype=torch.float64),
                                r_b=torch.tensor(0.4, dtype=torch.float64), goal_weight=w, desired_speed=1.0)
        out = rollout(s0.replace(v=v0), scene, params, frame_dt=0.04, n_frames=6, checkpoint_frames=checkpoint_frames)
        ((out.velocity - target) ** 2).mean().backward()
        return [t.grad for t in (eps, k, w, v0)]

    plain, ckpt = grads(None), grads(2)
    for a, b in zip(plain, ckpt):
        assert a is not None and torch.isfinite(a).all() and a.abs().sum() > 0
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12)


def test_a_uniform_grid_force_accelerates_everyone_equally():
    """grid_force(velocity, mass) -> force: F = m a on every node gives every person dv = a dt."""
    s = random_crowd(50, OPEN, speed=0.0, seed=7)
    a = torch.tensor([0.5, -0.25])
    seen = []

    def push(velocity, mass):
        seen.append((velocity.shape, mass.shape))
        return mass.unsqueeze(-1) * a

    out, grid = step_full(s, OPEN, crowd_params(terms=()), 0.1, grid_force=[push])
    assert seen == [((12, 12, 2), (12, 12))]
    assert torch.allclose(out.v, (0.1 * a).expand_as(out.v), atol=1e-6)


def test_parameters_may_come_from_a_function_of_the_state_each_step():
    scene = room(6.0)
    s = random_crowd(40, scene, seed=8)
    calls = []

    def params_now(state):
        calls.append(state.t)
        return crowd_params().replace(eps=torch.full_like(state.J, 2.0))  # per-particle eps [N], as NN_eps gives

    out = advance(s, scene, params_now, 0.2)
    assert len(calls) == out.substeps and calls == sorted(calls)
    assert torch.isfinite(out.state.x).all()


def _free_streaming_error(wavy: bool, steps_per_frame: int, frames: int = 5, frame_s: float = 0.04) -> float:
    """RMS |v(t) - v(0)| / RMS |v(0)| of a force-free crowd in the open grid after `frames` frames of
    `steps_per_frame` steps (free streaming keeps every velocity exactly), C the field's own gradient."""
    s = random_crowd(75, OPEN, speed=0.0, seed=5)
    x = 3.0 + 0.5 * s.x
    c = torch.zeros(len(x), 2, 2)  # C[i, j] = dv_i / dx_j
    if wavy:  # wavelength pi m, about 3 cells
        v = torch.stack([0.3 + 0.3 * torch.sin(2.0 * x[:, 1]), 0.3 * torch.sin(2.0 * x[:, 0])], 1)
        c[:, 0, 1], c[:, 1, 0] = 0.6 * torch.cos(2.0 * x[:, 1]), 0.6 * torch.cos(2.0 * x[:, 0])
    else:  # a drift and a rotation
        v = torch.stack([0.3 + 0.1 * (x[:, 1] - 5.0), -0.1 * (x[:, 0] - 5.0)], 1)
        c[:, 0, 1], c[:, 1, 0] = 0.1, -0.1
    s = s.replace(x=x, v=v, C=c)
    params = crowd_params(terms=())
    for _ in range(frames * steps_per_frame):
        s, _ = step_full(s, OPEN, params, frame_s / steps_per_frame)
    return float(((s.v - v) ** 2).mean().sqrt() / (v ** 2).mean().sqrt())


def test_transfers_keep_an_affine_field_whatever_the_step_and_filter_the_rest_once_per_step():
    """APIC's P2G -> G2P keeps an affine field exactly, so its free streaming does not depend on the step
    (what remains is the field's own change as people move, 1e-3); what is not affine within a cell is
    filtered once per step, so more steps filter more (the README's engine error figures)."""
    assert _free_streaming_error(False, 1) < 2e-3 and _free_streaming_error(False, 32) < 2e-3
    assert _free_streaming_error(True, 32) > 1.5 * _free_streaming_error(True, 1) > 0.1
