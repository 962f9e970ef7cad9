"""`grid` in segments: one fields file per segment of pairs, resumable, joined by streaming.

Segment i holds pairs [i F, (i + 1) F) of flow.h5, F = GridParams.segment seconds at the flow's
frame rate. Each is gridded by `grid_flow(..., frames=)` (so only one segment's [F, ny, nx]
fields are in memory), written under a temporary name and renamed into place when complete; a
killed run keeps the finished ones in the stage's work folder. `join_fields` appends them, one
at a time, to one fields.nc along an unlimited time axis (netCDF4, raw values, no re-gridding).
`grid_segment` is the pure per-segment task a distributed runner can hand out.
"""

from __future__ import annotations

import functools
import json
import os
import shutil
import tempfile
from pathlib import Path

import xarray as xr

from crowdflow.flow import gridding
from crowdflow.flow.gridding import GridParams, fields_bytes, plan_grid, segment_frames
from crowdflow.io import names as N
from crowdflow.io.flowfile import open_flow
from crowdflow.io.interrupt import deferred_interrupt
from crowdflow.ui import progress

PLAN_FILE = "grid-segments.json"


def planned_segment(work: Path, flow_path: Path, p: GridParams) -> float | None:
    """A segment length (s) that gives the frames per segment of the plan in a work folder, where
    that plan is for this flow and differs from p's; else None."""
    try:
        plan = json.loads((Path(work) / PLAN_FILE).read_text())
        frames, pairs = int(plan["frames"]), int(plan["pairs"])
    except (OSError, ValueError, KeyError, TypeError):
        return None
    with open_flow(flow_path) as flow:
        if pairs != flow.n or frames == segment_frames(flow, p):
            return None
        return (frames - 0.5) / flow.fps  # segment_frames rounds it up to exactly `frames` (a multiple of BATCH)


def _segment_path(work: Path, i: int) -> Path:
    return Path(work) / f"segment-{i:06d}.nc"


def grid_segment(flow_path: Path, p: GridParams, i: int, out: Path, *, png_mask: Path | None = None,
                 grid_fn=None, advance=None) -> dict | None:
    """Segment i of a flow.h5 gridded into the fields file `out`; None where there is no segment i.

    grid_fn: the gridding function (default crowdflow.flow.gridding.grid_flow); advance: called with the frames
    each batch gridded (a bar over all segments), else the segment shows none."""
    with open_flow(flow_path) as flow:
        f, n = segment_frames(flow, p), flow.n
    if i * f >= n:
        return None
    tmp = Path(out).with_name(f".tmp-{os.getpid()}-{Path(out).name}")
    try:
        info = (grid_fn or gridding.grid_flow)(flow_path, tmp, p, png_mask=png_mask,
                                               frames=range(i * f, min(n, (i + 1) * f)),
                                               advance=advance or (lambda k: None))  # no bar of its own
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return info


def join_fields(parts: list[Path], out: Path, *, after_each=None) -> int:
    """Append fields files of one grid (segments, in order) into `out` along time; returns frames.

    The first part is rewritten with an unlimited time axis, then every later part's time-
    dependent variables are appended as stored (no mask or scale applied, so values are exact).
    """
    import netCDF4  # after h5py and hdf5plugin (crowdflow.io)

    parts, out = [Path(p).absolute() for p in parts], Path(out).absolute()  # netCDF-C expands a leading ~ itself
    with xr.open_dataset(parts[0], decode_times=False, decode_timedelta=False) as first:
        ds = first.load()  # time as stored (seconds since the CF epoch): no round trip through dates
    enc = {name: {"zlib": True, "complevel": 1} for name in ds.data_vars}
    with deferred_interrupt():  # a Ctrl-C inside xarray's locked write hangs its close (crowdflow.io.interrupt)
        ds.to_netcdf(out, engine="netcdf4", encoding=enc, unlimited_dims=[N.DIM_TIME])
    if after_each is not None:
        after_each(parts[0])
    with netCDF4.Dataset(out, "a") as dst:
        dst.set_auto_maskandscale(False)
        n = len(dst.dimensions[N.DIM_TIME])
        for part in parts[1:]:
            with netCDF4.Dataset(part) as src:
                src.set_auto_maskandscale(False)
                m = len(src.dimensions[N.DIM_TIME])
                for name, var in src.variables.items():
                    if var.dimensions and var.dimensions[0] == N.DIM_TIME:
                        dst.variables[name][n:n + m] = var[:]
                n += m
            if after_each is not None:
                after_each(part)
    return n


def grid_in_segments(flow_path: Path, out: Path, p: GridParams, *, work_dir: Path | None = None,
                     png_mask: Path | None = None, report=None, grid_fn=None, cells: int | None = None) -> dict:
    """Grid a flow.h5 into fields.nc segment by segment, resuming from finished segments in work_dir.

    work_dir None: a temporary folder beside `out`, removed at the end.
    cells: grid cells per frame, for the disk-space check before any segment (None: the pixel grid
        `plan_grid` makes of p; a calibrated grid's caller gives its own).

    Raises BadInput, before any segment is gridded, where the fields will not fit in the free space.
    """
    own = work_dir is None
    work = Path(tempfile.mkdtemp(prefix=".grid-segments-", dir=Path(out).parent)) if own else Path(work_dir)
    try:
        with open_flow(flow_path) as flow:
            f, n = segment_frames(flow, p), flow.n
            if cells is None:
                cells = plan_grid(flow, p)[0].n_cells
        count = -(-n // f)
        work.mkdir(parents=True, exist_ok=True)
        plan = json.dumps({"frames": f, "pairs": n}, sort_keys=True)
        if (work / PLAN_FILE).is_file() and (work / PLAN_FILE).read_text() != plan:
            shutil.rmtree(work)
            work.mkdir(parents=True)
        (work / PLAN_FILE).write_text(plan)
        for t in work.glob(".tmp-*"):
            t.unlink(missing_ok=True)
        done = [i for i in range(count) if _segment_ok(_segment_path(work, i))]
        todo = sum(min(n, (i + 1) * f) - i * f for i in range(count) if i not in done)
        check_space(work, out, p, cells=cells, frames=n, todo=todo, segment=min(n, f), name=Path(flow_path).name)
        if done and report:
            report(f"{'grid':<9}resuming: {len(done)} of {count} segment(s) of {p.segment:g} s kept")
        missing: list[int] = []
        nx = ny = 0
        with progress("frames") as bar:  # one bar over the segments, the kept ones counted done
            task = bar.add_task(f"grid {Path(flow_path).name}", total=n, completed=n - todo)
            for i in range(count):
                if i in done:  # a kept segment's NaN frames are reported as a run that gridded it would
                    missing.extend(missing_pairs(_segment_path(work, i), first=i * f))
                    continue
                info = grid_segment(flow_path, p, i, _segment_path(work, i), png_mask=png_mask, grid_fn=grid_fn,
                                    advance=functools.partial(bar.advance, task))
                missing.extend(info["missing_frames"])
                nx, ny = info["nx"], info["ny"]
        parts = [_segment_path(work, i) for i in range(count)]
        frames = join_fields(parts, out, after_each=lambda q: q.unlink())
        check_some_frame(missing, frames, Path(flow_path).name)
        say_missing(missing, frames, report)
        if not nx:
            with xr.open_dataset(out) as ds:
                ny, nx = ds.sizes[N.DIM_Y], ds.sizes[N.DIM_X]
        return {"frames": frames, "nx": nx, "ny": ny, "missing_frames": missing, "segments": count,
                "resumed_segments": len(done)}
    finally:
        if own:
            shutil.rmtree(work, ignore_errors=True)


# --- the same fields.nc as segment tasks and a join (crowdflow.cache.segmented, for a cluster) -------------


def open_grid(flow_path: Path, out_dir: Path, p: GridParams, work: Path, *, cells: int) -> int:
    """Ready the work folder for segment tasks (run once, under the key's lock); returns how many.

    The plan is written (a folder of another plan is emptied) and the disk space checked as
    `grid_in_segments` does; temporary files are left: each segment task sweeps its own.
    """
    work = Path(work)
    with open_flow(flow_path) as flow:
        f, n = segment_frames(flow, p), flow.n
    count = -(-n // f)
    plan = json.dumps({"frames": f, "pairs": n}, sort_keys=True)
    if (work / PLAN_FILE).is_file() and (work / PLAN_FILE).read_text() != plan:
        shutil.rmtree(work)
    work.mkdir(parents=True, exist_ok=True)
    tmp = work / f".tmp-{os.getpid()}-{PLAN_FILE}"
    tmp.write_text(plan)
    os.replace(tmp, work / PLAN_FILE)
    done = [i for i in range(count) if _segment_ok(_segment_path(work, i))]
    todo = sum(min(n, (i + 1) * f) - i * f for i in range(count) if i not in done)
    check_space(work, Path(out_dir) / "fields.nc", p, cells=cells, frames=n, todo=todo, segment=min(n, f),
                name=Path(flow_path).name)
    return count


def grid_one(flow_path: Path, p: GridParams, work: Path, i: int, *, png_mask: Path | None = None,
             grid_fn=None) -> dict:
    """Segment i gridded into the work folder (kept where it is finished there), under its lock.

    Returns {"kept": bool, "missing": the flow pairs gridded as missing, "nx", "ny" (0 where kept)}.
    """
    path = _segment_path(work, i)
    for t in Path(work).glob(f".tmp-*-{path.name}"):  # a killed writer's: this task holds the segment's lock
        t.unlink(missing_ok=True)
    with open_flow(flow_path) as flow:
        f = segment_frames(flow, p)
    if _segment_ok(path):
        return {"kept": True, "missing": missing_pairs(path, first=i * f), "nx": 0, "ny": 0}
    info = grid_segment(flow_path, p, i, path, png_mask=png_mask, grid_fn=grid_fn)
    return {"kept": False, "missing": list(info["missing_frames"]), "nx": info["nx"], "ny": info["ny"]}


def join_grid(work: Path, out: Path, records: list[dict], report=None) -> dict:
    """fields.nc `out` from the finished segments (every task's `grid_one` record, by index); the
    summary `grid_in_segments` returns, and its status line of missing frames."""
    from crowdflow.errors import BadInput

    parts = [_segment_path(work, i) for i in range(len(records))]
    gone = [i for i, q in enumerate(parts) if not _segment_ok(q)]
    if gone:
        raise BadInput(f"grid segment {gone[0]} is missing after the run",
                       "run grid again (finished segments are kept)", keep_work=True)
    frames = join_fields(parts, out, after_each=lambda q: q.unlink())
    missing = [k for r in records for k in r["missing"]]
    check_some_frame(missing, frames, out.name)
    say_missing(missing, frames, report)
    made = [r for r in records if not r["kept"]]
    nx, ny = (made[-1]["nx"], made[-1]["ny"]) if made else (0, 0)
    if not nx:
        with xr.open_dataset(out) as ds:
            ny, nx = ds.sizes[N.DIM_Y], ds.sizes[N.DIM_X]
    return {"frames": frames, "nx": nx, "ny": ny, "missing_frames": missing, "segments": len(records),
            "resumed_segments": len(records) - len(made)}


def say_missing(missing: list[int], frames: int, report) -> None:
    """--allow-missing's frames said on a status line, not only kept as the fields' NaN."""
    gone = sorted(set(missing))
    if gone and report is not None:
        shown = ", ".join(map(str, gone[:5])) + (", ..." if len(gone) > 5 else "")
        report(f"{'grid':<9}[yellow]{len(gone)} of {frames} frames had NaN or infinite flow: gridded as missing "
               f"(NaN u and v; the flow's pair {shown})[/]")


def check_some_frame(missing: list[int], frames: int, name: str) -> None:
    """BadInput where every frame was missing (NaN flow): --allow-missing would write fields of NaN alone."""
    from crowdflow.errors import BadInput

    if frames and len(set(missing)) >= frames:
        raise BadInput(f"{name}: every one of its {frames} frames has NaN flow (missing): nothing to grid",
                       "re-extract the video; --allow-missing grids some missing frames, not all")


def check_space(work: Path, out: Path, p: GridParams, *, cells: int, frames: int, todo: int, segment: int,
                name: str) -> None:
    """BadInput where the segments still to grid and the joined fields.nc will not fit on the disk.

    The segments to grid land in `work`; the join then writes fields.nc while it deletes the
    segments one by one, so the disk holds at most every segment, the output so far and one segment
    more: todo + one segment's fields beyond what is there already (`gridding.fields_bytes`; where
    out is on another filesystem, the whole of it there).
    """
    from crowdflow.limits import check_disk

    per = fields_bytes(1, cells, mask=p.mask)
    what = f"the fields of {name} ({frames} frames x {cells} cells)"
    hint = "free space, pass --cache-dir on a larger disk, or grid less (a larger --dx, a smaller --roi)"
    w, o = _existing(work), _existing(Path(out).parent)
    if os.stat(w).st_dev == os.stat(o).st_dev:
        check_disk(w, per * (todo + segment), what=what, hint=hint, keep_work=True)
    else:
        check_disk(w, per * todo, what=what, hint=hint, keep_work=True)
        check_disk(o, per * frames, what=what, hint=hint, keep_work=True)


def _existing(p: Path) -> Path:
    while not p.exists() and p != p.parent:
        p = p.parent
    return p


def missing_pairs(path: Path, *, first: int) -> list[int]:
    """The flow pairs a fields file of pairs first.. gridded as missing (`grid --allow-missing`:
    their u is NaN, which a gridded frame never is), as `grid_flow`'s `missing_frames` lists them."""
    import netCDF4
    import numpy as np

    with netCDF4.Dataset(path) as ds:
        ds.set_auto_maskandscale(False)
        u = ds.variables[N.VAR_U]
        bad = [k for k in range(u.shape[0]) if np.isnan(u[k]).any()]
    return [first + k for k in bad]


def _segment_ok(path: Path) -> bool:
    import netCDF4

    if not path.is_file():
        return False
    try:
        with netCDF4.Dataset(path) as ds:
            return N.VAR_U in ds.variables and len(ds.dimensions[N.DIM_TIME]) > 0
    except (OSError, KeyError):
        path.unlink(missing_ok=True)
        return False


__all__ = ["grid_in_segments", "grid_one", "grid_segment", "join_fields", "join_grid", "open_grid"]
