"""Weakly compressible crowd stress (eq. 8-9): G_p = -(4 / dx^2) eps_p V0_p (J_p - 1) I.

The node force is w_ip G_p (x_i - x_p) (eq. 8), the MLS-MPM form of the Cauchy stress
sigma = eps (1 - 1/J) I, so the term is an affine contribution A_p = g_p I.
"""

from __future__ import annotations

import torch

from crowdflow.mpm.forces.base import Contribution, ForceContext


def stress_scale(ctx: ForceContext) -> torch.Tensor:
    """[N] g_p with G_p = g_p I (eq. 9), 0 for particles not alive."""
    def make():
        s = ctx.state
        g = -(4.0 / ctx.scene.grid.dx**2) * ctx.params.eps * s.vol0 * (s.J - 1.0)
        return g if ctx.all_alive else torch.where(ctx.alive, g, torch.zeros_like(g))
    return ctx.shared("stress_scale", make)


def contribution(ctx: ForceContext) -> Contribution:
    g = stress_scale(ctx)
    eye = torch.eye(2, dtype=g.dtype, device=g.device)
    return Contribution(affine=g[:, None, None] * eye)
