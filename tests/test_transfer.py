"""P2G / G2P invariants of the quadratic B-spline transfers (crowdflow.mpm.transfer)."""

import torch

from crowdflow.io.grid import GridSpec
from crowdflow.mpm.forces import Contribution
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import p2g_with_forces
from crowdflow.mpm.transfer import g2p, g2p_affine, p2g, stencil, velocity_from_momentum

GRID = GridSpec(x0=0.0, y0=0.0, dx=0.5, nx=12, ny=10)


def _particles(n=200, seed=0, margin=0.0):
    g = torch.Generator().manual_seed(seed)
    lo = torch.tensor([margin, margin], dtype=torch.float64)
    size = torch.tensor([GRID.nx * GRID.dx - 2 * margin, GRID.ny * GRID.dx - 2 * margin], dtype=torch.float64)
    x = lo + torch.rand(n, 2, generator=g, dtype=torch.float64) * size
    return x, torch.rand(n, generator=g, dtype=torch.float64) + 0.5, torch.randn(n, 2, generator=g, dtype=torch.float64)


def test_p2g_conserves_mass_and_momentum_even_at_the_edges():
    x, m, v = _particles()
    x = torch.cat((x, torch.tensor([[-3.0, 1.0], [100.0, 100.0]], dtype=torch.float64)))  # off the grid
    m = torch.cat((m, torch.tensor([1.0, 2.0], dtype=torch.float64)))
    v = torch.cat((v, torch.tensor([[1.0, 0.0], [0.0, -1.0]], dtype=torch.float64)))
    st = stencil(x, GRID)
    grid = p2g(st, torch.cat((m[:, None], m[:, None] * v), 1))
    assert torch.allclose(grid[:, 0].sum(), m.sum())
    assert torch.allclose(grid[:, 1:].sum(0), (m[:, None] * v).sum(0))


def test_apic_affine_part_adds_no_momentum():
    x, m, _ = _particles(margin=1.0)
    C = torch.randn(x.shape[0], 2, 2, dtype=torch.float64)
    s = ParticleState.create(x, torch.zeros_like(x), radius=0.1, dtype=torch.float64).replace(C=C)
    _, momentum = p2g_with_forces(stencil(x, GRID), s, m, Contribution(), 0.01)  # the step's P2G
    assert torch.allclose(momentum.sum(0), torch.zeros(2, dtype=torch.float64), atol=1e-10)


def test_g2p_conserves_momentum_of_the_grid():
    """sum_p m_p v_p after G2P = sum_i m_i v_i (the weights of each particle sum to one)."""
    x, m, v = _particles()
    st = stencil(x, GRID)
    sums = p2g(st, torch.cat((m[:, None], m[:, None] * v), 1))
    vg = velocity_from_momentum(sums[:, 1:], sums[:, 0])
    vp = g2p(st, vg)
    w_m = p2g(st, m[:, None])[:, 0]
    assert torch.allclose((m[:, None] * vp).sum(0), (w_m[:, None] * vg).sum(0))


def test_g2p_after_p2g_reproduces_a_uniform_field():
    x, m, _ = _particles(n=2000)
    u = torch.tensor([1.5, -0.7], dtype=torch.float64)
    st = stencil(x, GRID)
    sums = p2g(st, torch.cat((m[:, None], m[:, None] * u), 1))
    vg = velocity_from_momentum(sums[:, 1:], sums[:, 0])
    v, C = g2p_affine(st, vg, GRID.dx)
    assert torch.allclose(v, u.expand_as(v), atol=1e-12)
    assert torch.allclose(C, torch.zeros_like(C), atol=1e-9)


def test_g2p_after_apic_p2g_reproduces_an_affine_field_in_the_interior():
    x, m, _ = _particles(n=4000)
    A = torch.tensor([[0.3, -0.8], [0.5, 0.1]], dtype=torch.float64)
    b = torch.tensor([1.0, 2.0], dtype=torch.float64)
    v_p = x @ A.T + b
    s = ParticleState.create(x, v_p, radius=0.1, dtype=torch.float64).replace(C=A.expand(x.shape[0], 2, 2).clone())
    mass, momentum = p2g_with_forces(stencil(x, GRID), s, m, Contribution(), 0.01)  # the step's APIC P2G
    vg = velocity_from_momentum(momentum, mass)
    ys, xs = torch.meshgrid(torch.as_tensor(GRID.y_centres()), torch.as_tensor(GRID.x_centres()), indexing="ij")
    xs, ys = xs.reshape(-1), ys.reshape(-1)  # flat node order j * nx + i
    exact = torch.stack((xs, ys), -1) @ A.T + b
    interior = ((xs > 2 * GRID.dx) & (xs < (GRID.nx - 2) * GRID.dx)
                & (ys > 2 * GRID.dx) & (ys < (GRID.ny - 2) * GRID.dx))
    assert torch.allclose(vg[interior], exact[interior], atol=1e-9)
    inner = (x > 2.5 * GRID.dx).all(1) & (x[:, 0] < (GRID.nx - 2.5) * GRID.dx) & (x[:, 1] < (GRID.ny - 2.5) * GRID.dx)
    v, C = g2p_affine(stencil(x[inner], GRID), vg, GRID.dx)
    assert torch.allclose(v, v_p[inner], atol=1e-9)
    assert torch.allclose(C, A.expand_as(C), atol=1e-8)


def test_stencil_matches_its_per_axis_definition():
    """index, weight and offset equal the quadratic B-spline written out one node at a time."""
    from crowdflow.mpm.transfer import bspline_1d

    x, _, _ = _particles(n=300, seed=4)
    x = torch.cat((x, torch.tensor([[-1.0, 0.2], [30.0, 30.0]], dtype=torch.float64)))  # clamped nodes too
    st = stencil(x, GRID)
    bx, wx, ox = bspline_1d((x[:, 0] - GRID.x0) / GRID.dx - 0.5)
    by, wy, oy = bspline_1d((x[:, 1] - GRID.y0) / GRID.dx - 0.5)
    for row in range(3):
        for col in range(3):
            k = 3 * row + col
            node = (by + row).clamp(0, GRID.ny - 1) * GRID.nx + (bx + col).clamp(0, GRID.nx - 1)
            assert torch.equal(st.index[:, k], node)
            assert torch.allclose(st.weight[:, k], wy[:, row] * wx[:, col], atol=0, rtol=1e-15)
            assert torch.allclose(st.offset[:, k], torch.stack((ox[:, col], oy[:, row]), -1) * GRID.dx)
