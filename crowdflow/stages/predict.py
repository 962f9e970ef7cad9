"""`predict`: a model and the fields observed up to a start in, the next seconds out.

Outputs: prediction.nc (u, v, mass at the asked times, per trial), trajectories.csv (the
people), and with `flow` the predicted per-pixel flow flow_pred.h5 (crowdflow.learn.predict).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from crowdflow.analysis.danger import ALARM_FILE, ALARM_PNG, alarm_dataset, check_alarm, density_scale, plot_alarm
from crowdflow.cache.hashing import hash_text
from crowdflow.cache.stage import Stage, StageContext
from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import (MODEL_VARIABLES, check_cells_ever_finite, check_model_grid, grid_of,
                                 open_fields)
from crowdflow.io.interrupt import deferred_interrupt
from crowdflow.learn.checkpoint import load_checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.scene import named_scene, trained_forces
from crowdflow.learn.inputs import FIELDS_FILE
from crowdflow.learn.predict import (FLOW_FILE, MAX_HORIZON_FRAMES, PREDICTION_FILE, TRAJECTORIES_FILE,
                                     prediction_times, prediction_bytes, predict_to_files, start_index)
from crowdflow.limits import check_count, check_disk, check_memory, check_seed, check_trials
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path
from crowdflow.stages.train import MODEL_FILE


DEFAULT_HORIZON = "2s"


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `predict`.

    Attributes:
        start: time of the observed start frame (s, or `4s`).
        horizon: predict every frame interval up to this (s, or `2s`); times: exact times after the
            start instead (`0.5s,1s,2s`).
        trials: stochastic trials (>= 1); seed: random seed (>= 0); flow: also the per-pixel flow.
        alarm: also the alarm map (alarm.nc, alarm.png) of the cells whose predicted density
            exceeds this many persons m-2 (`crowdflow.analysis.danger.alarm_dataset`); None: none.

    The optional input `scene` is the fields' own scene (`crowdflow.learn.scene.named_scene`: a
    dataset's name, a file of WKT lines in metres, or `none` for no walls); without it the model
    rolls out in the scene it was trained in.
    """

    start: float | str = 0.0
    horizon: float | str | None = None  # None: 2 s, unless times say when
    times: str | None = None
    trials: int = 10
    seed: int = 0
    flow: bool = False
    alarm: float | None = None

    def __post_init__(self) -> None:
        if self.alarm is not None:
            check_alarm(self.alarm)
        check_trials(self.trials)
        check_seed(self.seed)
        if self.times is not None and self.horizon is not None:  # the horizon was dropped without a word
            raise BadInput(f"--times {self.times} and --horizon {self.horizon} both say when to predict",
                           "give one of them")
        if self.horizon is None:
            object.__setattr__(self, "horizon", DEFAULT_HORIZON)
        if self.times is not None:
            prediction_times(horizon=self.horizon, times=self.times, frame_dt=1.0)
        else:  # the horizon alone: its frame count is checked against the fields' frame interval
            parse_duration(self.horizon, what="--horizon")


def _compute(ctx: StageContext) -> dict:
    import torch
    torch.set_num_threads(1)  # many small ops: one thread is fastest (see TrainOptions.threads)
    p = ctx.params
    ck = load_checkpoint(as_path(ctx.inputs["model"], MODEL_FILE))
    fields = open_fields(as_path(ctx.inputs["fields"], FIELDS_FILE))
    check_space(ctx.out_dir, ck, fields, p)
    scene = ctx.inputs.get("scene", p.get("scene"))  # a file (keyed by content), else a name
    spec = named_scene(str(scene), fields, trained=trained_forces(ck)) if scene is not None else None
    out = predict_to_files(ck, fields, ctx.out_dir, start=p["start"], horizon=p["horizon"], times=p["times"],
                           trials=int(p["trials"]), seed=int(p["seed"]), flow=bool(p["flow"]), scene_spec=spec)
    if p.get("alarm") is not None:
        out["alarm_cells"] = write_alarm(ck, fields, ctx.out_dir, float(p["alarm"]))
    return out


def check_space(out_dir: Path, ck, fields, p: dict) -> None:
    """Refuse, before the rollout, a prediction whose files will not fit in out_dir's free space."""
    n = len(prediction_times(horizon=p["horizon"], times=p["times"], frame_dt=series_from_fields(fields).frame_dt))
    trials = int(p["trials"])
    need = prediction_bytes(fields, times=n, trials=trials, stochastic=ck.variant.stochastic,
                            radius=float(ck.scales.radius), flow=bool(p["flow"]))
    if p.get("alarm") is not None:
        need += n * 5.0 * grid_of(fields).n_cells  # alarm.nc: a byte and a float per cell and time (+ the PNG)
    check_disk(out_dir, need, what=f"the prediction of {n} times x {trials} trials",
               hint="free space, pass --cache-dir on a larger disk, or predict less (a shorter --horizon, "
                    "fewer --trials, no --flow)")


def write_alarm(ck, fields, out_dir: Path, threshold: float) -> list[int]:
    """alarm.nc and alarm.png beside prediction.nc; the number of alarm cells per predicted time."""
    pred = open_fields(Path(out_dir) / PREDICTION_FILE).load()
    scale, _ = density_scale(fields)
    ds = alarm_dataset(pred, threshold=threshold, radius=float(ck.scales.radius), scale=scale)
    with deferred_interrupt():  # a Ctrl-C inside xarray's locked write hangs its close (crowdflow.io.interrupt)
        ds.to_netcdf(Path(out_dir) / ALARM_FILE, engine="netcdf4")
    plot_alarm(ds, Path(out_dir) / ALARM_PNG)
    return [int(n) for n in ds["alarm"].values.sum(axis=(1, 2))]


def check_scene(ck, fields, scene, *, where: str = "the fields", hint: str | None = None) -> tuple[dict, dict]:
    """The scene predict (or eval) will use on these fields, checked before the cache (`crowdflow.learn.predict.
    setup`'s checks). Returns the cache's inputs and key for it: a file as an input (keyed by its content), a
    dataset's name and its geometry's digest, or `none`, in the key."""
    from crowdflow.learn.scene import GIVEN_HINT, check_fits

    spec = named_scene(str(scene), fields, trained=trained_forces(ck), where=where) if scene is not None else ck.scene
    if spec is not None and not isinstance(spec, str):
        check_fits(spec, fields, trained_in=scene is None, where=where,
                   hint=hint or f"{GIVEN_HINT}, or predict on fields of that scene")
    return scene_keys(scene, spec)


def scene_keys(scene, spec) -> tuple[dict, dict]:
    """The cache's inputs and key of a scene given as `scene` (a file, a dataset's name, `none`; None: not
    given) and placed as `spec`: a file as an input (keyed by its content), a dataset's name and its
    geometry's digest, or `none`, in the key."""
    from crowdflow.learn.scene import NO_SCENE

    if scene is None:
        return {}, {}
    if isinstance(spec, str):
        return {}, {"scene": NO_SCENE}
    if Path(scene).is_file():
        return {"scene": as_input(Path(scene).resolve())}, {}
    return {}, {"scene": str(scene), "scene_geometry": hash_text(spec.to_text() + repr(spec.body_forces))}


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    """Fail fast (before the cache) on a foreign checkpoint, other units, a bad horizon or start."""
    model, fields = inputs["model"], inputs["fields"]
    ds = open_fields(as_path(fields, FIELDS_FILE), require=MODEL_VARIABLES)
    check_model_grid(ds, as_path(fields, FIELDS_FILE), what="predict on")
    ck = load_checkpoint(as_path(model, MODEL_FILE))
    ck.check_fields(ds.attrs)
    scene_input, scene_key = check_scene(ck, ds, inputs.get("scene"))
    i = start_index(ds, params.start)
    frame_dt = series_from_fields(ds).frame_dt
    if not params.times:  # the horizon's frame count and memory, before prediction_times allocates them
        n = parse_duration(params.horizon, what="--horizon") / frame_dt
        check_count(f"--horizon {params.horizon}", n, unit="frames", limit=MAX_HORIZON_FRAMES,
                    hint="predict a shorter horizon")
        cells = ds.sizes[N.DIM_Y] * ds.sizes[N.DIM_X]
        check_memory(f"predict --horizon {params.horizon}", n * cells * 4 * 4 * (1 + params.trials),
                     "predict a shorter horizon or fewer --trials")
    prediction_times(horizon=params.horizon, times=params.times, frame_dt=frame_dt)
    start = [ds[v].isel({N.DIM_TIME: i}).values for v in (N.VAR_U, N.VAR_V)]
    if not all(np.isfinite(a).all() for a in start):
        check_cells_ever_finite(ds, as_path(fields, FIELDS_FILE).name)  # "pass another --start" could not help
        raise BadInput(f"the start frame at {float(ds[N.DIM_TIME][i]):g} s has NaN velocities (a frame that "
                       "could not be computed)", "pass another --start")
    if params.alarm is not None:
        _, why = density_scale(ds)
        if why:
            raise BadInput(f"--alarm needs persons per m^2: {why}",
                           "grid fields whose flow.h5 carries world_to_px, or fields in metres")
    outputs = ((PREDICTION_FILE, TRAJECTORIES_FILE) + ((FLOW_FILE,) if params.flow else ())
               + ((ALARM_FILE, ALARM_PNG) if params.alarm is not None else ()))
    key = {k: v for k, v in asdict(params).items() if k != "alarm" or v is not None}  # no alarm: the key as before
    key.update(scene_key)
    t0 = float(ds[N.DIM_TIME].values[i])
    asked = parse_duration(params.start, what="--start", zero=True)
    label = f"start {t0:g} s" + ("" if abs(asked - t0) < 1e-9 else f" (the frame nearest --start {params.start})")
    return Prepared(inputs={"model": as_input(model), "fields": as_input(fields), **scene_input}, params=key,
                    label=label, outputs=outputs)


SPEC = StageSpec(stage=Stage(name="predict", version=5, fn=_compute, outputs=(PREDICTION_FILE, TRAJECTORIES_FILE)),
                 params=Params,
                 slots=(Slot("model", upstream=("train",), hint="run `crowdflow train` first, or pass --model"),
                        Slot("fields", upstream=("grid",), hint="run `crowdflow grid` first, or pass --fields"),
                        Slot("scene", required=False)),
                 prepare=_prepare)
