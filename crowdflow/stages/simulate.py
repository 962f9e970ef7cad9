"""`simulate`: a scene (+ what-if edits, events, a material or a trained model) in, a crowd's run out.

    scene file + edits + events + material (hand-set or model.pt) -> trajectories.txt, fields.nc,
    geometry.wkt, stress.png, summary.json (+ simulate.mp4)

The key holds the scene file's content, the edits, events, parameters and seed, so a repeated
what-if is a cache hit; `threads` and `device` stay out of it. `-o DIR` receives every output.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crowdflow.cache.stage import FileInput, Stage, StageContext, StageResult
from crowdflow.durations import optional_duration
from crowdflow.errors import BadInput, require_file
from crowdflow.limits import check_count, check_disk, check_memory, check_seed, check_threads, is_whole
from crowdflow.sim import outputs as O
from crowdflow.sim.edits import parse_length, unchanged_width
from crowdflow.sim.run import Material, crowd_from_trajectories, crowd_size, make_crowd, scene_grid, simulate_scene
from crowdflow.sim.scene_file import (MAX_FPS, SceneConfig, check_spawns, crowding_problem, load_scene, per_m2,
                                      scene_path)
from crowdflow.sim.whatif import (WhatIf, apply_what_if, check_device, check_event_times, check_force_keys,
                                  model_params, print_summary)
from crowdflow.stages.contract import Prepared, Slot, StageSpec
from crowdflow.ui import progress, say, warn



@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `simulate` (None: the scene's setting).

    Attributes:
        exit_width: what-if width of the exits with a door line (m, or `2m`, `50cm`); exit_name: only this exit.
        obstacles: (WKT, radius m) added at t = 0; events: `KIND@TIME WKT [key=value ...]` strings.
        set: hand-set material values (eps, k, r_a, r_b, gamma; desired_speed, goal_weight, goal_tau of the goal
            force; centripetal_weight of the centripetal one: refused where the scene has not that force).
        people, density: the crowd (a head count, or persons m-2 in the spawn areas).
        duration (s), fps: run length and recorded frame rate.
        seed: initial positions (None: the scene file's `seed`, else 0); video: write simulate.mp4; threads,
            device: where it runs.
    """

    exit_width: float | str | None = None
    exit_name: str | None = None
    obstacles: tuple[tuple[str, float], ...] = ()
    events: tuple[str, ...] = ()
    set: dict[str, float] = field(default_factory=dict)
    people: int | None = None
    density: float | None = None
    duration: float | str | None = None
    fps: float | None = None
    seed: int | None = None
    video: bool = True
    threads: int = 1
    device: str = "cpu"

    def __post_init__(self) -> None:
        check_threads(self.threads)
        if self.exit_width is not None:
            object.__setattr__(self, "exit_width", parse_length(self.exit_width))
        if isinstance(self.events, str):  # a pipeline's `events = "..."` (one string): it was read letter by letter
            raise BadInput(f"events = {self.events!r} is one string, not a list of events",
                           f'write events = ["{self.events}"]')
        if isinstance(self.obstacles, str) or any(isinstance(o, str) for o in self.obstacles):
            raise BadInput(f"obstacles = {self.obstacles!r}: each obstacle is a pair [WKT, radius in m]",
                           'write obstacles = [["POINT (3 4)", 0.5]]')
        object.__setattr__(self, "obstacles", tuple(tuple(o) for o in self.obstacles))
        for o in self.obstacles:
            if len(o) != 2 or not isinstance(o[0], str) or isinstance(o[1], bool) \
                    or not isinstance(o[1], (int, float)) or not (math.isfinite(o[1]) and o[1] > 0):
                raise BadInput(f"obstacle {o!r} is not (WKT, radius m > 0)", 'e.g. ["POINT (3 4)", 0.5]')
        for e in self.events:
            if not isinstance(e, str):
                raise BadInput(f"event {e!r} is not a string", 'e.g. "repel@5 POINT (3 4) radius=1.5"')
        object.__setattr__(self, "duration", optional_duration(self.duration, what="--duration"))
        check_device(self.device)
        if self.seed is not None:
            check_seed(self.seed)
        if self.people is not None and self.density is not None:
            raise BadInput("--people and --density both set the crowd", "pass one of them")
        if self.people is not None and not (is_whole(self.people) and self.people >= 1):
            raise BadInput(f"--people {self.people} must be a whole number >= 1", "give a head count")
        if self.density is not None and not self.density > 0:
            raise BadInput(f"--density {self.density} must be > 0", "give persons per m2")
        if self.fps is not None:
            check_fps(self.fps, what="--fps")

    def what_if(self) -> WhatIf:
        return WhatIf(exit_width=self.exit_width, exit_name=self.exit_name, obstacles=self.obstacles,
                      events=self.events)


def _compute(ctx: StageContext) -> dict[str, Any]:
    p = ctx.params
    torch.set_num_threads(max(1, int(p["threads"])))
    device = torch.device(p["device"])
    cfg = apply_what_if(load_scene(Path(ctx.inputs["scene"])), WhatIf(
        exit_width=p["what_if"]["exit_width"], exit_name=p["what_if"]["exit_name"],
        obstacles=tuple(tuple(o) for o in p["what_if"]["obstacles"]), events=tuple(p["what_if"]["events"])))
    material = Material.from_values({**cfg.material, **p["set"]})
    grid_force = None
    if "model" in ctx.inputs:
        params, grid_force, radius = model_params(Path(ctx.inputs["model"]), cfg, material, device)
        if abs(radius - cfg.radius) > 1e-9:
            say(f"{'':<9}people take the model's radius {radius:g} m (the scene says {cfg.radius:g} m)")
            cfg = cfg.replace(radius=radius)
    else:
        params = material.params(cfg.radius, device=device)
    duration = p["duration"] if p["duration"] is not None else cfg.duration
    fps = p["fps"] if p["fps"] is not None else cfg.fps
    if duration * fps < 1:
        raise BadInput(f"--fps {fps:g} records no frame within the {duration:g} s run (one every {1 / fps:g} s)",
                       f"pass --fps of at least {1 / duration:g}, e.g. --fps 25")
    cfg = cfg.replace(fps=fps)
    if "start_from" in ctx.inputs:
        from crowdflow.io.trajectories import read_trajectories
        traj = read_trajectories(Path(ctx.inputs["start_from"]), fps_option=None, unit_option=None)  # no such options
        crowd = crowd_from_trajectories(traj, cfg, duration=duration)
    else:
        crowd = make_crowd(cfg, duration=duration, people=p["people"], density=p["density"],
                           rng=np.random.default_rng(p["seed"]))
    crowd = dataclasses.replace(crowd, state=crowd.state.to(device))
    n_frames = max(1, round(duration * fps))
    check_space(ctx.out_dir, cfg, frames=n_frames + 1, people=crowd.spawned + crowd.entering, video=p["video"])
    say(f"{'':<9}{crowd.spawned} people" + (f" + {crowd.entering} entering" if crowd.entering else "")
        + f", {duration:g} s at {fps:g} fps")
    say_left_out(crowd, cfg.name, duration)
    with progress("frames") as bar:
        task = bar.add_task(f"simulate {cfg.name}", total=n_frames)
        rec, grid = simulate_scene(cfg, params, duration=duration, fps=fps, crowd=crowd, grid_force=grid_force,
                                   on_frame=lambda k, n: bar.advance(task))
    summary = O.write_outputs(rec, cfg, grid, ctx.out_dir, params=p, people=crowd.spawned, entering=crowd.entering,
                              video=p["video"])
    return {"summary": summary}


def say_left_out(crowd, scene: str, duration: float) -> None:
    """A line for each kind of person of --start-from the run leaves out: first seen outside the scene, or at or
    after the end of the run (they never enter)."""
    total = crowd.left_out + crowd.late + crowd.spawned + crowd.entering
    if crowd.left_out:
        say(f"{'':<9}left out {crowd.left_out} of the {total} people of --start-from: first seen outside scene "
            f"{scene}'s walkable area (trajectories of another place, or of this one in other coordinates?)")
    if crowd.late:
        say(f"{'':<9}left out {crowd.late} of the {total} people of --start-from: first seen at or after the end of "
            f"the {duration:g} s run (a longer --duration takes them in)")


def check_space(out_dir: Path, cfg: SceneConfig, *, frames: int, people: int, video: bool) -> None:
    """Refuse, before the run, one whose files will not fit in out_dir's free space."""
    check_disk(out_dir, O.output_bytes(cfg, scene_grid(cfg), frames=frames, people=people, video=video),
               what=f"the run of {people} people x {frames} frames" + (" with its video" if video else ""),
               hint="free space, pass --cache-dir on a larger disk, or simulate less (a shorter --duration, "
                    "a lower --fps, --no-video)")


def check_fps(fps: float, *, what: str) -> None:
    """Refuse a frame rate that is not > 0 or above MAX_FPS."""
    if not fps > 0:
        raise BadInput(f"{what} {fps:g} must be > 0", "give frames per second")
    if not fps <= MAX_FPS:
        raise BadInput(f"{what} {fps:g} is above the limit of {MAX_FPS:g} frames per second",
                       f"give a frame rate up to {MAX_FPS:g}, e.g. --fps 25")


def check_run_size(cfg: SceneConfig, *, people: int | None, density: float | None, duration: float | None,
                   fps: float | None) -> None:
    """Refuse a run too long or too large to finish, with its figure, before it starts."""
    duration = duration if duration is not None else cfg.duration
    frames = duration * (fps if fps is not None else cfg.fps)
    check_count("the recording", frames, unit="frames", limit=1e6, hint="give a shorter --duration or a lower --fps")
    check_spawns(cfg, cfg.geometry.walkable_area(),  # --people 30 was checked as the scene's own 170 people
                 lambda what, hint: BadInput(f"scene {cfg.name} with the what-if edits: {what}", hint),
                 crowding=people is None and density is None)
    check_crowd_override(cfg, people=people, density=density)
    n = crowd_size(cfg, duration=duration, people=people, density=density)
    if n:
        check_count(f"{n:.3g} people x {frames:.3g} frames", n * frames, unit="person-frames", limit=1e9,
                    hint="simulate fewer people or a shorter --duration")
        check_memory(f"simulate with {n:.3g} people", n * (frames * 64 + 16384),
                     "simulate fewer people or a shorter --duration")


def check_crowd_override(cfg: SceneConfig, *, people: int | None, density: float | None) -> None:
    """Refuse a --people / --density that crowds the spawn areas denser than people can stand."""
    walk = cfg.geometry.walkable_area()
    area = sum(s.area.intersection(walk).area for s in cfg.spawn)
    if area <= 0 or (people is None and density is None):
        return  # no spawn at all (check_spawns refused one without free space): make_crowd says so
    d = density if density is not None else people / area
    problem = crowding_problem(d, cfg.radius)
    if problem is None:
        return
    option = f"--density {density:g}" if density is not None else f"--people {people}"
    raise BadInput(f"{option} puts {per_m2(d)} persons/m^2 in the {area:.3g} m^2 of scene {cfg.name}'s spawn "
                   f"areas, {problem}", f"give a lower {option.split()[0]}")


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    path = scene_path(inputs["scene"])
    model, start_from = inputs.get("model"), inputs.get("start_from")
    if model is not None and params.set:
        raise BadInput("--model and --set both give the material", "pass one of them")
    if model is not None:
        require_file(model, "model", "pass a model.pt written by `crowdflow train`")
    if start_from is not None and (params.people is not None or params.density is not None):
        raise BadInput("--start-from gives the people; --people / --density cannot change them", "pass one of them")
    if start_from is not None and params.seed is not None:  # it draws only the positions --start-from gives
        raise BadInput(f"--seed {params.seed} draws the people's initial positions, and --start-from gives everyone's",
                       "drop --seed")
    if start_from is not None:
        require_file(start_from, "trajectory file", "pass a PeTrack text or JuPedSim sqlite file")
    # the scene and the edits are checked before anything is computed or cached
    base = load_scene(path)
    cfg = apply_what_if(base, params.what_if())
    same = unchanged_width(base, params.exit_width, name=params.exit_name) if params.exit_width is not None else None
    if same:
        warn(same)
    check_run_size(cfg, people=params.people, density=params.density, duration=params.duration, fps=params.fps)
    check_event_times(cfg, params.duration if params.duration is not None else cfg.duration, own=len(base.events),
                      texts=tuple(params.events))
    check_force_keys(cfg, cfg.material, where="the scene's material")
    check_force_keys(cfg, params.set, where="--set")
    material = Material.from_values({**cfg.material, **params.set})
    material.params(cfg.radius)
    if model is not None:
        model_params(Path(model), cfg, material)  # a foreign or pixel-trained model fails here, before the run
    cache_inputs: dict[str, Any] = {"scene": FileInput(path)}
    if model is not None:
        cache_inputs["model"] = FileInput(Path(model))
    if start_from is not None:
        cache_inputs["start_from"] = FileInput(Path(start_from))
    cache_params = {"what_if": params.what_if().to_params(), "set": dict(params.set), "people": params.people,
                    "density": params.density, "duration": params.duration, "fps": params.fps,
                    "seed": int(cfg.seed if params.seed is None else params.seed),  # the scene's own was ignored
                    "video": bool(params.video), "threads": int(params.threads), "device": params.device}
    return Prepared(inputs=cache_inputs, params=cache_params, label=cfg.name)


def show(result: StageResult) -> None:
    """People out per exit, peak density and stress, the engine's speed."""
    print_summary(json.loads(result.output(O.SUMMARY).read_text()))


# version 9: the people of --start-from first seen at or after the end of the run are left out, not counted as
#            entering (summary.json's entering)
SPEC = StageSpec(stage=Stage(name="simulate", version=9, fn=_compute,
                             outputs=(O.FIELDS, O.TRAJECTORIES, O.PEOPLE, O.GEOMETRY, O.STRESS_MAP, O.SUMMARY),
                             ignore=("threads", "device")),
                 params=Params,
                 slots=(Slot("scene", hint="pass --scene NAME or a scene file (.toml)"),
                        Slot("model", required=False), Slot("start_from", required=False)),
                 prepare=_prepare, folder_output=True, show=show)
