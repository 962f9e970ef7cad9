"""The cached `simulate` stage and the one library call behind `crowdflow simulate`.

    scene file + edits + events + material (hand-set or model.pt) -> trajectories.txt, fields.nc,
    geometry.wkt, stress.png, summary.json (+ simulate.mp4)

The key holds the scene file's content, the edits, events, parameters and seed, so a repeated
what-if is a cache hit; `--threads` stays out of it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from rich.table import Table

from crowdflow.analysis.stage import place_outputs
from crowdflow.cache.stage import FileInput, Stage, StageContext, run_stage
from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput
from crowdflow.sim import outputs as O
from crowdflow.sim.edits import with_exit_width, with_obstacle
from crowdflow.sim.events import parse_event
from crowdflow.sim.run import Material, crowd_from_trajectories, make_crowd, simulate_scene
from crowdflow.sim.scene_file import SceneConfig, load_scene, scene_path
from crowdflow.ui import console, progress, say


@dataclass(frozen=True, kw_only=True)
class WhatIf:
    """Edits of a scene from the command line.

    Attributes:
        exit_width: new width (m) of the exits with a door line, or None.
        exit_name: only this exit (default: all with a door).
        obstacles: (WKT, radius m) added at t = 0.
        events: `KIND@TIME WKT [key=value ...]` strings.
    """

    exit_width: float | None = None
    exit_name: str | None = None
    obstacles: tuple[tuple[str, float], ...] = ()
    events: tuple[str, ...] = ()

    def to_params(self) -> dict:
        return {"exit_width": self.exit_width, "exit_name": self.exit_name,
                "obstacles": [list(o) for o in self.obstacles], "events": list(self.events)}


def apply_what_if(cfg: SceneConfig, what: WhatIf) -> SceneConfig:
    """The scene with the edits applied (each checked: a bad edit is one BadInput)."""
    if what.exit_width is not None:
        cfg = with_exit_width(cfg, what.exit_width, name=what.exit_name)
    for wkt, radius in what.obstacles:
        cfg = with_obstacle(cfg, wkt, radius=radius)
    if what.events:
        cfg = cfg.replace(events=cfg.events + tuple(parse_event(e) for e in what.events))
    return cfg


def model_params(model_path: Path, cfg: SceneConfig, material: Material, device=None):
    """(params callable, grid forces, person radius) of a trained model, in the scene's metres."""
    from crowdflow.learn.checkpoint import load_checkpoint

    ck = load_checkpoint(model_path)
    if ck.scales.space_units != "m":
        raise BadInput(f"{model_path} was trained on fields in {ck.scales.space_units}; scenes are in metres",
                       "train on fields gridded in metres (grid with --px-per-m) to simulate with it")
    model = ck.model().to(device) if device is not None else ck.model()
    body = dict(goal_weight=material.goal_weight, goal_tau=material.goal_tau, desired_speed=material.desired_speed,
                centripetal_weight=material.centripetal_weight)

    def params(state):
        return model.material(state).replace(**body)
    forces = model.grid_forces(residual=False, generator=None)
    return params, (forces or None), ck.scales.radius


def _simulate_fn(ctx: StageContext) -> dict[str, Any]:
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
    cfg = cfg.replace(fps=fps)
    if "start_from" in ctx.inputs:
        from crowdflow.io.trajectories import read_trajectories
        crowd = crowd_from_trajectories(read_trajectories(Path(ctx.inputs["start_from"])), cfg)
    else:
        crowd = make_crowd(cfg, duration=duration, people=p["people"], density=p["density"],
                           rng=np.random.default_rng(p["seed"]))
    crowd = dataclasses.replace(crowd, state=crowd.state.to(device))
    n_frames = max(1, round(duration * fps))
    say(f"{'':<9}{crowd.spawned} people" + (f" + {crowd.entering} entering" if crowd.entering else "")
        + f", {duration:g} s at {fps:g} fps")
    with progress("frames") as bar:
        task = bar.add_task(f"simulate {cfg.name}", total=n_frames)
        rec, grid = simulate_scene(cfg, params, duration=duration, fps=fps, crowd=crowd, grid_force=grid_force,
                                   on_frame=lambda k, n: bar.advance(task))
    summary = O.write_outputs(rec, cfg, grid, ctx.out_dir, params=p, people=crowd.spawned, entering=crowd.entering,
                              video=p["video"])
    return {"summary": summary}


SIMULATE = Stage(name="simulate", version=4, fn=_simulate_fn,
                 outputs=(O.FIELDS, O.TRAJECTORIES, O.PEOPLE, O.GEOMETRY, O.STRESS_MAP, O.SUMMARY),
                 ignore=("threads", "device"))


def summary_tables(summary: dict) -> list[Table]:
    """People out per exit; peak density and stress; speed of the run."""
    exits = Table(title=f"{summary['scene']}: people out")
    for col in ("exit", "width m", "out", "between (s)", "persons/s", "peak stress near"):
        exits.add_column(col)
    for e in summary["exits"]:
        f = (lambda v, fmt: "" if v is None else format(v, fmt))
        between = "" if e["first"] is None else f"{e['first']:.1f}-{e['last']:.1f}"
        exits.add_row(e["name"], f(e["width"], ".3g"), str(e["people"]), between, f(e["flow"], ".3g"),
                      f(e.get("peak_stress_near"), ".3g"))
    peaks = Table(title=f"{summary['scene']}: peaks")
    for col in ("quantity", "value", "where (x, y) m", "when (s)"):
        peaks.add_column(col)
    for name, key, units in (("density", "peak_density", "m-2"), ("stress", "peak_stress", summary["stress_units"])):
        pk = summary[key]
        peaks.add_row(name, f"{pk['value']:.4g} {units}", f"({pk['x']:.3g}, {pk['y']:.3g})", f"{pk['time']:.2f}")
    return [exits, peaks]


def check_device(device: str) -> None:
    """BadInput unless the torch device exists here."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise BadInput(f"unknown device '{device}'", "pass --device cpu or --device cuda") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda: no CUDA GPU is available here", "run with --device cpu")


@dataclass(frozen=True)
class SimulateResult:
    entry: Entry
    summary: dict


def check_run_size(cfg: SceneConfig, *, people: int | None, density: float | None, duration: float | None,
                   fps: float | None) -> None:
    """Refuse a run too long or too large to finish, with its figure, before it starts."""
    from crowdflow.limits import check_count, check_memory

    frames = (duration if duration is not None else cfg.duration) * (fps if fps is not None else cfg.fps)
    check_count("the recording", frames, unit="frames", limit=1e6, hint="give a shorter --duration or a lower --fps")
    n = people if people is not None else (density * cfg.geometry.walkable.area if density is not None else 0)
    if n:
        check_count(f"{n:.3g} people x {frames:.3g} frames", n * frames, unit="person-frames", limit=1e9,
                    hint="simulate fewer people or a shorter --duration")
        check_memory(f"simulate with {n:.3g} people", n * (frames * 64 + 16384),
                     "simulate fewer people or a shorter --duration")


def simulate(scene: str | Path, *, store: Store, what_if: WhatIf = WhatIf(), set_values: dict[str, float] | None = None,
             model: Path | None = None, people: int | None = None, density: float | None = None,
             start_from: Path | None = None,
             duration: float | None = None, fps: float | None = None, seed: int = 0, video: bool = True,
             threads: int = 1, device: str = "cpu", out_dir: Path | None = None, force: bool = False) -> SimulateResult:
    """Run (or find in the cache) a what-if simulation and print what came out of it."""
    path = scene_path(scene)
    check_device(device)
    if model is not None and set_values:
        raise BadInput("--model and --set both give the material", "pass one of them")
    if model is not None and not Path(model).is_file():
        raise BadInput(f"model not found: {model}", "pass a model.pt written by `crowdflow train`")
    if start_from is not None and (people is not None or density is not None):
        raise BadInput("--start-from gives the people; --people / --density cannot change them", "pass one of them")
    if start_from is not None and not Path(start_from).is_file():
        raise BadInput(f"trajectory file not found: {start_from}", "pass a PeTrack text or JuPedSim sqlite file")
    if people is not None and density is not None:
        raise BadInput("--people and --density both set the crowd", "pass one of them")
    if people is not None and people < 1:
        raise BadInput(f"--people {people} must be >= 1", "give a head count")
    if density is not None and not density > 0:
        raise BadInput(f"--density {density} must be > 0", "give persons per m2")
    if duration is not None and not duration > 0:
        raise BadInput(f"--duration {duration} must be > 0", "give seconds, e.g. --duration 20s")
    if fps is not None and not fps > 0:
        raise BadInput(f"--fps {fps} must be > 0", "give frames per second")
    from crowdflow.limits import check_seed

    check_seed(seed)
    if out_dir is not None:
        from crowdflow.cache.stage import check_output_dir

        check_output_dir(out_dir)
    # check the scene and the edits before anything is computed or cached
    cfg = apply_what_if(load_scene(path), what_if)
    check_run_size(cfg, people=people, density=density, duration=duration, fps=fps)
    material = Material.from_values({**cfg.material, **(set_values or {})})
    material.params(cfg.radius)
    if model is not None:
        model_params(Path(model), cfg, material)  # a foreign or pixel-trained model fails here, before the run
    inputs: dict[str, Any] = {"scene": FileInput(path)}
    if model is not None:
        inputs["model"] = FileInput(Path(model))
    if start_from is not None:
        inputs["start_from"] = FileInput(Path(start_from))
    params = {"what_if": what_if.to_params(), "set": dict(set_values or {}), "people": people, "density": density,
              "duration": duration, "fps": fps, "seed": int(seed), "video": bool(video), "threads": int(threads),
              "device": device}
    result = run_stage(SIMULATE, inputs=inputs, params=params, store=store, force=force, label=cfg.name, report=say)
    summary = json.loads(result.entry.output(O.SUMMARY).read_text())
    for table in summary_tables(summary):
        console.print(table)
    if summary.get("ms_per_step"):
        say(f"{'':<9}{summary['steps']} engine steps, {summary['ms_per_step']:.3g} ms per step "
            f"({summary['steps_per_s']:.0f} steps/s)")
    if out_dir is not None:
        place_outputs(result.entry, out_dir)
        say(f"{'':<9}-> {out_dir}/")
    return SimulateResult(entry=result.entry, summary=summary)
