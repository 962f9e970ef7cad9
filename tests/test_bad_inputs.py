"""Nothing breaks: every stage, fed bad files, bad values and a full disk, ends in one clear line.

Each case runs through the CLI and must give: exit code 2 (1 where a computation fails), exactly
one `error:` line, no traceback, nothing new in the cache (no entry, lock or temporary folder)
and nothing at `-o`. Failures are tagged TRACEBACK, CRASH, SILENT (exit 0 on bad input),
LEFTOVER or LINES, so a run of the sweep counts each kind.
"""

from __future__ import annotations

import errno
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from typer.testing import CliRunner

from crowdflow.cli.main import app
from crowdflow.io.fields import write_fields
from crowdflow.io.flowfile import write_flow
from crowdflow.io.grid import GridSpec
from tests.conftest import write_translation_video
from tests.test_train import drifting_blob

runner = CliRunner()
STAGES = ("synth", "extract", "grid", "train", "predict", "eval", "analyze", "simulate", "run")


# --- the world of good and bad files ------------------------------------------------------------

def _fields(path: Path, *, u_value=None, mass_value=None, nan_frame: int | None = None) -> Path:
    ds = drifting_blob(30)
    if u_value is not None:
        ds["u"].values[...] = u_value
    if mass_value is not None and "mass" in ds:
        ds["mass"].values[...] = mass_value
    if nan_frame is not None:
        ds["u"].values[nan_frame] = np.nan
        ds["v"].values[nan_frame] = np.nan
    write_fields(ds, path)
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("world")
    w: dict[str, Path] = {"dir": d}
    write_translation_video(d / "v.avi", n=8)
    w["video"] = d / "v.avi"
    w["fields"] = _fields(d / "f.nc")
    w["fields_inf"] = _fields(d / "f_inf.nc", u_value=np.inf)
    w["fields_nan"] = _fields(d / "f_nan.nc", u_value=np.nan)
    w["fields_nan0"] = _fields(d / "f_nan0.nc", nan_frame=0)
    w["fields_nan_test"] = _fields(d / "f_nan27.nc", nan_frame=27)  # inside the test split (last 20 %)
    w["fields_zero_mass"] = _fields(d / "f_m0.nc", mass_value=0.0)
    from tests.test_foreign_fields import piv_export
    w["foreign_irregular"] = piv_export(d / "piv_irregular.nc", irregular=True)  # a CF grid, x not regular
    t = np.arange(6) / 10.0
    flow = np.full((6, 32, 48, 2), 0.1, np.float32)
    write_flow(d / "flow.h5", flow, time=t, fps=10.0)
    w["flow"] = d / "flow.h5"
    write_flow(d / "flow_dt0.h5", flow, time=t, fps=10.0, dt=np.zeros(6))
    w["flow_dt0"] = d / "flow_dt0.h5"
    res = runner.invoke(app, ["train", "--fields", str(w["fields"]), "--model", "full", "--epochs", "1",
                              "--radius", "0.3", "--clip", "0.2s", "--clips-per-epoch", "1", "--cache-dir",
                              str(d / "trcache"), "-o", str(d / "model.pt")])
    assert res.exit_code == 0, res.output
    w["model"] = d / "model.pt"
    (d / "empty").write_bytes(b"")
    w["empty"] = d / "empty"
    (d / "text.txt").write_text("hello [n, H, W, 2]\n")
    w["text"] = d / "text.txt"
    torch.save({"a": 1}, d / "other.pt")
    w["torch_other"] = d / "other.pt"
    from crowdflow.learn.checkpoint import FORMAT
    torch.save({"format": FORMAT}, d / "half.pt")
    w["torch_half"] = d / "half.pt"
    for name in ("fields", "flow", "model", "video"):
        data = w[name].read_bytes()
        (d / f"trunc_{w[name].name}").write_bytes(data[: len(data) // 2])
        w[f"trunc_{name}"] = d / f"trunc_{w[name].name}"
        damaged = bytearray(data)
        mid = len(data) // 2
        damaged[mid - 8192: mid + 8192] = bytes(min(16384, len(data)))[: len(damaged[mid - 8192: mid + 8192])]
        (d / f"dmg_{w[name].name}").write_bytes(bytes(damaged))
        w[f"dmg_{name}"] = d / f"dmg_{w[name].name}"
    (d / "a_file").write_text("x")
    w["a_file"] = d / "a_file"
    from crowdflow.io.fields import open_fields
    good = open_fields(w["fields"])
    write_fields(good.drop_vars("mass"), d / "f_nomass.nc")
    w["fields_no_mass"] = d / "f_nomass.nc"
    write_fields(good.assign_attrs(space_units="px", units="px s-1"), d / "f_pixels.nc")
    w["fields_px"] = d / "f_pixels.nc"
    write_fields(good.assign_attrs(dx="abc"), d / "f_dxword.nc")
    w["fields_dx_word"] = d / "f_dxword.nc"
    write_fields(good.isel(time=0), d / "f_notime.nc")  # time a scalar: no series
    w["fields_no_time"] = d / "f_notime.nc"
    write_fields(good.assign(occupancy=good["u"] * 0 + np.inf), d / "f_occinf.nc")
    w["fields_occ_inf"] = d / "f_occinf.nc"
    write_flow(d / "flow_back.h5", flow, time=t[::-1].copy(), fps=10.0)
    w["flow_time_back"] = d / "flow_back.h5"
    frame0 = good.assign_coords(frame=good["frame"] * 0)
    write_fields(frame0, d / "f_frame0.nc")
    w["fields_frame0"] = d / "f_frame0.nc"  # analyze named frame 0 for every peak, predict wrote start_frame 0
    write_flow(d / "flow_frame_twice.h5", flow, time=t, fps=10.0, frame=np.array([0, 1, 2, 3, 3, 5]))
    w["flow_frame_twice"] = d / "flow_frame_twice.h5"  # it gridded, exit 0, with the frame repeated in fields.nc
    import h5py
    shutil.copy(d / "flow.h5", d / "flow_mask.h5")
    with h5py.File(d / "flow_mask.h5", "a") as h5:  # a mask of another frame size than the flow's
        h5.create_dataset("mask", data=np.ones((6, 8, 8), np.uint8))
    w["flow_mask_shape"] = d / "flow_mask.h5"
    write_fields(good.assign(occupancy=good["u"] * 0 + np.nan), d / "f_occnan.nc")
    w["fields_occ_nan"] = d / "f_occnan.nc"
    write_fields(good.assign(mass=good["mass"] * np.nan), d / "f_massnan.nc")
    w["fields_mass_nan"] = d / "f_massnan.nc"
    write_fields(good.isel(time=slice(0, 1)), d / "f_one.nc")  # one frame: what predict starts from
    w["fields_one"] = d / "f_one.nc"
    write_fields(good.assign_attrs(units="furlongs"), d / "f_furlongs.nc")  # read as m s-1 without a word
    w["fields_units_word"] = d / "f_furlongs.nc"
    nox = good.isel(x=slice(0, 0)).copy()  # no cells along x: it was blamed on the crowd mask
    for v in nox.variables:
        nox[v].encoding = {}  # no chunks of a zero-length dimension
    nox.to_netcdf(d / "f_nox.nc")
    w["fields_no_x"] = d / "f_nox.nc"
    write_fields(good.assign_attrs(start_frame=3, start_time=0.3, model="full"), d / "f_forecast.nc")
    w["fields_forecast"] = d / "f_forecast.nc"
    inf = flow.copy()
    inf[2] = np.inf
    write_flow(d / "flow_inf.h5", inf, time=t, fps=10.0)
    w["flow_inf"] = d / "flow_inf.h5"
    shutil.copy(d / "flow.h5", d / "flow_nocrowd.h5")
    with h5py.File(d / "flow_nocrowd.h5", "a") as h5:  # a crowd mask with no crowd in any frame
        h5.create_dataset("mask", data=np.zeros((6, 32, 48), np.uint8))
    w["flow_no_crowd"] = d / "flow_nocrowd.h5"
    import cv2
    cv2.imwrite(str(d / "black.png"), np.zeros((32, 48), np.uint8))
    w["black_png"] = d / "black.png"
    cv2.imwrite(str(d / "small.png"), np.full((8, 12), 255, np.uint8))  # the flow's aspect, a quarter its size
    w["small_png"] = d / "small.png"
    from crowdflow.sim.scene_file import scene_path
    scene = scene_path("bottleneck").read_text()
    assert "people = 170" in scene
    (d / "frac.toml").write_text(scene.replace("people = 170", "people = 10.5"))
    w["scene_people_frac"] = d / "frac.toml"
    (d / "traj_ragged.txt").write_text("# framerate: 16\n1 0 1.0 2.0 0\n1 1 1.0 2.0 0 5 6 7\n")
    w["traj_ragged"] = d / "traj_ragged.txt"  # pandas' tokenizer error ends in a newline
    write_fields(good.assign_coords(x=good["x"].values * 3), d / "f_x_vs_dx.nc")  # x spaced 3, dx = 1
    w["fields_x_vs_dx"] = d / "f_x_vs_dx.nc"
    write_fields(good.isel(x=slice(4, 5), y=slice(5, 6)).assign_attrs(origin=[4.0, 5.0]), d / "f_one_cell.nc")
    w["fields_one_cell"] = d / "f_one_cell.nc"
    write_fields(good.isel(x=slice(0, 3), y=slice(0, 3)), d / "f_corner.nc")  # 9 of the 120 cells
    w["fields_corner"] = d / "f_corner.nc"
    write_fields(good.transpose("x", "y", "time"), d / "f_transposed.nc")
    w["fields_transposed"] = d / "f_transposed.nc"
    write_fields(good.assign(v=good["v"] * 0 + 1e30), d / "f_huge.nc")
    w["fields_huge"] = d / "f_huge.nc"
    write_fields(drifting_blob(30, grid=GridSpec(x0=0.0, y0=0.0, dx=2.0, nx=12, ny=10)), d / "f_dx2.nc")
    w["fields_dx2"] = d / "f_dx2.nc"  # the model's units, another cell size
    still = good.copy(deep=True)
    still["u"].values[:-1] = np.nan  # only the last frame (in the test split) moves
    still["v"].values[:-1] = np.nan
    write_fields(still, d / "f_lastmove.nc")
    w["fields_last_moving"] = d / "f_lastmove.nc"
    return w


# --- the promise ---------------------------------------------------------------------------------

def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()} if root.exists() else set()


def check_promise(res, cache: Path, before: set[str], outs: list[Path], *, codes=(2,)) -> None:
    """One `error:` line, an exit code in codes, no traceback, nothing new in the cache or at -o."""
    text = res.output
    if res.exit_code == 0:
        raise AssertionError(f"SILENT: exit 0 on bad input\n{text}")
    if "Traceback" in text or (res.exception is not None and not isinstance(res.exception, SystemExit)):
        raise AssertionError(f"TRACEBACK: {res.exception!r}\n{text}")
    errors = [ln for ln in text.splitlines() if ln.startswith("error:")]
    if len(errors) != 1 or res.exit_code not in codes:
        raise AssertionError(f"LINES: exit {res.exit_code}, {len(errors)} error lines\n{text}")
    new = _files(cache) - before
    if new:
        raise AssertionError(f"LEFTOVER: new in the cache {sorted(new)}\n{text}")
    for o in outs:
        if o.exists() or any(p.name.startswith((".", ".tmp")) and o.name in p.name for p in o.parent.glob("*")
                             if o.parent.is_dir()):
            raise AssertionError(f"LEFTOVER: at -o {o}\n{text}")


def run_case(tmp_path: Path, args: list[str], *, out: bool = True, codes=(2,), env=None, outs=()):
    cache = tmp_path / "cache"
    before = _files(cache)
    out_path = tmp_path / "out" / "o"
    (tmp_path / "out").mkdir(exist_ok=True)
    extra = ["--cache-dir", str(cache)] + (["-o", str(out_path)] if out else [])
    res = runner.invoke(app, args + extra, env=env)
    check_promise(res, cache, before, [out_path, *outs] if out else list(outs), codes=codes)
    return res


def _pipeline(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(body)
    return p


# stage -> list of (case id, args with {placeholders}, whether -o applies)
CASES: list[tuple[str, list[str], bool]] = [
    # extract
    ("extract-text", ["extract", "{text}"], True),
    ("extract-empty", ["extract", "{empty}"], True),
    ("extract-fields", ["extract", "{fields}"], True),
    ("extract-trunc", ["extract", "{trunc_video}"], True),
    ("extract-inf", ["extract", "{video}", "--duration", "inf"], True),
    ("extract-start", ["extract", "{video}", "--start", "100"], True),
    ("extract-stride", ["extract", "{video}", "--stride", "0"], True),
    ("extract-scale", ["extract", "{video}", "--scale", "2"], True),
    ("extract-scale-tiny", ["extract", "{video}", "--scale", "0.001"], True),
    ("extract-mask-threshold", ["extract", "{video}", "--mask-threshold", "-1"], True),
    # grid
    ("grid-fields", ["grid", "{fields}"], True),
    ("grid-text", ["grid", "{text}"], True),
    ("grid-empty", ["grid", "{empty}"], True),
    ("grid-trunc", ["grid", "{trunc_flow}"], True),
    ("grid-model", ["grid", "{model}"], True),
    ("grid-dt0", ["grid", "{flow_dt0}", "--mask", "none"], True),
    ("grid-dx-tiny", ["grid", "{flow}", "--mask", "none", "--dx", "0.0001"], True),
    ("grid-dx-neg", ["grid", "{flow}", "--mask", "none", "--dx", "-1"], True),
    ("grid-dx-nan", ["grid", "{flow}", "--mask", "none", "--dx", "nan"], True),
    ("grid-mask-shape", ["grid", "{flow_mask_shape}"], True),
    ("grid-time-back", ["grid", "{flow_time_back}", "--mask", "none"], True),
    ("grid-frame-twice", ["grid", "{flow_frame_twice}", "--mask", "none"], True),
    ("analyze-frame0", ["analyze", "speed", "{fields_frame0}"], True),
    ("predict-frame0", ["predict", "--model", "{model}", "--fields", "{fields_frame0}", "--horizon", "0.2s"], True),
    ("grid-inf", ["grid", "{flow_inf}", "--mask", "none"], True),
    ("grid-mask-no-crowd", ["grid", "{flow_no_crowd}"], True),
    ("grid-png-black", ["grid", "{flow}", "--mask", "{black_png}"], True),
    # train
    ("train-flow", ["train", "--fields", "{flow}", "--epochs", "1"], True),
    ("train-units-word", ["train", "--fields", "{fields_units_word}", "--epochs", "1"], True),
    ("train-model-empty", ["train", "--fields", "{fields}", "--epochs", "1", "--model", ""], True),
    ("train-clip-no-frame", ["train", "--fields", "{fields}", "--epochs", "1", "--clip", "1ms"], True),
    ("train-drop-most", ["train", "--fields", "{fields}", "--epochs", "1", "--drop-frames", "0.99"], True),
    ("train-forecast", ["train", "--fields", "{fields_forecast}", "--epochs", "1"], True),
    ("train-text", ["train", "--fields", "{text}", "--epochs", "1"], True),
    ("train-empty", ["train", "--fields", "{empty}", "--epochs", "1"], True),
    ("train-model", ["train", "--fields", "{model}", "--epochs", "1"], True),
    ("train-trunc", ["train", "--fields", "{trunc_fields}", "--epochs", "1"], True),
    ("train-inf", ["train", "--fields", "{fields_inf}", "--epochs", "1"], True),
    ("train-lr", ["train", "--fields", "{fields}", "--lr", "-1", "--epochs", "1"], True),
    ("train-cpe", ["train", "--fields", "{fields}", "--clips-per-epoch", "0", "--epochs", "1"], True),
    ("train-epochs", ["train", "--fields", "{fields}", "--epochs", "0"], True),
    ("train-seed", ["train", "--fields", "{fields}", "--seed", "-1", "--epochs", "1"], True),
    ("train-radius-huge", ["train", "--fields", "{fields}", "--radius", "1e9", "--epochs", "1"], True),
    ("train-no-mass", ["train", "--fields", "{fields_no_mass}", "--epochs", "1"], True),
    ("train-mixed-units", ["train", "--fields", "{fields}", "--fields", "{fields_px}", "--epochs", "1"], True),
    # predict
    ("predict-model-fields", ["predict", "--model", "{fields}", "--fields", "{fields}"], True),
    ("predict-model-text", ["predict", "--model", "{text}", "--fields", "{fields}"], True),
    ("predict-model-other", ["predict", "--model", "{torch_other}", "--fields", "{fields}"], True),
    ("predict-model-half", ["predict", "--model", "{torch_half}", "--fields", "{fields}"], True),
    ("predict-model-trunc", ["predict", "--model", "{trunc_model}", "--fields", "{fields}"], True),
    ("predict-fields-flow", ["predict", "--model", "{model}", "--fields", "{flow}"], True),
    ("predict-fields-dmg", ["predict", "--model", "{model}", "--fields", "{dmg_fields}"], True),
    ("predict-horizon", ["predict", "--model", "{model}", "--fields", "{fields}", "--horizon", "1e9s"], True),
    ("predict-seed", ["predict", "--model", "{model}", "--fields", "{fields}", "--seed", "-1"], True),
    ("predict-nan-start", ["predict", "--model", "{model}", "--fields", "{fields_nan0}"], True),
    ("predict-no-mass", ["predict", "--model", "{model}", "--fields", "{fields_no_mass}"], True),
    ("predict-times-twice", ["predict", "--model", "{model}", "--fields", "{fields}", "--times", "1s,1s"], True),
    # eval
    ("eval-fields-flow", ["eval", "--model", "{model}", "--fields", "{flow}", "--baselines", "none"], False),
    ("eval-model-text", ["eval", "--model", "{text}", "--fields", "{fields}", "--baselines", "none"], False),
    ("eval-zero-mass", ["eval", "--model", "{model}", "--fields", "{fields_zero_mass}"], False),
    ("eval-all-nan", ["eval", "--model", "{model}", "--fields", "{fields_nan}"], False),
    ("eval-nan-test", ["eval", "--model", "{model}", "--fields", "{fields_nan_test}", "--horizon", "0.1s"], False),
    ("eval-trials", ["eval", "--model", "{model}", "--fields", "{fields}", "--trials", "0"], False),
    ("eval-horizon", ["eval", "--model", "{model}", "--fields", "{fields}", "--horizon", "-1"], False),
    ("eval-noise-huge", ["eval", "--model", "{model}", "--fields", "{fields}", "--noise", "gaussian:1e30"], False),
    ("eval-mixed-units", ["eval", "--fields", "{fields}", "--train-fields", "{fields_px}", "--baselines", "damped"],
     False),
    ("eval-split-nan", ["eval", "--model", "{model}", "--fields", "{fields}", "--split", "nan,0.2,0.2"], False),
    ("eval-foreign-irregular", ["eval", "--fields", "{foreign_irregular}", "--baselines", "persistence"], False),
    ("train-foreign-irregular", ["train", "--fields", "{foreign_irregular}", "--epochs", "1"], True),
    ("train-select-model", ["train", "--fields", "{fields}", "--select", "--model", "fluid", "--epochs", "1"], True),
    ("predict-alarm-zero", ["predict", "--model", "{model}", "--fields", "{fields}", "--alarm", "0"], True),
    ("predict-times-empty", ["predict", "--model", "{model}", "--fields", "{fields}", "--times", ""], True),
    ("predict-times-gap", ["predict", "--model", "{model}", "--fields", "{fields}", "--times", "0.1s,,0.2s"], True),
    ("predict-horizon-under-a-frame", ["predict", "--model", "{model}", "--fields", "{fields}", "--horizon", "1ms"],
     True),
    # analyze
    ("analyze-pressure-radius", ["analyze", "pressure", "{fields}", "--px-per-m", "40", "--pressure-radius", "-1"],
     True),
    ("analyze-foreign-irregular", ["analyze", "divergence", "{foreign_irregular}"], True),
    ("analyze-flow", ["analyze", "divergence", "{flow}"], True),
    ("analyze-empty", ["analyze", "divergence", "{empty}"], True),
    ("analyze-model", ["analyze", "divergence", "{model}"], True),
    ("analyze-trunc", ["analyze", "divergence", "{trunc_fields}"], True),
    ("analyze-zero-mass", ["analyze", "divergence", "{fields_zero_mass}"], True),
    ("analyze-inf", ["analyze", "divergence", "{fields_inf}"], True),
    ("analyze-quantity", ["analyze", "vorticityy", "{fields}"], True),
    ("analyze-dx-word", ["analyze", "divergence", "{fields_dx_word}"], True),
    ("analyze-no-x", ["analyze", "divergence", "{fields_no_x}"], True),
    ("analyze-body-area-huge", ["analyze", "density", "{fields}", "--body-area", "100"], True),
    ("analyze-pressure-radius-huge", ["analyze", "pressure", "{fields}", "--pressure-radius", "1e9"], True),
    ("analyze-threshold-nan", ["analyze", "density", "{fields}", "--density-threshold", "nan"], True),
    ("analyze-radius-zero", ["analyze", "density", "{fields}", "--radius", "0"], True),
    ("analyze-no-time", ["analyze", "divergence", "{fields_no_time}"], True),
    ("analyze-occupancy-inf", ["analyze", "divergence", "{fields_occ_inf}"], True),
    ("analyze-occupancy-nan", ["analyze", "divergence", "{fields_occ_nan}"], True),
    ("analyze-mass-nan", ["analyze", "density", "{fields_mass_nan}"], True),
    # simulate
    ("simulate-people", ["simulate", "--scene", "bottleneck", "--people", "1000000", "--no-video"], True),
    ("simulate-duration", ["simulate", "--scene", "bottleneck", "--duration", "1e9s", "--no-video"], True),
    ("simulate-exit", ["simulate", "--scene", "bottleneck", "--exit-width", "100m", "--no-video"], True),
    ("simulate-seed", ["simulate", "--scene", "bottleneck", "--seed", "-1", "--no-video"], True),
    ("simulate-people0", ["simulate", "--scene", "bottleneck", "--people", "0", "--no-video"], True),
    ("simulate-fps", ["simulate", "--scene", "bottleneck", "--fps", "0", "--no-video"], True),
    ("simulate-model", ["simulate", "--scene", "bottleneck", "--model", "{text}", "--no-video"], True),
    ("simulate-scene", ["simulate", "--scene", "{text}", "--no-video"], True),
    ("simulate-event-inf", ["simulate", "--scene", "bottleneck", "--event", "repel@1 POINT (3 4) strength=inf",
                            "--no-video"], True),
    ("simulate-event-nan", ["simulate", "--scene", "bottleneck", "--event", "repel@1 POINT (nan 4)", "--no-video"],
     True),
    ("simulate-event-line", ["simulate", "--scene", "bottleneck", "--event", "add-obstacle@1 LINESTRING (1 1, 2 2)",
                             "--no-video"], True),
    ("simulate-goal-tau", ["simulate", "--scene", "bottleneck", "--set", "goal_tau=0", "--no-video"], True),
    ("simulate-fps-slow", ["simulate", "--scene", "bottleneck", "--duration", "2s", "--fps", "0.001", "--no-video"],
     True),
    ("simulate-threads", ["simulate", "--scene", "bottleneck", "--threads", "0", "--no-video"], True),
    ("simulate-set-eps-huge", ["simulate", "--scene", "bottleneck", "--set", "eps=1e30", "--no-video"], True),
    ("simulate-people-fraction", ["simulate", "--scene", "{scene_people_frac}", "--no-video"], True),
    ("simulate-exit-unknown", ["simulate", "--scene", "bottleneck", "--exit", "nosuch", "--no-video"], True),
    ("simulate-radius-alone", ["simulate", "--scene", "bottleneck", "--radius", "-1", "--no-video"], True),
    ("simulate-event-no-place", ["simulate", "--scene", "bottleneck", "--event", "repel@100", "--no-video"], True),
    ("simulate-event-after-end", ["simulate", "--scene", "bottleneck", "--duration", "1s", "--event",
                                  "repel@100 POINT (3 4)", "--no-video"], True),
    ("simulate-attract-far", ["simulate", "--scene", "bottleneck", "--duration", "1s", "--event",
                              "attract@0.5 POINT (300 400)", "--no-video"], True),  # ran, exit 0: a pile at a wall
    ("simulate-repel-negative", ["simulate", "--scene", "bottleneck", "--duration", "1s", "--event",
                                 "repel@0.5 POINT (3 4) strength=-5", "--no-video"], True),  # pulled, exit 0
    ("simulate-attract-backwards", ["simulate", "--scene", "bottleneck", "--duration", "1s", "--event",
                                    "attract@0.5 POINT (3 4) speed=-1", "--no-video"], True),
    ("simulate-obstacle-nan", ["simulate", "--scene", "bottleneck", "--add-obstacle", "POINT(nan)", "--no-video"],
     True),
    ("simulate-traj-ragged", ["simulate", "--scene", "bottleneck", "--start-from", "{traj_ragged}", "--no-video"],
     True),
    # fields whose grid or values cannot be used
    ("analyze-x-vs-dx", ["analyze", "divergence", "{fields_x_vs_dx}"], True),
    ("predict-x-vs-dx", ["predict", "--model", "{model}", "--fields", "{fields_x_vs_dx}"], True),
    ("eval-one-cell", ["eval", "--model", "{model}", "--fields", "{fields_one_cell}", "--trials", "1",
                       "--baselines", "persistence", "--danger", "none", "--horizon", "0.2s"], False),
    ("train-one-cell", ["train", "--fields", "{fields_one_cell}", "--model", "fluid", "--epochs", "1", "--clip",
                        "0.2s", "--clips-per-epoch", "1", "--no-closure"], True),
    ("predict-one-cell", ["predict", "--model", "{model}", "--fields", "{fields_one_cell}"], True),
    ("eval-mean-field-other-grid", ["eval", "--fields", "{fields}", "--train-fields", "{fields_corner}",
                                    "--baselines", "mean-field", "--horizon", "0.2s"], False),
    ("analyze-transposed", ["analyze", "divergence", "{fields_transposed}"], True),
    ("analyze-huge", ["analyze", "divergence", "{fields_huge}"], True),
    ("predict-huge", ["predict", "--model", "{model}", "--fields", "{fields_huge}"], True),
    ("eval-baselines-empty", ["eval", "--fields", "{fields}", "--baselines", ""], False),
    ("eval-seed", ["eval", "--fields", "{fields}", "--baselines", "persistence", "--seed", "-5"], False),
    ("grid-png-small", ["grid", "{flow}", "--mask", "{small_png}"], True),
    # synth
    ("synth-seed", ["synth", "demo", "--seed", "-1"], True),
    ("synth-text", ["synth", "{text}"], True),
    ("synth-empty", ["synth", "{empty}"], True),
    ("synth-dx", ["synth", "demo", "--dx", "0"], True),
    ("synth-fps", ["synth", "demo", "--fps", "-1"], True),
    ("synth-fps-huge", ["synth", "demo", "--fps", "1e6"], True),
    ("synth-traj-ragged", ["synth", "{traj_ragged}"], True),
]

# case id -> what its one line must say (the line names what is wrong, not a symptom of it)
SAYS = {
    "simulate-repel-negative": "a repel event's strength=-5 must be > 0; e.g. strength=3; to move people the other "
                               "way use an attract event",
    "simulate-attract-backwards": "an attract event's speed=-1 must be >= 0",
    "analyze-frame0": "its frame coordinate does not increase with time (index 1: frame 0 after 0)",
    "predict-frame0": "its frame coordinate does not increase with time (index 1: frame 0 after 0)",
    "simulate-attract-far": "lies outside scene bottleneck, farther from it than the scene is wide (490 m)",
    "grid-frame-twice": "'frame' is not finite and increasing (pair 4: video frame 3)",
    "analyze-body-area-huge": "--body-area 100 m^2 is outside the sensible range",  # a map of nothing, exit 0
    "analyze-pressure-radius-huge": "--pressure-radius 1e+09 m is outside the sensible range",
    "train-model-empty": "--model is empty",  # '' trained the full model
    "analyze-no-x": "its grid has 0 cells along x",
    "analyze-mass-nan": "variable mass holds no finite value",
    "analyze-occupancy-nan": "variable occupancy holds no finite value",
    "grid-inf": "has infinite flow (frame 2)",
    "grid-mask-no-crowd": "its crowd mask marks no crowd pixel in any of its 6 frames",
    "grid-png-black": "marks no crowd: no pixel is brighter than 127 of 255",
    "train-select-model": "--model fluid would be ignored",
    "predict-alarm-zero": "e.g. --alarm 5 (",
    "predict-times-empty": "--times '' has an empty entry",
    "predict-times-gap": "--times '0.1s,,0.2s' has an empty entry",
    "predict-horizon-under-a-frame": "--horizon 0.001 s is shorter than one frame interval",
    "analyze-pressure-radius": "--pressure-radius -1.0 must be a positive number",
    "simulate-set-eps-huge": "--set eps=1e30 is outside 0 .. 1e+06",
    "simulate-people-fraction": "spawn[0].people = 10.5 is not a whole number",
    "simulate-exit-unknown": "--exit 'nosuch': scene bottleneck has no exit of that name (its exits: 'corridor end')",
    "simulate-radius-alone": "--radius -1 must be a positive length",
    "simulate-event-no-place": "has no place: a WKT geometry must follow the time",
    "simulate-event-after-end": "starts at 100 s, at or after the end of the 1 s run",
    "simulate-obstacle-nan": "--add-obstacle 'POINT(nan)' has non-finite coordinates",
    "simulate-traj-ragged": "(Expected 5 fields in line 3, saw 8); pass",
    "synth-traj-ragged": "(Expected 5 fields in line 3, saw 8); pass",
    "analyze-x-vs-dx": "coordinate x is spaced 3 apart but its attribute dx is 1",
    "predict-x-vs-dx": "coordinate x is spaced 3 apart but its attribute dx is 1",
    "eval-one-cell": "its grid of 1 x 1 cells is too small to score",
    "predict-one-cell": "its grid of 1 x 1 cells is too small to predict on",
    "eval-mean-field-other-grid": "mean-field fits on training fields of 3 x 3 cells of 1 at (0, 0) but would score "
                                  "fields of 12 x 10 cells",
    "analyze-transposed": "variable u has dims ('x', 'y', 'time'), expected (time, y, x)",
    "eval-baselines-empty": "--baselines is empty",
    "eval-seed": "--seed -5 must be a whole number from 0 to",
    "grid-png-small": "is 12 x 8 px, smaller than the flow's 48 x 32 px frames",
    "analyze-huge": "variable v reaches 1e+30 m s-1, beyond any crowd's speed",
    "predict-huge": "variable v reaches 1e+30 m s-1, beyond any crowd's speed",
}

PIPELINES = {
    "run-dx-word": '[[stage]]\nname = "extract"\nvideo = "{video}"\n\n[[stage]]\nname = "grid"\ndx = "twenty"\n',
    "run-epochs0": '[[stage]]\nname = "extract"\nvideo = "{video}"\n\n[[stage]]\nname = "grid"\nmask = "none"\n\n'
                   '[[stage]]\nname = "train"\nepochs = 0\n',
    "run-garbage": 'this is [not toml',
    "run-empty": '',
    "run-unknown": '[[stage]]\nname = "extrakt"\n',
    "run-video-text": '[[stage]]\nname = "extract"\nvideo = "{text}"\n',
    "run-event-number": '[[stage]]\nname = "simulate"\nscene = "evacuation"\nevents = [3]\n',
    "run-obstacle-radius": '[[stage]]\nname = "simulate"\nscene = "evacuation"\nobstacles = [["POINT (1 1)", "x"]]\n',
    "run-people-fraction": '[[stage]]\nname = "simulate"\nscene = "evacuation"\npeople = 2.5\n',
    "run-set-word": '[[stage]]\nname = "simulate"\nscene = "evacuation"\nset = {{eps = "x"}}\n',
    "run-stage-table": '[stage]\nname = "extract"\nvideo = "{video}"\n',
    "run-fields-list": '[[stage]]\nname = "analyze"\nfields = ["{fields}", "{fields}"]\n',
    "run-prediction-and-fields": '[[stage]]\nname = "analyze"\nprediction = true\nfields = "{fields}"\n',
}


def _fill(args: list[str], w: dict[str, Path]) -> list[str]:
    return [a.format(**{k: str(v) for k, v in w.items()}) for a in args]


@pytest.mark.parametrize("case,args,out", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_one_line_and_leaves_nothing(world, tmp_path, case, args, out):
    res = run_case(tmp_path, _fill(args, world), out=out)
    if case in SAYS:
        line = next(ln for ln in res.output.splitlines() if ln.startswith("error:"))
        assert SAYS[case] in line, f"LINES: the line does not say {SAYS[case]!r}\n{res.output}"
        assert res.output.strip().count("\n") == 0, f"LINES: more than the one line\n{res.output}"


def test_grid_refuses_a_flow_whose_every_frame_is_missing(tmp_path):
    write_flow(tmp_path / "nan.h5", np.full((4, 32, 48, 2), np.nan, np.float32), time=np.arange(4) / 10.0, fps=10.0)
    res = run_case(tmp_path, ["grid", str(tmp_path / "nan.h5"), "--mask", "none", "--allow-missing"])
    assert "every one of its 4 frames has NaN flow (missing)" in res.output


@pytest.mark.parametrize("case,says", [("train-clip-no-frame", "--clip 0.001 s is shorter than one frame interval"),
                                       ("train-drop-most", "a smaller --drop-frames"),  # it blamed the fields
                                       ("train-units-word", "attribute units = 'furlongs' contradicts space_units = "
                                                            "'m' (velocities in m s-1)"),
                                       ("train-forecast", "is a prediction of model 'full', not observed fields")])
def test_train_names_what_is_wrong_with_its_fields_or_options(world, tmp_path, case, says):
    """units = furlongs was read as m s-1 and a prediction.nc trained on, each with exit 0."""
    args = next(a for c, a, _ in CASES if c == case)
    res = run_case(tmp_path, _fill(args, world))  # its status line on the model's size comes first
    assert says in res.output, res.output


def test_train_refuses_a_one_cell_grid_naming_its_size(world, tmp_path):
    args = next(a for c, a, _ in CASES if c == "train-one-cell")
    res = run_case(tmp_path, _fill(args, world))  # its status line on the model's size comes first
    assert "its grid of 1 x 1 cells is too small to train on (at least 3 x 3 cells)" in res.output


RESUME = ["train", "--fields", "{fields}", "--resume", "{model}", "--model", "full"]  # model: 1 epoch, clip 0.2 s


@pytest.mark.parametrize("args,says", [
    (RESUME[:2] + ["{fields_px}"] + RESUME[3:] + ["--epochs", "2", "--radius", "0.3"],
     "model.pt was trained on fields in m (dx 1); the --fields are in px (dx 1); resume only on fields of the same "
     "units and cell size, or train afresh without --resume"),
    (RESUME[:2] + ["{fields_dx2}"] + RESUME[3:] + ["--epochs", "2"], "in m (dx 1); the --fields are in m (dx 2)"),
    (RESUME + ["--epochs", "2", "--clip", "0.5s"], "--clip 0.5 s differs from the 0.2 s "),
    (RESUME + ["--epochs", "2", "--radius", "0.5"], "--radius 0.5 m differs from the 0.3 m "),
    (RESUME + ["--epochs", "1"], "model.pt already ran 1 epoch; --epochs 1 trains none; give more --epochs"),
    (["train", "--fields", "{fields}", "--select", "--resume", "{model}", "--epochs", "2"],
     "--select trains every variant from scratch, --resume continues one model; drop one of them"),
], ids=["units", "dx", "clip", "radius", "epochs", "select"])
def test_a_resume_that_cannot_go_on_is_refused_before_training(world, tmp_path, args, says):
    res = run_case(tmp_path, _fill(args, world))
    line = next(ln for ln in res.output.splitlines() if ln.startswith("error:"))
    assert says in line and "epoch   1" not in res.output, res.output


def test_training_frames_without_motion_are_named(world, tmp_path):
    res = run_case(tmp_path, _fill(["train", "--fields", "{fields_last_moving}", "--model", "fluid", "--epochs", "1"],
                                   world))
    assert ("the training frames 0..17 of f_lastmove.nc have no valid velocity (every u, v is 0 or missing; only "
            "frame 29, in the test split, has one)") in res.output


def test_the_sweep_says_what_is_wrong_only_of_its_cases():
    assert set(SAYS) <= {c[0] for c in CASES}


@pytest.mark.parametrize("case", sorted(PIPELINES))
def test_bad_pipeline_is_one_line_and_leaves_nothing(world, tmp_path, case):
    p = _pipeline(tmp_path, PIPELINES[case].format(**{k: str(v) for k, v in world.items()}))
    run_case(tmp_path, ["run", str(p)], out=False)


def test_every_stage_is_swept():
    swept = {c[1][0] for c in CASES} | {"run"}
    assert swept == set(STAGES)


# --- -o that cannot be written: refused before computing, for file and folder outputs -----------

@pytest.mark.parametrize("args", [
    ["grid", "{flow}", "--mask", "none"],
    ["train", "--fields", "{fields}", "--epochs", "1", "--clips-per-epoch", "1", "--clip", "0.2s"],
    ["analyze", "divergence", "{fields}"],
    ["simulate", "--scene", "bottleneck", "--people", "5", "--duration", "1s", "--no-video"],
    ["synth", "demo", "--duration", "1s"],
], ids=["grid", "train", "analyze", "simulate", "synth"])
@pytest.mark.parametrize("where", ["missing-folder", "under-a-file"])
def test_unwritable_o_fails_before_computing(world, tmp_path, args, where):
    target = tmp_path / "nope" / "x" if where == "missing-folder" else world["a_file"] / "x"
    cache = tmp_path / "cache"
    res = runner.invoke(app, _fill(args, world) + ["--cache-dir", str(cache), "-o", str(target)])
    check_promise(res, cache, set(), [])


# --- a full disk --------------------------------------------------------------------------------

@pytest.fixture
def full_disk(tmp_path):
    """A folder on a tiny filesystem with ~8 KiB free (a tmpfs, where this process may mount one)."""
    mnt = tmp_path / "tiny"
    mnt.mkdir()
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("mounting a tmpfs needs root; the monkeypatched ENOSPC test covers this")
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mnt)], capture_output=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.decode().strip()})")
    try:
        with open(mnt / "filler", "wb") as f:
            try:
                f.write(b"\0" * (256 * 1024 - 8192))
            except OSError:
                pass
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


DISK_CASES = [
    ["extract", "{video}"],
    ["grid", "{flow}", "--mask", "none"],
    ["train", "--fields", "{fields}", "--epochs", "1", "--clips-per-epoch", "1", "--clip", "0.2s",
     "--radius", "0.3"],
    ["predict", "--model", "{model}", "--fields", "{fields}", "--trials", "1", "--horizon", "0.2s"],
    ["eval", "--model", "{model}", "--fields", "{fields}", "--trials", "1", "--baselines", "persistence",
     "--horizon", "0.2s"],
    ["analyze", "divergence", "{fields}"],
    ["simulate", "--scene", "bottleneck", "--people", "5", "--duration", "1s", "--no-video"],
    ["synth", "demo", "--duration", "1s"],
]


@pytest.mark.parametrize("args", DISK_CASES, ids=[a[0] for a in DISK_CASES])
def test_full_cache_disk_is_one_line_and_leaves_nothing(world, full_disk, args):
    cache = full_disk / "cache"
    before = _files(full_disk)
    res = runner.invoke(app, _fill(args, world) + ["--cache-dir", str(cache)])
    check_promise(res, full_disk, before, [])
    assert "no space left on device" in res.output


@pytest.mark.parametrize("args", [a for a in DISK_CASES if a[0] in ("analyze", "simulate", "synth", "grid")],
                         ids=["grid", "analyze", "simulate", "synth"])
def test_full_o_disk_is_one_line_and_leaves_no_partial_output(world, full_disk, tmp_path, args):
    out = full_disk / "out"
    res = runner.invoke(app, _fill(args, world) + ["--cache-dir", str(tmp_path / "cache"), "-o", str(out)])
    check_promise(res, full_disk, _files(full_disk), [out])
    assert "no space left on device" in res.output


def test_enospc_from_any_write_is_one_line(world, tmp_path, monkeypatch):
    """Without a tmpfs: the write of the manifest raises ENOSPC; the stage's temporary folder goes."""
    from crowdflow.cache.store import Store

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", "manifest.json")

    monkeypatch.setattr(Store, "commit", full)
    res = run_case(tmp_path, _fill(["grid", "{flow}", "--mask", "none"], world))
    assert "no space left on device writing manifest.json" in res.output


def test_unexpected_error_is_one_line_naming_the_stage_and_debug_shows_the_traceback(world, tmp_path,
                                                                                     monkeypatch):
    import crowdflow.stages.grid as gridding  # the stage module holds the name it calls

    def boom(*a, **k):
        raise ZeroDivisionError("planted")

    monkeypatch.setattr(gridding, "grid_flow", boom)
    res = run_case(tmp_path, _fill(["grid", "{flow}", "--mask", "none"], world), codes=(1,))
    assert "grid failed unexpectedly: ZeroDivisionError: planted" in res.output and "--debug" in res.output
    res = runner.invoke(app, ["--debug", *_fill(["grid", "{flow}", "--mask", "none"], world),
                              "--cache-dir", str(tmp_path / "c2")])
    assert res.exit_code == 1 and "ZeroDivisionError" in res.output
    assert "Traceback" in res.output or "Traceback" in (res.stderr if hasattr(res, "stderr") else "")


def test_bracketed_text_survives_the_error_line(tmp_path):
    from crowdflow.cli.main import print_error
    from crowdflow.ui import err_console

    with err_console.capture() as cap:
        print_error("dataset 'flow' has shape (3,), expected [n, H, W, 2]; has no [] tables")
    assert "expected [n, H, W, 2]" in cap.get() and "no [] tables" in cap.get()


def test_usage_errors_keep_exit_code_2():
    assert runner.invoke(app, ["grid", "--dx", "abc"]).exit_code == 2
    assert runner.invoke(app, ["no-such-verb"]).exit_code == 2


def test_an_output_that_is_an_input_is_refused_and_the_input_survives(world, tmp_path):
    """-o (and eval's --json, --csv, --plot) naming one of the command's own inputs overwrote it, exit 0: a flow
    became fields, fields a model, a model a PNG."""
    def copy(name):
        dst = tmp_path / world[name].name
        shutil.copyfile(world[name], dst)
        return dst
    flow, fields, model = copy("flow"), copy("fields"), copy("model")
    folder = tmp_path / "an"
    folder.mkdir()
    shutil.copyfile(world["fields"], folder / "analysis.nc")
    cache = ["--cache-dir", str(tmp_path / "c")]
    cases = [(["grid", str(flow), "-o", str(flow)], flow),
             (["train", "--fields", str(fields), "--model", "fluid", "--epochs", "1", "--clip", "0.2s",
               "--radius", "0.3", "-o", str(fields)], fields),
             (["predict", "--model", str(model), "--fields", str(fields), "--horizon", "0.2s", "-o", str(model)], model),
             (["analyze", "curl", str(folder / "analysis.nc"), "-o", str(folder)], folder / "analysis.nc"),
             (["eval", "--model", str(model), "--fields", str(fields), "--baselines", "persistence", "--plot",
               str(model)], model)]
    for args, victim in cases:
        before = victim.read_bytes()
        res = runner.invoke(app, [*args, *cache])
        assert res.exit_code == 2 and "would overwrite the input" in res.output, (args, res.output)
        assert victim.read_bytes() == before, args
    res = runner.invoke(app, ["eval", "--model", str(model), "--fields", str(fields), "--json", str(tmp_path / "m"),
                              "--csv", str(tmp_path / "m"), *cache])
    assert res.exit_code == 2 and "name the same file" in res.output
    beside = tmp_path / "p.trajectories.csv"  # predict -o p.nc writes its trajectories there
    shutil.copyfile(world["model"], beside)
    before = beside.read_bytes()
    res = runner.invoke(app, ["predict", "--model", str(beside), "--fields", str(fields), "--horizon", "0.2s",
                              "-o", str(tmp_path / "p.nc"), *cache])
    assert res.exit_code == 2 and "would overwrite the input" in res.output and beside.read_bytes() == before


def test_a_window_that_crosses_where_a_truncated_video_breaks_off_is_refused(tmp_path):
    """--start / --duration over the part of a truncated file that is gone gave a short flow, exit 0, cached as the
    whole window; a window before the break is fine, and a window that holds no frame says so (not "corrupt")."""
    from crowdflow.flow.video import probe

    write_translation_video(tmp_path / "v.avi", n=100, fps=10.0)
    data = (tmp_path / "v.avi").read_bytes()
    (tmp_path / "cut.avi").write_bytes(data[: int(0.6 * len(data))])
    assert probe(tmp_path / "cut.avi").n_frames == 100  # the container still says 100 frames
    cache = ["--cache-dir", str(tmp_path / "c")]
    res = runner.invoke(app, ["extract", str(tmp_path / "cut.avi"), "--start", "5s", "--duration", "4s", *cache])
    assert res.exit_code == 2 and "truncated" in res.output, res.output
    assert not (tmp_path / "c" / "extract").exists() or not any((tmp_path / "c" / "extract").rglob("flow.h5"))
    res = runner.invoke(app, ["extract", str(tmp_path / "cut.avi"), "--start", "1s", "--duration", "2s", *cache])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["extract", str(tmp_path / "v.avi"), "--start", "1.02s", "--duration", "0.01s", *cache])
    assert res.exit_code == 2 and "holds no frame" in res.output, res.output


def test_an_empty_cache_dir_or_a_file_as_the_cache_is_refused(world, tmp_path, monkeypatch):
    """--cache-dir '' made the working folder the cache (./grid/...); a file as the cache made predict say
    "no grid artifact in the cache, run crowdflow grid"."""
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["grid", str(world["flow"]), "--mask", "none", "--cache-dir", ""])
    assert res.exit_code == 2 and "--cache-dir is empty" in res.output, res.output
    assert not (tmp_path / "grid").exists()
    (tmp_path / "afile").write_text("x")
    res = runner.invoke(app, ["predict", "--model", str(world["model"]), "--cache-dir", str(tmp_path / "afile")])
    assert res.exit_code == 2 and "is a file, not a folder" in res.output, res.output


def test_infinite_flow_is_one_line_without_a_numpy_warning(tmp_path):
    """numpy's "invalid value encountered in multiply", with its source line, came before the error line."""
    import warnings

    flow = np.full((4, 32, 48, 2), 0.1, np.float32)
    flow[1] = np.inf
    write_flow(tmp_path / "inf.h5", flow, time=np.arange(4) / 10.0, fps=10.0)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        res = runner.invoke(app, ["grid", str(tmp_path / "inf.h5"), "--mask", "none", "--cache-dir",
                                  str(tmp_path / "c")])
    assert res.exit_code == 2 and "has infinite flow (frame 1)" in res.output, res.output
    assert not [w for w in caught if issubclass(w.category, RuntimeWarning)], [str(w.message) for w in caught]


def test_frames_too_small_for_flow_are_said_so_not_fixed_by_a_smaller_scale(tmp_path):
    """A 1 x 1 px video was told to pass --scale 0.5, which only shrinks frames."""
    import cv2

    wr = cv2.VideoWriter(str(tmp_path / "tiny.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (1, 1))
    for k in range(6):
        wr.write(np.full((1, 1, 3), 40 * k, np.uint8))
    wr.release()
    res = runner.invoke(app, ["extract", str(tmp_path / "tiny.avi"), "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and "too small for flow (at least 8 px a side)" in res.output, res.output
    assert "--scale" not in res.output
    write_translation_video(tmp_path / "small.avi", n=6, h=20, w=24)
    res = runner.invoke(app, ["extract", str(tmp_path / "small.avi"), "--scale", "0.1", "--cache-dir",
                              str(tmp_path / "c")])
    assert res.exit_code == 2 and "at least 0.4" in res.output, res.output


@pytest.mark.parametrize("size, scale, says", [
    ((10, 10), "1", "DIS flow needs frames of at least 16 px a side, and these are 10 x 10 px; pass --method "
                    "farneback (from 8 px a side)"),
    ((40, 40), "0.25", "these are 10 x 10 px (at --scale 0.25); pass --method farneback (from 8 px a side), or a "
                       "larger --scale"),
    ((12, 64), "1", "these are 64 x 12 px; pass --method farneback"),  # OpenCV segfaulted: exit 139, no line (review)
])
def test_frames_too_small_for_dis_are_one_line(tmp_path, size, scale, says):
    """OpenCV's DIS asserts 12 px along one side: an 8 x 8 or a --scale 0.12 video was 'extract failed unexpectedly'
    with OpenCV's assertion, exit 1 (helper-76)."""
    write_translation_video(tmp_path / "v.avi", n=4, h=size[0], w=size[1])
    res = runner.invoke(app, ["extract", str(tmp_path / "v.avi"), "--method", "dis", "--scale", scale,
                              "--cache-dir", str(tmp_path / "c")])
    assert res.exit_code == 2 and says in " ".join(res.output.split()), res.output


def test_grid_cells_smaller_than_a_pixel_are_refused(tmp_path):
    """`grid --dx 0.5` on px fields (0.5 meant in metres) gridded cells of half a pixel, most holding none, and train
    ran on them, exit 0 (helper-76)."""
    from crowdflow.io.flowfile import write_flow

    write_flow(tmp_path / "f.h5", np.full((3, 32, 48, 2), 0.1, np.float32), time=np.arange(3) / 10.0, fps=10.0)
    res = runner.invoke(app, ["grid", str(tmp_path / "f.h5"), "--mask", "none", "--dx", "0.5", "--cache-dir",
                              str(tmp_path / "c")])
    said = " ".join(res.output.split())
    assert res.exit_code == 2 and "grid --dx 0.5 px is smaller than a pixel of the flow (1 px)" in said, res.output
    assert "or calibrate (--px-per-m, --calibration) to give it in metres" in said


def test_an_option_of_one_value_given_twice_is_refused_not_silently_the_last(tmp_path):
    """`grid --dx 20 --dx 10` gridded at 10 without a word; lists (--model A --model B) and flags may repeat."""
    for args in (["grid", "f.h5", "--dx", "20", "--dx=10"], ["analyze", "curl", "f.nc", "-o", "a", "--output", "b"],
                 ["cache", "list", "--cache-dir", "a", "--cache-dir", "b"], ["predict", "-o", "a", "-ob"],
                 ["bench", "--json", "a", "--json", "b", "--quick"]):  # a group's own options too
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and "given 2 times" in res.output and "Traceback" not in res.output, res.output
        assert not (tmp_path / "a").exists()
    res = runner.invoke(app, ["eval", "--model", "a.pt", "--model", "b.pt", "--cache-dir", str(tmp_path / "c")])
    assert "given 2 times" not in res.output
    res = runner.invoke(app, ["bench", "engine", "--quick", "--quick", "--threads", "0"])
    assert "given 2 times" not in res.output
    res = runner.invoke(app, ["grid", "f.h5", "--dx", "20", "--help"])  # help wins
    assert res.exit_code == 0 and "Usage" in res.output


# --- the cache after errors, kills and damage ---------------------------------------------------

def test_normal_run_leaves_no_lock_and_a_killed_runs_temporary_is_swept_and_reported(world, tmp_path):
    cache = tmp_path / "cache"
    args = _fill(["grid", "{flow}", "--mask", "none", "--cache-dir", str(cache)], world)
    assert runner.invoke(app, args).exit_code == 0
    assert not list(cache.rglob("*.lock"))
    # a run killed mid-stage: a temporary folder of a process that is gone
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    tmp = next(cache.glob("grid/*")) / f".tmp-deadbeef-{dead.pid}-x"
    tmp.mkdir()
    (tmp / "fields.nc").write_bytes(b"partial")
    res = runner.invoke(app, ["cache", "verify", "--cache-dir", str(cache)])
    assert res.exit_code == 0 and "leftover" in res.output and "1 leftover" in res.output
    assert not tmp.exists()
    tmp.mkdir()
    res = runner.invoke(app, args[:-2] + ["--dx", "10", "--cache-dir", str(cache)])  # another key of grid
    assert res.exit_code == 0 and not tmp.exists()


def test_a_hit_whose_file_was_damaged_is_recomputed(world, tmp_path):
    cache = tmp_path / "cache"
    args = _fill(["grid", "{flow}", "--mask", "none", "--cache-dir", str(cache)], world)
    assert runner.invoke(app, args).exit_code == 0
    f = next(cache.glob("grid/*/*/fields.nc"))
    data = bytearray(f.read_bytes())
    mid = len(data) // 2
    data[mid: mid + 512] = bytes(x ^ 0xFF for x in data[mid: mid + 512])
    f.write_bytes(bytes(data))
    res = runner.invoke(app, args)
    assert res.exit_code == 0 and "corrupt entry" in res.output and "computed" in res.output


def test_a_killed_o_copy_is_swept_by_the_next(world, tmp_path):
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "f.nc"
    stale = tmp_path / f".tmp-crowdflow-{dead.pid}-f.nc"
    stale.write_bytes(b"partial")
    res = runner.invoke(app, _fill(["grid", "{flow}", "--mask", "none", "--cache-dir", str(tmp_path / "c"),
                                    "-o", str(out)], world))
    assert res.exit_code == 0 and out.is_file() and not stale.exists()


# --- property-based: option values and damaged bytes --------------------------------------------

_BAD_NUMBERS = st.sampled_from(["-1", "0", "nan", "inf", "-inf", "1e400", "abc", "", "1e9", "-0"])


@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--dx", "--roi"]), value=_BAD_NUMBERS)
def test_grid_options(world, tmp_path, option, value):
    args = ["grid", str(world["flow"]), "--mask", "none", option, value]
    res = runner.invoke(app, args + ["--cache-dir", str(tmp_path / "c")], env={"CROWDFLOW_MAX_MEMORY": "2e9"})
    if res.exit_code != 0:
        assert "Traceback" not in res.output and res.exit_code == 2
        assert sum(ln.startswith("error:") or "Error" in ln for ln in res.output.splitlines()) >= 1


@settings(max_examples=12, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(option=st.sampled_from(["--horizon", "--trials", "--seed", "--start"]), value=_BAD_NUMBERS)
def test_predict_options(world, tmp_path, option, value):
    args = ["predict", "--model", str(world["model"]), "--fields", str(world["fields"]), "--trials", "1",
            "--horizon", "0.2s", option, value]
    res = runner.invoke(app, args + ["--cache-dir", str(tmp_path / "c")])
    assert "Traceback" not in res.output and res.exit_code in (0, 2), res.output
    if value in ("nan", "inf", "-inf", "1e400", "abc", "-1") and option != "--start":
        assert res.exit_code == 2, res.output


def _damage(data: bytes, offset: float, length: int, mode: str) -> bytes:
    b = bytearray(data)
    at = int(offset * max(len(b) - 1, 0))
    if mode == "truncate":
        return bytes(b[:at])
    if mode == "zero":
        b[at: at + length] = bytes(len(b[at: at + length]))
    else:
        b[at: at + length] = bytes((x ^ 0xFF) for x in b[at: at + length])
    return bytes(b)


@settings(max_examples=10, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["fields", "flow", "model"]), offset=st.floats(0, 1), length=st.integers(1, 16384),
       mode=st.sampled_from(["truncate", "zero", "flip"]))
def test_damaged_files_never_crash(world, tmp_path, kind, offset, length, mode):
    """A damaged file, fed to the stages that read its kind, in a child process (a segfault shows)."""
    bad = tmp_path / f"bad_{world[kind].name}"
    bad.write_bytes(_damage(world[kind].read_bytes(), offset, length, mode))
    stage = {"fields": ["analyze", "divergence", str(bad)], "flow": ["grid", str(bad), "--mask", "none"],
             "model": ["predict", "--model", str(bad), "--fields", str(world["fields"]), "--trials", "1",
                       "--horizon", "0.2s"]}[kind]
    r = subprocess.run([sys.executable, "-m", "crowdflow.cli.main", *stage, "--cache-dir", str(tmp_path / "c")],
                       capture_output=True, text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode >= 0, f"CRASH: signal {-r.returncode}\n{r.stderr}"
    assert "Traceback" not in r.stderr, f"TRACEBACK\n{r.stderr}"
    if r.returncode != 0:
        assert r.returncode in (1, 2) and sum(ln.startswith("error:") for ln in r.stderr.splitlines()) == 1, r.stderr


@pytest.mark.slow
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kind=st.sampled_from(["fields", "flow", "model"]), offset=st.floats(0, 1), length=st.integers(1, 65536),
       mode=st.sampled_from(["truncate", "zero", "flip"]))
def test_damaged_files_never_crash_wide(world, tmp_path, kind, offset, length, mode):
    test_damaged_files_never_crash.hypothesis.inner_test(world, tmp_path, kind, offset, length, mode)


def test_a_pseudo_filesystem_is_not_a_full_disk():
    """/proc has no blocks at all: -o there is a folder that cannot be written, not a full disk."""
    from crowdflow.cache.stage import disk_full

    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc on this system")
    assert not disk_full(Path("/proc/x"))
    res = runner.invoke(app, ["analyze", "speed", "/nonexistent.nc", "-o", "/proc/x"])
    assert res.exit_code == 2 and "no space left" not in res.output


@pytest.mark.parametrize("args", [["synth", "demo", "--duration", "1s", "-o", "/proc/x.mp4"],
                                  ["simulate", "--scene", "bottleneck", "--people", "5", "--duration", "1s",
                                   "--no-video", "-o", "/proc/x"]], ids=["synth", "simulate"])
def test_an_o_in_a_folder_that_takes_no_files_is_refused_before_computing(args):
    """os.access says /proc is writable to root; the result then failed after the render or the simulation."""
    if not Path("/proc/self").is_dir():
        pytest.skip("no /proc on this system")
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    said = "accepts no new files" if os.geteuid() == 0 else "is not writable"  # os.access passes for root only
    assert said in res.output and "computed" not in res.output, res.output
    assert not list(Path("/proc").glob(".tmp-crowdflow-*"))


def test_an_o_inside_the_cache_is_refused_and_the_entry_is_left_as_it_was(world, tmp_path):
    """`synth -o <an entry's folder>` wrote another render over that entry (exit 0), and `extract -o <cache>/x.h5`
    left a file the cache does not own."""
    cache = tmp_path / "cache"
    base = ["--cache-dir", str(cache)]
    assert runner.invoke(app, ["synth", "demo", "--duration", "0.5s", *base]).exit_code == 0
    (entry,) = [p.parent for p in cache.glob("synth/*/*/video.mp4")]
    before = {p.name: p.read_bytes() for p in entry.iterdir() if p.is_file()}
    (cache / "extract").mkdir()  # a stage folder with no entry yet is the cache's too
    for args, out in ((["synth", "demo", "--duration", "0.5s", "--seed", "2"], entry),
                      (["extract", str(world["video"])], cache / "synth" / "x.h5"),
                      (["extract", str(world["video"])], cache / "extract" / "x.h5"),
                      (["synth", "demo", "--duration", "0.5s"], cache)):
        res = runner.invoke(app, [*args, *base, "-o", str(out)])
        assert res.exit_code == 2 and ("folder, which holds its entries" in res.output or "is the cache" in res.output
                                       ), res.output
    assert {p.name: p.read_bytes() for p in entry.iterdir() if p.is_file()} == before
    assert not (cache / "synth" / "x.h5").exists() and not (cache / "extract" / "x.h5").exists()
    res = runner.invoke(app, ["extract", str(world["video"]), *base, "-o", str(cache / "mine.h5")])
    assert res.exit_code == 0, res.output  # the rest of the root is the user's: --cache-dir . and -o x.h5 there


def test_a_cache_under_a_file_names_the_file_and_a_blank_cache_variable_is_unset(tmp_path, monkeypatch):
    """A cache below a file was "no cache there: a stage run makes it", and the run named the deepest folder;
    CROWDFLOW_CACHE=" " made a cache folder named " " in the working directory."""
    (tmp_path / "afile").write_text("x")
    monkeypatch.setenv("CROWDFLOW_CACHE", str(tmp_path / "afile" / "sub"))
    for args in (["cache", "list"], ["synth", "demo", "--duration", "0.5s"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 2 and f"{tmp_path / 'afile'} is a file, not a folder" in res.output, res.output
    monkeypatch.setenv("CROWDFLOW_CACHE", " ")
    monkeypatch.chdir(tmp_path)
    from crowdflow.cache.store import DEFAULT_ROOT, default_root
    assert default_root() == DEFAULT_ROOT


def test_a_run_refused_inside_its_progress_bar_prints_its_one_line_and_nothing_else(world, tmp_path):
    """Off a terminal, extract's refused window printed its bar ("0/0 ... pairs/s ... eta") above the error, and a
    bar cut short by an error ended with rich's empty line."""
    import subprocess
    import sys

    f = np.zeros((6, 32, 48, 2), np.float32)
    f[2] = np.inf
    write_flow(tmp_path / "inf.h5", f, time=np.arange(6) / 10.0, fps=10.0)
    for args in (["extract", str(world["video"]), "--stride", "100"], ["grid", str(tmp_path / "inf.h5"), "--mask",
                                                                        "none"]):
        r = subprocess.run([sys.executable, "-c", "from crowdflow.cli.main import main; main()", *args, "--cache-dir",
                            str(tmp_path / "c"), "-o",
                            str(tmp_path / "out")], capture_output=True, text=True)
        assert r.returncode == 2, r.stderr
        assert r.stdout == "" and len(r.stderr.splitlines()) == 1 and r.stderr.startswith("error:"), (r.stdout,
                                                                                                  r.stderr)


# --- options refused where they would be ignored, and outputs that are no path -------------------

@pytest.mark.parametrize("args", [
    ["extract", "{video}"],
    ["grid", "{flow}", "--mask", "none"],
    ["train", "--fields", "{fields}", "--epochs", "1", "--clips-per-epoch", "1", "--clip", "0.2s"],
    ["predict", "--model", "{model}", "--fields", "{fields}", "--trials", "1", "--horizon", "0.2s"],
    ["analyze", "divergence", "{fields}"],
    ["simulate", "--scene", "bottleneck", "--people", "5", "--duration", "1s", "--no-video"],
    ["synth", "demo", "--duration", "1s"],
], ids=["extract", "grid", "train", "predict", "analyze", "simulate", "synth"])
@pytest.mark.parametrize("empty", ["", " "])
def test_an_empty_o_is_refused_and_nothing_lands_in_the_working_directory(world, tmp_path, monkeypatch, args,
                                                                            empty):
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)  # Path("") is the working directory: a folder output would land here
    cache = tmp_path / "cache"
    res = runner.invoke(app, _fill(args, world) + ["--cache-dir", str(cache), "-o", empty])
    check_promise(res, cache, set(), [])
    assert "-o/--output is empty" in res.output and not list(here.iterdir()), res.output


@pytest.mark.parametrize("args, says", [
    (["bench", "-o", "{dir}/b", "engine"], "`bench engine` takes no -o"),
    (["bench", "--json", "{dir}/b.json", "--quick", "models"], "put --quick --json after the subcommand"),
], ids=["o-engine", "json-models"])
def test_bench_group_options_before_a_subcommand_are_refused_not_ignored(world, monkeypatch, args, says):
    import crowdflow.cli._bench_parts as parts
    import crowdflow.cli.bench as bench

    def ran(*a, **k):
        raise AssertionError("SILENT: the benchmark ran with the group's options ignored")

    monkeypatch.setattr(bench, "run_engine", ran)
    monkeypatch.setattr(parts, "aggregate", ran)
    res = runner.invoke(app, _fill(args, world))
    check_promise(res, world["dir"] / "no-cache", set(), [world["dir"] / "b", world["dir"] / "b.json"])
    assert says in res.output


def test_datasets_add_refuses_a_horizon_longer_than_the_video(world, tmp_path, monkeypatch):
    from crowdflow import resources

    monkeypatch.setenv(resources.ENV_CONFIG_DIR, str(tmp_path / "user-config"))
    monkeypatch.delenv(resources.ENV_CONFIG_PATH, raising=False)
    res = runner.invoke(app, ["datasets", "add", "mine", "--video", str(world["video"]), "--horizon", "1e9"])
    check_promise(res, tmp_path / "cache", set(), [tmp_path / "user-config" / "datasets" / "mine.toml"])
    assert "--horizon 1e+09 s is not shorter than v.avi" in res.output, res.output


def test_a_one_frame_fields_file_predicts_at_its_own_frame_rate(world, tmp_path):
    """One observed frame is all predict needs: its frame interval is the file's fps, not an assumed 1 s
    (which made `--horizon 0.5s` an error about "output times 1..0.5 s")."""
    out = tmp_path / "p.nc"
    res = runner.invoke(app, ["predict", "--model", str(world["model"]), "--fields", str(world["fields_one"]),
                              "--trials", "1", "--horizon", "0.5s", "--cache-dir", str(tmp_path / "c"), "-o",
                              str(out)])
    assert res.exit_code == 0, res.output
    from crowdflow.io.fields import open_fields

    assert np.allclose(open_fields(out, require=())["time"].values, [0.1, 0.2, 0.3, 0.4, 0.5])


def test_a_truncated_mp4_is_one_line_on_stderr(tmp_path):
    """FFmpeg's own "moov atom not found" (written by C code to fd 2, unseen by CliRunner) is silenced."""
    import cv2

    mp4 = tmp_path / "v.mp4"
    vw = cv2.VideoWriter(str(mp4), cv2.VideoWriter_fourcc(*"mp4v"), 10.0, (64, 48))
    for i in range(8):
        vw.write(np.full((48, 64, 3), 20 * i, np.uint8))
    vw.release()
    data = mp4.read_bytes()
    (tmp_path / "trunc.mp4").write_bytes(data[: len(data) // 2])  # the index (moov) is at the end: cut off
    env = {k: v for k, v in os.environ.items() if not k.startswith("OPENCV_")}
    r = subprocess.run([sys.executable, "-m", "crowdflow.cli.main", "extract", str(tmp_path / "trunc.mp4"),
                        "--cache-dir", str(tmp_path / "c")], capture_output=True, text=True, timeout=300,
                       env={**env, "OMP_NUM_THREADS": "1"})
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error:"), r.stderr
