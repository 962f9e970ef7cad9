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
from crowdflow.learn.model import CrowdMPM, Rollout, join, observe_persons, rollout
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import PER_PARTICLE, ParticleState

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
    cat = {n: torch.cat([getattr(s, n) for s in states]) for n in PER_PARTICLE}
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
        if mass.dim() == 2:  # a scene of one copy has [ny, nx] grids: the one clip's, not its first row
            mass = mass.unsqueeze(0)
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


def items_speeds(model: CrowdMPM, items: list[Item]) -> torch.Tensor | None:
    """[B, ny, nx] the observed desired speed at each clip's start (`crowdflow.learn.desired`), or None."""
    from crowdflow.learn.desired import start_speeds

    if not items:
        return None
    parts = [start_speeds(model.variant, it.series.fields, [it.clip.start]) for it in items]
    return None if parts[0] is None else torch.cat(parts)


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
        with model.speeds(scenes[idx[0]].grid, items_speeds(model, [items[k] for k in idx])):
            ro = rollout_batch(model, [items[k] for k in idx], scenes[idx[0]], residual=residual,
                               generator=generator(idx[0]))
        for b, k in enumerate(idx):
            out[k] = clip_errors(ro.velocity[:, b], items[k])
    return out


def select_tiles(state: ParticleState, tiles: list[int]) -> ParticleState:
    """The people of copies `tiles` (ascending) of a tiled state, renumbered 0 .. len(tiles) - 1."""
    remap = torch.full((int(state.tile.max()) + 1,), -1, dtype=torch.long, device=state.x.device)
    remap[torch.as_tensor(tiles, device=state.x.device)] = torch.arange(len(tiles), device=state.x.device)
    keep = remap[state.tile] >= 0
    return state.replace(neighbours=None, tile=remap[state.tile[keep]],
                         **{n: getattr(state, n)[keep] for n in PER_PARTICLE})


def merge_tiles(parts: list[tuple[list[int], ParticleState]]) -> ParticleState:
    """Copies run apart (`select_tiles`) as one tiled state again, copy-major, each copy's people in order."""
    tile = torch.cat([torch.as_tensor(idx, device=s.x.device)[s.tile] for idx, s in parts])
    order = torch.argsort(tile, stable=True)
    cat = {n: torch.cat([getattr(s, n) for _, s in parts])[order] for n in PER_PARTICLE}
    return parts[0][1].replace(neighbours=None, tile=tile[order], **cat)


def select_params(p, state: ParticleState, tiles: list[int]):
    """The MaterialParams of copies `tiles` (per-particle [N] tensors cut like `select_tiles`)."""
    keep = torch.isin(state.tile, torch.as_tensor(tiles, device=state.x.device))
    n = state.n

    def cut(value):
        return value[keep] if isinstance(value, torch.Tensor) and value.dim() >= 1 and value.shape[0] == n else value
    return p.replace(**{f: cut(getattr(p, f)) for f in ("eps", "k", "r_a", "r_b", "goal_weight", "desired_speed",
                                                         "centripetal_weight")})


def _first_then(first, material: Callable):
    """state -> MaterialParams: `first` at the first call (None: computed), `material` after."""
    calls = [0]

    def params(s: ParticleState):
        calls[0] += 1
        return first if calls[0] == 1 and first is not None else material(s)
    return params


def advance_copies(model: CrowdMPM, state: ParticleState, scene: Scene, tiles: int, duration: float, *,
                   residual: bool, generators: list[torch.Generator] | None = None
                   ) -> tuple[ParticleState, torch.Tensor, torch.Tensor]:
    """One interval of `duration` s of the people of `tiles` copies of the scene, each copy with its own CFL substeps.

    Alone, a run takes the substeps its own people need; here each copy's own bound
    (`crowdflow.mpm.cfl.stable_dt_tiles`) at the start of the interval gives its count, the copies
    with the same count advance together in one engine call of that count, the others in their own,
    and they join again after it.

    Args:
        state: the people of every copy (state.tile), time relative to the copies' common start.
        residual: the CVAE's residual force (where the variant has one).
        generators: [tiles] the CVAE's random source of each copy, advanced only when that copy steps.

    Returns:
        the state after the interval, velocity [B, ny, nx, 2] and mass [B, ny, nx] of each copy
        (`model.observe`) then.
    """
    from crowdflow.learn.model import observe
    from crowdflow.mpm import rollout as engine
    from crowdflow.mpm.cfl import stable_dt_tiles, substeps

    b = tiles
    cfl = model.variant.train.max_substep_cfl
    p0 = model.material(state) if b > 1 else None  # the interval's first material, for the bounds and the steps
    own = stable_dt_tiles(state, scene.tiled(b), p0, cfl=cfl) if b > 1 else [None]
    counts = [None] * b if b == 1 else [substeps(duration, d) for d in own]
    v_t = state.x.new_zeros((b, scene.grid.ny, scene.grid.nx, 2))
    m_t = state.x.new_zeros((b, scene.grid.ny, scene.grid.nx))
    parts = []
    for n in dict.fromkeys(counts):
        idx = [k for k in range(b) if counts[k] == n]
        sub = select_tiles(state, idx) if len(idx) < b else state
        forces = model.grid_forces(residual=residual,
                                   generator=None if generators is None else [generators[k] for k in idx])
        first = None if p0 is None else p0 if len(idx) == b else select_params(p0, state, idx)
        with model.speeds_of_copies(idx):
            out = engine.advance(sub, scene.tiled(len(idx)), _first_then(first, model.material), duration,
                                 grid_force=forces or None, cfl=cfl, steps=n, hold_s=model.material_hold_s)
        v, m = observe(out.state, scene.grid, len(idx))
        v_t[idx], m_t[idx] = (v, m) if len(idx) > 1 else (v[None], m[None])
        parts.append((idx, out.state))
    return (parts[0][1] if len(parts) == 1 else merge_tiles(parts)), v_t, m_t


def rollout_own_substeps(model: CrowdMPM, states: list[ParticleState], scene: Scene, times: list[float], *,
                         generators: Callable[[int], torch.Generator] | None = None, persons: bool = False
                         ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
    """B rollouts (residual on) on copies of the scene, each exactly as its run alone would go.

    Each output interval is one `advance_copies`: every copy takes the CFL substeps its own people
    need, and each copy's CVAE draws come from its own generator, advanced only when that copy steps.

    Args:
        states: B start states; times: [T] s after each state's start.
        generators: b -> a fresh generator of run b's CVAE draws (None: the variant has no CVAE).

    Returns:
        velocity [T, B, ny, nx, 2] and mass [T, B, ny, nx], the observed field (`model.observe`)
        of each copy at each time, and with `persons` the persons' mass [T, B, ny, nx] then
        (`model.observe_persons`; else None).
    """
    b = len(states)
    gens = None if generators is None else [generators(k) for k in range(b)]
    state = stack(states)
    ts = [float(t) for t in times]
    vel, mass, crowd = [], [], []
    for a, z in zip([0.0, *ts[:-1]], ts):
        state, v_t, m_t = advance_copies(model, state, scene, b, z - a, residual=True, generators=gens)
        vel.append(v_t)
        mass.append(m_t)
        if persons:
            crowd.append(observe_persons(state, scene.grid, b).reshape(m_t.shape))
    return torch.stack(vel).detach(), torch.stack(mass).detach(), torch.stack(crowd).detach() if persons else None
