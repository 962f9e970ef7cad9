"""A what-if run: people spawned into a scene, rolled forward on the CrowdMPM engine, recorded per frame.

`simulate_scene` is a pure function of the scene, the parameters and the seed. Each recorded frame
is advanced by the engine's loop (`crowdflow.mpm.rollout.advance`: CFL substeps, the finiteness
check); its before-substep hook adds the accelerations of the active events to the velocities;
obstacle events rebuild the static scene at their frame.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import shapely
import torch

from crowdflow.analysis.density import compute_density_from_particles
from crowdflow.analysis.stress import stress_on_grid
from crowdflow.errors import BadInput
from crowdflow.mpm import rollout as engine
from crowdflow.mpm.cfl import CFL
from crowdflow.io.grid import GridSpec
from crowdflow.mpm.params import REPULSION, STRESS, MaterialParams
from crowdflow.mpm.scene import Scene
from crowdflow.mpm.state import ParticleState
from crowdflow.mpm.stress import particle_stress
from crowdflow.sim.events import Event, event_acceleration
from crowdflow.sim.scene_file import SceneConfig, material_problem
from crowdflow.sim.spawn import place_people, random_points

Params = engine.Params
SET_KEYS = ("eps", "k", "r_a", "r_b", "desired_speed", "goal_weight", "goal_tau", "centripetal_weight", "gamma")


@dataclass(frozen=True, kw_only=True)
class Material:
    """Hand-set crowd material, scene units (m, s; mass = area at density 1). The defaults are the
    bottleneck scene's, calibrated on the embedded JuPedSim demo (configs/scenes/README.md).

    Attributes:
        eps: Young's modulus of eq. 9 (mass s-2; wave speed sqrt(eps) m s-1); 0 = no stress term.
        k: strength of the exponential resistance, eq. 10 (force units); 0 = no resistance term.
        r_a, r_b: incompressible and comfort radius (m); default 0.75 and 1.25 person radii.
        desired_speed: v_d of the goal attraction (m s-1).
        goal_weight, goal_tau: w and tau of the goal attraction (tau in s).
        centripetal_weight: weight of the centripetal force.
        gamma: wall damping of eq. 4.
    """

    eps: float = 1.0
    k: float = 1.0
    r_a: float | None = None
    r_b: float | None = None
    desired_speed: float = 0.6
    goal_weight: float = 0.03
    goal_tau: float = 0.02
    centripetal_weight: float = 1.0
    gamma: float = 1.0

    @classmethod
    def from_values(cls, values: dict[str, float]) -> Material:
        unknown = sorted(set(values) - set(SET_KEYS))
        if unknown:
            raise BadInput(f"unknown parameter {', '.join(map(repr, unknown))}", f"valid: {', '.join(SET_KEYS)}")
        out = {}
        for k, v in values.items():
            try:
                out[k] = float(v)
            except (TypeError, ValueError):
                raise BadInput(f"--set {k}={v!r} is not a number", f"e.g. --set {k}=0.5") from None
            bad = material_problem(k, out[k])  # a pipeline's `set` table, and the scene's [material], come here too
            if bad:
                raise BadInput(f"--set {k}={out[k]:g} {bad[0]}", bad[1])
        return cls(**out)

    def params(self, radius: float, dtype=torch.float32, device=None) -> MaterialParams:
        r_a = self.r_a if self.r_a is not None else 0.75 * radius
        r_b = self.r_b if self.r_b is not None else 1.25 * radius
        if not r_a > 0:  # said before as "r_b=0.25 must exceed r_a=0 > 0", which it did
            raise BadInput(f"the incompressible radius r_a={r_a:g} must be > 0 (and below r_b={r_b:g} m)",
                           f"e.g. --set r_a={0.6 * r_b:.2g}")
        if not r_b > r_a:
            raise BadInput(f"comfort radius r_b={r_b:g} must exceed the incompressible radius r_a={r_a:g}",
                           "set r_a < r_b (metres)")
        terms = tuple(t for t, on in ((STRESS, self.eps > 0), (REPULSION, self.k > 0)) if on)
        return MaterialParams.uniform(eps=self.eps, k=self.k, r_a=r_a, r_b=r_b, dtype=dtype, device=device,
                                      goal_weight=self.goal_weight, goal_tau=self.goal_tau,
                                      desired_speed=self.desired_speed, centripetal_weight=self.centripetal_weight,
                                      gamma=self.gamma, terms=terms)


POSITIVE_KEYS = ("goal_tau",)  # divisors: zero is no parameter


def parse_set(text: str | None) -> dict[str, float]:
    """`eps=100,k=0.5` -> {"eps": 100.0, "k": 0.5}."""
    out: dict[str, float] = {}
    if text is None:
        return out
    if not text.strip():  # `--set ''` was taken as no setting while `--set ,` was refused
        raise BadInput("--set '' is empty", f"write --set eps=100,k=0.5 (keys: {', '.join(SET_KEYS)}), or leave it out")
    for item in text.split(","):
        key, sep, val = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise BadInput(f"--set '{item}' is not key=value", f"write --set eps=100,k=0.5 (keys: {', '.join(SET_KEYS)})")
        if key not in SET_KEYS:
            raise BadInput(f"--set: unknown parameter '{key}'", f"valid: {', '.join(SET_KEYS)}")
        if key in out:  # the last value won silently, where a repeated option is refused
            raise BadInput(f"--set {key} is given twice", "give each key once")
        try:
            num = float(val)
        except ValueError:
            raise BadInput(f"--set {key}={val}: not a number", "give a number") from None
        if not (math.isfinite(num) and num >= 0):
            raise BadInput(f"--set {key}={val} must be a number >= 0", "give a non-negative value")
        if key in POSITIVE_KEYS and num == 0:
            raise BadInput(f"--set {key}=0: a relaxation time must be positive", f"e.g. --set {key}=0.5")
        bad = material_problem(key, num)
        if bad:
            raise BadInput(f"--set {key}={val.strip()} {bad[0]}", bad[1])
        out[key] = num
    return out


@dataclass(frozen=True, kw_only=True)
class Crowd:
    """The people of a run and when they join."""

    state: ParticleState
    spawned: int
    entering: int
    left_out: int = 0  # people of a trajectory file first seen outside the scene's walkable area
    late: int = 0  # people of a trajectory file first seen at or after the end of the run


def crowd_size(cfg: SceneConfig, *, duration: float, people: int | None = None,
               density: float | None = None) -> float:
    """About how many people a run holds (as make_crowd places them), before any is placed: the spawns'
    (or --people / --density over their free space) and those the entrances bring within `duration`."""
    walk = cfg.geometry.walkable_area()
    areas = [s.area.intersection(walk).area for s in cfg.spawn]
    if people is not None:
        spawned = float(people)
    elif density is not None:
        spawned = density * sum(areas)
    else:
        spawned = sum(s.people if s.people is not None else s.density * a for s, a in zip(cfg.spawn, areas))
    entering = sum(max(0.0, (min(e.stop, duration) - e.start) * e.rate) for e in cfg.geometry.entrances)
    return spawned + entering


def make_crowd(cfg: SceneConfig, *, duration: float, people: int | None = None, density: float | None = None,
               rng: np.random.Generator, dtype=torch.float32) -> Crowd:
    """People of the spawn areas (counts overridden by --people or --density) and of the entrances."""
    walk = cfg.geometry.walkable_area()
    spawns = list(cfg.spawn)
    if (people is not None or density is not None) and not spawns:
        raise BadInput(f"scene {cfg.name} has no spawn area for --people / --density", "add [[spawn]] to the scene")
    areas = [s.area.intersection(walk) for s in spawns]
    total_area = sum(a.area for a in areas)
    xs, vs, ts = [], [], []
    for s, area in zip(spawns, areas):
        if people is not None:
            n = round(people * area.area / total_area)
        elif density is not None:
            n = round(density * area.area)
        else:
            n = s.people if s.people is not None else round(s.density * area.area)
        pts = place_people(area, n, radius=0.5 * cfg.radius, rng=rng)
        xs.append(pts), vs.append(np.tile(s.velocity, (len(pts), 1))), ts.append(np.full(len(pts), -math.inf))
    spawned = sum(len(p) for p in xs)
    entering = 0
    for e in cfg.geometry.entrances:
        stop = min(e.stop, duration)
        n = max(0, math.floor((stop - e.start) * e.rate))
        pts = random_points(e.area.intersection(walk), n, rng=rng)
        xs.append(pts), vs.append(np.tile(e.velocity, (n, 1))), ts.append(e.start + np.arange(n) / e.rate)
        entering += n
    x = np.concatenate(xs) if xs else np.zeros((0, 2))
    if len(x) == 0:
        raise BadInput(f"scene {cfg.name} has nobody in it: its spawn areas at the density asked for and its "
                       "entrances place no one", "give more --people N, a higher --density D or a spawn area")
    state = ParticleState.create(torch.as_tensor(x, dtype=dtype), torch.as_tensor(np.concatenate(vs), dtype=dtype),
                                 radius=cfg.radius, entry_time=torch.as_tensor(np.concatenate(ts), dtype=dtype),
                                 dtype=dtype)
    return Crowd(state=state, spawned=spawned, entering=entering)


def scene_grid(cfg: SceneConfig) -> GridSpec:
    """The grid covering the walkable area and the exits, one cell of margin around."""
    geoms = [cfg.geometry.walkable] + [e.area for e in cfg.geometry.exits]
    x0, y0, x1, y1 = shapely.union_all(geoms).bounds
    m = cfg.dx
    return GridSpec.covering(x0=x0 - m, y0=y0 - m, width=x1 - x0 + 2 * m, height=y1 - y0 + 2 * m, dx=cfg.dx)


def build_scene(cfg: SceneConfig, grid: GridSpec, *, added: tuple = (), removed: tuple = (),
                dtype=torch.float32, device=None) -> Scene:
    """The engine's static scene for the config, with event obstacles added / removed."""
    return Scene.from_geometry(grid, cfg.geometry, extra_obstacles=tuple(added), removed=tuple(removed),
                               goal="path", dtype=dtype, device=device)


@dataclass
class SimRecord:
    """Per recorded frame (T frames, N people).

    Attributes:
        time: [T] s; x: [T, N, 2] m; v: [T, N, 2] m s-1; alive: [T, N] bool; stress: [T, N] pressure.
        u, v_grid, mass, density, stress_grid: [T, ny, nx] fields.
        exit_of: [N] index of the exit each person left through (-1: still in, -2: left elsewhere).
        left_time: [N] s (nan: did not leave).
        steps: total engine steps; seconds: wall time of the stepping alone.
        walls: walkable area at each obstacle change, [(time, polygon)].
    """

    time: list = field(default_factory=list)
    x: list = field(default_factory=list)
    v: list = field(default_factory=list)
    alive: list = field(default_factory=list)
    stress: list = field(default_factory=list)
    u: list = field(default_factory=list)
    v_grid: list = field(default_factory=list)
    mass: list = field(default_factory=list)
    density: list = field(default_factory=list)
    stress_grid: list = field(default_factory=list)
    exit_of: np.ndarray | None = None
    left_time: np.ndarray | None = None
    steps: int = 0
    seconds: float = 0.0
    walls: list = field(default_factory=list)


def assign_exits(x: np.ndarray, cfg: SceneConfig) -> np.ndarray:
    """[M] index of the nearest exit to each position (-2 where the scene has none)."""
    if not cfg.geometry.exits:
        return np.full(len(x), -2)
    pts = shapely.points(x[:, 0], x[:, 1])
    d = np.stack([shapely.distance(pts, e.area) for e in cfg.geometry.exits], axis=-1)
    return np.where(d.min(-1) <= 2 * cfg.dx, d.argmin(-1), -2)


def simulate_scene(cfg: SceneConfig, params: Params, *, duration: float, fps: float, crowd: Crowd,
                   grid_force=None, cfl: float = CFL, on_frame: Callable[[int, int], None] | None = None
                   ) -> tuple[SimRecord, GridSpec]:
    """Roll the crowd forward `duration` seconds, recording `fps` frames per second."""
    grid = scene_grid(cfg)
    dtype = crowd.state.x.dtype
    events = tuple(sorted(cfg.events, key=lambda e: e.time))
    added: tuple = ()
    removed: tuple = ()
    device = crowd.state.x.device
    scene = build_scene(cfg, grid, dtype=dtype, device=device)
    rec = SimRecord(walls=[(0.0, scene.walkable)])
    state = crowd.state
    n_frames = max(1, round(duration * fps))
    frame_dt = 1.0 / fps
    exit_of = np.full(state.n, -1)
    left_time = np.full(state.n, np.nan)
    record(rec, state, scene, engine.resolve(params, state))
    done_events: set[int] = set()
    for k in range(n_frames):
        t = state.t
        changed = False
        for idx, ev in enumerate(events):
            if idx in done_events or ev.is_force or ev.time > t + 1e-9:
                continue
            done_events.add(idx)
            if ev.kind == "add-obstacle":
                added = added + (ev.obstacle,)
            else:
                removed = removed + (ev.obstacle,)
                added = tuple(a for a in added if not a.intersects(ev.obstacle))
            changed = True
        if changed:
            scene = build_scene(cfg, grid, added=added, removed=removed, dtype=dtype, device=device)
            rec.walls.append((t, scene.walkable))
        was_left = state.left.clone()
        t0 = time.perf_counter()
        state, n_steps = advance_frame(state, scene, params, frame_dt, events=events, grid_force=grid_force, cfl=cfl,
                                       step_index=rec.steps)
        rec.seconds += time.perf_counter() - t0
        rec.steps += n_steps
        new_left = (state.left & ~was_left).cpu().numpy()
        if new_left.any():
            exit_of[new_left] = assign_exits(state.x.cpu().numpy()[new_left], cfg)
            left_time[new_left] = state.t
        record(rec, state, scene, engine.resolve(params, state))
        if on_frame is not None:
            on_frame(k, n_steps)
    rec.exit_of, rec.left_time = exit_of, left_time
    return rec, grid


def event_forces(events: tuple[Event, ...]):
    """The engine loop's before-substep hook: the active events' accelerations added to the velocities."""
    def before_substep(state: ParticleState, dt: float) -> ParticleState:
        acc = event_acceleration(state.x, state.v, events, state.t)
        if acc is None:
            return state
        return state.replace(v=torch.where(state.alive.unsqueeze(-1), state.v + dt * acc, state.v))
    return before_substep


def advance_frame(state: ParticleState, scene: Scene, params: Params, frame_dt: float, *,
                  events: tuple[Event, ...], grid_force, cfl: float, step_index: int) -> tuple[ParticleState, int]:
    """One recorded frame through the engine's loop (CFL substeps, event accelerations before each)."""
    with torch.no_grad():
        out = engine.advance(state, scene, params, frame_dt, grid_force=grid_force, cfl=cfl, step_index=step_index,
                             before_substep=event_forces(events))
    return out.state, out.substeps


def record(rec: SimRecord, state: ParticleState, scene: Scene, params: MaterialParams) -> None:
    """Append one frame: positions, velocities, stress per person and the fields on the grid."""
    from crowdflow.mpm.transfer import p2g, stencil, velocity_from_momentum

    g = scene.grid
    alive = state.alive
    ps = particle_stress(state, scene, params).pressure
    mass = torch.where(alive, state.mass, torch.zeros_like(state.mass))
    sums = p2g(stencil(state.x, g), torch.cat((mass.unsqueeze(-1), mass.unsqueeze(-1) * state.v), dim=-1))
    vel = velocity_from_momentum(sums[:, 1:], sums[:, 0]).reshape(g.ny, g.nx, 2)
    rec.time.append(state.t)
    rec.x.append(state.x.cpu().numpy().copy())
    rec.v.append(state.v.cpu().numpy().copy())
    rec.alive.append(alive.cpu().numpy().copy())
    rec.stress.append(ps.cpu().numpy().copy())
    rec.u.append(vel[..., 0].cpu().numpy())
    rec.v_grid.append(vel[..., 1].cpu().numpy())
    rec.mass.append(sums[:, 0].reshape(g.ny, g.nx).cpu().numpy())
    rec.density.append(compute_density_from_particles(positions=state.x, grid=g, alive=alive))
    rec.stress_grid.append(stress_on_grid(state, scene, ps).cpu().numpy())


def crowd_from_trajectories(traj, cfg: SceneConfig, *, duration: float = math.inf, dtype=torch.float32) -> Crowd:
    """The people of a trajectory file (metres), each where and when it was first seen.

    Everyone seen in the first frame starts there with their measured velocity; the others join at
    their first frame (their entry time, s after the first frame). People first seen outside the walkable
    area are left out (`Crowd.left_out`, which the run reports), with the count in the BadInput if nobody is left;
    so are those first seen at or after the end of the `duration` s run (`Crowd.late`: they never entered, and
    were counted as entering).
    """
    if traj.units != "m":
        raise BadInput(f"the trajectories are in {traj.units}; scenes are in metres", "pass trajectories in metres")
    first = np.r_[True, np.diff(traj.id) != 0]  # rows are sorted by (id, frame)
    x = np.column_stack((traj.x[first], traj.y[first]))
    v = np.column_stack((traj.vx[first], traj.vy[first]))
    t = (traj.frame[first] - traj.frame.min()) / traj.fps
    inside = shapely.contains_xy(cfg.geometry.walkable_area(), x[:, 0], x[:, 1])
    if not inside.any():
        raise BadInput(f"none of the {len(x)} people of the trajectories starts inside scene {cfg.name}",
                       "pass trajectories recorded in this scene's coordinates")
    within = inside & (t < duration)
    if not within.any():
        first_in = float(t[inside].min())
        raise BadInput(f"nobody of the trajectories is seen inside scene {cfg.name} before the end of the "
                       f"{duration:g} s run (the first of the {int(inside.sum())} there at {first_in:g} s)",
                       f"give a --duration longer than {first_in:g} s")
    x, v, t = x[within], v[within], t[within]
    entry = np.where(t <= 0, -math.inf, t)
    state = ParticleState.create(torch.as_tensor(x, dtype=dtype), torch.as_tensor(v, dtype=dtype), radius=cfg.radius,
                                 entry_time=torch.as_tensor(entry, dtype=dtype), dtype=dtype)
    return Crowd(state=state, spawned=int((t <= 0).sum()), entering=int((t > 0).sum()),
                 left_out=int((~inside).sum()), late=int((inside & ~within).sum()))
