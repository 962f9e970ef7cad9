"""How close extract + grid come to the truth: speed against error on rendered scenes.

The error of a fields.nc against the people field of truth.nc (the field CrowdMPM models):

    err = mean over occupied (frame, cell) of |v - v_people|^2      (px^2 s^-2)
    rel = err / mean over the same cells of |v_people|^2

Occupied cells are those where the people's P2G weight (`mass_people`) is at least
`MIN_PEOPLE_MASS` of one person. With stride K, the flow of pair t spans frames t .. t + K, so it
is compared with the mean of the true fields of pairs t .. t + K - 1 (the same span, no lag).

    python -m crowdflow.synth.accuracy [--quick] [--out DIR]

prints the speed-against-error table (DIS presets and finest scales, Farneback, strides, masks
none / background / true, cell sizes 0.25 / 0.5 / 1 m; demo and the Juelich bottleneck; clean and
cctv camera) as markdown and writes it as CSV.
"""

from __future__ import annotations

import argparse
import csv
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import xarray as xr

from crowdflow.io.fields import open_fields
from crowdflow.io.flowfile import open_flow, write_flow

MIN_PEOPLE_MASS = 0.1
MASKS = ("none", "background", "true")


@dataclass(frozen=True)
class FieldError:
    """Error of estimated fields against the people field.

    Attributes:
        mse: mean |v - v_people|^2 over occupied cells (px^2 s^-2); rel: mse / mean |v_people|^2.
        mse_m: mse in (m/s)^2; n_cells: occupied (frame, cell) pairs compared.
    """

    mse: float
    rel: float
    mse_m: float
    n_cells: int


def truth_over_span(truth: xr.Dataset, frames: np.ndarray, stride: int) -> tuple[np.ndarray, ...]:
    """(u_people, v_people, mass_people, keep): the people field averaged over pairs f .. f + stride - 1
    of each frame f ([n, ny, nx]; mass is the minimum over the span), and which frames have a full span."""
    tf = truth["frame"].values
    pos = np.searchsorted(tf, frames)
    n = tf.size
    keep = (pos + stride - 1 < n) & (pos < n)
    pos = pos[keep]
    if not np.array_equal(tf[np.minimum(pos, n - 1)], frames[keep]):
        raise ValueError("fields frames are not frames of the truth")
    up, vp, mp = (truth[k].values for k in ("u_people", "v_people", "mass_people"))
    span = pos[:, None] + np.arange(stride)[None, :]
    return up[span].mean(axis=1), vp[span].mean(axis=1), mp[span].min(axis=1), keep


def field_error(fields: xr.Dataset, truth: xr.Dataset, *, stride: int = 1,
                min_people_mass: float = MIN_PEOPLE_MASS) -> FieldError:
    """The error of fields (u, v; px/s) against truth's people field, on the same grid."""
    if fields.sizes["x"] != truth.sizes["x"] or fields.sizes["y"] != truth.sizes["y"]:
        raise ValueError(f"grids differ: {dict(fields.sizes)} vs {dict(truth.sizes)}")
    up, vp, mp, keep = truth_over_span(truth, fields["frame"].values, stride)
    u = fields["u"].values[keep]
    v = fields["v"].values[keep]
    occ = (mp >= min_people_mass) & np.isfinite(u) & np.isfinite(v)
    if not occ.any():
        raise ValueError("no occupied cells to compare")
    err = ((u - up) ** 2 + (v - vp) ** 2)[occ]
    ref = (up**2 + vp**2)[occ]
    ppm = float(truth.attrs["px_per_m"])
    mse = float(err.mean())
    return FieldError(mse=mse, rel=mse / float(ref.mean()), mse_m=mse / ppm**2, n_cells=int(occ.sum()))


def with_true_mask(flow_path: Path, flow_truth: Path, out: Path) -> Path:
    """A copy of an extracted flow.h5 whose crowd mask is the true one (pair t's mask of frame t)."""
    with open_flow(flow_path) as f, open_flow(flow_truth) as t:
        if (f.height, f.width) != (t.height, t.width):
            raise ValueError("the true mask is for another frame size (use --scale 1)")
        flow = np.stack([f.read(i) for i in range(f.n)])
        mask = np.stack([t.read_mask(int(fr)) for fr in f.frame]).astype(np.uint8)
        write_flow(out, flow, time=f.time, fps=f.fps, method=str(f.attrs.get("method", "")), mask=mask, dt=f.dt,
                   frame=f.frame)
    return out


@dataclass(frozen=True)
class RenderedScene:
    """A scene rendered once, with its truth on every cell size asked for.

    Attributes:
        name, camera: what was rendered; folder: holds video.mp4 and flow_truth.h5.
        px_per_m: scale; truths: dx (px) -> truth fields.
    """

    name: str
    camera: str
    folder: Path
    px_per_m: float
    truths: dict = field(default_factory=dict)


def render_scene(name: str, *, camera: str, folder: Path, dxs_m: tuple[float, ...], px_per_m: float = 40.0,
                 start: float = 0.0, duration: float | None = None) -> RenderedScene:
    """Render a dataset scene (demo, bottleneck) and its truth fields at each cell size (m)."""
    from crowdflow.datasets import require_dataset
    from crowdflow.io.trajectories import read_trajectories
    from crowdflow.io.geometry import parse_lines
    from crowdflow.synth.synthesize import (Renderer, SynthParams, scene_view, synthesize,
                                            window)
    from crowdflow.synth.truth import compute_truth_fields_at

    ds = require_dataset(name)
    traj = read_trajectories(ds.file_path(ds.trajectories), fps=ds.traj_fps, unit=ds.unit)
    geom_text = ds.geometry_text()
    geom = parse_lines(geom_text) if geom_text else None
    p = SynthParams(px_per_m=px_per_m, camera=camera, dx=dxs_m[0] * px_per_m, start=start, duration=duration)
    folder.mkdir(parents=True, exist_ok=True)
    synthesize(traj, geom, p, folder, source_name=name, show_progress=False)
    truths = {p.dx: open_fields(folder / "truth.nc", require=("u_people", "v_people"))}
    tw = window(traj, start, duration)
    view = scene_view(tw, geom, p)
    px = view.trajectories(tw)
    renderer = Renderer(px, view, geom, seed=p.seed)
    if len(dxs_m) > 1:
        truths.update(compute_truth_fields_at(px, width=view.width, height=view.height, px_per_m=px_per_m,
                                              dxs_px=[d * px_per_m for d in dxs_m[1:]], owners=renderer.owner))
    return RenderedScene(name=name, camera=camera, folder=folder, px_per_m=px_per_m, truths=truths)


@dataclass(frozen=True, kw_only=True)
class Method:
    """An extract configuration."""

    method: str = "dis"
    preset: str = "medium"
    finest_scale: int | None = None
    stride: int = 1

    def label(self) -> str:
        if self.method == "farneback":
            name = "farneback"
        else:
            name = f"dis {self.preset}" + ("" if self.finest_scale is None else f" fs{self.finest_scale}")
        return name + (f" stride {self.stride}" if self.stride > 1 else "")


def evaluate(scene: RenderedScene, m: Method, *, masks: tuple[str, ...] = MASKS, dxs_m: tuple[float, ...] | None = None,
             workdir: Path) -> list[dict]:
    """Extract + grid a rendered scene with one method; rows of (mask, dx) with times and errors.

    dxs_m: cell sizes (m) to grid at, a subset of the scene's truths (None: all of them).
    """
    from crowdflow.flow.extract import ExtractParams, compute_flow
    from crowdflow.flow.gridding import GridParams, grid_flow

    flow = workdir / "flow.h5"
    p = ExtractParams(method=m.method, preset=m.preset, finest_scale=m.finest_scale, stride=m.stride,
                      mask="median")
    t0 = time.perf_counter()
    info = compute_flow(scene.folder / "video.mp4", flow, p, show_progress=False)
    t_extract = (time.perf_counter() - t0) / info["pairs"]
    flows = {"none": flow, "background": flow}
    if "true" in masks:
        flows["true"] = with_true_mask(flow, scene.folder / "flow_truth.h5", workdir / "flow_true_mask.h5")
    rows = []
    truths = scene.truths if dxs_m is None else {d * scene.px_per_m: scene.truths[d * scene.px_per_m] for d in dxs_m}
    for mask in masks:
        for dx_px, truth in truths.items():
            out = workdir / "fields.nc"
            t0 = time.perf_counter()
            grid_flow(flows[mask], out, GridParams(dx=dx_px, mask="none" if mask == "none" else "background"),
                      show_progress=False)
            t_grid = (time.perf_counter() - t0) / info["pairs"]
            err = field_error(open_fields(out), truth, stride=m.stride)
            rows.append({"scene": scene.name, "camera": scene.camera, "method": m.label(), "stride": m.stride,
                         "mask": mask, "dx_m": dx_px / scene.px_per_m, "extract_ms": 1e3 * t_extract,
                         "grid_ms": 1e3 * t_grid, "mse": err.mse, "mse_m": err.mse_m, "rel": err.rel,
                         "cells": err.n_cells})
    return rows


def truth_flow_rows(scene: RenderedScene, *, workdir: Path) -> list[dict]:
    """Perfect flow (flow_truth.h5) gridded without and with the true mask: the floor of the error."""
    from crowdflow.flow.gridding import GridParams, grid_flow

    rows = []
    for mask in ("none", "true"):
        for dx_px, truth in scene.truths.items():
            out = workdir / "fields_truth.nc"
            grid_flow(scene.folder / "flow_truth.h5", out,
                      GridParams(dx=dx_px, mask="none" if mask == "none" else "background"), show_progress=False)
            err = field_error(open_fields(out), truth)
            rows.append({"scene": scene.name, "camera": scene.camera, "method": "true flow", "stride": 1,
                         "mask": mask, "dx_m": dx_px / scene.px_per_m, "extract_ms": 0.0, "grid_ms": 0.0,
                         "mse": err.mse, "mse_m": err.mse_m, "rel": err.rel, "cells": err.n_cells})
    return rows


@dataclass(frozen=True)
class Run:
    """One extraction of the table and the (mask, cell size) grids made from it."""

    method: Method
    masks: tuple[str, ...] = MASKS
    dxs_m: tuple[float, ...] = (0.5,)


_DIS = [Method(method="dis", preset=p, finest_scale=fs) for p in ("ultrafast", "fast", "medium") for fs in (None, 0, 1, 2)]
_SWEPT = (Method(preset="ultrafast"), Method(preset="medium"), Method(method="farneback"))
# every method at 0.5 m with all masks; the cell-size sweep for three of them; strides for three
PLAN_FULL = tuple(
    [Run(m, dxs_m=(0.5, 0.25, 1.0) if m in _SWEPT else (0.5,)) for m in (*_DIS, Method(method="farneback"))]
    + [Run(Method(method=m.method, preset=m.preset, stride=s), masks=("background", "true"))
       for m in _SWEPT for s in (2, 3, 4)])
PLAN_QUICK = (Run(Method(preset="ultrafast"), dxs_m=(0.5, 0.25, 1.0)), Run(Method(preset="medium")),
              Run(Method(method="farneback")), Run(Method(preset="ultrafast", stride=2), masks=("background",)))
# time windows with motion: the demo's door jam after the first push; the Juelich run's middle
WINDOWS = {"demo": (8.0, 4.0), "bottleneck": (20.0, 4.0)}


def accuracy_table(*, scenes=("demo", "bottleneck"), cameras=("clean", "cctv"), plan=PLAN_FULL,
                   dxs_m=(0.5, 0.25, 1.0), px_per_m: float = 40.0, duration: float | None = None,
                   workdir: Path, log=print) -> list[dict]:
    """The speed-against-error rows for every scene, camera, method, mask and cell size."""
    rows: list[dict] = []
    for name in scenes:
        start, dur = WINDOWS.get(name, (0.0, 4.0))
        for camera in cameras:
            folder = workdir / f"{name}_{camera}"
            scene = render_scene(name, camera=camera, folder=folder, dxs_m=dxs_m, px_per_m=px_per_m, start=start,
                                 duration=duration or dur)
            if camera == cameras[0]:
                rows += truth_flow_rows(scene, workdir=folder)
            for run in plan:
                new = evaluate(scene, run.method, masks=run.masks, dxs_m=run.dxs_m, workdir=folder)
                rows += new
                best = min(new, key=lambda r: r["rel"])
                log(f"{name:<10} {camera:<5} {run.method.label():<28} {new[0]['extract_ms']:6.1f} ms/pair  "
                    f"best rel {best['rel']:.3f} ({best['mask']}, {best['dx_m']:g} m)", flush=True)
    return rows


def markdown(rows: list[dict]) -> str:
    cols = ("scene", "camera", "method", "mask", "dx_m", "extract_ms", "grid_ms", "mse_m", "rel")
    fmt = {"dx_m": "{:g}", "extract_ms": "{:.1f}", "grid_ms": "{:.2f}", "mse_m": "{:.4f}", "rel": "{:.3f}"}
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append("| " + " | ".join(fmt.get(c, "{}").format(r[c]) for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="extract + grid against the truth on rendered scenes")
    ap.add_argument("--quick", action="store_true", help="4 methods, clean camera, demo only")
    ap.add_argument("--out", type=Path, default=Path("accuracy"))
    ap.add_argument("--scenes", default="demo,bottleneck")
    ap.add_argument("--cameras", default="clean,cctv")
    args = ap.parse_args(argv)
    import torch

    torch.set_num_threads(2)
    args.out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        if args.quick:
            rows = accuracy_table(scenes=("demo",), cameras=("clean",), plan=PLAN_QUICK, workdir=Path(tmp))
        else:
            rows = accuracy_table(scenes=tuple(args.scenes.split(",")), cameras=tuple(args.cameras.split(",")),
                                  workdir=Path(tmp))
    with open(args.out / "accuracy.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    (args.out / "accuracy.md").write_text(markdown(rows) + "\n")
    print(markdown(rows))


if __name__ == "__main__":
    main()
