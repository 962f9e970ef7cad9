"""The crowd material's stress per particle, from the step's own force terms.

A 2D pressure per particle (positive under compression, mass s-2 with mass = area at density 1):
- weakly compressible part (eq. 9): sigma_p = eps_p (1 - 1 / J_p) I, so p_eps = eps_p (1 / J_p - 1);
  where the repulsion's traction projection is on (eq. 11), the part of it along the contact
  directions is removed, p_eps (1 - tr P_p / 2) with P_p the step's saturated sum of e e^T;
- exponential resistance (eq. 10), as a virial stress: p_rep = sum_p' |f_pp'| |x_p - x_p'| / (4 A_p)
  with A_p = J_p V0_p the particle's current area.
G_p, the neighbour pairs, eq. 10's push and the projection are the functions the step applies
(`crowdflow.mpm.forces.stress`, `crowdflow.mpm.forces.repulsion`), so this is the stress the
step applies, not a second model of it.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from crowdflow.mpm.forces.base import force_context
from crowdflow.mpm.forces.repulsion import alive_pairs, pair_geometry, resistance, saturate
from crowdflow.mpm.forces.stress import stress_scale
from crowdflow.mpm.params import REPULSION, STRESS, MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState


@dataclass(frozen=True)
class ParticleStress:
    """Attributes:
        pressure: [N] total crowd-material pressure (>= 0 compressive), 0 for people not in the scene.
        elastic: [N] the weakly compressible part; resistance: [N] the exponential resistance part.
    """

    pressure: torch.Tensor
    elastic: torch.Tensor
    resistance: torch.Tensor


@torch.no_grad()
def particle_stress(state: ParticleState, scene: Scene, params: MaterialParams) -> ParticleStress:
    """The stress of each particle now (see the module docstring)."""
    ctx = force_context(state, scene, params, 0.0)
    zero = torch.zeros_like(state.J)
    elastic = zero
    if STRESS in params.terms:
        g = stress_scale(ctx)  # G_p = g_p I = -(4/dx^2) eps V0 (J - 1) I, eq. 9
        elastic = -g * scene.grid.dx**2 / (4.0 * state.vol0) / state.J  # eps (1/J - 1) = eps (1 - J) / J
    push_sum = zero
    if REPULSION in params.terms and state.n > 1:
        i, j = alive_pairs(ctx)
        tiny = 1e-4 * float(torch.as_tensor(params.r_a).min().clamp_min(1e-12))
        e, dist = pair_geometry(state.x, i, j, tiny)
        push, contact = resistance(params, i, dist)  # eq. 10 seen from i
        area = (state.J * state.vol0).clamp_min(1e-12)
        push_sum = zero.index_add(0, i, push * dist) / (4.0 * area)
        if STRESS in params.terms:
            ee = e.unsqueeze(-1) * e.unsqueeze(-2) * contact.to(e.dtype)[:, None, None]
            P = saturate(state.x.new_zeros((state.n, 2, 2)).index_add(0, i, ee))
            elastic = elastic * (1.0 - 0.5 * (P[:, 0, 0] + P[:, 1, 1]))
    elastic = torch.where(ctx.alive, elastic, zero)
    push_sum = torch.where(ctx.alive, push_sum, zero)
    return ParticleStress(pressure=elastic + push_sum, elastic=elastic, resistance=push_sum)
