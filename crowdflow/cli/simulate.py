"""`crowdflow simulate --scene SCENE`: what-if crowd simulation on the CrowdMPM engine."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, output_path
from crowdflow.ui import say

ORDER = 70


def simulate_command(
    scene: Annotated[str, typer.Option("--scene", help="Scene file (.toml) or the name of one in configs/scenes "
                                       "(bottleneck, enclosed-push, evacuation, ...).", show_default=False)],
    model: Annotated[Optional[Path], typer.Option("--model", help="model.pt of `crowdflow train` (fields in metres) "
                                                  "for the crowd material.", show_default=False)] = None,
    set_values: Annotated[Optional[str], typer.Option("--set", help="Hand-set material, e.g. eps=100,k=0 "
                                                      "(eps: mass s-2, k: force; 0 switches a term off; also r_a, "
                                                      "r_b, gamma; desired_speed, goal_weight, goal_tau of the "
                                                      "goal force; centripetal_weight of the centripetal one).",
                                                      show_default=False)] = None,
    people: Annotated[Optional[int], typer.Option("--people", help="Head count spread over the spawn areas.",
                                                  show_default=False)] = None,
    density: Annotated[Optional[float], typer.Option("--density", help="Persons per m2 in the spawn areas.",
                                                     show_default=False)] = None,
    start_from: Annotated[Optional[Path], typer.Option("--start-from", help="Start everyone where and when a "
                                                       "trajectory file (PeTrack text, JuPedSim sqlite; metres) "
                                                       "first sees them.", show_default=False)] = None,
    duration: Annotated[Optional[str], typer.Option("--duration", help="Run length, e.g. 20s (default: the "
                                                    "scene's).", show_default=False)] = None,
    fps: Annotated[Optional[float], typer.Option("--fps", help="Recorded frames per second (default: the "
                                                 "scene's).", show_default=False)] = None,
    exit_width: Annotated[Optional[str], typer.Option("--exit-width", help="What-if: exits with a door line "
                                                      "this wide, e.g. 2m.", show_default=False)] = None,
    exit_name: Annotated[Optional[str], typer.Option("--exit", help="Only resize this exit (by name).",
                                                     show_default=False)] = None,
    add_obstacle: Annotated[Optional[list[str]], typer.Option("--add-obstacle", help="What-if: an obstacle, "
                                                              "\"POINT (x y)\" (a pillar of --radius) or a "
                                                              "POLYGON; repeatable.", show_default=False)] = None,
    radius: Annotated[Optional[float], typer.Option("--radius", help="Radius (m) of point obstacles "
                                                    "\\[default: 0.5].", show_default=False)] = None,
    event: Annotated[Optional[list[str]], typer.Option("--event", help="Timed event KIND@TIME WKT [key=value]: "
                                                       "add-obstacle, remove-obstacle, repel (an explosion), "
                                                       "attract (an evacuation call), e.g. \"repel@5 POINT (3 4) "
                                                       "radius=1.5 strength=4\"; repeatable.",
                                                       show_default=False)] = None,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Random seed of the initial positions \\[default: the "
                                                "scene file's seed, else 0].", show_default=False)] = None,
    video: Annotated[bool, typer.Option("--video/--no-video", help="Write simulate.mp4.")] = True,
    threads: Annotated[int, typer.Option("--threads", help="Torch CPU threads (1 is fastest below a few "
                                         "thousand people).")] = 1,
    device: Annotated[str, typer.Option("--device", help="Torch device: cpu or cuda.")] = "cpu",
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Also copy every output into this "
                                                   "folder.", show_default=False, parser=output_path)] = None,
    cache_dir: CacheDir = None,
    force: Force = False,
) -> None:
    """What-if simulation: trajectories, fields.nc, stress map and MP4; people out per exit, peak density and stress."""
    from crowdflow.cache.store import default_store
    from crowdflow.sim.edits import point_obstacles
    from crowdflow.sim.run import parse_set
    from crowdflow.stages import run
    from crowdflow.stages import simulate as stage

    params = stage.Params(exit_width=exit_width, exit_name=exit_name,
                          obstacles=point_obstacles(add_obstacle, radius), events=tuple(event or []),
                          set=parse_set(set_values), people=people, density=density, duration=duration, fps=fps,
                          seed=seed, video=video, threads=threads, device=device)
    result = run(stage.SPEC, {"scene": scene, "model": model, "start_from": start_from}, params,
                 store=default_store(cache_dir), force=force, out=output, report=say)
    stage.SPEC.show(result)

def register(app: typer.Typer) -> None:
    app.command("simulate")(simulate_command)
