"""What-if edits of a scene, a trained model's material in a scene, and the tables of a run.

The stage itself is crowdflow.stages.simulate.
"""

from __future__ import annotations

import math

from dataclasses import dataclass
from pathlib import Path

import torch
from rich.table import Table

from crowdflow.errors import BadInput
from crowdflow.sim.edits import check_exit_name, with_exit_width, with_obstacle
from crowdflow.sim.events import Event, parse_event
from crowdflow.sim.run import Material
from crowdflow.sim.scene_file import MAX_CROWD_DENSITY, SceneConfig
from crowdflow.ui import console, say, warn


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
    """The scene with the edits applied (each checked: a bad edit is one BadInput), its description
    rewritten to describe the edited scene (see `edited_description`)."""
    before = cfg
    if what.exit_width is not None:
        cfg = with_exit_width(cfg, what.exit_width, name=what.exit_name)
    elif what.exit_name is not None:
        check_exit_name(cfg, what.exit_name)
        raise BadInput(f"--exit '{what.exit_name}' picks the exit that --exit-width resizes, and no --exit-width "
                       "is given", "add --exit-width (e.g. --exit-width 2m), or leave --exit out")
    for wkt, radius in what.obstacles:
        cfg = with_obstacle(cfg, wkt, radius=radius)
    own = len(cfg.events)  # the scene file's own events, checked as the command line's are
    if what.events:
        cfg = cfg.replace(events=cfg.events + tuple(parse_event(e) for e in what.events))
    for ev, label in zip(cfg.events, event_labels(cfg.name, own, what.events)):
        check_removal(cfg, ev, label)
        check_event_place(cfg, ev, label)
    return cfg.replace(description=edited_description(before, cfg, what))


def event_labels(scene: str, own: int, texts: tuple[str, ...] | list[str]) -> list[str]:
    """How messages name a run's events: the scene file's `own` first events, then the command line's."""
    return [f"the scene file's events[{i}]" for i in range(own)] + [f"--event '{t}'" for t in texts]


def check_event_times(cfg: SceneConfig, duration: float, *, own: int, texts: tuple[str, ...]) -> None:
    """Refuse an event or an entrance that starts at or after the end of the run: it would never happen (a scene
    file's were run without a word). The command line's events (`texts`) are checked against the run's
    `duration`; the scene file's `own` first events and its entrances against the file's own duration (a
    shorter --duration previews the first seconds of a scene whose events come later)."""
    labels = event_labels(cfg.name, own, texts)
    for k, (ev, label) in enumerate(zip(cfg.events, labels)):
        end = cfg.duration if k < own else duration
        if ev.time >= end:
            raise BadInput(f"{label} starts at {ev.time:g} s, at or after the end of the {end:g} s run",
                           f"give a time before {end:g} s, or a longer " + ("duration in the scene file" if k < own
                                                                          else "--duration"))
    for i, e in enumerate(cfg.geometry.entrances):
        if e.start >= cfg.duration:
            raise BadInput(f"the scene file's geometry.entrances[{i}] starts at {e.start:g} s, at or after the end of "
                           f"its {cfg.duration:g} s run: nobody would enter",
                           f"give a start before {cfg.duration:g} s, or a longer duration in the scene file")


FORCE_OF_KEY = {"desired_speed": "goal", "goal_weight": "goal", "goal_tau": "goal", "centripetal_weight": "centripetal"}


def check_force_keys(cfg: SceneConfig, values: dict[str, float], *, where: str) -> None:
    """Refuse a material value of a body force the scene does not switch on (`where`: `--set` or the scene file's
    `material`): `--set centripetal_weight=5` in a scene of the goal force ran and changed nothing."""
    on = set(cfg.geometry.body_forces)
    for key in values:
        force = FORCE_OF_KEY.get(key)
        if force is not None and force not in on:
            forces = " and ".join(sorted(on)) or "no body force"
            raise BadInput(f"{where} {key} is a value of the {force} force, and scene {cfg.name} has {forces}",
                           f"drop {key}, or add \"{force}\" to [forces] body in the scene file")


def check_removal(cfg: SceneConfig, ev: Event, label: str) -> None:
    """Refuse a `remove-obstacle` event where no obstacle is: none of the scene's, nor one an earlier event adds
    (label: how the message names the event, `--event '...'` or `the scene file's events[i]`)."""
    if ev.kind != "remove-obstacle":
        return
    there = list(cfg.geometry.obstacles) + [e.obstacle for e in cfg.events
                                            if e.kind == "add-obstacle" and e.time <= ev.time]
    if not any(o.intersects(ev.obstacle) for o in there):
        raise BadInput(f"{label} removes no obstacle: none of the scene's {len(cfg.geometry.obstacles)} "
                       "obstacle(s), nor one added before it, lies there",
                       "give the place (and radius=) of an obstacle of the scene or of an add-obstacle event")


def check_event_place(cfg: SceneConfig, ev: Event, label: str) -> None:
    """Refuse an event that acts nowhere in the scene: an obstacle or a push outside the walkable area (they ran
    and did nothing), or an obstacle that covers all of it (refused only halfway through the run)."""
    if ev.kind == "remove-obstacle":
        return
    walk = cfg.geometry.walkable_area()
    where = ev.obstacle if ev.kind == "add-obstacle" else ev.at if not math.isfinite(ev.radius) else ev.at.buffer(
        ev.radius)
    x0, y0, x1, y1 = walk.bounds
    gap = where.distance(walk)  # 0 where it reaches the floor
    far = not math.isfinite(ev.radius) and gap > math.hypot(x1 - x0, y1 - y0)  # an attractor of pixels, not metres
    if (math.isfinite(ev.radius) and gap > 0) or far:
        raise BadInput(f"{label} lies outside scene {cfg.name}" + (
                       f", farther from it than the scene is wide ({gap:.3g} m)" if far else "") +
                       f" (its walkable area lies within x {x0:.3g}..{x1:.3g}, y {y0:.3g}..{y1:.3g} m)",
                       "place it inside the scene, or near it (coordinates in metres)")
    if ev.kind == "add-obstacle" and walk.difference(where).is_empty:
        raise BadInput(f"{label} covers the whole walkable area", "make the obstacle smaller")


def edited_description(before: SceneConfig, after: SceneConfig, what: WhatIf) -> str:
    """The scene's description as edited: an exit width it names (`1.2 m`) becomes the new one, and a
    `what-if:` clause lists the edits, e.g. "hall evacuation through a 2 m exit (what-if: exit 2 m wide,
    was 1.2 m)". The unedited description where there are no edits."""
    text = before.description or before.name
    edits = []
    old = {e.name: e.width for e in before.geometry.exits}
    for e in after.geometry.exits:
        w0, w1 = old.get(e.name), e.width
        if w0 is None or w1 is None or abs(w1 - w0) < 1e-9:
            continue
        text = text.replace(f"{w0:g} m", f"{w1:g} m")
        which = f"exit {e.name}" if len(after.geometry.exits) > 1 else "exit"
        edits.append(f"{which} {w1:g} m wide, was {w0:g} m")
    edits += [f"obstacle r {r:g} m at {wkt}" if wkt.lstrip().upper().startswith("POINT") else f"obstacle {wkt}"
              for wkt, r in what.obstacles]
    edits += [f"event {e}" for e in what.events]
    return f"{text} (what-if: {'; '.join(edits)})" if edits else text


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
        where, when = ("-", "-") if pk["x"] is None else (f"({pk['x']:.3g}, {pk['y']:.3g})", f"{pk['time']:.2f}")
        peaks.add_row(name, f"{pk['value']:.4g} {units}", where, when)
    return [exits, peaks]


def check_device(device: str) -> None:
    """BadInput unless the torch device exists here."""
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise BadInput(f"unknown device '{device}'", "pass --device cpu or --device cuda") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise BadInput("--device cuda: no CUDA GPU is available here", "run with --device cpu")



IMPOSSIBLE_DENSITY = 2.0 * MAX_CROWD_DENSITY  # persons m-2 in a cell's estimate: a squeeze no body allows (a dense
#   bottleneck's smoothed peak reaches 14; a timed obstacle dropped on a standing crowd gave 86)


def print_summary(summary: dict) -> None:
    """The tables of a simulate run and its engine speed; a warning where the peak density is beyond standing room."""
    for table in summary_tables(summary):
        console.print(table)
    peak = summary.get("peak_density") or {}
    if (peak.get("value") or 0.0) > IMPOSSIBLE_DENSITY:
        where = "" if peak.get("x") is None else f" at ({peak['x']:.3g}, {peak['y']:.3g}) m, {peak['time']:.2f} s"
        warn(f"the peak density {peak['value']:.3g} persons/m^2{where} is more than twice the "
             f"{MAX_CROWD_DENSITY:g} the densest crowds reach: the run squeezed people beyond standing room (an "
             "obstacle or event placed on a standing crowd, or more people than the space holds)")
    if summary.get("ms_per_step"):
        say(f"{'':<9}{summary['steps']} engine steps, {summary['ms_per_step']:.3g} ms per step "
            f"({summary['steps_per_s']:.0f} steps/s)")
