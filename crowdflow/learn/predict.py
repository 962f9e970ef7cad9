"""Prediction: roll a trained CrowdMPM out from the last observed frame to any times (continuous time).

The people at the start frame are estimated from the K observed frames up to it
(`crowdflow.learn.assimilate.estimate_state`, with the window and gain the model was trained with).

Writes `prediction.nc` (the fields layout): `u`, `v`, `mass` = the mean over trials at the asked
times (s after the start frame, any values, whatever the video's frame rate), `u_std`, `v_std`
their spread over trials, and for a stochastic model `u_trial`, `v_trial`, `mass_trial` per
trial; the people's trajectories of every trial (`trajectories.csv`: trial, id, time, x, y);
with `flow`, the predicted optical flow per pixel by G2P (`flow_pred.h5`, the flow.h5 layout).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import xarray as xr

from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, make_fields
from crowdflow.io.framerate import frame_interval, frame_rate
from crowdflow.learn.checkpoint import Checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.assimilate import assimilation_of, estimate_state
from crowdflow.learn.model import rollout
from crowdflow.learn.sampling import reference_mass
from crowdflow.mpm.scene import Scene

PREDICTION_FILE = "prediction.nc"
TRAJECTORIES_FILE = "trajectories.csv"
FLOW_FILE = "flow_pred.h5"


def prediction_times(*, horizon: str | float | None, times: str | None, frame_dt: float) -> np.ndarray:
    """[T] seconds after the start: the listed `times`, else every frame interval up to `horizon`."""
    if times:
        out = np.array([parse_duration(t, what="--times entry") for t in str(times).split(",") if t.strip()])
        if out.size == 0:
            raise BadInput(f"--times {times} must list durations > 0", "e.g. --times 0.5s,1s,2s")
        return np.sort(out)
    h = parse_duration(horizon if horizon is not None else "2s", what="--horizon")
    n = max(1, int(np.floor(h / frame_dt + 1e-9)))
    out = frame_dt * np.arange(1, n + 1)
    return out if abs(out[-1] - h) < 1e-9 else np.append(out, h)


def start_index(fields: xr.Dataset, start: str | float) -> int:
    """The frame at time `start` (s) of the fields (nearest frame; outside the video is an error)."""
    t = np.asarray(fields[N.DIM_TIME].values, dtype=float)
    s = parse_duration(start, what="--start", zero=True)
    dt = frame_interval(fields)
    if s < t[0] - 0.5 * dt or s > t[-1] + 0.5 * dt:
        raise BadInput(f"--start {s:g} s is outside the video ({t[0]:g} .. {t[-1]:g} s)",
                       f"pass a --start between {t[0]:g} and {t[-1]:g}")
    return int(np.argmin(np.abs(t - s)))


def rollout_trials(ck: Checkpoint, fields: xr.Dataset, start: int, times: np.ndarray, *, trials: int = 1,
                   seed: int = 0, walkable=None, threshold: float | None = None, scene_spec=None):
    """Roll out `trials` times from the people estimated at frame `start` (frames <= start are read).

    On the fields' own grid (any size and origin, the training units); scene_spec: the target's
    scene (walls, exits, body force in the fields' units), default the one trained with.

    Returns velocity [trials, T, ny, nx, 2], mass [trials, T, ny, nx], trajectories.
    """
    if trials < 1:
        raise BadInput(f"--trials {trials} must be >= 1")
    grid = grid_of(fields)
    ck.check_units(str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px")), fields.attrs.get(N.ATTR_PX_PER_M))
    model = ck.model(grid)
    spec = scene_spec if scene_spec is not None else ck.scene
    if spec is not None:  # the scene (walls, exits, body force): the target's, else the one trained with
        from crowdflow.learn.scene import build_scene, check_overlap
        check_overlap(spec, fields, where="the fields")
        scene = build_scene(spec, grid)
        walkable = spec.walkable_area() if walkable is None else walkable
    else:
        scene = Scene.build(grid, walkable=walkable)
    t0 = float(fields[N.DIM_TIME].values[start])
    ref = reference_mass(fields.isel({N.DIM_TIME: slice(0, start + 1)}))
    if threshold is None:
        threshold = ck.train_params.get("sample_threshold")  # None: sampling.default_threshold
    a = assimilation_of(ck.train_params)
    vel, mass, traj = [], [], []
    n_trials = trials if ck.variant.stochastic else 1
    with torch.no_grad():
        state = estimate_state(model, fields, scene, end_frame=start, k=a.k, gain=a.gain,
                               final_iterations=a.final_iterations, fill=a.fill, radius=ck.scales.radius,
                               threshold=threshold, seed=seed, ref_mass=ref, settle_iterations=a.settle)
        if state.n == 0:
            raise BadInput(f"frame {start} (t = {t0:g} s) shows no crowd to start from",
                           "pick a --start where the fields have people")
        for k in range(n_trials):
            gen = torch.Generator().manual_seed(seed * 1000 + k)
            out = rollout(model, state, scene, torch.as_tensor(t0 + times, dtype=torch.float64), generator=gen)
            vel.append(out.velocity.numpy())
            mass.append(out.mass.numpy())
            traj.append((out.positions.numpy(), out.alive.numpy()))
    vel = np.stack(vel)
    mass = np.stack(mass)
    if n_trials < trials:  # a deterministic model: every trial is the same
        vel = np.repeat(vel, trials, axis=0)
        mass = np.repeat(mass, trials, axis=0)
    return vel, mass, traj


def prediction_dataset(ck: Checkpoint, fields: xr.Dataset, start: int, times: np.ndarray, vel: np.ndarray,
                       mass: np.ndarray) -> xr.Dataset:
    """prediction.nc: mean and spread over trials, and the trials of a stochastic model."""
    grid = grid_of(fields)
    t0 = float(fields[N.DIM_TIME].values[start])
    fps = frame_rate(fields)
    mean, std = vel.mean(0), vel.std(0)
    attrs = {k: v for k, v in fields.attrs.items() if k in ("pixel_size", "frame_width", "frame_height",
                                                             N.ATTR_PX_PER_M)}
    attrs.update({N.ATTR_START_TIME: t0, N.ATTR_START_FRAME: int(fields[N.COORD_FRAME].values[start])
                  if N.COORD_FRAME in fields.coords else start, N.ATTR_MODEL: ck.variant.name})
    ds = make_fields(grid=grid, time=t0 + times, frame=np.full(len(times), -1), fps=fps,
                     space_units=str(fields.attrs.get(N.ATTR_SPACE_UNITS, "px")),
                     source=f"crowdflow predict ({ck.variant.name})", attrs=attrs,
                     params={"trials": int(vel.shape[0])},
                     u=mean[..., 0], v=mean[..., 1], mass=mass.mean(0), u_std=std[..., 0], v_std=std[..., 1])
    if ck.variant.stochastic:
        dims = (N.DIM_TRIAL, N.DIM_TIME, N.DIM_Y, N.DIM_X)
        units = ds[N.VAR_U].attrs["units"]
        ds[N.VAR_U_TRIAL] = (dims, vel[..., 0].astype("f4"), {"long_name": "x velocity per trial", "units": units})
        ds[N.VAR_V_TRIAL] = (dims, vel[..., 1].astype("f4"), {"long_name": "y velocity per trial", "units": units})
        ds[N.VAR_MASS_TRIAL] = (dims, mass.astype("f4"), {"long_name": "people's grid mass per trial", "units": "1"})
    return ds


def write_trajectories(path: Path, traj, times_abs: np.ndarray) -> None:
    """trajectories.csv: trial, id, time (s), x, y of every alive person at every asked time."""
    rows = []
    for k, (pos, alive) in enumerate(traj):
        ti, pid = np.nonzero(alive)  # [M] (time index, person) of everyone present
        rows.append(np.column_stack((np.full(ti.shape, k), pid, times_abs[ti], pos[ti, pid, 0], pos[ti, pid, 1])))
    table = np.concatenate(rows) if rows else np.zeros((0, 5))
    np.savetxt(path, table, delimiter=",", header="trial,id,time,x,y", comments="",
               fmt=["%d", "%d", "%.6f", "%.5f", "%.5f"])


def write_predicted_flow(path: Path, ds: xr.Dataset, fields: xr.Dataset) -> None:
    """flow_pred.h5: G2P of the mean predicted velocity to every flow pixel, px per frame."""
    from crowdflow.flow.gridding import fields_to_flow
    from crowdflow.io.flowfile import write_flow

    if fields.attrs.get(N.ATTR_SPACE_UNITS, "px") != "px" or "frame_width" not in fields.attrs:
        raise BadInput("--flow needs fields gridded from a video's flow (pixel units, frame size known)",
                       "predict on a fields.nc written by `crowdflow grid`")
    ps = float(fields.attrs.get("pixel_size", 1.0))
    width = int(round(float(fields.attrs["frame_width"]) / ps))
    height = int(round(float(fields.attrs["frame_height"]) / ps))
    fps = frame_rate(fields)
    flow = fields_to_flow(ds[N.VAR_U].values, ds[N.VAR_V].values, grid_of(fields), height=height, width=width,
                          dt=1.0 / fps, pixel_size=ps)
    write_flow(path, flow.astype(np.float32), time=ds[N.DIM_TIME].values, fps=fps, method="crowdmpm",
               params={"model": ds.attrs.get(N.ATTR_MODEL, "")})


def predict_to_files(ck: Checkpoint, fields: xr.Dataset, out_dir: Path, *, start: str | float,
                     horizon: str | float | None = None, times: str | None = None, trials: int = 1, seed: int = 0,
                     flow: bool = False) -> dict:
    """The predict stage's work: prediction.nc, trajectories.csv (and flow_pred.h5) in out_dir."""
    idx = start_index(fields, start)
    series = series_from_fields(fields)
    rel = prediction_times(horizon=horizon, times=times, frame_dt=series.frame_dt)
    vel, mass, traj = rollout_trials(ck, fields, idx, rel, trials=trials, seed=seed)
    ds = prediction_dataset(ck, fields, idx, rel, vel, mass)
    from crowdflow.io.fields import write_fields
    write_fields(ds, Path(out_dir) / PREDICTION_FILE)
    write_trajectories(Path(out_dir) / TRAJECTORIES_FILE, traj, ds[N.DIM_TIME].values)
    if flow:
        write_predicted_flow(Path(out_dir) / FLOW_FILE, ds, fields)
    return {"start_index": idx, "start_time": float(fields[N.DIM_TIME].values[idx]), "times": rel.tolist(),
            "trials": trials, "model": ck.variant.name}
