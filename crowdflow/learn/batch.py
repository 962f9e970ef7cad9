"""Many clips in one engine call: the clips' people on B copies of the scene (`Scene.tiled`).

Each clip's people keep their own coordinates and carry their copy's index (`ParticleState.tile`);
the transfers offset their nodes by tile * n_cells, the networks see a batch of B grids, neighbour
searches keep copies apart. One step then costs what one step of all the clips' people and cells
costs, O(particles + cells), with one P2G, one G2P and one network call for all clips instead of B.

A clip's result is that of its own run but for two things: all clips of a call take the same CFL
substeps (the finest any of them needs; on the usual data every clip needs the same), and the
CVAE's latent draws come from one generator for the batch. Clips are run in time relative to their
start frame; clips whose frame intervals differ (a shorter clip at the end of a series) go into
separate calls.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch

from crowdflow.learn.data import Clip, FieldSeries
from crowdflow.learn.model import CrowdMPM, Rollout, join, rollout
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

Entries = Callable[[int, torch.Tensor], "ParticleState | None"]


@dataclass(frozen=True)
class Item:
    """One clip of a batch: its series, the clip, its people at the start frame, and the callback of
    people entering during it (k, grid mass [ny, nx] of this clip -> new people or None)."""

    series: FieldSeries
    clip: Clip
    state: ParticleState
    entries: Entries | None = None


def stack(states: list[ParticleState]) -> ParticleState:
    """The people of B runs as one state, run b's on copy b (tile = b), all at t = 0.

    Args:
        states: B states (their own t is dropped: batched runs count time from their start).
    """
    names = ("x", "v", "C", "J", "mass", "vol0", "radius", "alive", "left", "entry_time")
    cat = {n: torch.cat([getattr(s, n) for s in states]) for n in names}
    dev = states[0].x.device
    tile = torch.cat([torch.full((s.n,), b, dtype=torch.long, device=dev) for b, s in enumerate(states)])
    shifted = cat["entry_time"] - torch.cat([torch.full((s.n,), s.t, dtype=s.entry_time.dtype, device=dev)
                                             for s in states])
    return ParticleState(**{**cat, "entry_time": shifted}, t=0.0, tile=tile)


def relative_times(item: Item) -> tuple[float, ...]:
    """The clip's frame times from its start frame (s)."""
    t = item.series.time
    t0 = float(t[item.clip.start])
    return tuple(round(float(t[f]) - t0, 9) for f in item.clip.frames)


def groups(items: list[Item], scenes: list[Scene] | None = None) -> list[list[int]]:
    """Indices of the items that can share one call (the same scene object and relative frame
    times), in order."""
    by: dict[tuple, list[int]] = {}
    for k, it in enumerate(items):
        by.setdefault((id(scenes[k]) if scenes else 0, relative_times(it)), []).append(k)
    return list(by.values())


def batch_entries(items: list[Item]) -> Entries | None:
    """The tiled run's entry callback: each clip's own, its people joining on its copy."""
    if all(it.entries is None for it in items):
        return None

    def entries(k: int, mass: torch.Tensor) -> ParticleState | None:  # mass [B, ny, nx]
        new = None
        for b, it in enumerate(items):  # between frames, not inside a step
            s = it.entries(k, mass[b]) if it.entries is not None else None
            if s is None or s.n == 0:
                continue
            s = s.replace(tile=torch.full((s.n,), b, dtype=torch.long))
            new = s if new is None else join(new, s)
        return new
    return entries


def rollout_states(model: CrowdMPM, states: list[ParticleState], scene: Scene, times: list[float], *,
                   residual: bool, generator: torch.Generator | list[torch.Generator] | None = None,
                   entries: Entries | None = None) -> Rollout:
    """One engine run of B states on B copies of the scene, to `times` (s after each state's start).

    Args:
        generator: the CVAE's random source: one for the batch, or B (run b draws from the b-th,
            as its run alone would).

    Returns:
        the model's Rollout with velocity [T, B, ny, nx, 2] and mass [T, B, ny, nx].
    """
    out = rollout(model, stack(states), scene.tiled(len(states)), list(times), residual=residual,
                  generator=generator, entries=entries)
    if len(states) == 1:  # a scene of one copy has [ny, nx] grids
        out.velocity, out.mass = out.velocity.unsqueeze(1), out.mass.unsqueeze(1)
    return out


def rollout_batch(model: CrowdMPM, items: list[Item], scene: Scene, *, residual: bool,
                  generator: torch.Generator | None = None) -> Rollout:
    """One engine run of B clips with the same relative frame times (see `groups`).

    Returns:
        the model's Rollout with velocity [T, B, ny, nx, 2] and mass [T, B, ny, nx].
    """
    return rollout_states(model, [it.state for it in items], scene, list(relative_times(items[0])),
                          residual=residual, generator=generator, entries=batch_entries(items))


def clip_errors(out_velocity: torch.Tensor, item: Item) -> torch.Tensor | None:
    """[T_kept, ny, nx] squared velocity errors of one clip's observed frames, or None if none is."""
    s, frames = item.series, list(item.clip.frames)
    keep = s.valid[frames]
    if not bool(keep.any()):
        return None
    target = s.velocity[frames].to(out_velocity.device)
    return ((out_velocity - target) ** 2).sum(-1)[keep.to(out_velocity.device)]


def batch_errors(model: CrowdMPM, items: list[Item], scenes: list[Scene], *, residual: bool,
                 generator: Callable[[int], torch.Generator | None] = lambda k: None
                 ) -> list[torch.Tensor | None]:
    """Per item, the squared errors of `clip_errors` from batched runs (None: no observed frame or
    nobody to roll).

    Args:
        scenes: the scene of each item (items share a call where they share the scene object).
        generator: k -> the generator of the call whose first item is k.
    """
    out: list[torch.Tensor | None] = [None] * len(items)
    live = [k for k, it in enumerate(items) if it.state.n > 0]
    for g in groups([items[k] for k in live], [scenes[k] for k in live]):
        idx = [live[k] for k in g]
        ro = rollout_batch(model, [items[k] for k in idx], scenes[idx[0]], residual=residual,
                           generator=generator(idx[0]))
        for b, k in enumerate(idx):
            out[k] = clip_errors(ro.velocity[:, b], items[k])
    return out


MAX_ROUNDS = 3  # batched reruns of the copies whose substeps differed, before they run one by one


def rollout_own_substeps(model: CrowdMPM, states: list[ParticleState], scene: Scene, times: list[float], *,
                         generators: Callable[[int], torch.Generator] | None = None
                         ) -> tuple[torch.Tensor, torch.Tensor]:
    """B rollouts (residual on) in batched engine calls, each exactly as its run alone would go.

    A tiled call takes the CFL substeps the finest copy needs; a copy whose own bound
    (`crowdflow.mpm.cfl.stable_dt_tiles`, checked at the start of every interval) asks for fewer
    in some interval went otherwise than alone, and is rerun with the other such copies (after
    `MAX_ROUNDS` calls, or where a call made no progress, one by one). The copies that agree all
    the way keep their results: equal states, equal steps, equal results.

    Args:
        states: B start states; times: [T] s after each state's start.
        generators: b -> a fresh generator of run b's CVAE draws (None: the variant has no CVAE).

    Returns:
        velocity [T, B, ny, nx, 2] and mass [T, B, ny, nx] (detached).
    """
    b_all = len(states)
    vel: list[torch.Tensor | None] = [None] * b_all
    mass: list[torch.Tensor | None] = [None] * b_all
    todo, rounds = list(range(b_all)), 0
    while todo:
        one_by_one = rounds >= MAX_ROUNDS
        runs = [[b] for b in todo] if one_by_one else [todo]
        left = []
        for run in runs:
            v, m, ok = _own_substeps_call(model, [states[b] for b in run], scene, times,
                                          None if generators is None else [generators(b) for b in run])
            for j, b in enumerate(run):
                if ok[j] or len(run) == 1:
                    vel[b], mass[b] = v[:, j], m[:, j]
                else:
                    left.append(b)
        rounds = MAX_ROUNDS if len(left) == len(todo) else rounds + 1
        todo = left
    return torch.stack(vel, dim=1), torch.stack(mass, dim=1)


def _own_substeps_call(model: CrowdMPM, states: list[ParticleState], scene: Scene, times: list[float],
                       gens: list[torch.Generator] | None):
    """One tiled call: velocity [T, B, ...], mass, and per copy whether its own substeps were taken."""
    from crowdflow.learn.model import observe
    from crowdflow.mpm import rollout as engine
    from crowdflow.mpm.cfl import stable_dt_tiles, substeps

    b = len(states)
    tiled = scene.tiled(b)
    cfl = model.variant.train.max_substep_cfl
    bounds: list[list[float]] = []  # per call of the material (every substep), each copy's own CFL dt

    def params(s: ParticleState):
        p = model.material(s)
        bounds.append(stable_dt_tiles(s, tiled, p, cfl=cfl))
        return p

    forces = model.grid_forces(residual=True, generator=gens)
    out = engine.rollout(stack(states), tiled, params, times=list(times), grid_force=forces or None, cfl=cfl,
                         observe=lambda s, _: observe(s, scene.grid, b))
    durations = [b1 - a1 for a1, b1 in zip([0.0, *list(times)[:-1]], list(times))]
    ok = [True] * b
    call = 0
    for n, duration in zip(out.substeps, durations):  # interval j's bound: its first material call
        for j, dt in enumerate(bounds[call]):
            ok[j] = ok[j] and substeps(duration, dt) == n
        call += max(n, 1)
    v, m = out.velocity.detach(), out.mass.detach()
    if b == 1:
        v, m = v.unsqueeze(1), m.unsqueeze(1)
    return v, m, ok
