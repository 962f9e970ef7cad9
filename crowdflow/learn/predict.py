"""Prediction: roll a trained CrowdMPM out from the last observed frame to any times (continuous time).

The people at the start frame are estimated from the K observed frames up to it
(`crowdflow.learn.assimilate.estimate_state`, with the window and gain the model was trained with).

Writes `prediction.nc` (the fields layout): `u`, `v`, `mass` = the mean over trials at the asked
times (s after the start frame, any values, whatever the video's frame rate), `u_std`, `v_std`
their spread over trials, and for a stochastic model `u_trial`, `v_trial`, `mass_trial` per
trial; the people's trajectories of every trial (`trajectories.csv`: trial, id, time, x, y);
with `flow`, the predicted optical flow per pixel by G2P (`flow_pred.h5`, the flow.h5 layout).
"""

from __future__ import annotations

import math

import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
import xarray as xr

from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, make_fields
from crowdflow.io.framerate import frame_interval, frame_rate
from crowdflow.flow.view import out_of_view
from crowdflow.learn.checkpoint import Checkpoint, same_grid
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.assimilate import assimilation_of, estimate_state, estimate_states
from crowdflow.learn.desired import start_speeds
from crowdflow.learn.closure import Closure, ClosureBands, ClosureConfig, fit_closure_bands, observation_windows
from crowdflow.learn.correction import (MAX_STARTS, RECENT_WINDOWS_S, Correction, FitData, fit_candidate,
                                        forecast_error, interior_mask, linear_candidate, select_and_fit, spread_starts)
from crowdflow.learn.model import CrowdMPM, persons_along, rollout
from crowdflow.learn.sampling import grid_velocities, reference_mass
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState

PREDICTION_FILE = "prediction.nc"
TRAJECTORIES_FILE = "trajectories.csv"
FLOW_FILE = "flow_pred.h5"


MAX_HORIZON_FRAMES = 1e6  # frame intervals a forecast may reach ahead (`predict --horizon` is held to it too)


def prediction_times(*, horizon: str | float | None, times: str | None, frame_dt: float) -> np.ndarray:
    """[T] seconds after the start: the listed `times`, else every frame interval up to `horizon`."""
    if times is not None:
        items = str(times).split(",")
        if not str(times).strip() or any(not t.strip() for t in items):
            raise BadInput(f"--times {str(times)!r} has an empty entry", "list durations > 0, e.g. --times 0.5s,1s,2s")
        out = np.array([parse_duration(t, what="--times entry") for t in items])
        if np.unique(out).size != out.size:
            raise BadInput(f"--times {times} lists a time twice", "list each time once, e.g. --times 0.5s,1s,2s")
        frames = float(out.max()) / frame_dt
        if frames > MAX_HORIZON_FRAMES:  # the rollout would run for ever, and its substep limit blamed the model
            raise BadInput(f"--times {times}: {out.max():g} s is {frames:.3g} frame intervals ahead, more than the "
                           f"limit of {MAX_HORIZON_FRAMES:.0g}", "predict nearer times")
        return np.sort(out)
    h = parse_duration(horizon if horizon is not None else "2s", what="--horizon")
    if h < frame_dt * (1 - 1e-9):
        raise BadInput(f"--horizon {h:g} s is shorter than one frame interval of the fields ({frame_dt:g} s)",
                       f"give a horizon of at least one frame, e.g. --horizon {frame_dt:g}s")
    n = max(1, int(np.floor(h / frame_dt + 1e-9)))
    out = frame_dt * np.arange(1, n + 1)
    return out if abs(out[-1] - h) < 1e-9 else np.append(out, h)


def start_index(fields: xr.Dataset, start: str | float) -> int:
    """The frame at time `start` (s) of the fields (nearest frame; outside the video is an error)."""
    t = np.asarray(fields[N.DIM_TIME].values, dtype=float)
    s = parse_duration(start, what="--start", zero=True)
    dt = frame_interval(fields)
    if s < t[0] - 0.5 * dt or s > t[-1] + 0.5 * dt:
        raise BadInput(f"--start {s:g} s is outside the video ({t[0]:g} .. {t[-1]:g} s)",
                       f"pass a --start between {t[0]:g} and {t[-1]:g}")
    return int(np.argmin(np.abs(t - s)))


@dataclass(frozen=True)
class Setup:
    """What every start of one prediction on these fields shares (built once, used by every start).

    Attributes:
        model: the checkpoint's model on the fields' grid.
        scene: the engine scene (the target's walls and exits, else the one trained with, else none).
        walkable: where people may be placed (None: wherever the frames show crowd).
        threshold: the occupied-cell threshold of the sampling (None: `sampling.default_threshold`).
    """

    model: CrowdMPM
    scene: Scene
    walkable: object
    threshold: float | None


def setup(ck: Checkpoint, fields: xr.Dataset, *, walkable=None, threshold: float | None = None,
          scene_spec=None) -> Setup:
    """The model, scene and sampling settings of a prediction on the fields' grid (any size and
    origin, the training units); scene_spec: the target's scene (`crowdflow.learn.scene.NO_SCENE`:
    none, no walls), default the one trained with.

    Raises:
        BadInput: the scene trained in misses the grid, or leaves much of the fields' crowd outside its walls.
    """
    from crowdflow.learn.scene import NO_SCENE, build_scene, check_fits

    grid = grid_of(fields)
    ck.check_fields(fields.attrs)
    model = ck.model(grid)
    if scene_spec is None:
        spec = ck.scene
    elif isinstance(scene_spec, str) and scene_spec == NO_SCENE:
        spec = None
    else:
        spec = scene_spec
    if spec is not None:  # the scene (walls, exits, body force): the target's, else the one trained with
        if scene_spec is None:  # a scene given for these fields (a dataset's, predict --scene) was checked where named
            check_fits(spec, fields, trained_in=True)
        scene = build_scene(spec, grid)
        walkable = spec.walkable_area() if walkable is None else walkable
    else:
        scene = Scene.build(grid, walkable=walkable)
    if threshold is None:
        threshold = ck.train_params.get("sample_threshold")  # None: sampling.default_threshold
    return Setup(model=model, scene=scene, walkable=walkable, threshold=threshold)


def start_state(ck: Checkpoint, su: Setup, fields: xr.Dataset, start: int, *, seed: int) -> ParticleState:
    """The people at frame `start`, estimated from the frames up to it (frames after it are never read).

    Raises:
        BadInput: the frame shows no crowd to start from.
    """
    seen = fields.isel({N.DIM_TIME: slice(0, start + 1)})
    a = assimilation_of(ck.train_params)
    with torch.no_grad():
        state = estimate_state(su.model, seen, su.scene, end_frame=start, k=a.k, gain=a.gain,
                               final_iterations=a.final_iterations, fill=a.fill, radius=ck.scales.radius,
                               threshold=su.threshold, seed=seed, ref_mass=reference_mass(seen),
                               settle_iterations=a.settle)
    if state.n == 0:
        t0 = float(fields[N.DIM_TIME].values[start])
        raise BadInput(f"frame {start} (t = {t0:g} s) shows no crowd to start from",
                       "pick a --start where the fields have people")
    return state


def start_states(ck: Checkpoint, su: Setup, fields: xr.Dataset, starts: np.ndarray, *,
                 seeds: np.ndarray) -> list[ParticleState]:
    """`start_state` at every start [S] (start i seeded seeds[i]), the windows of all starts estimated
    together on copies of the scene (`crowdflow.learn.assimilate.estimate_states`); a start whose
    frame shows no crowd gets a state of no people (where `start_state` raises)."""
    a = assimilation_of(ck.train_params)
    starts = np.asarray(starts, dtype=int)
    refs = prefix_reference_masses(fields, starts)
    return estimate_states(su.model, fields, su.scene, end_frames=starts, seeds=np.asarray(seeds, dtype=int),
                           ref_masses=refs, k=a.k, gain=a.gain, final_iterations=a.final_iterations, fill=a.fill,
                           radius=ck.scales.radius, threshold=su.threshold, settle_iterations=a.settle)


def prefix_reference_masses(fields: xr.Dataset, ends: np.ndarray) -> np.ndarray:
    """[S] `sampling.reference_mass` of the frames 0 .. ends[i] (what `start_state` samples start i with)."""
    return np.array([reference_mass(fields.isel({N.DIM_TIME: slice(0, int(e) + 1)})) for e in ends])


def trial_generator(seed: int, trial: int) -> torch.Generator:
    """The CVAE's random source of one trial of a rollout seeded `seed`."""
    return torch.Generator().manual_seed(seed * 1000 + trial)


def rollout_trials(ck: Checkpoint, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                   seed: int = 0, walkable=None, threshold: float | None = None, scene_spec=None,
                   corrected: bool = True, persons: bool = False):
    """Roll out `trials` times from the people estimated at frame `start` (frames <= start are read).

    On the fields' own grid (any size and origin, the training units); scene_spec: the target's
    scene (walls, exits, body force in the fields' units), default the one trained with. With
    `corrected` and a checkpoint that has fitted innovation factors, the velocity carries the start's
    innovation (`crowdflow.learn.correction`); mass and trajectories are the people's (with `persons`,
    the mass of the persons they stand for, `model.observe_persons`).

    Returns velocity [trials, T, ny, nx, 2], mass [trials, T, ny, nx], trajectories.
    """
    if trials < 1:
        raise BadInput(f"--trials {trials} must be >= 1")
    su = setup(ck, fields, walkable=walkable, threshold=threshold, scene_spec=scene_spec)
    state = start_state(ck, su, fields, start, seed=seed)
    t0 = float(fields[N.DIM_TIME].values[start])
    corr = ck.innovation if corrected else None
    vel, mass, traj = [], [], []
    n_trials = trials if ck.variant.stochastic else 1
    with torch.no_grad(), su.model.speeds(grid_of(fields), start_speeds(ck.variant, fields, [start])):
        for k in range(n_trials):
            out = rollout(su.model, state, su.scene, torch.as_tensor(t0 + times, dtype=torch.float64),
                          generator=trial_generator(seed, k))
            v = out.velocity.numpy()
            if corr is not None:
                one = rollout(su.model, state, su.scene, torch.tensor([t0 + corr.lag_s], dtype=torch.float64),
                              generator=trial_generator(seed, k))
                v = corr.apply(v, one.velocity[0].numpy(), observed_history(fields, start, corr.history), times,
                               mass=out.mass.numpy(), first_mass=one.mass[0].numpy(),
                               in_scene=in_scene(ck, fields, scene_spec),
                               recent=recent_of(corr, fields, start, one=True))
            vel.append(v)
            mass.append((persons_along(out, su.scene.grid) if persons else out.mass).numpy())
            traj.append((out.positions.numpy(), out.alive.numpy()))
    vel = np.stack(vel)
    mass = np.stack(mass)
    if n_trials < trials:  # a deterministic model: every trial is the same
        vel = np.repeat(vel, trials, axis=0)
        mass = np.repeat(mass, trials, axis=0)
    return vel, mass, traj


TILES = 64  # rollouts (start frames x trials) run as copies of the scene in one engine call


PARTS = 2  # a call's start frames go in this many parts, each its own model, scene and engine calls
MIN_PART = 8  # start frames of a part, at least: fewer go as one part


def rollout_starts(ck: Checkpoint, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                   trials: int = 1, seeds: np.ndarray | None = None, scene_spec=None,
                   tiles: int = TILES, corrected: bool = True,
                   first_s: float | None = None, persons: bool = False, workers: int = 1) -> tuple[np.ndarray, ...]:
    """`rollout_trials` from every start frame, the rollouts batched into engine calls.

    The starts go in `PARTS` consecutive parts (one part below 2 x `MIN_PART` starts), the same
    parts whatever `workers` is, so the result never depends on it: with workers > 1 the parts run
    on that many threads at once, each with its own model and scene (the engine's ops leave the GIL
    to each other: 1.4-1.5x on 2 cores at one torch thread each), else in turn.
    Arguments and results: as `rollout_part`, which rolls out one part.
    """
    if trials < 1:
        raise BadInput(f"--trials {trials} must be >= 1")
    starts = np.asarray(starts, dtype=int)
    times = np.asarray(times, dtype=float).reshape(len(starts), -1)
    seeds = np.zeros(len(starts), dtype=int) if seeds is None else np.asarray(seeds, dtype=int)
    every = np.arange(len(starts))
    parts = np.array_split(every, PARTS) if len(starts) >= PARTS * MIN_PART else [every]

    def part(ix: np.ndarray) -> tuple[np.ndarray, ...]:
        return rollout_part(ck, fields, starts[ix], times[ix], trials=trials, seeds=seeds[ix], scene_spec=scene_spec,
                            tiles=tiles, corrected=corrected, first_s=first_s, persons=persons)
    if workers > 1 and len(parts) > 1:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(max_workers=min(workers, len(parts)), thread_name_prefix="crowdflow-rollout") as ex:
            outs = list(ex.map(part, parts))
    else:
        outs = [part(ix) for ix in parts]
    return outs[0] if len(outs) == 1 else tuple(np.concatenate(got, axis=0) for got in zip(*outs))


def rollout_part(ck: Checkpoint, fields: xr.Dataset, starts: np.ndarray, times: np.ndarray, *,
                 trials: int = 1, seeds: np.ndarray | None = None, scene_spec=None,
                 tiles: int = TILES, corrected: bool = True,
                 first_s: float | None = None, persons: bool = False) -> tuple[np.ndarray, ...]:
    """`rollout_trials` from every start frame, the rollouts batched into engine calls.

    The model and scene are built once; each start's people are estimated from its own frames
    (`start_state`); then the rollouts of all starts and trials with the same relative times run
    `tiles` at a time on copies of the scene (`crowdflow.learn.batch.rollout_own_substeps`), each
    trial drawing the CVAE's latents from its own generator and taking its own CFL substeps, as it
    does alone: each rollout's result is its own run's.

    Args:
        starts: [S] start frame indices; times: [S, T] seconds after each start (> 0).
        seeds: [S] the seed of each start (default 0 for every start): the seed of `rollout_trials`.
        corrected: carry the start's innovation where the checkpoint has fitted factors.
        first_s: also return each rollout's one-frame forecast this long after its start (uncorrected;
            what `crowdflow.learn.correction` fits with), and its mass.
        persons: the mass returned is the persons' (`model.observe_persons`: what a density forecast reads)
            instead of the particles' (what the output map reads; the first_s mass stays the particles').

    Returns:
        velocity [S, trials, T, ny, nx, 2], mass [S, trials, T, ny, nx] (float32) and live [S] bool:
        the start frame shows a crowd (else its velocity and mass are zeros); with first_s, a fourth
        [S, trials, ny, nx, 2] and a fifth [S, trials, ny, nx]: the velocity and mass first_s after each start.
    """
    if trials < 1:
        raise BadInput(f"--trials {trials} must be >= 1")
    starts = np.asarray(starts, dtype=int)
    times = np.asarray(times, dtype=float).reshape(len(starts), -1)
    seeds = np.zeros(len(starts), dtype=int) if seeds is None else np.asarray(seeds, dtype=int)
    ny, nx = fields.sizes[N.DIM_Y], fields.sizes[N.DIM_X]
    vel = np.zeros((len(starts), trials, times.shape[1], ny, nx, 2), dtype=np.float32)
    mass = np.zeros(vel.shape[:-1], dtype=np.float32)
    su = setup(ck, fields, scene_spec=scene_spec)
    n_trials = trials if ck.variant.stochastic else 1
    live = np.zeros(len(starts), dtype=bool)
    people: list[tuple[int, int, ParticleState]] = []  # (start, trial, people) of every rollout
    for i, state in enumerate(start_states(ck, su, fields, starts, seeds=seeds)):
        if state.n == 0:  # the start frame shows no crowd: zeros
            continue
        live[i] = True
        people.extend((i, k, state) for k in range(n_trials))
    runs: dict[tuple, list] = {}  # relative times -> rollouts
    for run in people:
        runs.setdefault(tuple(np.round(times[run[0]], 9)), []).append(run)
    persons_mass = np.zeros_like(mass) if persons else None
    for key, group in runs.items():
        v, m, p = _batched(ck, su, group, list(key), seeds, tiles, fields=fields, starts=starts, persons=persons)
        for b, (i, k, _) in enumerate(group):
            vel[i, k], mass[i, k] = v[:, b], m[:, b]
            if persons:
                persons_mass[i, k] = p[:, b]
    corr = ck.innovation if corrected else None
    lag = first_s if first_s is not None else (corr.lag_s if corr is not None else None)
    first = np.zeros((len(starts), trials, ny, nx, 2), dtype=np.float32)
    first_mass = np.zeros(first.shape[:-1], dtype=np.float32)
    if lag is not None and people:
        if np.allclose(times[live, 0], lag, rtol=0.0, atol=1e-9):  # every first output is that forecast already
            first[live], first_mass[live] = vel[live, :, 0], mass[live, :, 0]
        else:
            v, m, _ = _batched(ck, su, people, [float(lag)], seeds, tiles, fields=fields, starts=starts)
            for b, (i, k, _) in enumerate(people):
                first[i, k], first_mass[i, k] = v[0, b], m[0, b]
    if n_trials < trials:  # a deterministic model: every trial is the same
        vel[:, 1:], mass[:, 1:], first[:, 1:], first_mass[:, 1:] = (vel[:, :1], mass[:, :1], first[:, :1],
                                                                     first_mass[:, :1])
        if persons:
            persons_mass[:, 1:] = persons_mass[:, :1]
    if corr is not None and live.any():
        history = observed_history(fields, starts, corr.history)  # [S, K, ny, nx, 2], one read for every start
        here, recent = in_scene(ck, fields, scene_spec), recent_of(corr, fields, starts)
        for i in np.flatnonzero(live):  # per start: its own times
            vel[i] = corr.apply(vel[i], first[i], history[i], times[i], mass=mass[i], first_mass=first_mass[i],
                                in_scene=here, recent=None if recent is None else recent[i, None])
    if persons:  # the closure above read the people's mass; the caller wants their persons'
        mass = persons_mass
    return (vel, mass, live, first, first_mass) if first_s is not None else (vel, mass, live)


def recent_of(corr, fields: xr.Dataset, starts, *, one: bool = False) -> np.ndarray | None:
    """[S, ny, nx, 2] (with `one`, [ny, nx, 2] of the one start) the recent mean a linear output map is pulled
    towards, else None."""
    if not getattr(corr, "recent_factors", ()):
        return None
    r = recent_mean(fields, starts, corr.recent_window_s)
    return r[0] if one else r


def in_scene(ck: Checkpoint, fields: xr.Dataset, scene_spec=None) -> bool:
    """Whether a forecast on these fields may use the scene mean of ck's output map: they are on its training
    grid (the mean is kept only for a model trained on one video cut in time, `fit_correction(scene_mean=)`)
    and roll out in the scene trained in (scene_spec None, or that very scene: `eval --dataset` of the
    training dataset). `predict --scene none` or another scene on fields of the training grid's size is
    another place, whose flow the training video's mean would have pulled towards its own."""
    if not same_grid(grid_of(fields), ck.grid):
        return False
    return scene_spec is None or (not isinstance(scene_spec, str) and ck.scene is not None
                                  and same_scene(scene_spec, ck.scene))


def same_scene(a, b) -> bool:
    """Whether two `SceneGeometry`s are the same walls, exits and body forces (by their text)."""
    return a.to_text() == b.to_text() and tuple(a.body_forces) == tuple(b.body_forces)


def recent_mean(fields: xr.Dataset, starts, window_s: float) -> np.ndarray:
    """[S, ny, nx, 2] the observed mean per cell over the frames within window_s up to each start (inclusive; those
    there are where a start is earlier), 0 where a cell is not observed in them: the recent mean flow an output map
    may pull its forecast towards (`crowdflow.learn.correction`)."""
    starts = np.atleast_1d(np.asarray(starts, dtype=int))
    n = max(1, int(round(window_s / frame_interval(fields))))
    lo = np.clip(starts - n + 1, 0, None)
    span = slice(int(lo.min()), int(starts.max()) + 1)  # only the frames the windows cover (hours of video: not all)
    v = np.stack((fields[N.VAR_U][span].values, fields[N.VAR_V][span].values), axis=-1).astype(np.float64)
    seen = np.isfinite(v)  # [t, ny, nx, 2]
    zero = np.zeros((1, *v.shape[1:]))
    total = np.concatenate([zero, np.cumsum(np.where(seen, v, 0.0), axis=0)])
    count = np.concatenate([zero, np.cumsum(seen, axis=0)])
    hi, lo = starts + 1 - span.start, lo - span.start
    s, c = total[hi] - total[lo], count[hi] - count[lo]
    return np.where(c > 0, s / np.maximum(c, 1), 0.0)


def recent_means(fields: xr.Dataset, starts) -> np.ndarray:
    """[S, len(RECENT_WINDOWS_S), ny, nx, 2] `recent_mean` over each of the windows an output map may pull towards."""
    return np.stack([recent_mean(fields, starts, w) for w in RECENT_WINDOWS_S], axis=1)


def observed_history(fields: xr.Dataset, start, k: int) -> np.ndarray:
    """[..., k, ny, nx, 2] the observed frames start, start - 1, ..., start - k + 1 (NaN as 0; frame 0 repeats
    before the first), for start an int or an array of start frames."""
    frames = np.clip(np.asarray(start)[..., None] - np.arange(k), 0, None)
    return grid_velocities(fields, frames)


def _batched(ck: Checkpoint, su: Setup, group: list, times: list[float], seeds: np.ndarray,
             tiles: int = TILES, *, fields: xr.Dataset, starts: np.ndarray, persons: bool = False) -> tuple:
    """The rollouts (start, trial, people) of `group` to the same relative times, `tiles` per engine call:
    velocity [T, B, ny, nx, 2], mass [T, B, ny, nx] and, with `persons`, the persons' mass [T, B, ny, nx]
    (else None) (B = len(group)); start i is frame starts[i] of fields."""
    from crowdflow.learn.batch import rollout_own_substeps

    vs, ms, ps = [], [], []
    with torch.no_grad():
        for c in range(0, len(group), max(1, tiles)):
            part = group[c:c + max(1, tiles)]

            def gens(b: int, part=part) -> torch.Generator:
                return trial_generator(int(seeds[part[b][0]]), part[b][1])
            speeds = start_speeds(ck.variant, fields, [starts[i] for i, _, _ in part])
            with su.model.speeds(grid_of(fields), speeds):
                v, m, p = rollout_own_substeps(su.model, [st for _, _, st in part], su.scene, times,
                                               generators=gens if ck.variant.stochastic else None, persons=persons)
            vs.append(v.numpy())
            ms.append(m.numpy())
            if persons:
                ps.append(p.numpy())
    return (np.concatenate(vs, axis=1), np.concatenate(ms, axis=1),
            np.concatenate(ps, axis=1) if persons else None)


def fit_data(ck: Checkpoint, fields: list[xr.Dataset], *, horizon_s: float, scene_spec=None,
             max_starts: int = MAX_STARTS, progress=None,
             what: str = "rollouts") -> tuple[FitData | None, np.ndarray | None]:
    """Uncorrected rollouts from start frames spread evenly over every file, with what was observed.

    At most `max_starts` starts in all, each with its K observed frames before it and `horizon_s` after
    it; each is rolled out once (seed = its frame, the CVAE's sample where the variant has one) to every
    frame up to the horizon. Files at another frame rate than the first are left out (their frames are
    not these lags).

    progress: called with (what, starts done, starts in all, "starts") after each engine call's worth (TILES).

    Returns:
        (FitData, lags [T] s) or (None, None) where no start fits.
    """
    k = assimilation_of(ck.train_params).k
    per_file = max(1, max_starts // max(1, len(fields)))
    plan, lags = [], None
    for ds in fields:
        dt = frame_interval(ds)
        steps = max(1, min(int(np.floor(horizon_s / dt + 1e-9)), ds.sizes[N.DIM_TIME] - k))
        starts = spread_starts(ds.sizes[N.DIM_TIME], first=k - 1, steps=steps, count=per_file)
        if starts.size == 0:
            continue
        rel = dt * np.arange(1, steps + 1)
        lags = rel if lags is None else lags
        if len(rel) == len(lags) and np.allclose(rel, lags):
            plan.append((ds, starts, rel))
    total, done = sum(len(st) for _, st, _ in plan), 0
    parts: list[FitData] = []
    for ds, starts, rel in plan:
        outs = []
        for part in np.array_split(starts, -(-len(starts) // TILES)):  # an engine call's worth at a time
            outs.append(rollout_starts(ck, ds, part, np.tile(rel, (len(part), 1)), seeds=part, scene_spec=scene_spec,
                                       corrected=False, first_s=ck.scales.frame_dt))
            done += len(part)
            if progress:
                progress(what, done, total, "starts")
        vel, mass, live, first, first_mass = (np.concatenate(x) for x in zip(*outs))
        starts = starts[live]
        steps = len(rel)
        frames = starts[:, None] + np.arange(1, steps + 1)[None]  # [S, T]
        u = np.asarray(ds[N.VAR_U].values)
        unseen = out_of_view(ds)  # a tilted camera's cells beyond its footprint: no observation, no error
        parts.append(FitData(velocity=vel[live, 0], mass=mass[live, 0], first=first[live, 0],
                             first_mass=first_mass[live, 0],
                             target=grid_velocities(ds, frames.ravel()).reshape(vel[live, 0].shape),
                             observed=np.isfinite(u[frames]).reshape(*frames.shape, -1).any(-1),
                             history=observed_history(ds, starts, k), recent=recent_means(ds, starts),
                             seen=None if unseen is None else np.broadcast_to(~unseen, (len(starts),) + unseen.shape)))
    if not parts:
        return None, None
    return FitData.concatenate(parts), lags


def too_short_text(ck: Checkpoint, fields: list[xr.Dataset], horizon_s: float) -> str:
    """Why `fit_data` found no start in the fields, in words: a start needs the K frames its state is estimated
    from and one after it. Said where the map is dropped: the train log stopped at "rolling out" before."""
    k = assimilation_of(ck.train_params).k
    longest = max(ds.sizes[N.DIM_TIME] for ds in fields)
    return (f"the validation split's {longest} frame{'s' * (longest != 1)} cannot hold one start: its state takes {k} "
            f"frames, its {horizon_s:g} s forecast at least one more")


CLOSURE_STARTS = 192  # training starts the closure network is fitted on (with 2/3 of the validation starts and
#                      every observed window of the training fields)
CLOSURE_VALUES = 2e7  # at most this many cell-lags of rollouts (S x T x ny x nx) for it: ~80 MB per float32 field
CLOSURE_VAL_STARTS = 48  # validation starts where a closure is tried: the linear correction's too
ROLLOUT_SHARE = 0.25  # under a deadline: the most of the time left the closure's training rollouts may take


def closure_applies(fields: list[xr.Dataset], train_fields: list[xr.Dataset], closure: ClosureConfig | None) -> bool:
    """Whether `fit_correction` tries the closure network on these fields (else the linear correction alone)."""
    if not fields or not train_fields or closure is None:
        return False
    return int(interior_mask(fields[0].sizes[N.DIM_Y], fields[0].sizes[N.DIM_X]).sum()) >= closure.min_cells


def fit_correction(ck: Checkpoint, fields: list[xr.Dataset], *, horizon_s: float, scene_spec=None,
                   max_starts: int = MAX_STARTS, train_fields: list[xr.Dataset] = (),
                   closure: ClosureConfig | None = None, log=None, progress=None,
                   deadline: float | None = None,
                   scene_mean: np.ndarray | None = None) -> Correction | Closure | ClosureBands | None:
    """The map from the people's field to the forecast, fitted after training.

    The linear correction of `crowdflow.learn.correction` (its form chosen by two-fold cross-validation
    over the validation starts) and, with `closure` and training fields, the closure network of
    `crowdflow.learn.closure` (on grids of at least `min_cells` interior cells): fitted on rollouts from
    `CLOSURE_STARTS` training starts and the first two thirds of `CLOSURE_VAL_STARTS` validation starts, and on
    observed windows of every start of the training fields;
    the last third, which neither the network nor the linear form it is compared with (refitted on the
    same first two thirds) has seen, decides which the model keeps. The kept linear form is refitted on
    every validation start.
    log: called with a line at each step; progress: with (what, done, total, unit) as the rollouts and the fit go.
    deadline: a `time.perf_counter()` by which the closure's training rollouts (at most `ROLLOUT_SHARE` of the time
        left after the validation rollouts, by their cost per start) and fits are done (None: no limit); where not
        even `min_starts` rollouts fit, the linear correction alone.
    scene_mean: [ny, nx, 2] the training frames' mean velocity where the training and validation frames are one
        video's (a time split of one file): the linear forms are also tried pulled towards it
        (`crowdflow.learn.correction.select_and_fit`); forecasts on the training grid then use it.

    Returns:
        the Correction, Closure or ClosureBands (lags of the first file's frame interval up to the horizon), or None
        where no validation start fits (too short a validation split).
    """
    if not fields:
        return None
    if not closure_applies(fields, train_fields, closure):
        closure = None  # the linear correction alone
    n_val = CLOSURE_VAL_STARTS if closure is not None else max_starts
    if log:
        log(f"output map: rolling out up to {n_val} validation starts to {horizon_s:g} s")
    t_val = time.perf_counter()
    val, lags = fit_data(ck, fields, horizon_s=horizon_s, scene_spec=scene_spec, max_starts=n_val, progress=progress,
                         what="output map: validation rollouts")
    val_s = time.perf_counter() - t_val
    if val is None:
        if log:
            log(f"output map: none ({too_short_text(ck, fields, horizon_s)})")
        return None
    times_s = tuple(float(t) for t in lags)
    whole = int(math.floor(horizon_s / float(ck.scales.frame_dt) + 1e-9))  # the lags a long split gives
    if log and times_s and len(times_s) < whole:  # fit_data cut it to what the split holds
        log(f"output map: fitted to {times_s[-1]:.3g} s, not the {horizon_s:g} s horizon: the validation split holds "
            f"no longer forecast (a forecast beyond {times_s[-1]:.3g} s takes the last lag's factors)")
    lag_s = float(ck.scales.frame_dt)
    linear = select_and_fit(val, lag_s=lag_s, times_s=times_s, scene_mean=scene_mean)
    if closure is None or len(val.velocity) < 3:
        return linear
    per_start = len(lags) * val.velocity.shape[2] * val.velocity.shape[3]  # cell-lags of one start
    n_train = int(min(CLOSURE_STARTS, max(closure.min_starts, CLOSURE_VALUES // per_start)))
    if deadline is not None:
        per_rollout = val_s / len(val.velocity)
        affordable = int(ROLLOUT_SHARE * (deadline - time.perf_counter()) / max(per_rollout, 1e-9))
        if affordable < closure.min_starts:
            if log:
                log(f"closure: the time budget leaves no time for {closure.min_starts} rollouts of "
                    f"{per_rollout:.2g} s: the linear correction alone")
            return linear
        n_train = min(n_train, affordable)
    if log:
        log(f"closure: rolling out up to {n_train} training starts to {horizon_s:g} s")
    train, train_lags = fit_data(ck, train_fields, horizon_s=horizon_s, scene_spec=scene_spec, max_starts=n_train,
                                 progress=progress, what="closure: training rollouts")
    n_fit = (2 * len(val.velocity)) // 3
    fit_val, held = val.subset(np.arange(n_fit)), val.subset(np.arange(n_fit, len(val.velocity)))
    if train is None or len(train_lags) != len(lags) or not np.allclose(train_lags, lags):
        return linear
    data = FitData.concatenate([train, fit_val])
    if len(data.velocity) < closure.min_starts:
        return linear
    def windows_of(scale: float):  # every start of the training fields (never the validation ones: held decides)
        return observation_windows(train_fields, history=data.history.shape[1], steps=len(lags), scale=scale,
                                   shape=data.velocity.shape[2:4], frame_dt=float(lags[0]))

    seconds = None if deadline is None else max(0.0, deadline - time.perf_counter())
    net = fit_closure_bands(data, lag_s=lag_s, times_s=times_s, cfg=closure, windows_of=windows_of, log=log,
                            progress=progress, seconds=seconds)
    kept = linear_candidate(linear)
    linear_score = forecast_error(fit_candidate(fit_val, kept, lag_s=lag_s, times_s=times_s, scene_mean=scene_mean),
                                  held)
    net_score = forecast_error(net, held)
    note = (f"closure {net_score:.4g} against {kept.label()} {linear_score:.4g} on {len(held.velocity)} held-out "
            f"validation starts (the closure fitted on {len(data.velocity)} starts and {net.n_windows} windows of the "
            f"training fields, the linear form on {len(fit_val.velocity)} starts)")
    if net_score < linear_score:
        return replace(net, selection=f"kept the closure network: {note}; the linear form's CV: {linear.selection}")
    return replace(linear, selection=f"kept {kept.label()}: {note}; {linear.selection}")


def prediction_dataset(ck: Checkpoint, fields: xr.Dataset, start: int, times: np.ndarray, vel: np.ndarray,
                       mass: np.ndarray) -> xr.Dataset:
    """prediction.nc: mean and spread over trials, and the trials of a stochastic model."""
    grid = grid_of(fields)
    t0 = float(fields[N.DIM_TIME].values[start])
    fps = frame_rate(fields)
    mean, std = vel.mean(0), vel.std(0)
    attrs = {k: v for k, v in fields.attrs.items() if k in ("pixel_size", "frame_width", "frame_height",
                                                             N.ATTR_PX_PER_M, N.ATTR_WORLD_TO_PX, N.ATTR_Y_AXIS,
                                                             N.ATTR_IMAGE_TO_GROUND, N.ATTR_CALIBRATION)}
    attrs.update({N.ATTR_START_TIME: t0, N.ATTR_START_FRAME: int(fields[N.COORD_FRAME].values[start])
                  if N.COORD_FRAME in fields.coords else start, N.ATTR_MODEL: ck.variant.name,
                  N.ATTR_PARTICLE_RADIUS: float(ck.scales.radius)})  # mass / (pi r_p^2): the people (analyze density)
    ds = make_fields(grid=grid, time=t0 + times, frame=np.full(len(times), -1), fps=fps,
                     space_units=str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px")),
                     source=f"crowdflow predict ({ck.variant.name})", attrs=attrs,
                     params={"trials": int(vel.shape[0])},
                     u=mean[..., 0], v=mean[..., 1], mass=mass.mean(0), u_std=std[..., 0], v_std=std[..., 1])
    if ck.variant.stochastic:
        dims = (N.DIM_TRIAL, N.DIM_TIME, N.DIM_Y, N.DIM_X)
        units = ds[N.VAR_U].attrs["units"]
        ds[N.VAR_U_TRIAL] = (dims, vel[..., 0].astype("f4"), {"long_name": "x velocity per trial", "units": units})
        ds[N.VAR_V_TRIAL] = (dims, vel[..., 1].astype("f4"), {"long_name": "y velocity per trial", "units": units})
        ds[N.VAR_MASS_TRIAL] = (dims, mass.astype("f4"), {"long_name": "persons' grid mass per trial",
                                                           "units": ds[N.VAR_MASS].attrs["units"]})
    return ds


def write_trajectories(path: Path, traj, times_abs: np.ndarray) -> None:
    """trajectories.csv: trial, id, time (s), x, y of every alive person at every asked time."""
    rows = []
    for k, (pos, alive) in enumerate(traj):
        ti, pid = np.nonzero(alive)  # [M] (time index, person) of everyone present
        rows.append(np.column_stack((np.full(ti.shape, k), pid, times_abs[ti], pos[ti, pid, 0], pos[ti, pid, 1])))
    table = np.concatenate(rows) if rows else np.zeros((0, 5))
    np.savetxt(path, table, delimiter=",", header="trial,id,time,x,y", comments="",
               fmt=["%d", "%d", "%.6f", "%.5f", "%.5f"])


def write_predicted_flow(path: Path, ds: xr.Dataset, fields: xr.Dataset) -> None:
    """flow_pred.h5: G2P of the mean predicted velocity to every flow pixel, px per frame."""
    from crowdflow.flow.gridding import fields_to_flow
    from crowdflow.io.flowfile import write_flow

    if fields.attrs.get(N.ATTR_SPACE_UNITS, "px") != "px" or "frame_width" not in fields.attrs:
        raise BadInput("--flow needs fields gridded from a video's flow (pixel units, frame size known)",
                       "predict on a fields.nc written by `crowdflow grid`")
    ps = float(fields.attrs.get("pixel_size", 1.0))
    width = int(round(float(fields.attrs["frame_width"]) / ps))
    height = int(round(float(fields.attrs["frame_height"]) / ps))
    fps = frame_rate(fields)
    flow = fields_to_flow(ds[N.VAR_U].values, ds[N.VAR_V].values, grid_of(fields), height=height, width=width,
                          dt=1.0 / fps, pixel_size=ps)
    times = np.asarray(ds[N.DIM_TIME].values, dtype=np.float64)
    frame = np.round((times - times[0]) * fps).astype(np.int64)  # `--times 0.5,1,2` are frames 0, 5, 15 apart
    write_flow(path, flow.astype(np.float32), time=times, fps=fps, method="crowdmpm",
               params={"model": ds.attrs.get(N.ATTR_MODEL, "")}, frame=frame)


TRAJECTORY_ROW_BYTES = 48.0  # one trajectories.csv row: "%d,%d,%.6f,%.5f,%.5f" of a few-digit id and positions


def prediction_bytes(fields: xr.Dataset, *, times: int, trials: int, stochastic: bool, radius: float,
                     flow: bool) -> float:
    """Bytes `predict` will write for `times` predicted times: prediction.nc (u, v, mass, u_std,
    v_std float32 per cell and time, and u, v, mass per trial of a stochastic model), trajectories.csv
    (a row per person, time and trial, the people at most as many as discs of `radius` fill the grid,
    in the fields' units) and with `flow` flow_pred.h5 (frame-sized float16 at the default codec)."""
    from crowdflow.io.codecs import DEFAULT_CODEC, get_codec

    grid = grid_of(fields)
    variables = 5 + (3 * trials if stochastic else 0)
    total = times * (variables * 4.0 * grid.n_cells + 16.0)
    people = grid.n_cells * grid.dx ** 2 / (np.pi * radius ** 2) if radius > 0 else grid.n_cells
    total += people * times * trials * TRAJECTORY_ROW_BYTES
    if flow and "frame_width" in fields.attrs:
        ps = float(fields.attrs.get("pixel_size", 1.0))
        pixels = float(fields.attrs["frame_width"]) * float(fields.attrs["frame_height"]) / ps ** 2
        total += times * pixels * 2 * 2 / get_codec(DEFAULT_CODEC).expected_ratio
    return total


def scene_words(ck: Checkpoint, scene_spec) -> str:
    """The scene a prediction rolls out in, for its file: `none`, a given scene's name, or the trained-in one."""
    from crowdflow.learn.scene import NO_SCENE

    if isinstance(scene_spec, str) and scene_spec == NO_SCENE:
        return "none (no walls)"
    if scene_spec is not None:
        return f"{scene_spec.name or 'given'} (given)"
    if ck.scene is None:
        return "none (no walls; the model was trained without a scene)"
    return f"{ck.scene.name or 'unnamed'} (the one the model was trained in)"


def predict_to_files(ck: Checkpoint, fields: xr.Dataset, out_dir: Path, *, start: str | float,
                     horizon: str | float | None = None, times: str | None = None, trials: int = 1, seed: int = 0,
                     flow: bool = False, scene_spec=None) -> dict:
    """The predict stage's work: prediction.nc, trajectories.csv (and flow_pred.h5) in out_dir;
    scene_spec as in `setup`."""
    idx = start_index(fields, start)
    series = series_from_fields(fields)
    rel = prediction_times(horizon=horizon, times=times, frame_dt=series.frame_dt)
    vel, mass, traj = rollout_trials(ck, fields, idx, rel, trials=trials, seed=seed, persons=True,
                                     scene_spec=scene_spec)
    ds = prediction_dataset(ck, fields, idx, rel, vel, mass)
    ds.attrs[N.ATTR_SCENE] = scene_words(ck, scene_spec)
    from crowdflow.io.fields import write_fields
    write_fields(ds, Path(out_dir) / PREDICTION_FILE)
    write_trajectories(Path(out_dir) / TRAJECTORIES_FILE, traj, ds[N.DIM_TIME].values)
    if flow:
        write_predicted_flow(Path(out_dir) / FLOW_FILE, ds, fields)
    return {"start_index": idx, "start_time": float(fields[N.DIM_TIME].values[idx]), "times": rel.tolist(),
            "trials": trials, "model": ck.variant.name}
