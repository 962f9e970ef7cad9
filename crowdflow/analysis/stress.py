"""The crowd material's stress, per particle and on the grid, from the engine's own stress terms.

Per particle p, a 2D pressure (positive under compression, mass s-2 with mass = area at density 1):
- weakly compressible part (eq. 9): sigma_p = eps_p (1 - 1 / J_p) I, so p_eps = eps_p (1 / J_p - 1);
  where the repulsion's traction projection is on (eq. 11), the part of it along the contact
  directions is removed, p_eps (1 - tr P_p / 2) with P_p the engine's saturated sum of e e^T;
- exponential resistance (eq. 10), as a virial stress: p_rep = sum_p' |f_pp'| |x_p - x_p'| / (4 A_p)
  with A_p = J_p V0_p the particle's current area.
Grid stress = P2G of p_p V0_p / P2G of V0_p (a volume-weighted average), 0 in empty cells.
The engine's own functions give G_p, the neighbour pairs and the projection, so this is the
stress the step applies, not a second model of it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from crowdflow.mpm.forces.base import ForceContext
from crowdflow.mpm.forces.repulsion import alive_pairs, pair_geometry, per_pair, saturate
from crowdflow.mpm.forces.stress import stress_scale
from crowdflow.mpm.params import REPULSION, STRESS, MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.step import alive_now
from crowdflow.mpm.transfer import p2g, stencil

STRESS_UNITS = "mass s-2"  # 2D stress, mass = area at density 1 (kg s-2 for 1 kg m-2)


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
def compute_particle_stress(state: ParticleState, scene: Scene, params: MaterialParams) -> ParticleStress:
    """The stress of each person now (see the module docstring)."""
    alive = alive_now(state)
    mass = torch.where(alive, state.mass, torch.zeros_like(state.mass))
    ctx = ForceContext(state=state, scene=scene, params=params, dt=0.0, st=stencil(state.x, scene.grid),
                       alive=alive, mass=mass, static_p=None)
    zero = torch.zeros_like(state.J)
    elastic = zero
    if STRESS in params.terms:
        g = stress_scale(ctx)  # G_p = g_p I = -(4/dx^2) eps V0 (J - 1) I, eq. 9
        elastic = -g * scene.grid.dx**2 / (4.0 * state.vol0) / state.J  # eps (1/J - 1) = eps (1 - J) / J
    resistance = zero
    if REPULSION in params.terms and state.n > 1:
        i, j = alive_pairs(ctx)
        r_a, r_b, k = per_pair(params.r_a, i), per_pair(params.r_b, i), per_pair(params.k, i)
        tiny = 1e-4 * float(torch.as_tensor(params.r_a).min().clamp_min(1e-12))
        e, dist = pair_geometry(state.x, i, j, tiny)
        d = (dist - 2.0 * r_a) / (2.0 * (r_b - r_a))
        contact = d < 1.0
        push = torch.where(contact, -k * torch.log(d.clamp(params.log_floor, 1.0)), torch.zeros_like(d))
        area = (state.J * state.vol0).clamp_min(1e-12)
        resistance = zero.index_add(0, i, push * dist) / (4.0 * area)
        if STRESS in params.terms:
            ee = e.unsqueeze(-1) * e.unsqueeze(-2) * contact.to(e.dtype)[:, None, None]
            P = saturate(state.x.new_zeros((state.n, 2, 2)).index_add(0, i, ee))
            elastic = elastic * (1.0 - 0.5 * (P[:, 0, 0] + P[:, 1, 1]))
    elastic = torch.where(alive, elastic, zero)
    resistance = torch.where(alive, resistance, zero)
    return ParticleStress(pressure=elastic + resistance, elastic=elastic, resistance=resistance)


@torch.no_grad()
def stress_on_grid(state: ParticleState, scene: Scene, values: torch.Tensor) -> torch.Tensor:
    """[ny, nx] volume-weighted average of per-particle values (0 in empty cells)."""
    alive = alive_now(state).to(state.x.dtype)
    w = (state.vol0 * alive).unsqueeze(-1)
    sums = p2g(stencil(state.x, scene.grid), torch.cat((w, w * values.unsqueeze(-1)), dim=-1))
    vol, num = sums[:, 0], sums[:, 1]
    out = torch.where(vol > 1e-12 * float(w.max().clamp_min(1e-30)), num / vol.clamp_min(1e-30), torch.zeros_like(num))
    return out.reshape(scene.grid.ny, scene.grid.nx)


@torch.no_grad()
def stress_of_model_rollout(fields: xr.Dataset, model_path: Path, *, seed: int = 0) -> np.ndarray:
    """[time, y, x] stress of a learned model rolled out from the first frame of observed fields.

    People are sampled from frame 0 as `predict` does (the model's particle radius), rolled forward
    deterministically (no CVAE residual) to every time of the fields, and their stress is put on
    the fields' grid at each time.
    """
    from crowdflow.io import names as N
    from crowdflow.io.fields import grid_of
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.model import rollout
    from crowdflow.learn.sampling import sample_from_frame

    grid = grid_of(fields)
    ck = load_checkpoint(Path(model_path), grid=grid)
    model = ck.model()
    state = sample_from_frame(fields, 0, radius=ck.scales.radius, seed=seed)
    scene = Scene.build(grid)
    times = fields[N.DIM_TIME].values
    out = [stress_on_grid(state, scene, compute_particle_stress(state, scene, model.material(state)).pressure)]
    for t_next in times[1:]:
        state = rollout(model, state, scene, [float(t_next)], residual=False).state
        ps = compute_particle_stress(state, scene, model.material(state)).pressure
        out.append(stress_on_grid(state, scene, ps))
    return torch.stack(out).numpy().astype(np.float64)
