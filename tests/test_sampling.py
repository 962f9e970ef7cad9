"""People from one observed frame: where the crowd is, at the radius' density, with G2P velocities."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
import torch

from crowdflow.errors import BadInput
from crowdflow.io.fields import make_fields
from crowdflow.learn.sampling import sample_entries, sample_from_frame, sample_from_trajectories
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.transfer import p2g, stencil

GRID = GridSpec(x0=0.0, y0=0.0, dx=1.0, nx=20, ny=10)


def block_fields(u=1.5, v=-0.5, mass_block=(slice(2, 8), slice(4, 12)), occupancy=False):
    mass = np.zeros((2, GRID.ny, GRID.nx), dtype=np.float32)
    mass[(slice(None), *mass_block)] = 4.0
    uu = np.where(mass > 0, u, 0.0)
    vv = np.where(mass > 0, v, 0.0)
    extra = {"occupancy": (mass > 0).astype(np.float32)} if occupancy else {}
    return make_fields(grid=GRID, time=np.array([0.0, 0.04]), fps=25, space_units="m", u=uu, v=vv, mass=mass,
                       **extra)


@pytest.mark.parametrize("occupancy", [False, True])
def test_people_fill_the_occupied_cells_at_the_radius_density(occupancy):
    ds = block_fields(occupancy=occupancy)
    r = 0.25
    s = sample_from_frame(ds, 0, radius=r, seed=1)
    x = s.x.numpy()
    assert (x[:, 0] >= 4 - 0.2).all() and (x[:, 0] <= 12 + 0.2).all()
    assert (x[:, 1] >= 2 - 0.2).all() and (x[:, 1] <= 8 + 0.2).all()
    area = 6 * 8
    assert abs(len(x) - area / (2 * r) ** 2) <= 0.1 * area / (2 * r) ** 2  # one person per (2 r)^2
    # velocities by G2P: the uniform field inside the block (one cell from its edge)
    core = (x[:, 0] > 5.5) & (x[:, 0] < 10.5) & (x[:, 1] > 3.5) & (x[:, 1] < 6.5)
    assert np.allclose(s.v.numpy()[core], [1.5, -0.5], atol=1e-5)
    assert torch.allclose(s.mass, torch.full_like(s.mass, np.pi * r**2))
    assert s.alive.all() and s.t == 0.0


def test_each_particle_stands_for_the_persons_the_occupancy_shows():
    """A lattice point where a third of the cell is crowd stands for 4 / (3 pi) persons, so the people's persons
    add up to occupancy x area / (pi r^2); where the cell is covered, or the fields carry no occupancy, one each."""
    ds = block_fields(occupancy=True)
    ds["occupancy"].values[:, 2:8, 4:8] = 1.0 / 3.0  # the block's left half thinly covered
    r = 0.25
    s = sample_from_frame(ds, 0, radius=r, seed=1)
    x, n = s.x.numpy(), s.persons.numpy()
    left = x[:, 0] < 8
    assert np.allclose(n[left], 4.0 / (3.0 * np.pi)) and np.allclose(n[~left], 1.0)
    observed = 6 * 4 * (1.0 / 3.0) / (np.pi * r**2)  # 40.7 persons in the thin half
    assert abs(n[left].sum() - observed) < 0.1 * observed
    assert bool((sample_from_frame(block_fields(), 0, radius=r, seed=1).persons == 1).all())


def test_walkable_area_and_seed():
    ds = block_fields()
    walk = shapely.box(0, 0, 8, 10)
    s = sample_from_frame(ds, 0, radius=0.25, walkable=walk, seed=3)
    assert (s.x[:, 0] < 8).all()
    again = sample_from_frame(ds, 0, radius=0.25, walkable=walk, seed=3)
    other = sample_from_frame(ds, 0, radius=0.25, walkable=walk, seed=4)
    assert torch.equal(s.x, again.x) and not torch.equal(s.x, other.x)


def test_sampled_people_reproduce_the_field_by_p2g():
    ds = block_fields()
    s = sample_from_frame(ds, 0, radius=0.2)
    st = stencil(s.x, GRID)
    mom = p2g(st, s.mass[:, None] * s.v)
    m = p2g(st, s.mass[:, None])[:, 0]
    nodes = torch.tensor([j * GRID.nx + i for j in (4, 5) for i in (7, 8, 9)])  # well inside the block
    vel = mom[nodes] / m[nodes, None]
    assert torch.allclose(vel, torch.tensor([1.5, -0.5]), atol=0.05)


def test_entries_appear_only_at_the_edge_where_the_model_has_nobody():
    ds = block_fields(mass_block=(slice(0, 10), slice(0, 3)))  # crowd along the left edge
    empty = np.zeros(GRID.shape)
    new = sample_entries(ds, 1, empty, radius=0.25, band_cells=2)
    x = new.x.numpy()
    middle = (x[:, 1] > 2.2) & (x[:, 1] < 7.8)  # away from the top and bottom edges
    assert len(x) > 0 and (x[:, 0] < 3.2).all() and (x[middle, 0] < 2.2).all() and middle.any()
    full = np.full(GRID.shape, 10.0)
    assert len(sample_entries(ds, 1, full, radius=0.25).x) == 0
    assert abs(new.t - 0.04) < 1e-9


def test_bad_inputs():
    ds = block_fields()
    with pytest.raises(BadInput, match="radius"):
        sample_from_frame(ds, 0, radius=0.0)
    with pytest.raises(BadInput, match="outside"):
        sample_from_frame(ds, 5, radius=0.2)


def test_from_trajectories_drops_missing_people():
    x = np.array([[1.0, 2.0], [np.nan, 1.0], [3.0, 3.0]])
    v = np.array([[0.1, 0.0], [0.0, 0.0], [0.0, 0.2]])
    s = sample_from_trajectories(x, v, radius=0.2)
    assert s.n == 2 and torch.allclose(s.v[1], torch.tensor([0.0, 0.2]))


def test_refined_velocities_give_back_the_observed_field():
    from crowdflow.learn.sampling import grid_velocity, refine_velocities
    yy, xx = np.meshgrid(GRID.y_centres(), GRID.x_centres(), indexing="ij")
    wave = np.sin(2 * np.pi * xx / 5.0)[None].repeat(2, 0)  # a short wave G2P + P2G blurs
    ds = make_fields(grid=GRID, time=np.array([0.0, 0.04]), fps=25, space_units="m", u=wave,
                     v=np.zeros_like(wave), mass=np.ones_like(wave))
    s = sample_from_frame(ds, 0, radius=0.2)
    target = torch.as_tensor(grid_velocity(ds, 0), dtype=torch.float32).reshape(-1, 2)
    inner = torch.tensor([j * GRID.nx + i for j in range(2, 8) for i in range(2, 18)])

    def field_error(state):
        st = stencil(state.x, GRID)
        m = p2g(st, state.mass[:, None])[:, 0]
        vel = p2g(st, state.mass[:, None] * state.v) / m[:, None]
        return float(((vel[inner] - target[inner]) ** 2).mean())

    refined = refine_velocities(s, grid_velocity(ds, 0), GRID, iterations=3)
    assert field_error(refined) < 0.3 * field_error(s)
    assert torch.equal(refine_velocities(s, grid_velocity(ds, 0), GRID, iterations=0).v, s.v)


def test_thinly_occupied_cells_get_people_where_the_fields_carry_occupancy():
    from crowdflow.learn.sampling import DEFAULT_OCCUPIED, DEFAULT_OCCUPIED_MASS, default_threshold, occupied_cells
    ds = block_fields(occupancy=True)
    ds["occupancy"].values[:, 2:8, 12] = 0.1  # the crowd's thin, fast edge: a tenth of the cell
    assert default_threshold(ds) == DEFAULT_OCCUPIED
    assert occupied_cells(ds, 0)[2:8, 12].all()
    s = sample_from_frame(ds, 0, radius=0.25, seed=1)
    assert ((s.x[:, 0] > 12) & (s.x[:, 0] < 13)).any()
    # a mass-only share spreads beyond the crowd: its tail is no crowd
    mass_only = block_fields(occupancy=False)
    assert default_threshold(mass_only) == DEFAULT_OCCUPIED_MASS
    mass_only["mass"].values[:, 2:8, 12] = 0.4  # a tenth of the full cell's 4.0
    assert not occupied_cells(mass_only, 0)[2:8, 12].any()
