"""The engine's small-N and large-N code paths compute the same step (and the same gradients).

Below `SMALL_N` particles the transfers are batched matrix products and below `SMALL` pairs the
repulsion is one gather and one scatter; above, everything goes one component at a time. Forcing
either path on the same crowd must give the same numbers to float64 round-off.
"""

import pytest
import torch

from crowdflow.mpm import transfer
from crowdflow.mpm.forces import Contribution
from crowdflow.mpm.forces import repulsion
from crowdflow.mpm.step import p2g_with_forces, step_full
from crowdflow.mpm.testing import bench_case, crowd_params


def crowd(n=60, seed=0):
    state, scene, params = bench_case(n, per_cell=2.0, dtype=torch.float64)
    return state, scene, params


def both_paths(monkeypatch, fn):
    """fn() on the small paths, then on the large ones."""
    small = fn()
    monkeypatch.setattr(transfer, "SMALL_N", 0)
    monkeypatch.setattr(repulsion, "SMALL", 0)
    return small, fn()


def test_transfers_agree_on_both_paths(monkeypatch):
    state, scene, _ = crowd()
    g = torch.Generator().manual_seed(1)
    C = torch.randn(state.n, 2, 2, dtype=torch.float64, generator=g)
    force = torch.randn(state.n, 2, dtype=torch.float64, generator=g)
    affine = torch.randn(state.n, 2, 2, dtype=torch.float64, generator=g)
    s = state.replace(C=C)
    gv = torch.randn(scene.grid.n_cells, 2, dtype=torch.float64, generator=g)

    def run():
        st = transfer.stencil(s.x, scene.grid)
        m, p = p2g_with_forces(st, s, s.mass, Contribution(force=force, affine=affine), 0.01)
        v, Cn = transfer.g2p_affine(st, gv, scene.grid.dx)
        return m, p, v, Cn, transfer.g2p(st, gv), st.offset

    small, large = both_paths(monkeypatch, run)
    assert transfer.stencil(s.x, scene.grid).basis is None  # the large path really ran
    for a, b in zip(small, large):
        torch.testing.assert_close(a, b, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("per_particle", [False, True])
def test_steps_and_gradients_agree_on_both_paths(monkeypatch, per_particle):
    state, scene, _ = crowd()
    eps = torch.full((state.n,), 2.0, dtype=torch.float64) if per_particle else torch.tensor(2.0, dtype=torch.float64)
    k = torch.linspace(0.03, 0.07, state.n, dtype=torch.float64) if per_particle else torch.tensor(0.05, dtype=torch.float64)

    def run():
        e, kk = eps.clone().requires_grad_(True), k.clone().requires_grad_(True)
        v0 = state.v.clone().requires_grad_(True)
        p = crowd_params(dtype=torch.float64).replace(eps=e, k=kk)
        s, loss = state.replace(v=v0), 0.0
        for _ in range(3):
            s, grid = step_full(s, scene, p, 0.02)
            loss = loss + (grid.velocity ** 2).sum()
        loss.backward()
        return s.x, s.v, s.C, s.J, e.grad, kk.grad, v0.grad

    small, large = both_paths(monkeypatch, run)
    assert bool(small[5].abs().sum() > 0)  # the repulsion acts (k has a gradient)
    for a, b in zip(small, large):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-10)
