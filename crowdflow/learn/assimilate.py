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
        v_p <- v_p + gain G2P(dv),  C_p <- C_p + gain G2P_C(dv)  # dv = v_obs - observe(state) on covered nodes

where `observe` is the engine's APIC P2G of m (v + C (x_i - x_p)), the field the next step starts
from. At the end frame the correction is applied in full, `final_iterations` times, so the state's
field gives back the frame it ends at (on the demo's validation frames to 0.13 (px/s)^2, against
1.2 with P2G of v alone) while positions, C and J carry the model's history. Time advances only
through `crowdflow.learn.model.rollout`, one observed frame interval per call.

`settle` (off by default) can then correct the end state through one force-free step of the engine,
so that the step's transport (round trip, walls, move) gives back the end frame: on the demo's
validation frames it lowered the first predicted frame's error from 9.6 to 8.4 (px/s)^2 (persistence
2.4), but where the model's transport is the truth (a state rolled out by the model itself) it turns a
first-frame error 14x below persistence's into persistence's: it makes the start aim at persistence.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import torch
import xarray as xr

from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of
from crowdflow.learn.desired import start_speeds
from crowdflow.learn.model import CrowdMPM, join, observe, rollout
from crowdflow.learn.sampling import (default_threshold, grid_velocities, grid_velocity, occupied_cells,
                                      reference_mass, sample_entries, sample_from_frame)
from crowdflow.io.grid import GridSpec
from crowdflow.mpm import rollout as engine
from crowdflow.mpm.boundary import grid_boundary
from crowdflow.mpm.params import MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import PER_PARTICLE, ParticleState
from crowdflow.mpm.transfer import g2p_affine, stencil

DEFAULT_K = 10  # observed frames (the SimVP-style row's input length)
DEFAULT_GAIN = 0.5  # share of the grid misfit corrected after each observed frame
FINAL_ITERATIONS = 3  # full corrections at the end frame
COVERED = 0.05
PRUNE = 1.0  # people leave cells below this share of the sampling threshold
SETTLE = 0  # corrections of the end state through one force-free step (`settle`; off, see there)


@dataclass(frozen=True, kw_only=True)
class Assimilation:
    """How the state is estimated.

    Attributes:
        k: observed frames used (the end frame and the k - 1 before it; fewer where the video starts later).
        gain: nudging gain in [0, 1] after each frame of the window before the end frame.
        final_iterations: full corrections at the end frame (0: none).
        fill: people join where a frame shows crowd and the model has nobody (anywhere in the view).
        settle: corrections of the end state so that one force-free step gives back the end frame (0: none).
    """

    k: int = DEFAULT_K
    gain: float = DEFAULT_GAIN
    final_iterations: int = FINAL_ITERATIONS
    fill: bool = True
    settle: int = SETTLE

    def check(self) -> Assimilation:
        if self.k < 1:
            raise BadInput(f"assimilation window k = {self.k} must be >= 1", "use k = 10 (the SimVP row's input)")
        if not 0.0 <= self.gain <= 1.0:
            raise BadInput(f"nudging gain {self.gain} must be in [0, 1]", "use a gain of 0.5")
        if self.final_iterations < 0:
            raise BadInput(f"final_iterations {self.final_iterations} must be >= 0")
        if self.settle < 0:
            raise BadInput(f"settle {self.settle} must be >= 0", f"use settle = {SETTLE}")
        return self

    def to_params(self) -> dict:
        return {"k": self.k, "gain": self.gain, "final_iterations": self.final_iterations, "fill": self.fill,
                "settle": self.settle}


ASSIMILATION_KEY = "assimilation"  # where a checkpoint's train_params keep the Assimilation


def assimilation_of(train_params: dict) -> Assimilation:
    """The Assimilation a model was trained with (the defaults for a checkpoint that has none)."""
    p = dict(train_params.get(ASSIMILATION_KEY) or {})
    known = {"k", "gain", "final_iterations", "fill", "settle"}
    return Assimilation(**{k: v for k, v in p.items() if k in known}).check()


def nudge(state: ParticleState, observed: torch.Tensor, grid: GridSpec, *, gain: float,
          iterations: int = 1, tiles: int = 1) -> ParticleState:
    """Move the people's velocities (and C) towards an observed grid velocity.

    Args:
        state: the people.
        observed: [ny, nx, 2] observed velocity (0 where unknown); [B, ny, nx, 2] on `tiles` = B
            copies of the grid (people on copy state.tile), each copy nudged towards its own.
        grid: the grid.
        gain: share of the misfit corrected per iteration.
        iterations: corrections applied one after another.
        tiles: copies of the grid the people live on.

    Returns:
        the state with v_p += gain G2P(dv) and C_p += gain G2P_C(dv) (eq. 5-6's gather of the grid misfit
        dv = v_obs - observe(state) (the APIC P2G) on nodes the alive people cover).
    """
    if state.n == 0 or gain <= 0 or iterations <= 0:
        return state
    st = stencil(state.x, grid, state.tile if tiles > 1 else None, tiles)
    _, node_mass = observe(state, grid, tiles)
    if tiles > 1:  # each copy's own largest mass
        top = state.mass.new_zeros(tiles).scatter_reduce(0, state.tile, state.mass, "amax", include_self=False)
        covered = (node_mass.reshape(tiles, -1) > COVERED * top[:, None]).reshape(-1, 1)
    else:
        covered = (node_mass.reshape(-1) > COVERED * float(state.mass.max())).unsqueeze(-1)
    target = observed.to(dtype=state.v.dtype, device=state.x.device).reshape(-1, 2)
    alive = state.alive.unsqueeze(-1)
    for _ in range(iterations):  # whole-field corrections, not a loop over particles
        model, _ = observe(state, grid, tiles)  # APIC P2G: the field the next step starts from
        dv = torch.where(covered, target - model.reshape(-1, 2), torch.zeros_like(target))
        dvp, dC = g2p_affine(st, dv, grid.dx)
        state = state.replace(v=torch.where(alive, state.v + gain * dvp, state.v),
                              C=torch.where(alive.unsqueeze(-1), state.C + gain * dC, state.C))
    return state


def free_params(model: CrowdMPM, state: ParticleState) -> MaterialParams:
    """No material force (no stress, no repulsion), the model's wall damping gamma (eq. 4)."""
    return MaterialParams.uniform(eps=0.0, k=0.0, r_a=1.0, r_b=2.0, dtype=state.x.dtype, device=state.x.device,
                                  gamma=model.variant.material.gamma, terms=())


def free_step(model: CrowdMPM, state: ParticleState, scene: Scene, dt: float) -> torch.Tensor:
    """[ny, nx, 2] the field the people show after dt s of the engine's loop without any force.

    What remains of a step is its transport: the APIC round trip P2G -> G2P (eq. 2, 5-6), the wall
    boundary (eq. 4), the move, the wall projection and the exits. The state is not advanced.
    """
    free = dataclasses.replace(scene, body_forces=())
    out = engine.advance(state, free, free_params(model, state), dt, cfl=model.variant.train.max_substep_cfl)
    return observe(out.state, scene.grid)[0]


def settle(model: CrowdMPM, state: ParticleState, observed: torch.Tensor, scene: Scene, dt: float, *,
           iterations: int) -> ParticleState:
    """Correct v and C so that one force-free step of dt gives back the observed field.

    Each step's transport loses part of the field: on the demo's validation frames one force-free
    step took a state whose APIC P2G matched its frame to 0.13 (px/s)^2 to 3.7 off that frame, more
    than the 2.2 by which the next frame differs from it (persistence); the loss is the same at
    1.6, 6 and 25 people per cell (the round trip alone: 0.82, 0.89, 0.85), so more particles do not
    remove it. Iterating v_p <- v_p + G2P(dv), C_p <- C_p + G2P_C(dv) with dv = v_obs - free_step(state)
    on covered nodes (the misfit of the rollout's own map, with G2P as its approximate inverse) leaves
    what the forces change in the first step as the model's forecast of it.

    Args:
        observed: [ny, nx, 2] the observed field at state.t (0 where unknown).
        dt: the step to the next frame (s).
        iterations: corrections (0: the state as it is).
    """
    if state.n == 0 or iterations <= 0 or not dt > 0:
        return state
    grid = scene.grid
    st = stencil(state.x, grid)
    _, node_mass = observe(state, grid)
    covered = (node_mass.reshape(-1) > COVERED * float(state.mass.max())).unsqueeze(-1)
    target = observed.to(dtype=state.v.dtype, device=state.x.device).reshape(-1, 2)
    target = grid_boundary(target, scene, model.variant.material.gamma)  # no step keeps a flow into a wall
    alive = state.alive.unsqueeze(-1)
    for _ in range(iterations):  # whole-field corrections, not a loop over particles
        dv = torch.where(covered, target - free_step(model, state, scene, dt).reshape(-1, 2), torch.zeros_like(target))
        dvp, dC = g2p_affine(st, dv, grid.dx)
        state = state.replace(v=torch.where(alive, state.v + dvp, state.v),
                              C=torch.where(alive.unsqueeze(-1), state.C + dC, state.C))
    return state


def window(end_frame: int, k: int, valid: np.ndarray) -> list[int]:
    """The observed frames of the window ending at end_frame (at most k, end_frame last)."""
    first = max(0, end_frame - k + 1)
    return [f for f in range(first, end_frame + 1) if valid[f] or f == end_frame]


def estimate_state(model: CrowdMPM, fields: xr.Dataset, scene: Scene, *, end_frame: int, k: int = DEFAULT_K,
                   gain: float = DEFAULT_GAIN, final_iterations: int = FINAL_ITERATIONS, fill: bool = True,
                   radius: float | None = None, threshold: float | None = None, walkable=None, seed: int = 0,
                   ref_mass: float | None = None, velocity: torch.Tensor | None = None,
                   valid: np.ndarray | None = None, settle_iterations: int = SETTLE) -> ParticleState:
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
        settle_iterations: corrections of the end state through one force-free step of the frame
            interval (`settle`), after the end frame's nudging.

    Returns:
        the people at t = fields.time[end_frame] (on the model's device); none where the window shows no crowd.
    """
    Assimilation(k=k, gain=gain, final_iterations=final_iterations, fill=fill, settle=settle_iterations).check()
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
    with torch.no_grad(), model.speeds(grid, start_speeds(model.variant, fields, [end_frame])):
        state = sample_from_frame(fields, frames[0], seed=seed, **sample)
        state = nudge(state, observed(frames[0]), grid, gain=1.0, iterations=final_iterations).to(device=device)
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
        state = settle(model, drop_gone(state), observed(end_frame), scene, frame_interval(times),
                       iterations=settle_iterations)
    return drop_gone(state)


def estimate_states(model: CrowdMPM, fields: xr.Dataset, scene: Scene, *, end_frames, seeds, ref_masses,
                    k: int = DEFAULT_K, gain: float = DEFAULT_GAIN, final_iterations: int = FINAL_ITERATIONS,
                    fill: bool = True, radius: float | None = None, threshold: float | None = None,
                    walkable=None, settle_iterations: int = SETTLE, velocity: torch.Tensor | None = None,
                    valid: np.ndarray | None = None) -> list[ParticleState]:
    """`estimate_state` at every frame of end_frames, the windows of many starts run as copies of the scene.

    Starts whose windows have the same relative frame times share the engine calls: their people
    live on copies of the scene (`crowdflow.learn.batch`), each copy taking the CFL substeps its
    own people need (`crowdflow.learn.batch.advance_copies`), its own prune, joins and nudges, so
    each start's people are those `estimate_state` gives it alone (to float rounding).

    Args:
        end_frames: [S] the last observed frame of each start; seeds: [S] its seed; ref_masses: [S]
            its reference cell mass (`sampling.reference_mass` of its frames up to it).
        velocity, valid: as `estimate_state` ([T, ny, nx, 2] with NaN as 0; [T] bool observed frames).
        the rest: as `estimate_state`.

    Returns:
        S states, the people at fields.time[end_frames[i]] (on the model's device).
    """
    Assimilation(k=k, gain=gain, final_iterations=final_iterations, fill=fill, settle=settle_iterations).check()
    ends = np.asarray(end_frames, dtype=int).reshape(-1)
    n = fields.sizes[N.DIM_TIME]
    if ends.size and not (0 <= ends.min() and ends.max() < n):
        raise BadInput(f"frames {ends.min()}..{ends.max()} are outside the fields (0..{n - 1})")
    grid = grid_of(fields)
    if grid.shape != scene.grid.shape:
        raise BadInput(f"the scene's grid {scene.grid.shape} is not the fields' {grid.shape}",
                       "build the scene on the fields' grid")
    times = np.asarray(fields[N.DIM_TIME].values, dtype=float)
    if valid is None:
        valid = np.isfinite(np.asarray(fields[N.VAR_U].values)).reshape(n, -1).any(-1)
    valid = np.asarray(valid)
    wins = [window(int(e), k, valid) for e in ends]
    groups: dict[tuple, list[int]] = {}  # relative window times -> starts
    for i, w in enumerate(wins):
        groups.setdefault(tuple(np.round(times[w] - times[w[0]], 9)), []).append(i)
    out: list[ParticleState | None] = [None] * len(ends)
    sample = dict(radius=float(model.scales.radius if radius is None else radius),
                  threshold=default_threshold(fields) if threshold is None else threshold, walkable=walkable)
    with torch.no_grad():
        for rel, members in groups.items():
            frames = np.array([wins[i] for i in members])  # [B, W]
            states = _estimate_copies(model, fields, scene, frames, np.asarray(rel), seeds=[int(seeds[i]) for i in members],
                                      refs=[float(ref_masses[i]) for i in members], gain=gain,
                                      final_iterations=final_iterations, fill=fill, sample=sample,
                                      velocity=velocity)
            for i, st in zip(members, states):
                out[i] = st
    if settle_iterations > 0:  # the end state through one force-free step: each start alone
        dt = frame_interval(times)
        with torch.no_grad():
            for i, e in enumerate(ends):
                with model.speeds(grid, start_speeds(model.variant, fields, [int(e)])):
                    seen = velocity[int(e)] if velocity is not None else torch.as_tensor(
                        grid_velocity(fields, int(e)), dtype=torch.float32)
                    out[i] = drop_gone(settle(model, out[i], seen, scene, dt, iterations=settle_iterations))
    return out


def _estimate_copies(model: CrowdMPM, fields: xr.Dataset, scene: Scene, frames: np.ndarray, rel: np.ndarray, *,
                     seeds: list[int], refs: list[float], gain: float, final_iterations: int, fill: bool,
                     sample: dict, velocity: torch.Tensor | None = None) -> list[ParticleState]:
    """`estimate_state`'s loop (without settle) for B windows frames [B, W] with the same relative times rel [W]
    (s after each window's first frame), copy b's people on copy b of the scene; velocity: as `estimate_state`'s."""
    from crowdflow.learn.batch import select_tiles, stack

    b = len(frames)
    grid = grid_of(fields)
    times = np.asarray(fields[N.DIM_TIME].values, dtype=float)
    device = next(model.parameters(), torch.empty(0)).device
    threshold = sample["threshold"]

    def observed(col: int) -> torch.Tensor:  # [B, ny, nx, 2] the frames of window column col
        if velocity is not None:
            return velocity[torch.as_tensor(frames[:, col])]
        return torch.as_tensor(grid_velocities(fields, frames[:, col]), dtype=torch.float32)

    ends = frames[:, -1]
    with model.speeds(grid, start_speeds(model.variant, fields, ends)):
        state = stack([sample_from_frame(fields, int(frames[j, 0]), seed=seeds[j], ref_mass=refs[j], **sample)
                       for j in range(b)])
        state = nudge(state, observed(0), grid, gain=1.0, iterations=final_iterations, tiles=b).to(device=device)
        last = frames.shape[1] - 1
        for col in range(1, frames.shape[1]):
            state = _advance_people(model, state, scene, b, float(rel[col]))
            if fill:
                state = drop_gone(prune_copies(state, fields, frames[:, col], grid, threshold=PRUNE * threshold,
                                               ref_masses=refs, tiles=b))
                state = join_copies(state, fields, frames[:, col], grid, seeds=seeds, refs=refs, tiles=b, **sample)
            if col != last:
                state = nudge(state, observed(col), grid, gain=gain, tiles=b)
        if fill and frames.shape[1] == 1:
            state = join_copies(state, fields, frames[:, 0], grid, seeds=seeds, refs=refs, tiles=b, **sample)
        state = drop_gone(nudge(state, observed(last), grid, gain=1.0, iterations=final_iterations, tiles=b))
    out = []
    for j in range(b):
        one = select_tiles(state, [j]) if b > 1 else state
        t_end = float(times[ends[j]])
        # entry times back in the start's own clock (people who joined at its end frame: exactly t_end)
        shifted = one.entry_time - torch.tensor(float(rel[-1]), dtype=one.entry_time.dtype) + torch.tensor(
            t_end, dtype=one.entry_time.dtype)
        out.append(one.replace(tile=None, t=t_end, entry_time=shifted))
    return out


def _advance_people(model: CrowdMPM, state: ParticleState, scene: Scene, b: int, t: float) -> ParticleState:
    """The copies that have people, advanced by the engine to time t (s, the copies' relative clock)."""
    from crowdflow.learn.batch import advance_copies, merge_tiles, select_tiles

    have = torch.zeros(b, dtype=torch.bool)
    if state.n:
        have[state.tile.unique()] = True
    active = torch.nonzero(have).squeeze(1).tolist()
    duration = t - state.t
    if not active:
        return state.replace(t=t)
    sub = state if len(active) == b else select_tiles(state, active)
    with model.speeds_of_copies(active):
        moved, _, _ = advance_copies(model, sub, scene, len(active), duration, residual=False)
    moved = moved if len(active) == b else merge_tiles([(active, moved)])
    return moved.replace(t=t)


def prune_copies(state: ParticleState, fields: xr.Dataset, frames: np.ndarray, grid: GridSpec, *, threshold: float,
                 ref_masses: list[float], tiles: int) -> ParticleState:
    """`prune` of the people of each copy b of the grid by its own frame frames[b]."""
    if state.n == 0:
        return state
    cells = torch.as_tensor(np.stack([occupied_cells(fields, int(f), threshold=threshold, ref_mass=r)
                                      for f, r in zip(frames, ref_masses)]), device=state.x.device)
    col = torch.floor((state.x[:, 0] - grid.x0) / grid.dx).long().clamp(0, grid.nx - 1)
    row = torch.floor((state.x[:, 1] - grid.y0) / grid.dx).long().clamp(0, grid.ny - 1)
    return state.replace(alive=state.alive & cells[state.tile, row, col])


def join_copies(state: ParticleState, fields: xr.Dataset, frames: np.ndarray, grid: GridSpec, *, seeds: list[int],
                refs: list[float], tiles: int, **sample) -> ParticleState:
    """`join_missing` on each copy b of the grid from its own frame frames[b]: each copy's people
    stay together (copy-major), the ones joining after its own, as they join a run alone."""
    _, mass = observe(state, grid, tiles)
    mass = mass.reshape(tiles, grid.ny, grid.nx).cpu().numpy()
    band = max(grid.nx, grid.ny)
    new = None
    for j in range(tiles):  # one sampling per copy (its frame's cells), not a loop over particles
        s = sample_entries(fields, int(frames[j]), mass[j], band_cells=band, seed=seeds[j], ref_mass=refs[j], **sample)
        if s.n:
            s = s.replace(tile=torch.full((s.n,), j, dtype=torch.long))
            new = s if new is None else join(new, s)
    if new is None:
        return state
    out = join(state, new.to(device=state.x.device))
    order = torch.argsort(out.tile, stable=True)
    return out.replace(neighbours=None, tile=out.tile[order], **{n: getattr(out, n)[order] for n in PER_PARTICLE})


def frame_interval(times: np.ndarray) -> float:
    """The fields' typical frame interval (s): the median step of their times (0 for a single frame)."""
    steps = np.diff(np.asarray(times, dtype=float))
    return float(np.median(steps)) if steps.size else 0.0


def join_missing(state: ParticleState, fields: xr.Dataset, f: int, grid: GridSpec, *, seed: int, **sample) -> ParticleState:
    """People join where frame f shows crowd and the model's people have (almost) no mass."""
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
    tile = None if state.tile is None else state.tile[keep]  # people on copies of a tiled scene keep theirs
    return state.replace(neighbours=None, tile=tile, **{name: getattr(state, name)[keep] for name in PER_PARTICLE})
