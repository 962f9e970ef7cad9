"""The learned parts: shapes, finiteness, gradients, and the operators against exact answers."""

from __future__ import annotations

import math

import pytest
import torch

from crowdflow.nn.alpha import AlphaNet, AlphaNetConfig, alignment_force
from crowdflow.nn.contconv import ContConv, bilinear_cells, gather_rows, pair_stencil, window
from crowdflow.nn.cvae import CVAEConfig, ResidualCVAE
from crowdflow.nn.eps_k import ParticleNetConfig, ParticleParameterNet, forward_both
from crowdflow.nn.operators import advection, derivative, divergence, grad_div, laplacian, toner_tu_condition


def brute_pairs(x: torch.Tensor, radius: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference neighbour pairs for a handful of particles (tests only)."""
    d = torch.cdist(x, x)
    i, j = torch.nonzero((d < radius) & ~torch.eye(len(x), dtype=torch.bool), as_tuple=True)
    return i, j


def crowd(n: int = 40, seed: int = 0, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand((n, 2), generator=g, dtype=dtype) * 10.0
    v = torch.randn((n, 2), generator=g, dtype=dtype)
    return x, v


def test_bilinear_weights_sum_to_one_and_hit_the_right_cell():
    d = torch.tensor([[-0.75, -0.75], [0.75, 0.75], [0.0, 0.0], [0.99, -0.99]])
    cell, w = bilinear_cells(d, 4)
    assert torch.allclose(w.sum(-1), torch.ones(4))
    # the centre of filter cell (0, 0) takes all the weight at its centre
    assert cell[0][w[0].argmax()] == 0 and math.isclose(w[0].max().item(), 1.0)
    assert cell[1][w[1].argmax()] == 15


def test_contconv_matches_a_loop_over_pairs():
    x, v = crowd(12, dtype=torch.float64)
    radius = 4.0
    i, j = brute_pairs(x, radius)
    conv = ContConv(2, 3, kernel=4).double()
    out = conv(v, x, (i, j), radius)
    ref = conv.bias.detach().expand(12, 3).clone()
    w = conv.weight.detach().reshape(16, 2, 3)
    for a, b in zip(i.tolist(), j.tolist()):
        d = ((x[b] - x[a]) / radius).unsqueeze(0)
        cell, bw = bilinear_cells(d, 4)
        win = window((d * d).sum(-1))
        for c, wc in zip(cell[0].tolist(), bw[0].tolist()):
            ref[a] += win[0] * wc * (v[b] @ w[c])
    assert torch.allclose(out.detach(), ref, atol=1e-10)


def test_contconv_is_zero_without_neighbours_and_ignores_far_ones():
    x = torch.tensor([[0.0, 0.0], [100.0, 0.0]])
    conv = ContConv(2, 4)
    empty = (torch.zeros(0, dtype=torch.long), torch.zeros(0, dtype=torch.long))
    out = conv(torch.ones(2, 2), x, empty, 1.0)
    assert torch.allclose(out, conv.bias.expand(2, 4))


def test_particle_net_starts_at_one_stays_in_range_and_has_gradients():
    x, v = crowd(50)
    net = ParticleParameterNet(ParticleNetConfig(channels=(8, 16, 16)))
    pairs = brute_pairs(x, 10 * 0.3)
    f = net(positions=x, velocity=v, pairs=pairs, particle_radius=0.3, velocity_scale=1.0)
    assert f.shape == (50,) and torch.allclose(f, torch.ones(50))
    # after a nudge of the head, the factor moves, stays in (0.2, 1.8) and every layer gets a gradient
    with torch.no_grad():
        net.head.weight.normal_(std=0.3)
    f = net(positions=x, velocity=v, pairs=pairs, particle_radius=0.3, velocity_scale=1.0)
    assert torch.isfinite(f).all() and (f >= 0.2).all() and (f <= 1.8).all() and f.std() > 0
    f.sum().backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    assert net.convs[0].weight.grad.abs().sum() > 0


def test_particle_net_is_translation_invariant_and_float64_gradcheck():
    x, v = crowd(8, dtype=torch.float64)
    net = ParticleParameterNet(ParticleNetConfig(channels=(4, 4))).double()
    with torch.no_grad():
        net.head.weight.normal_()
    pairs = brute_pairs(x, 5.0)
    f1 = net(positions=x, velocity=v, pairs=pairs, particle_radius=0.5, velocity_scale=1.0)
    f2 = net(positions=x + 3.0, velocity=v, pairs=pairs, particle_radius=0.5, velocity_scale=1.0)
    assert torch.allclose(f1, f2)
    vv = v.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda vel: net(positions=x, velocity=vel, pairs=pairs, particle_radius=0.5, velocity_scale=1.0), (vv,))


def test_gather_rows_is_advanced_indexing_with_its_gradient():
    g = torch.Generator().manual_seed(3)
    source = torch.randn(30, 5, generator=g, dtype=torch.float64, requires_grad=True)
    table = torch.randint(0, 30, (12, 7), generator=g)
    weight = torch.randn(12, 7, 5, generator=g, dtype=torch.float64)
    out = gather_rows(source, table)
    assert torch.equal(out, source[table])
    (got,) = torch.autograd.grad((out * weight).sum(), source)
    (ref,) = torch.autograd.grad((source[table] * weight).sum(), source)
    assert torch.equal(got, ref) and got.abs().sum() > 0  # repeated rows accumulate
    assert torch.autograd.gradcheck(lambda s: gather_rows(s, table), (source,))


@pytest.mark.parametrize("n, grad", [(40, True), (40, False), (600, False)])  # 600: the sparse path
def test_eps_and_k_as_one_network_give_both_networks_factors_and_gradients(n, grad):
    x, v = crowd(n, dtype=torch.float64)
    x = x * (n / 40) ** 0.5  # the same density at any n
    a, b = (ParticleParameterNet(ParticleNetConfig(channels=(4, 8, 8))).double() for _ in range(2))
    g = torch.Generator().manual_seed(2)
    with torch.no_grad():
        for p in (*a.parameters(), *b.parameters()):
            p.normal_(std=0.3, generator=g)
    with torch.set_grad_enabled(grad):
        st = pair_stencil(x, brute_pairs(x, 3.0), 3.0, kernel=4)
        assert (st.sparse is not None) == (n >= 500)
        fa, fb = forward_both(a, b, velocity=v, velocity_scale=1.0, stencil=st)
        ra = a(positions=x, velocity=v, particle_radius=0.5, velocity_scale=1.0, stencil=st)
        rb = b(positions=x, velocity=v, particle_radius=0.5, velocity_scale=1.0, stencil=st)
    assert fa.std() > 0.01 and fb.std() > 0.01 and not torch.allclose(fa, fb)
    assert torch.allclose(fa, ra, atol=1e-12) and torch.allclose(fb, rb, atol=1e-12)
    if grad:
        got = torch.autograd.grad((fa * fb).sum(), [*a.parameters(), *b.parameters()])
        ref = torch.autograd.grad((ra * rb).sum(), [*a.parameters(), *b.parameters()])
        for g, r in zip(got, ref):
            assert torch.allclose(g, r, atol=1e-12)


@pytest.mark.parametrize("shape", [(7, 11), (20, 30), (1, 5)])
def test_alpha_net_any_grid_size(shape):
    ny, nx = shape
    v = torch.randn(ny, nx, 2)
    m = torch.rand(ny, nx)
    net = AlphaNet(AlphaNetConfig(channels=(8, 8), alpha_max=2.0))
    a = net(v, m, velocity_scale=1.0)
    assert a.shape == (ny, nx) and torch.allclose(a, torch.zeros_like(a))  # starts without alignment
    with torch.no_grad():
        net.body[-1].weight.normal_(std=5.0)
    a = net(v, m, velocity_scale=1.0)
    assert (a.abs() <= 2.0).all() and a.abs().max() > 0
    f = alignment_force(a, v, m)
    assert f.shape == (ny, nx, 2) and torch.isfinite(f).all()
    f.pow(2).sum().backward()
    assert all(p.grad is not None for p in net.parameters())


def test_laplacian_uses_the_minus_two_stencil():
    # v = (x^2, y^2) in node units: laplacian is (2, 2) inside the grid
    yy, xx = torch.meshgrid(torch.arange(9.0), torch.arange(12.0), indexing="ij")
    v = torch.stack((xx**2, yy**2), -1)
    lap = laplacian(v, 1.0)
    assert torch.allclose(lap[1:-1, 1:-1], torch.full_like(lap[1:-1, 1:-1], 2.0))
    # a constant field has zero laplacian everywhere, edges included
    assert torch.allclose(laplacian(torch.ones(5, 6, 2), 0.5), torch.zeros(5, 6, 2))


def test_divergence_grad_div_and_advection_of_known_fields():
    dx = 0.5
    yy, xx = torch.meshgrid(torch.arange(8.0) * dx, torch.arange(10.0) * dx, indexing="ij")
    v = torch.stack((3 * xx, -yy), -1)  # div = 2 everywhere, grad div = 0
    assert torch.allclose(divergence(v, dx), torch.full((8, 10), 2.0))
    assert torch.allclose(grad_div(v, dx), torch.zeros(8, 10, 2), atol=1e-5)
    w = torch.stack((xx**2, torch.zeros_like(xx)), -1)  # div = 2x, grad div = (2, 0)
    gd = grad_div(w, dx)
    assert torch.allclose(gd[:, 2:-2, 0], torch.full_like(gd[:, 2:-2, 0], 2.0), atol=1e-4)
    adv = advection(v, dx)  # (v.grad)v = (3x * 3, -y * -1) = (9x, y)
    assert torch.allclose(adv, torch.stack((9 * xx, yy), -1), atol=1e-4)
    cond = toner_tu_condition(v, dx)
    assert cond.shape == (8, 10, 8)


@pytest.mark.parametrize("shape", [(3, 7, 9), (12, 5), (1, 6), (6, 2), (1, 1)])
def test_toner_tu_condition_is_its_four_terms_and_torch_gradient_inside(shape):
    v = torch.randn(*shape, 2, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    cond = toner_tu_condition(v, 0.5)
    terms = ((v * v).sum(-1, keepdim=True) * v, grad_div(v, 0.5), laplacian(v, 0.5), advection(v, 0.5))
    assert torch.allclose(cond, torch.cat(terms, -1), atol=1e-12)
    for dim in (-3, -2):  # the written-out derivative is torch.gradient's, to the bit, where that is defined
        for dx, w in ((0.5, v), (0.3, v.float())):
            if v.shape[dim] >= 2:
                assert torch.equal(derivative(w, dim, dx), torch.gradient(w, spacing=dx, dim=dim)[0])
            else:
                assert not derivative(w, dim, dx).any()


@pytest.mark.parametrize("shape", [(6, 9), (13, 4)])
def test_cvae_shapes_kl_and_prior_samples(shape, one_torch_thread):
    ny, nx = shape
    cfg = CVAEConfig(embed=8, hidden=8, latent=2, decoders=3)
    net = ResidualCVAE(cfg)
    v = torch.randn(2, ny, nx, 2)
    m = torch.rand(2, ny, nx)
    x = torch.randn(2, ny, nx, 2)
    out = net(x, v, m, velocity_scale=1.0, generator=torch.Generator().manual_seed(0))
    assert out.recon.shape == (2, ny, nx, 2) and out.mu.shape == (2, 2, ny, nx)
    loss = (out.recon - x).pow(2).mean() + cfg.kl_weight * out.kl(m > 0.5)
    assert torch.isfinite(loss)
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
    untrained = net.sample(v, m, velocity_scale=1.0, generator=torch.Generator().manual_seed(3))
    assert torch.equal(untrained, torch.zeros_like(untrained))  # no residual force before training
    with torch.no_grad():
        net.decoders[-1].weight.normal_(std=0.3)
    s1 = net.sample(v, m, velocity_scale=1.0, generator=torch.Generator().manual_seed(3))
    s2 = net.sample(v, m, velocity_scale=1.0, generator=torch.Generator().manual_seed(3))
    s3 = net.sample(v, m, velocity_scale=1.0, generator=torch.Generator().manual_seed(4))
    assert torch.equal(s1, s2) and not torch.equal(s1, s3)


def test_cvae_learns_to_reconstruct_a_residual(one_torch_thread):
    torch.manual_seed(0)
    net = ResidualCVAE(CVAEConfig(embed=8, hidden=16, latent=2, decoders=2))
    v = torch.randn(4, 8, 8, 2)
    m = torch.ones(4, 8, 8)
    target = 0.5 * v  # a residual that the condition explains
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    first = None
    for _ in range(60):
        out = net(target, v, m, velocity_scale=1.0)
        loss = (out.recon - target).pow(2).mean() + 0.01 * out.kl()
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.3 * first


def test_cvae_decoders_are_independent_and_mixed_by_softmax_weights():
    torch.manual_seed(1)
    net = ResidualCVAE(CVAEConfig(embed=4, hidden=4, latent=2, decoders=3))
    with torch.no_grad():
        net.decoders[-1].weight.normal_()
        net.decoders[-1].bias.normal_()
    v, m = torch.randn(1, 5, 6, 2), torch.ones(1, 5, 6)
    cond = net.condition(v, m, 1.0)
    z = torch.randn(1, 2, 5, 6)
    full = net.decode(z, cond)
    # zeroing decoder 0's output layer changes the mix only by its weighted share
    w = torch.softmax(net.mix(cond), dim=1)  # [1, K, ny, nx]
    outs = net.decoders(torch.cat((z, cond), 1).repeat(1, 3, 1, 1)).reshape(1, 3, 2, 5, 6)
    with torch.no_grad():
        net.decoders[-1].weight[:2] = 0.0
        net.decoders[-1].bias[:2] = 0.0
    without0 = net.decode(z, cond)
    expected = full - (w[:, 0:1] * outs[:, 0]).permute(0, 2, 3, 1)
    assert torch.allclose(without0, expected, atol=1e-5)
    assert torch.allclose(w.sum(1), torch.ones(1, 5, 6))


@pytest.mark.parametrize("relative", [False, True])
def test_contconv_neighbour_table_equals_the_pair_scatter(relative):
    """The batched-matmul path over the neighbour table gives the scatter over pairs' corners,
    values and gradients (features, positions, weights)."""
    from dataclasses import replace as dc_replace

    from crowdflow.mpm.neighbours import neighbour_pairs
    from crowdflow.nn.contconv import pair_stencil
    torch.manual_seed(2)
    x = (torch.rand(60, 2, dtype=torch.float64) * 4).requires_grad_(True)
    f = torch.randn(60, 3, dtype=torch.float64, requires_grad=True)
    conv = ContConv(3, 5, kernel=4).double()
    pairs = neighbour_pairs(x, 1.0)
    outs = []
    for table in (True, False):
        st = pair_stencil(x, pairs, 1.0, kernel=4)
        assert st.basis is not None and st.table.shape[1] == int(torch.bincount(pairs[0]).max())
        if not table:
            st = dc_replace(st, basis=None, table=None)
        y = conv(f, stencil=st, relative=relative, normaliser=1.0 + st.density)
        grads = torch.autograd.grad((y * torch.linspace(-1, 1, 5, dtype=torch.float64)).sum(), (x, f, conv.weight))
        outs.append((y, grads))
    assert torch.allclose(outs[0][0], outs[1][0], atol=1e-12)
    for a, b in zip(outs[0][1], outs[1][1]):
        assert torch.allclose(a, b, atol=1e-10)
    assert float(outs[0][1][0].abs().max()) > 0


@pytest.mark.parametrize("relative", [False, True])
def test_contconv_without_gradients_takes_the_sparse_matrix_and_the_same_sums(relative):
    """Rollouts without gradients (eval, predict, the output map's fit) convolve through one CSR matrix: the
    same values as the neighbour table's batched matmul, with and without neighbours."""
    from crowdflow.mpm.neighbours import neighbour_pairs
    from crowdflow.nn.contconv import pair_stencil
    torch.manual_seed(3)
    from crowdflow.nn.contconv import SPARSE_MIN

    x = torch.rand(SPARSE_MIN, 2, dtype=torch.float64) * 15
    f = torch.randn(SPARSE_MIN, 4, dtype=torch.float64)
    conv = ContConv(4, 6, kernel=4).double()
    pairs = neighbour_pairs(x, 1.0)
    dense = pair_stencil(x, pairs, 1.0, kernel=4)
    with torch.no_grad():
        sparse = pair_stencil(x, pairs, 1.0, kernel=4)
        assert sparse.sparse is not None and sparse.basis is None
        m = sparse.sparse  # a valid CSR matrix: each row's columns sorted and distinct (torch's own check)
        torch.sparse_csr_tensor(m.crow_indices(), m.col_indices(), m.values(), m.shape, check_invariants=True)
        got = conv(f, stencil=sparse, relative=relative, normaliser=1.0 + sparse.density)
        want = conv(f, stencil=dense, relative=relative, normaliser=1.0 + dense.density)
        assert torch.allclose(got, want, atol=1e-12)
        lonely = torch.arange(2.0 * SPARSE_MIN, dtype=torch.float64).reshape(SPARSE_MIN, 2) * 10.0
        empty = pair_stencil(lonely, neighbour_pairs(lonely, 1.0), 1.0, kernel=4)
        assert empty.sparse is not None and empty.i.numel() == 0
        assert torch.allclose(conv(torch.ones(SPARSE_MIN, 4, dtype=torch.float64), stencil=empty, relative=relative),
                              conv.bias.expand(SPARSE_MIN, 6))
        small = pair_stencil(x[:SPARSE_MIN - 1], neighbour_pairs(x[:SPARSE_MIN - 1], 1.0), 1.0, kernel=4)
        assert small.sparse is None and small.basis is not None
