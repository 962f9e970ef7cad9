"""Time integration over frames: CFL substeps, the finiteness check, checkpointed blocks.

`advance` covers one interval (a frame) with as many equal steps as the CFL bound needs and says
how many; `rollout` records the grid velocity at every frame for losses against observed fields.
`params` may be a MaterialParams or a callable state -> MaterialParams (NN_eps / NN_k each step).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence, Union

import torch
from torch.utils.checkpoint import checkpoint

from crowdflow.errors import BadInput
from crowdflow.mpm.cfl import CFL, stable_dt, substeps
from crowdflow.mpm.checks import check_inputs, diagnose, is_finite
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import GridState, ParticleState
from crowdflow.mpm.step import GridForce, step_full

Params = Union[MaterialParams, Callable[[ParticleState], MaterialParams]]


def resolve(params: Params, state: ParticleState) -> MaterialParams:
    return params(state) if callable(params) else params


@dataclass(frozen=True)
class Advanced:
    """Result of `advance`: the state after the interval, the last grid, the substeps taken."""

    state: ParticleState
    grid: GridState | None
    substeps: int


def advance(state: ParticleState, scene: Scene, params: Params, duration: float, *,
            grid_force: GridForce | Sequence[GridForce] | None = None, cfl: float = CFL,
            step_index: int = 0, check: bool = True) -> Advanced:
    """Advance by `duration` seconds in n equal steps, n = ceil(duration / stable_dt).

    Raises:
        NumericalError: a value went non-finite (naming the step, term and particle count) or
            the frame needs more than 100000 substeps.
    """
    p0 = resolve(params, state)
    if check and (bad := check_inputs(state, p0, step_index)) is not None:
        raise bad
    n = substeps(duration, stable_dt(state, scene, p0, cfl=cfl))
    dt = duration / n if n else 0.0
    grid = None
    for k in range(n):
        p = p0 if k == 0 else resolve(params, state)
        new, grid = step_full(state, scene, p, dt, grid_force=grid_force)
        if check and not is_finite(new):
            raise diagnose(state, scene, p, dt, step_index + k, new)
        state = new
    return Advanced(state=state, grid=grid, substeps=n)


@dataclass(frozen=True)
class Rollout:
    """A recorded rollout.

    Attributes:
        velocity: [T, ny, nx, 2] grid velocity at the end of each frame (space units s-1).
        mass: [T, ny, nx] grid mass at the end of each frame.
        state: particle state after the last frame.
        substeps: [T] steps taken per frame.
    """

    velocity: torch.Tensor
    mass: torch.Tensor
    state: ParticleState
    substeps: list[int]


def rollout(state: ParticleState, scene: Scene, params: Params, *, frame_dt: float, n_frames: int,
            grid_force: GridForce | Sequence[GridForce] | None = None, cfl: float = CFL,
            checkpoint_frames: int | None = None, report: Callable[[str], None] | None = None) -> Rollout:
    """Roll forward n_frames frames of frame_dt seconds from `state`.

    Args:
        checkpoint_frames: recompute blocks of this many frames in the backward pass
            (torch.utils.checkpoint), so memory grows with n_frames / block, not n_frames.
        report: called with one line when frames need substeps (e.g. `crowdflow.ui.say`).
    """
    if not (frame_dt > 0):
        raise BadInput(f"frame time {frame_dt} s must be > 0")
    if n_frames < 1:
        raise BadInput(f"n_frames={n_frames} must be >= 1")
    ny, nx = scene.grid.shape
    vels, masses, counts = [], [], []
    steps_done = 0

    def run_block(st: ParticleState, n_block: int, first_step: int):
        vs, ms, cs = [], [], []
        for _ in range(n_block):
            out = advance(st, scene, params, frame_dt, grid_force=grid_force, cfl=cfl,
                          step_index=first_step + sum(cs))
            st = out.state
            if out.grid is None:
                vs.append(st.x.new_zeros((ny, nx, 2)))
                ms.append(st.x.new_zeros((ny, nx)))
            else:
                vs.append(out.grid.velocity)
                ms.append(out.grid.mass)
            cs.append(out.substeps)
        return st, torch.stack(vs), torch.stack(ms), cs

    block = checkpoint_frames or n_frames
    frame = 0
    while frame < n_frames:
        nb = min(block, n_frames - frame)
        if checkpoint_frames and torch.is_grad_enabled():
            state, v, m, cs = checkpoint(run_block, state, nb, steps_done, use_reentrant=False)
        else:
            state, v, m, cs = run_block(state, nb, steps_done)
        vels.append(v)
        masses.append(m)
        counts += cs
        steps_done += sum(cs)
        frame += nb
    if report is not None and max(counts) > 1:
        report(f"substepping: frames of {frame_dt:g} s took {min(counts)}-{max(counts)} CFL steps "
               f"({steps_done} steps for {n_frames} frames)")
    return Rollout(velocity=torch.cat(vels), mass=torch.cat(masses), state=state, substeps=counts)
