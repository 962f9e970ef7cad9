"""`crowdflow synth SOURCE`: render trajectories (or a named scene) to a video with known true motion."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, output_path
from crowdflow.ui import say

ORDER = 5


def synth(
    source: Annotated[str, typer.Argument(
        help="Trajectory file (PeTrack .txt[.gz] with `id frame x y z`, JuPedSim .sqlite) or a scene: demo, "
             "bottleneck.", show_default=False)],
    output: Annotated[Optional[Path], typer.Option(
        "-o", "--output", help="Also copy all outputs (video.mp4, flow_truth.h5, truth.nc, trajectories) "
                               "into this folder.", show_default=False, parser=output_path)] = None,
    px_per_m: Annotated[Optional[float], typer.Option(
        help="Image scale in px per metre \\[default: the scene's, else 40].", show_default=False)] = None,
    fps: Annotated[Optional[float], typer.Option(
        help="Video frame rate; trajectories are resampled to it \\[default: theirs].", show_default=False)] = None,
    camera: Annotated[str, typer.Option(help="clean, or cctv (blur, sensor noise, JPEG compression).")] = "clean",
    dx: Annotated[Optional[float], typer.Option(
        help="Cell size of truth.nc in px, as `grid --dx` \\[default: the scene's, else 20].",
        show_default=False)] = None,
    start: Annotated[str, typer.Option(help="Where in the trajectories to begin: 10s, 500ms, 2min or "
                                            "seconds.")] = "0",
    duration: Annotated[Optional[str], typer.Option(help="How much to render, e.g. 10s \\[default: to the end].",
                                                    show_default=False)] = None,
    geometry: Annotated[Optional[Path], typer.Option(
        help="Scene geometry: `walkable: WKT`, `obstacle: WKT`, `exit: WKT` lines, metres.",
        show_default=False)] = None,
    traj_fps: Annotated[Optional[float], typer.Option(
        help="Frame rate of a trajectory file without a `# framerate` header.", show_default=False)] = None,
    unit: Annotated[Optional[str], typer.Option(
        help="Unit (m or cm) of a trajectory file whose header does not say.", show_default=False)] = None,
    seed: Annotated[int, typer.Option(help="Seed of the people's looks, the floor and the camera noise.")] = 0,
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Render a top-down video of people whose true motion is known, with the true flow and fields."""
    from crowdflow.cache import default_store
    from crowdflow.stages import run
    from crowdflow.stages import synth as stage

    if not source.strip():  # Path('') is the working folder: "trajectory file . is a folder"
        from crowdflow.errors import BadInput

        raise BadInput("SOURCE is empty", "pass a trajectory file or a scene name, e.g. crowdflow synth demo")
    is_file = Path(source).is_file()
    params = stage.Params(scene=None if is_file else source, px_per_m=px_per_m, fps=fps, camera=camera, dx=dx,
                          start=start, duration=duration, traj_fps=traj_fps, unit=unit, seed=seed)
    run(stage.SPEC, {"trajectories": Path(source) if is_file else None, "geometry": geometry}, params,
        store=default_store(cache_dir), force=force, out=output, report=say)

def register(app: typer.Typer) -> None:
    app.command()(synth)
