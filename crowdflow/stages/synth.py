"""`synth`: trajectories (a file, or a named scene's) in, a video with known true motion out.

Outputs: video.mp4 (primary: what `extract` reads), flow_truth.h5, truth.nc, trajectories_px.csv,
trajectories_m.txt and video.world_to_px.json; `-o DIR` receives all of them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from crowdflow.cache.stage import FileInput, Stage, StageContext
from crowdflow.errors import BadInput
from crowdflow.io.geometry import parse_lines
from crowdflow.io.trajectories import read_trajectories
from crowdflow.stages.contract import Prepared, Slot, StageSpec
from crowdflow.synth.source import resolve_source
from crowdflow.synth.synthesize import OUTPUTS, SynthParams, synthesize

RENDER_PARAMS = tuple(f.name for f in fields(SynthParams))


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `synth`; None = the scene's setting ([synth] of its dataset config), else SynthParams'.

    Attributes:
        scene: a named scene with trajectories (`demo`, `bottleneck`), where no trajectory file is given.
        run: one trajectory file of a scene of several runs (see `crowdflow.datasets.Dataset.runs`).
        px_per_m, fps, camera, dx, start, duration, margin, seed: see SynthParams.
        traj_fps, unit: frame rate and unit of a headerless trajectory file.
        quiet: no progress bar (does not change the result).
    """

    scene: str | None = None
    run: str | None = None
    px_per_m: float | None = None
    fps: float | None = None
    camera: str | None = None
    dx: float | None = None
    start: float | str | None = None
    duration: float | str | None = None
    margin: float | None = None
    seed: int | None = None
    traj_fps: float | None = None
    unit: str | None = None
    quiet: bool = False

    def __post_init__(self) -> None:
        SynthParams(**self.render())  # validates before anything is hashed

    def render(self) -> dict[str, Any]:
        """The SynthParams fields that were set."""
        return {k: getattr(self, k) for k in RENDER_PARAMS if getattr(self, k) is not None}


def _compute(ctx: StageContext) -> dict:
    p = ctx.params
    traj = read_trajectories(ctx.inputs["trajectories"], fps=p["traj_fps"], unit=p["unit"], fps_option="--traj-fps")
    geometry = parse_lines(p["geometry"], source="geometry") if p["geometry"] else None
    sp = SynthParams(**{k: p[k] for k in RENDER_PARAMS})
    return synthesize(traj, geometry, sp, ctx.out_dir, source_name=p.get("label", ""),
                      source_sha=str(ctx.keys.get("trajectories", "")), show_progress=not p.get("quiet", False))


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    traj = inputs.get("trajectories")
    if (traj is None) == (params.scene is None):
        raise BadInput("synth renders one source: a trajectory file or a scene name",
                       "pass a trajectory file (PeTrack .txt, JuPedSim .sqlite) or a scene such as demo")
    geometry = inputs.get("geometry")
    src = resolve_source(traj if traj is not None else params.scene,
                         geometry=Path(geometry) if geometry is not None else None,
                         traj_fps=params.traj_fps, unit=params.unit, run=params.run)
    sp = SynthParams(**{**src.defaults, **params.render()})  # the scene's settings, then the caller's
    cache_params = {**{f: getattr(sp, f) for f in RENDER_PARAMS}, "geometry": src.geometry,
                    "traj_fps": src.traj_fps, "unit": src.unit, "label": src.label, "quiet": params.quiet}
    return Prepared(inputs={"trajectories": FileInput(src.trajectories)}, params=cache_params, label=src.label)


SPEC = StageSpec(stage=Stage(name="synth", version=4, fn=_compute, outputs=OUTPUTS, ignore=("quiet",)),
                 params=Params,
                 slots=(Slot("trajectories", required=False), Slot("geometry", required=False)),
                 prepare=_prepare, folder_output=True)
