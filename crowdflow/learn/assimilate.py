"""The particle state at the last observed frame, estimated from the K frames before it (nudging).

People sampled from one frame start with C = 0, J = 1, velocities by G2P and nobody in cells
below the occupied-cell threshold: their P2G is a smoothed, partly empty copy of the frame, and
a rollout from them starts off the observation. `estimate_state` instead starts K - 1 frames
earlier and runs the model through the history, nudging the people towards each observed frame
(Newtonian relaxation, as in data assimilation):

    for each observed frame f of the window (after the first):
        state <- rollout(model, state, scene, [t_f])            # the model's own step (C, J follow)
        people in cells the frame shows empty leave              # below the occupied-cell threshold
        people the frame shows where the model has nobody join   # sample_entries over the whole view
        v_p <- v_p + gain G2P(dv),  C_p <- C_p + gain G2P_C(dv)  # dv = v_obs - P2G(v_p) on covered nodes

and at the end frame the correction is applied in full, `final_iterations` times (the fixed point
v_p <- v_p + G2P(v_obs - P2G(v_p)) of `sampling.refine_velocities`), so the state's P2G gives back
the frame it ends at while positions, C and J carry the model's history. Time advances only
through `crowdflow.learn.model.rollout`, one observed frame interval per call.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.learn.model import CrowdMPM, join, rollout
from crowdflow.learn.sampling import (default_threshold, grid_velocity, occupied_cells, reference_mass,
                                      refine_velocities, sample_entries, sample_from_frame)
from crowdflow.mpm.grid import GridSpec
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.transfer import g2p_affine, p2g, stencil, velocity_from_momentum

DEFAULT_K = 10  # observed frames (the SimVP-style row's input length)
DEFAULT_GAIN = 0.5  # share of the grid misfit corrected after each observed frame
FINAL_ITERATIONS = 3  # full corrections at the end frame
COVERED = 0.05
PRUNE = 1.0  # people leave cells below this share of the sampling threshold


@dataclass(frozen=True, kw_only=True)
class Assimilation:
    """How the state is estimated.

    Attributes:
        k: observed frames used (the end frame and the k - 1 before it; fewer where the video starts later).
        gain: nudging gain in [0, 1] after each frame of the window before the end frame.
        final_iterations: full corrections at the end frame (0: none).
        fill: people join where a frame shows crowd and the model has nobody (anywhere in the view).
    """

    k: int = DEFAULT_K
    gain: float = DEFAULT_GAIN
    final_iterations: int = FINAL_ITERATIONS
    fill: bool = True

    def check(self) -> Assimilation:
        if self.k < 1:
            raise BadInput(f"assimilation window k = {self.k} must be >= 1", "use k = 10 (the SimVP row's input)")
        if not 0.0 <= self.gain <= 1.0:
            raise BadInput(f"nudging gain {self.gain} must be in [0, 1]", "use a gain of 0.5")
        if self.final_iterations < 0:
            raise BadInput(f"final_iterations {self.final_iterations} must be >= 0")
        return self

    def to_params(self) -> dict:
        return {"k": self.k, "gain": self.gain, "final_iterations": self.final_iterations, "fill": self.fill}


ASSIMILATION_KEY = "assimilation"  # where a checkpoint's train_params keep the Assimilation


def assimilation_of(train_params: dict) -> Assimilation:
    """The Assimilation a model was trained with (the defaults for a checkpoint that has none)."""
    p = dict(train_params.get(ASSIMILATION_KEY) or {})
    known = {"k", "gain", "final_iterations", "fill"}
    return Assimilation(**{k: v for k, v in p.items() if k in known}).check()


def nudge(state: ParticleState, observed: torch.Tensor, grid: GridSpec, *, gain: float,
          iterations: int = 1) -> ParticleState:
    """Move the people's velocities (and C) towards an observed grid velocity.

    Args:
        state: the people.
        observed: [ny, nx, 2] observed velocity (0 where unknown).
        grid: the grid.
        gain: share of the misfit corrected per iteration.
        iterations: corrections applied one after another.

    Returns:
        the state with v_p += gain G2P(dv) and C_p += gain G2P_C(dv) (eq. 5-6's gather of the grid misfit
        dv = v_obs - P2G(m v) / P2G(m) on nodes the alive people cover).
    """
    if state.n == 0 or gain <= 0 or iterations <= 0:
        return state
    st = stencil(state.x, grid)
    mass = torch.where(state.alive, state.mass, torch.zeros_like(state.mass)).unsqueeze(-1)
    node_mass = p2g(st, mass)[:, 0]
    covered = (node_mass > COVERED * float(state.mass.max())).unsqueeze(-1)
    target = observed.to(dtype=state.v.dtype, device=state.x.device).reshape(-1, 2)
    v, C = state.v, state.C
    alive = state.alive.unsqueeze(-1)
    for _ in range(iterations):  # whole-field corrections, not a loop over particles
        model = velocity_from_momentum(p2g(st, mass * v), node_mass)
        dv = torch.where(covered, target - model, torch.zeros_like(target))
        dvp, dC = g2p_affine(st, dv, grid.dx)
        v = torch.where(alive, v + gain * dvp, v)
        C = torch.where(alive.unsqueeze(-1), C + gain * dC, C)
    return state.replace(v=v, C=C)


def window(end_frame: int, k: int, valid: np.ndarray) -> list[int]:
    """The observed frames of the window ending at end_frame (at most k, end_frame last)."""
    first = max(0, end_frame - k + 1)
    return [f for f in range(first, end_frame + 1) if valid[f] or f == end_frame]


def estimate_state(model: CrowdMPM, fields: xr.Dataset, scene: Scene, *, end_frame: int, k: int = DEFAULT_K,
                   gain: float = DEFAULT_GAIN, final_iterations: int = FINAL_ITERATIONS, fill: bool = True,
                   radius: float | None = None, threshold: float | None = None, walkable=None, seed: int = 0,
                   ref_mass: float | None = None, velocity: torch.Tensor | None = None,
                   valid: np.ndarray | None = None) -> ParticleState:
    """The people at fields.time[end_frame], estimated from the frames end_frame - k + 1 .. end_frame.

    Args:
        model: the trained (or untrained) CrowdMPM; its deterministic part runs the history.
        fields: observed fields (u, v, mass; occupancy where a mask was used); only frames <= end_frame are read.
        scene: the engine scene on the fields' grid.
        end_frame: index of the last observed frame (the prediction starts there).
        k: observed frames used (1: sample the end frame alone and correct it).
        gain: nudging gain after each frame before the end frame.
        final_iterations: full corrections at the end frame.
        fill: people join where a frame shows crowd and the model has nobody.
        radius: particle radius (default the model's).
        threshold, seed, ref_mass: as in `sampling.sample_from_frame`.
        walkable: where people may be placed (None: wherever the frames show crowd, the scene's walls
            then keep them in; on the demo's validation frames restricting the people to the walkable
            area raised the first predicted frame's Errvel from 8.9 to 13.0 (px/s)^2: the flow shows fast
            people at the exit and along walls, partly outside the polygon).
        velocity: [T, ny, nx, 2] the fields' velocity with NaN as 0 (computed where None).
        valid: [T] bool, frames that are observed (default: frames with a finite velocity).

    Returns:
        the people at t = fields.time[end_frame] (on the model's device); none where the window shows no crowd.
    """
    Assimilation(k=k, gain=gain, final_iterations=final_iterations, fill=fill).check()
    n = fields.sizes[N.DIM_TIME]
    if not 0 <= end_frame < n:
        raise BadInput(f"frame {end_frame} is outside the fields (0..{n - 1})")
    grid = grid_of(fields)
    if grid.shape != scene.grid.shape:
        raise BadInput(f"the scene's grid {scene.grid.shape} is not the fields' {grid.shape}",
                       "build the scene on the fields' grid")
    r = float(model.scales.radius if radius is None else radius)
    ref = reference_mass(fields.isel({N.DIM_TIME: slice(0, end_frame + 1)})) if ref_mass is None else ref_mass
    times = np.asarray(fields[N.DIM_TIME].values, dtype=float)
    if valid is None:
        u = np.asarray(fields[N.VAR_U].values[: end_frame + 1])
        valid = np.concatenate((np.isfinite(u).reshape(len(u), -1).any(-1), np.zeros(n - end_frame - 1, bool)))
    device = next(model.parameters(), torch.empty(0)).device

    def observed(f: int) -> torch.Tensor:
        return velocity[f] if velocity is not None else torch.as_tensor(grid_velocity(fields, f), dtype=torch.float32)

    frames = window(end_frame, k, np.asarray(valid))
    sample_threshold = default_threshold(fields) if threshold is None else threshold
    sample = dict(radius=r, threshold=sample_threshold, ref_mass=ref, walkable=walkable)
    with torch.no_grad():
        state = sample_from_frame(fields, frames[0], seed=seed, **sample)
        state = refine_velocities(state, observed(frames[0]).numpy(), grid, iterations=final_iterations)
        state = state.to(device=device)
        for f in frames[1:]:
            if state.n:
                state = rollout(model, state, scene, torch.tensor([times[f]], dtype=torch.float64),
                                residual=False).state
            else:
                state = state.replace(t=float(times[f]))
            if fill:
                state = drop_gone(prune(state, fields, f, grid, threshold=PRUNE * sample_threshold, ref_mass=ref))
                state = join_missing(state, fields, f, grid, seed=seed, **sample)
            if f != end_frame:
                state = nudge(state, observed(f), grid, gain=gain)
        if fill and len(frames) == 1:
            state = join_missing(state, fields, end_frame, grid, seed=seed, **sample)
        state = nudge(state, observed(end_frame), grid, gain=1.0, iterations=final_iterations)
    return drop_gone(state)


def join_missing(state: ParticleState, fields: xr.Dataset, f: int, grid: GridSpec, *, seed: int, **sample) -> ParticleState:
    """People join where frame f shows crowd and the model's people have (almost) no mass."""
    from crowdflow.learn.model import observe

    _, mass = observe(state, grid)
    band = max(grid.nx, grid.ny)  # the whole view: in a history, holes open anywhere
    new = sample_entries(fields, f, mass.cpu().numpy(), band_cells=band, seed=seed, **sample)
    if new.n == 0:
        return state
    new = new.to(device=state.x.device)
    if state.n == 0:
        return new.replace(t=state.t)
    return join(state, new)


def prune(state: ParticleState, fields: xr.Dataset, f: int, grid: GridSpec, *, threshold: float,
          ref_mass: float) -> ParticleState:
    """People standing in cells frame f shows without crowd leave (the cells `sample_from_frame` leaves empty)."""
    if state.n == 0:
        return state
    cells = torch.as_tensor(occupied_cells(fields, f, threshold=threshold, ref_mass=ref_mass), device=state.x.device)
    col = torch.floor((state.x[:, 0] - grid.x0) / grid.dx).long().clamp(0, grid.nx - 1)
    row = torch.floor((state.x[:, 1] - grid.y0) / grid.dx).long().clamp(0, grid.ny - 1)
    return state.replace(alive=state.alive & cells[row, col])


def drop_gone(state: ParticleState) -> ParticleState:
    """Only the people alive now (the ones who left or never entered are no part of a start state)."""
    if state.n == 0 or bool(state.alive.all()):
        return state
    keep = state.alive
    names = ("x", "v", "C", "J", "mass", "vol0", "radius", "alive", "left", "entry_time")
    return state.replace(neighbours=None, **{name: getattr(state, name)[keep] for name in names})
