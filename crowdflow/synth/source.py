"""What `synth` renders: a trajectory file, or the trajectories of a named scene, with its geometry.

The stage itself (crowdflow.stages.synth) writes video.mp4 (primary: what `extract` reads),
flow_truth.h5, truth.nc, trajectories_px.csv, trajectories_m.txt and video.world_to_px.json
(the camera's world-to-pixel transform, which `extract` reads beside the video).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from crowdflow.errors import BadInput, require_file
from crowdflow.io.trajectories import check_sqlite_intact, is_sqlite, read_jupedsim_geometry, read_trajectories
from crowdflow.io.geometry import read_lines
from crowdflow.ui import warn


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
                check_sqlite_intact(path)  # a damaged file is an error, not a file without walls
                read_trajectories(path, fps=traj_fps, unit=unit)  # one without trajectories is its one line, unwarned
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
    if path.is_dir():
        require_file(path, "trajectory file", "")  # says it is a folder, not a file
    raise BadInput(f"'{source}' is neither a file nor a scene",
                   f"pass a trajectory file (PeTrack .txt, JuPedSim .sqlite) or one of: "
                   f"{', '.join(n for n in dataset_names() if load_dataset(n).trajectories is not None)}")

