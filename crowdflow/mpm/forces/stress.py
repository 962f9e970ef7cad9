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
    return Contribution(affine=g[:, None, None] * _eye(g))


_EYES: dict = {}


def _eye(like: torch.Tensor) -> torch.Tensor:
    """The 2 x 2 identity in like's dtype and device (made once)."""
    key = (like.dtype, like.device)
    if key not in _EYES:
        _EYES[key] = torch.eye(2, dtype=like.dtype, device=like.device)
    return _EYES[key]
