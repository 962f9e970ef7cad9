"""The hard cases of issue 4 section 4, one test each: the engine stays finite and says what it did."""

import math

import pytest
import shapely
import torch

from crowdflow.errors import BadInput, NumericalError
from crowdflow.mpm.cfl import stable_dt
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.rollout import advance, rollout
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import J_MAX, J_MIN, step_full
from crowdflow.mpm.testing import corridor_with_exit, crowd_params, random_crowd, room

OPEN = Scene.build(GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=10, ny=10))


def finite(s: ParticleState) -> bool:
    return all(bool(torch.isfinite(t).all()) for t in (s.x, s.v, s.C, s.J))


def test_two_people_at_the_same_spot_stay_finite():
    """Their repulsions are equal and opposite on the same nodes, so the grid sees no net force:
    a particle-in-cell method cannot split two people at one spot, but must not blow up."""
    s = ParticleState.create(torch.tensor([[5.0, 5.0], [5.0, 5.0], [5.0, 5.0]]), radius=0.2)
    out = advance(s, OPEN, crowd_params(terms=("stress", "repulsion")), 0.5).state
    assert finite(out)
    assert torch.allclose(out.x, s.x)


def test_people_in_full_contact_feel_a_bounded_force():
    params = crowd_params(terms=("stress", "repulsion"))
    x = torch.tensor([[5.0, 5.0], [5.0 + 2 * 0.15, 5.0], [5.0 + 2 * 0.15 - 1e-7, 5.0]])  # touching, overlapping
    s = ParticleState.create(x, radius=0.2)
    _, grid = step_full(s, OPEN, params, 0.01)
    bound = 0.01 * 2 * params.k * -math.log(params.log_floor) * 2  # dt * 2 neighbours * k (-log floor), both ways
    assert torch.isfinite(grid.momentum).all()
    assert grid.momentum.abs().max() <= bound


def test_ten_people_per_square_metre_squeezed_into_a_corner_stay_inside_and_finite():
    scene = room(6.0, goal=False)
    g = torch.Generator().manual_seed(0)
    x = 1.0 + torch.rand(40, 2, generator=g) * 2.0  # 40 people on 4 m^2 in the top-left corner
    v = torch.tensor([-2.0, -2.0]).expand(40, 2).clone()  # into both walls
    s = ParticleState.create(x, v, radius=0.2)
    for _ in range(20):
        s = advance(s, scene, crowd_params(), 0.1).state
    assert finite(s)
    assert shapely.contains_xy(scene.walkable, s.x[:, 0].numpy(), s.x[:, 1].numpy()).all()


def test_frame_time_far_above_cfl_is_substepped_and_reported():
    scene = room(6.0)
    s = random_crowd(30, scene, speed=2.0)
    params = crowd_params()
    lines = []
    out = rollout(s, scene, params, frame_dt=2.0, n_frames=2, report=lines.append)
    assert out.substeps[0] == math.ceil(2.0 / stable_dt(s, scene, params) - 1e-9) > 10
    assert lines and "substepping" in lines[0] and str(sum(out.substeps)) in lines[0]
    assert finite(out.state)


def test_volume_ratio_driven_towards_zero_stays_in_its_safe_range():
    x = torch.tensor([[4.0, 4.0], [6.0, 4.0], [4.0, 6.0], [6.0, 6.0], [5.0, 5.0]])
    v = 20.0 * (torch.tensor([5.0, 5.0]) - x)  # a violent implosion
    s = ParticleState.create(x, v, radius=0.2).replace(J=torch.full((5,), 0.15))
    for _ in range(10):
        s, _ = step_full(s, OPEN, crowd_params(), 0.2)  # far above CFL on purpose
    assert finite(s)
    assert (s.J >= J_MIN).all() and (s.J <= J_MAX).all()


def test_cells_with_no_mass_have_zero_velocity():
    s = ParticleState.create(torch.tensor([[2.0, 2.0]]), torch.tensor([[1.0, 0.0]]), radius=0.2)
    _, grid = step_full(s, OPEN, crowd_params(), 0.01)
    empty = grid.mass == 0
    assert empty.sum() > 80 and torch.count_nonzero(grid.velocity[empty]) == 0


def test_people_passing_an_exit_leave_and_their_mass_with_them():
    scene = corridor_with_exit()
    s = ParticleState.create(torch.tensor([[9.5, 2.5], [3.0, 2.5]]), torch.tensor([[1.0, 0.0], [0.0, 0.0]]),
                             radius=0.2)
    params = crowd_params(desired_speed=1.5)
    out = rollout(s, scene, params, frame_dt=0.1, n_frames=20)
    assert out.state.left.tolist() == [True, False] and out.state.alive.tolist() == [False, True]
    assert torch.allclose(out.mass[-1].sum(), s.mass[1])
    assert out.state.x.shape == s.x.shape  # masked, not removed


def test_people_leaving_the_domain_edge_leave():
    s = ParticleState.create(torch.tensor([[9.6, 5.0], [5.0, 5.0]]), torch.tensor([[3.0, 0.0], [0.0, 0.0]]),
                             radius=0.2)
    out = advance(s, OPEN, crowd_params(terms=()), 1.0).state
    assert out.left.tolist() == [True, False]


def test_people_join_at_their_entry_time():
    s = ParticleState.create(torch.tensor([[3.0, 3.0], [6.0, 6.0]]), torch.tensor([[0.5, 0.0], [0.5, 0.0]]),
                             radius=0.2, entry_time=torch.tensor([0.0, 0.5]))
    out = rollout(s, OPEN, crowd_params(terms=()), frame_dt=0.1, n_frames=10)
    mass = out.mass.sum((1, 2))
    assert torch.allclose(mass[:4], s.mass[0].expand(4))  # frames ending at 0.1 .. 0.4 s
    assert torch.allclose(mass[5:], s.mass.sum().expand(5))
    assert out.state.x[1, 0] > 6.0 and out.state.x[1, 0] < 6.0 + 0.5 * 0.5 + 1e-4


def test_zero_people_is_a_valid_empty_rollout():
    s = ParticleState.create(torch.zeros(0, 2), radius=0.2)
    out = rollout(s, room(4.0), crowd_params(), frame_dt=0.1, n_frames=3)
    assert out.velocity.shape == (3, 6, 6, 2) and torch.count_nonzero(out.velocity) == 0


def test_outlier_velocities_of_1000_px_per_s_are_substepped_and_kept_inside():
    grid = GridSpec(x0=0.0, y0=0.0, dx=20.0, nx=20, ny=15)  # pixels
    scene = Scene.build(grid, walkable=shapely.box(20, 20, 380, 280))
    g = torch.Generator().manual_seed(1)
    x = 40 + torch.rand(50, 2, generator=g) * torch.tensor([320.0, 220.0])
    v = torch.randn(50, 2, generator=g) * 30.0
    v[:5] = torch.tensor([1000.0, -1000.0])
    s = ParticleState.create(x, v, radius=5.0)
    params = crowd_params(eps=2000.0, k=3.0, r_a=4.0, r_b=8.0)
    out = rollout(s, scene, params, frame_dt=1 / 25, n_frames=10)
    assert out.substeps[0] > 1
    assert finite(out.state)
    assert shapely.contains_xy(scene.walkable, out.state.x[:, 0].numpy(), out.state.x[:, 1].numpy()).all()


def test_a_non_finite_value_stops_the_run_naming_step_term_and_count():
    s = random_crowd(20, OPEN, seed=3)
    k = torch.full((20,), 0.05)
    k[[2, 7, 11]] = float("inf")
    params = crowd_params().replace(k=k)
    s = s.replace(x=5.0 + 0.1 * (s.x - 5.0))  # packed, so the inf k reaches the forces
    rollout(s, OPEN, params.replace(k=torch.full((20,), 0.05)), frame_dt=0.01, n_frames=1)  # finite k: fine
    with pytest.raises(NumericalError) as err:
        advance(s, OPEN, params, 0.01, step_index=4)
    assert "step 4" in err.value.line() and "input k is non-finite for 3 particles" in err.value.line()


def test_a_term_going_non_finite_is_named():
    s = random_crowd(20, OPEN, seed=3)
    s = s.replace(x=5.0 + 0.1 * (s.x - 5.0))
    params = crowd_params(terms=("repulsion",), r_a=0.15, r_b=0.3)
    params = params.replace(k=torch.tensor(1e38) * torch.ones(20))  # finite, but its forces overflow
    with pytest.raises(NumericalError) as err:
        advance(s, OPEN, params, 0.01, cfl=1e30)  # let dt through
    assert "term 'repulsion' is non-finite for" in err.value.line()


def test_unknown_scene_body_force_lists_the_valid_ones():
    with pytest.raises(BadInput) as err:
        Scene.build(OPEN.grid, body_forces=("goal", "wind"))
    assert "'wind'" in err.value.line() and "goal, centripetal" in err.value.line()


def test_walls_through_the_fine_nodes_still_hold():
    """A wall exactly on the nodes of the fine wall grid (no nearest-point normal there)."""
    grid = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=6, ny=6)
    scene = Scene.build(grid, walkable=shapely.box(0.125, 0.125, 5.875, 5.875))
    assert (scene.wall_fine[:, 1:].abs().sum(-1) > 0).all()
    g = torch.Generator().manual_seed(2)
    x = 0.5 + torch.rand(30, 2, generator=g) * 5.0
    s = ParticleState.create(x, torch.tensor([-3.0, -3.0]).expand(30, 2).clone(), radius=0.2)
    for _ in range(10):
        s = advance(s, scene, crowd_params(), 0.1).state
    assert shapely.contains_xy(scene.walkable, s.x[:, 0].numpy(), s.x[:, 1].numpy()).all()
