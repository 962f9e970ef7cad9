"""The floor of any MPM step: a bare APIC step in plain torch (quadratic B-spline P2G + G2P with
the affine term; no forces, no walls, no stencil reuse), about one particle per cell.

`bench engine` measures it in the same process as the engine, so a step's cost is a ratio that
holds across machines and loads (the floor pays what every transfer-based step pays).
"""

from __future__ import annotations

import time

import torch


def floor_case(n: int, *, seed: int = 0):
    """(step, x, v, C): a bare APIC step of n particles at about one per cell of a square grid."""
    side = max(4, int(n**0.5) + 4)
    g = torch.Generator().manual_seed(seed)
    x = 2 + torch.rand(n, 2, generator=g) * (side - 4)
    v = torch.randn(n, 2, generator=g) * 0.1
    C = torch.zeros(n, 2, 2)
    m = torch.ones(n)
    dx, dt = 1.0, 0.02
    off = torch.tensor([[i, j] for i in range(3) for j in range(3)], dtype=x.dtype)

    def step(x, v, C):
        base = (x / dx - 0.5).floor()
        fx = x / dx - base
        w = [0.5 * (1.5 - fx) ** 2, 0.75 - (fx - 1) ** 2, 0.5 * (fx - 0.5) ** 2]
        W = torch.stack([w[i][:, 0] * w[j][:, 1] for i in range(3) for j in range(3)], 1)  # [N, 9]
        node = base.long()[:, None, :] + off.long()[None]
        idx = (node[..., 1] * side + node[..., 0]).reshape(-1)
        d = (off[None] - fx[:, None, :]) * dx  # [N, 9, 2]
        mom = (m[:, None, None] * (v[:, None, :] + torch.einsum("nab,nkb->nka", C, d))) * W[..., None]
        gm = torch.zeros(side * side).index_add_(0, idx, (W * m[:, None]).reshape(-1))
        gp = torch.zeros(side * side, 2).index_add_(0, idx, mom.reshape(-1, 2))
        gv = gp / gm.clamp_min(1e-9)[:, None]
        nv = gv[idx].reshape(n, 9, 2)
        v2 = (W[..., None] * nv).sum(1)
        C2 = 4 / dx**2 * torch.einsum("nk,nka,nkb->nab", W, nv, d)
        return x + dt * v2, v2, C2

    return step, x, v, C


def time_floor(n: int, steps: int) -> list[float]:
    """Seconds of each of `steps` bare APIC steps of n particles (after a warm-up)."""
    step, x, v, C = floor_case(n)
    with torch.no_grad():
        for _ in range(3):
            step(x, v, C)
        out = []
        for _ in range(steps):
            t0 = time.perf_counter()
            step(x, v, C)
            out.append(time.perf_counter() - t0)
    return out
