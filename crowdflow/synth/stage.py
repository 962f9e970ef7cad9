"""The cached `synth` stage: a trajectory file or a named scene in, ground truth out.

Outputs (in the cache entry, and copied into `-o DIR` when asked): video.mp4 (primary: what
`extract` reads), flow_truth.h5, truth.nc, trajectories_px.txt, trajectories_m.txt and
video.world_to_px.json (the camera's world-to-pixel transform, which `extract` reads beside the video).
"""

from __future__ import annotations

import os
import shutil
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from crowdflow.cache import Stage, StageResult, Store, run_stage
from crowdflow.cache.stage import FileInput, StageContext
from crowdflow.errors import BadInput
from crowdflow.io.trajectories import is_sqlite, read_jupedsim_geometry, read_trajectories
from crowdflow.io.geometry import parse_lines, read_lines
from crowdflow.synth.synthesize import OUTPUTS, SynthParams, synthesize
from crowdflow.ui import warn

SYNTH_PARAMS = tuple(f.name for f in fields(SynthParams))
SOURCE_PARAMS = ("geometry", "traj_fps", "unit")


@dataclass(frozen=True)
class Source:
    """What to render: a trajectory file, its geometry (WKT text, "" if none), its fps and unit if headerless."""

    trajectories: Path
    geometry: str
    traj_fps: float | None
    unit: str | None
    label: str
    defaults: dict = field(default_factory=dict)


def resolve_source(source: str | Path, *, geometry: Path | None = None, traj_fps: float | None = None,
                   unit: str | None = None, run: str | None = None) -> Source:
    """A trajectory file path, or the name of a dataset with trajectories (`demo`, `bottleneck`);
    `run` picks one trajectory file of a dataset of several runs."""
    path = Path(source)
    if path.is_file():
        if geometry is not None:
            geom = read_lines(geometry).to_text()
        elif is_sqlite(path):  # JuPedSim stores its walkable area beside the trajectories
            try:
                geom = f"walkable: {read_jupedsim_geometry(path)}\n"
            except BadInput as exc:
                warn(f"{exc.message}: rendering without walls")
                geom = ""
        else:
            geom = ""
        return Source(path, geom, traj_fps, unit, path.name)
    from crowdflow.datasets import dataset_names, load_dataset, require_dataset

    name = str(source)
    if name in dataset_names():
        ds = load_dataset(name)
        if ds.trajectories is None:
            raise BadInput(f"dataset '{name}' has videos, not trajectories: nothing to synthesize",
                           "pass a trajectory file or a scene with trajectories (demo, bottleneck)")
        if run is None and len(ds.runs) > 1:
            raise BadInput(f"dataset '{name}' has {len(ds.runs)} runs: which one to render?",
                           f"name one: {', '.join(ds.runs)} (`crowdflow train --dataset {name}` renders all)")
        if run is not None and run not in ds.runs:
            raise BadInput(f"dataset '{name}' has no run {run}", f"use one of: {', '.join(ds.runs)}")
        require_dataset(name)
        geom = read_lines(geometry).to_text() if geometry is not None else (ds.geometry_text() or "")
        label = name if run is None or len(ds.runs) == 1 else f"{name}/{Path(run).stem}"
        return Source(ds.file_path(run or ds.trajectories), geom, traj_fps or ds.traj_fps, unit or ds.unit, label,
                      defaults=dict(ds.synth))
    raise BadInput(f"'{source}' is neither a file nor a scene",
                   f"pass a trajectory file (PeTrack .txt, JuPedSim .sqlite) or one of: "
                   f"{', '.join(n for n in dataset_names() if load_dataset(n).trajectories is not None)}")


def _synth(ctx: StageContext) -> dict:
    p = ctx.params
    traj = read_trajectories(ctx.inputs["trajectories"], fps=p["traj_fps"], unit=p["unit"], fps_option="--traj-fps")
    geometry = parse_lines(p["geometry"], source="geometry") if p["geometry"] else None
    sp = SynthParams(**{k: p[k] for k in SYNTH_PARAMS})
    return synthesize(traj, geometry, sp, ctx.out_dir, source_name=p.get("label", ""),
                      source_sha=str(ctx.keys.get("trajectories", "")),
                      show_progress=not p.get("quiet", False))


SYNTH = Stage(name="synth", version=2, fn=_synth, outputs=OUTPUTS, ignore=("quiet",))


def check_output_dir(out: Path) -> Path:
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"-o {out} is a file", "give a folder for synth's outputs")
    parent = out.parent if str(out.parent) else Path(".")
    if not out.exists() and not parent.is_dir():
        raise BadInput(f"cannot create -o {out}: folder {parent} does not exist", "create it or choose another -o")
    target = out if out.exists() else parent
    if not os.access(target, os.W_OK):
        raise BadInput(f"cannot write into -o {out}", "choose another -o")
    return out


def place_outputs(result: StageResult, out: Path) -> None:
    out.mkdir(exist_ok=True)
    for name in OUTPUTS:
        tmp = out / f".{name}.tmp-{os.getpid()}"
        try:
            shutil.copyfile(result.output(name), tmp)
            os.replace(tmp, out / name)
        except OSError as exc:
            tmp.unlink(missing_ok=True)
            raise BadInput(f"cannot write {out / name} ({exc.strerror})", "choose another -o") from exc


def run_synth(source: str | Path, *, store: Store, force: bool = False, out: Path | None = None, report=None,
              geometry: Path | None = None, traj_fps: float | None = None, unit: str | None = None,
              quiet: bool = False, run: str | None = None, **params: Any) -> StageResult:
    """Run `synth` through the cache.

    Args:
        source: a trajectory file or a scene name (`demo`, `bottleneck`).
        run: one trajectory file of a dataset of several runs (see `crowdflow.datasets.Dataset.runs`).
        out: a folder to copy all outputs into.
        geometry: a WKT-lines geometry file (see `crowdflow.io.geometry`), overriding the scene's.
        traj_fps, unit: frame rate and unit of a headerless trajectory file.
        params: SynthParams fields (px_per_m, fps, camera, dx, start, duration, margin, seed); None or
            absent = the scene's setting ([synth] of its dataset config), else SynthParams' default.
    """
    unknown = sorted(set(params) - set(SYNTH_PARAMS))
    if unknown:
        raise BadInput(f"unknown synth parameter(s) {', '.join(unknown)}", f"valid: {', '.join(SYNTH_PARAMS)}")
    params = {k: v for k, v in params.items() if v is not None}
    SynthParams(**params)  # validates before hashing
    if out is not None:
        out = check_output_dir(out)
    src = resolve_source(source, geometry=geometry, traj_fps=traj_fps, unit=unit, run=run)
    sp = SynthParams(**{**src.defaults, **params})  # the scene's settings, then the caller's
    all_params = {**{f.name: getattr(sp, f.name) for f in fields(SynthParams)}, "geometry": src.geometry,
                  "traj_fps": src.traj_fps, "unit": src.unit, "label": src.label, "quiet": quiet}
    result = run_stage(SYNTH, inputs={"trajectories": FileInput(src.trajectories)}, params=all_params,
                       store=store, force=force, label=src.label, report=report)
    if out is not None:
        place_outputs(result, out)
        if report:
            report(f"{'':<9}-> {out}/ ({', '.join(OUTPUTS)})")
    return result
