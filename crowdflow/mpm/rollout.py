"""Time integration, the one loop every caller steps time with: CFL substeps, the finiteness check,
checkpointed blocks, and hooks for what callers add between steps and frames.

`advance` covers one interval (a frame) with as many equal steps as the CFL bound needs and says
how many; `rollout` goes through a list of output times (or n equal frames), observes the grid at
each and lets a hook change the people between frames.
`params` may be a MaterialParams or a callable state -> MaterialParams (NN_eps / NN_k each step).

Hooks:
- `before_substep(state, dt) -> state`: called before every substep (e.g. timed event
  accelerations added to the velocities);
- `observe(state, grid) -> (velocity [ny, nx, 2], mass [ny, nx])`: the field recorded at each output
  time (default: the last step's grid velocity and mass);
- `between(k, state, mass) -> state`: after output time k (not the last), with the observed mass;
  e.g. people entering from an observed frame;
- `grid_force`: grid-force callbacks added in every step (see `crowdflow.mpm.step`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence, Union

import torch
from torch.utils.checkpoint import checkpoint

from crowdflow.errors import BadInput
from crowdflow.mpm.cfl import CFL, MAX_SUBSTEPS, stable_dt, substeps
from crowdflow.mpm.checks import check_inputs, diagnose, is_finite
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import GridState, ParticleState
from crowdflow.mpm.step import GridForce, step_full

Params = Union[MaterialParams, Callable[[ParticleState], MaterialParams]]
BeforeSubstep = Callable[[ParticleState, float], ParticleState]
Observe = Callable[[ParticleState, "GridState | None"], tuple[torch.Tensor, torch.Tensor]]
Between = Callable[[int, ParticleState, torch.Tensor], ParticleState]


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
            step_index: int = 0, check: bool = True, before_substep: BeforeSubstep | None = None,
            max_substeps: int = MAX_SUBSTEPS, steps: int | None = None,
            hold_s: float | None = None) -> Advanced:
    """Advance by `duration` seconds in n equal steps, n = ceil(duration / stable_dt) (or `steps`:
    the count a caller took from the bound of each copy of a tiled scene, see `cfl.stable_dt_tiles`).

    A callable `params` (a learned material) is evaluated at the start and then every substep, or,
    with `hold_s`, again only once `hold_s` seconds have passed since it was last evaluated (operator
    splitting: the material of a frame interval held over its CFL substeps).

    The bound (`crowdflow.mpm.cfl.stable_dt`) is taken from the state and the material at the
    start of the interval: advection, stress and repulsion wave speeds of the (possibly learned,
    per-particle) eps and k, and the goal relaxation.

    Raises:
        NumericalError: a value went non-finite (naming the step, term and particle count) or
            the interval needs more than `max_substeps` substeps (naming the figure).
    """
    p0 = resolve(params, state)
    if check and (bad := check_inputs(state, p0, step_index)) is not None:
        raise bad
    n = substeps(duration, stable_dt(state, scene, p0, cfl=cfl), max_substeps=max_substeps) if steps is None else steps
    dt = duration / n if n else 0.0
    grid = None
    p, held = p0, 0.0
    for k in range(n):
        if k > 0:
            held += dt
            if hold_s is None or held >= hold_s * (1.0 - 1e-6):
                p, held = resolve(params, state), 0.0
        if before_substep is not None:
            state = before_substep(state, dt)
        new, grid = step_full(state, scene, p, dt, grid_force=grid_force)
        if check and not is_finite(new):
            raise diagnose(state, scene, p, dt, step_index + k, new)
        state = new
    return Advanced(state=state, grid=grid, substeps=n)


@dataclass(frozen=True)
class Rollout:
    """A recorded rollout (T output times).

    Attributes:
        velocity: [T, ny, nx, 2] observed grid velocity at each output time (space units s-1).
        mass: [T, ny, nx] observed grid mass then.
        state: particle state after the last output time.
        substeps: [T] steps taken to reach each output time.
        positions: T tensors [N_k, 2] of the positions then (detached; N_k grows where people join).
        alive: T tensors [N_k] bool, who was in the scene then.
    """

    velocity: torch.Tensor
    mass: torch.Tensor
    state: ParticleState
    substeps: list[int]
    positions: list[torch.Tensor]
    alive: list[torch.Tensor]


def last_grid(state: ParticleState, grid: GridState | None, shape: tuple[int, ...]):
    """The default observation: the last step's grid velocity and mass (zeros before any step)."""
    if grid is None:
        return state.x.new_zeros((*shape, 2)), state.x.new_zeros(shape)
    return grid.velocity, grid.mass


def intervals(state: ParticleState, times, frame_dt: float | None, n_frames: int | None) -> list[float]:
    """Seconds from one output time to the next: between `times` (absolute, the first from state.t),
    else n_frames frames of frame_dt."""
    if times is None:
        if frame_dt is None or not (frame_dt > 0):
            raise BadInput(f"frame time {frame_dt} s must be > 0")
        if n_frames is None or n_frames < 1:
            raise BadInput(f"n_frames={n_frames} must be >= 1")
        return [float(frame_dt)] * n_frames
    ts = [float(t) for t in times]
    if not ts:
        raise BadInput("no output times", "give at least one time after the start")
    out = [b - a for a, b in zip([state.t] + ts[:-1], ts)]
    if min(out) < -1e-9:
        raise BadInput(f"output times {ts[0]:g}..{ts[-1]:g} s are not increasing from the start {state.t:g} s",
                       "give increasing times after the start")
    return out


def rollout(state: ParticleState, scene: Scene, params: Params, *, frame_dt: float | None = None,
            n_frames: int | None = None, times=None, grid_force: GridForce | Sequence[GridForce] | None = None,
            cfl: float = CFL, checkpoint_frames: int | None = None, report: Callable[[str], None] | None = None,
            observe: Observe | None = None, between: Between | None = None,
            before_substep: BeforeSubstep | None = None, max_substeps: int = MAX_SUBSTEPS,
            hold_s: float | None = None) -> Rollout:
    """Roll forward to each output time: `times` (absolute, s, increasing) or n_frames of frame_dt.

    Args:
        checkpoint_frames: recompute blocks of this many frames in the backward pass
            (torch.utils.checkpoint), so memory grows with n_frames / block, not n_frames.
        report: called with one line when frames need substeps (e.g. `crowdflow.ui.say`).
        observe, between, before_substep, grid_force: the hooks of the module docstring.
        max_substeps: most substeps one interval may take (more is a NumericalError naming it).
        hold_s: a learned material is evaluated again only after this many seconds (see `advance`).
    """
    ts = intervals(state, times, frame_dt, n_frames)
    shape = scene.grid_shape
    see = observe or (lambda s, g: last_grid(s, g, shape))
    vels, masses, counts, pos, alive = [], [], [], [], []

    def run_block(st: ParticleState, first: int, n_block: int, first_step: int):
        vs, ms, cs, ps, al = [], [], [], [], []
        for k in range(first, first + n_block):
            out = advance(st, scene, params, ts[k], grid_force=grid_force, cfl=cfl,
                          step_index=first_step + sum(cs), before_substep=before_substep,
                          max_substeps=max_substeps, hold_s=hold_s)
            st = out.state
            v, m = see(st, out.grid)
            vs.append(v), ms.append(m), cs.append(out.substeps)
            ps.append(st.x.detach()), al.append(st.alive)
            if between is not None and k + 1 < len(ts):
                st = between(k, st, m.detach())
        return st, torch.stack(vs), torch.stack(ms), cs, ps, al

    block = checkpoint_frames or len(ts)
    frame = steps_done = 0
    while frame < len(ts):
        nb = min(block, len(ts) - frame)
        if checkpoint_frames and torch.is_grad_enabled():
            state, v, m, cs, ps, al = checkpoint(run_block, state, frame, nb, steps_done, use_reentrant=False)
        else:
            state, v, m, cs, ps, al = run_block(state, frame, nb, steps_done)
        vels.append(v), masses.append(m), pos.extend(ps), alive.extend(al)
        counts += cs
        steps_done += sum(cs)
        frame += nb
    if report is not None and max(counts) > 1:
        report(f"substepping: intervals took {min(counts)}-{max(counts)} CFL steps "
               f"({steps_done} steps for {len(ts)} output times)")
    return Rollout(velocity=torch.cat(vels), mass=torch.cat(masses), state=state, substeps=counts,
                   positions=pos, alive=alive)
