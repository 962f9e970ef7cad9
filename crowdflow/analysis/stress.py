"""The crowd material's stress, per particle and on the grid.

Per particle: the engine's public `crowdflow.mpm.stress.particle_stress` (eq. 9's weakly
compressible pressure with eq. 11's projection, and eq. 10's resistance as a virial stress).
Grid stress = P2G of p_p V0_p / P2G of V0_p (a volume-weighted average), 0 in empty cells.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import xarray as xr

from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState, alive_now
from crowdflow.mpm.stress import particle_stress
from crowdflow.mpm.transfer import p2g, stencil

STRESS_UNITS = "m2 s-2"  # 2D stress in metres, mass = area at density 1 (kg s-2 per kg m-2 of crowd)


compute_particle_stress = particle_stress  # the stress of each person now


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
