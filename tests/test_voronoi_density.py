"""Density as PedPy's Voronoi density on the grid (`crowdflow.analysis.density.voronoi_density`):
each cell where someone is gets the walked cells nearest it, and its people spread over them."""

from __future__ import annotations

import numpy as np

from crowdflow.analysis.density import VORONOI_MIN_DENSITY, voronoi_density, walked_cells
from crowdflow.analysis.quantities import AnalysisOptions, compute_density
from crowdflow.io.fields import make_fields
from crowdflow.io.grid import GridSpec


def test_a_dense_crowd_keeps_its_counts():
    rho = np.random.default_rng(0).uniform(2, 7, size=(3, 5, 6))
    np.testing.assert_allclose(voronoi_density(rho), rho)


def test_a_lone_person_spreads_over_the_floor_the_crowd_uses():
    rho = np.zeros((2, 4, 5))
    rho[0] = 1.5  # frame 0: everyone everywhere, so every cell is walked
    rho[1, 1, 2] = 5.0  # frame 1: one cell holds one person's body (5 m-2 of a 0.2 m cell), the rest is empty
    out = voronoi_density(rho)
    np.testing.assert_allclose(out[1], 5.0 / 20)  # the person's share is the whole walked floor
    assert out[1].sum() == rho[1].sum()


def test_cells_go_to_their_nearest_generator_and_people_are_conserved():
    rho = np.zeros((1, 1, 8))
    rho[0, 0, 0], rho[0, 0, 7] = 8.0, 2.0
    rho[0, 0, 3] = 0.5  # below VORONOI_MIN_DENSITY: mask noise, joins its nearest generator
    walked = np.ones((1, 8), bool)
    out = voronoi_density(rho, walked=walked)
    np.testing.assert_allclose(out[0, 0, :4], 8.5 / 4)
    np.testing.assert_allclose(out[0, 0, 4:], 2.0 / 4)
    assert out.sum() == rho.sum() and VORONOI_MIN_DENSITY > 0.5


def test_walls_are_nobodys_floor():
    rho = np.zeros((200, 3, 3))
    rho[:, :, :2] = 3.0  # the crowd never enters the last column (a wall)
    rho[0, 2, 2] = 3.0  # but for one frame in 200: under WALKED_SHARE
    assert walked_cells(rho)[:, :2].all() and not walked_cells(rho)[:, 2].any()


def test_analyze_density_is_voronoi_by_default_and_counts_on_request():
    grid = GridSpec(x0=0, y0=0, dx=8, nx=4, ny=3)
    occ = np.zeros((2, 3, 4), np.float32)
    occ[0] = 0.5
    occ[1, 0, 0] = 0.5
    ds = make_fields(grid=grid, time=np.arange(2) / 10, fps=10, u=np.zeros_like(occ), v=np.zeros_like(occ),
                     mass=occ * 64, occupancy=occ, mask="background")
    cells = compute_density(ds, AnalysisOptions(radius=8.0, px_per_m=40.0, voronoi=False))
    vor = compute_density(ds, AnalysisOptions(radius=8.0, px_per_m=40.0))
    np.testing.assert_allclose(cells, occ / (np.pi * 0.2 ** 2), rtol=1e-6)
    np.testing.assert_allclose(vor[0], cells[0])
    np.testing.assert_allclose(vor[1], cells[1, 0, 0] / 12, rtol=1e-6)
