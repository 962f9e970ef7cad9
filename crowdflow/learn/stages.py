"""The cached `train` and `predict` stages and the library calls the CLI and the pipeline make.

    run_train(fields=[Entry | Path, ...], params={...}, store=...) -> StageResult (model.pt, train_log.json)
    run_predict(model=Entry | Path, fields=Entry | Path, params={...}, store=...) -> StageResult
        (prediction.nc, trajectories.csv, optionally flow_pred.h5)

Train/validation split: each fields file is split in time, 60 % / 20 % / 20 % (train, validation,
test; the test part is left for `eval`). Same inputs and parameters: a cache hit.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import xarray as xr

from crowdflow.cache.stage import Artifact, FileInput, Stage, StageContext, StageResult, run_stage
from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import open_fields
from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.predict import FLOW_FILE, PREDICTION_FILE, TRAJECTORIES_FILE, predict_to_files
from crowdflow.learn.splits import split_frames
from crowdflow.learn.train import TrainOptions, train
from crowdflow.learn.variants import load_variant

MODEL_FILE = "model.pt"
LOG_FILE = "train_log.json"
FIELDS_FILE = "fields.nc"
SPLIT = (0.6, 0.2, 0.2)

TRAIN_DEFAULTS: dict[str, Any] = {"model": "full", "epochs": 10, "seed": 0, "radius": None, "clip": None,
                                  "drop_frames": 0.0, "lr": None, "clips_per_epoch": None, "dataset": "",
                                  "device": "cpu", "threads": 1}
PREDICT_DEFAULTS: dict[str, Any] = {"start": 0.0, "horizon": "2s", "times": None, "trials": 10, "seed": 0,
                                    "flow": False}


def _fields_path(value: Path | Entry) -> Path:
    return value.output(FIELDS_FILE) if isinstance(value, Entry) else Path(value)


def split_series(paths: list[Path], *, drop_frames: float, seed: int):
    """(train, val) FieldSeries: each file split in time 60/20/20."""
    tr, va = [], []
    for k, p in enumerate(paths):
        ds = open_fields(p)
        a, b, _ = split_frames(ds.sizes[N.DIM_TIME], SPLIT)
        if a.stop - a.start < 2:
            raise BadInput(f"{p} has {ds.sizes[N.DIM_TIME]} frames: too few to train on",
                           "grid a longer video (at least 5 frames)")
        tr.append(series_from_fields(ds.isel({N.DIM_TIME: a}), label=f"{p.name}[train]", drop_frames=drop_frames,
                                     seed=seed + k))
        if b.stop - b.start >= 2:
            va.append(series_from_fields(ds.isel({N.DIM_TIME: b}), label=f"{p.name}[val]"))
    return tr, va


def default_radius(paths: list[Path]) -> float:
    """Without --radius: 0.2 m in metres, else 0.2 m at the fields' px_per_m, else 10 px."""
    from crowdflow.io.kinds import check_fields_file

    check_fields_file(paths[0])  # netCDF4 crashes on a flow.h5, a text or zero-byte file
    ds = xr.open_dataset(paths[0], engine="netcdf4")
    try:
        if ds.attrs.get(N.ATTR_SPACE_UNITS) == "m":
            return 0.2
        ppm = ds.attrs.get(N.ATTR_PX_PER_M)
        return 0.2 * float(ppm) if ppm else 10.0
    finally:
        ds.close()


def scene_of_dataset(name: str, paths: list[Path]):
    """The dataset's scene (walls, exits, body force) in the fields' units; None without a dataset or geometry.

    Every fields file must take the same placement (BadInput where the walls cannot be placed).
    """
    if not name:
        return None
    from crowdflow.learn.scene import dataset_scene
    specs = []
    for path in paths:
        ds = open_fields(path)
        specs.append(dataset_scene(name, ds, where=f"fields {path.name}"))
    if any(sp != specs[0] for sp in specs[1:]):
        raise BadInput(f"the fields of dataset '{name}' place its geometry differently",
                       "grid every video of the dataset on the same frame and units")
    return specs[0]


def _train(ctx: StageContext) -> dict:
    p = {**TRAIN_DEFAULTS, **ctx.params}
    paths = [_fields_path(v) for v in ctx.inputs["fields"]]
    variant = load_variant(p["model"])
    if p["lr"]:
        from dataclasses import replace
        variant = replace(variant, train=replace(variant.train, lr=float(p["lr"])))
    radius = float(p["radius"] or default_radius(paths))
    tr, va = split_series(paths, drop_frames=float(p["drop_frames"]), seed=int(p["seed"]))
    scene = scene_of_dataset(p["dataset"], paths)
    resume = load_checkpoint(Path(p["resume"]), variant=variant.name) if p.get("resume") else None
    opts = TrainOptions(epochs=int(p["epochs"]), seed=int(p["seed"]), radius=radius, clip_s=p["clip"],
                        clips_per_epoch=p["clips_per_epoch"], device=p["device"], threads=int(p["threads"]),
                        scene=scene,
                        dataset=p["dataset"] or ",".join(x.name for x in paths),
                        extra={"drop_frames": p["drop_frames"], "model": variant.name})
    from crowdflow.learn.progress import TrainProgress
    with TrainProgress(opts.epochs, variant_name=variant.name) as prog:
        ck = train(variant, tr, va, opts=opts, out_path=ctx.output(MODEL_FILE), resume=resume,
                   on_clip=prog.clip, on_epoch=prog.epoch)
    save_checkpoint(ck, ctx.output(MODEL_FILE))
    ctx.output(LOG_FILE).write_text(json.dumps(ck.history, indent=1))
    best = next((r for r in ck.history if r["epoch"] == ck.best_epoch), {})
    return {"variant": variant.name, "n_params": sum(v.numel() for v in ck.weights.values()),
            "best_epoch": ck.best_epoch, "best_val": ck.best_val, "val_errvel": best.get("val_errvel")}


TRAIN = Stage(name="train", version=2, fn=_train, outputs=(MODEL_FILE, LOG_FILE), ignore=("device", "threads"))


def _as_input(value: Path | Entry):
    return Artifact(value) if isinstance(value, Entry) else FileInput(Path(value))


def check_train_params(p: dict[str, Any]) -> None:
    """BadInput for a seed, epoch count, learning rate or clip count that cannot train."""
    from crowdflow.limits import check_seed

    check_seed(p["seed"])
    if not (isinstance(p["epochs"], int) and not isinstance(p["epochs"], bool) and p["epochs"] >= 1):
        raise BadInput(f"epochs = {p['epochs']!r} must be a whole number >= 1", "e.g. --epochs 10")
    lr = p.get("lr")
    if lr is not None and not (isinstance(lr, (int, float)) and math.isfinite(lr) and 0 < lr < 1):
        raise BadInput(f"--lr {lr!r} must be a learning rate > 0 and < 1", "e.g. --lr 1e-3, or leave it out")
    cpe = p.get("clips_per_epoch")
    if cpe is not None and not (isinstance(cpe, int) and not isinstance(cpe, bool) and cpe >= 1):
        raise BadInput(f"--clips-per-epoch {cpe!r} must be a whole number >= 1", "or leave it out for the variant's")


def run_train(fields: list[Path | Entry], params: dict[str, Any], *, store: Store, force: bool = False,
              out: Path | None = None, report=None) -> StageResult:
    """Train (or find in the cache) a model on fields files / grid artifacts."""
    if not fields:
        raise BadInput("no fields to train on", "pass --fields FIELDS.nc or --dataset NAME")
    p = {**TRAIN_DEFAULTS, **params}
    check_train_params(p)
    load_variant(p["model"])  # a bad name fails before anything runs
    scene_of_dataset(p["dataset"], [_fields_path(f) for f in fields])  # walls that cannot be placed: fail now
    inputs: dict[str, Any] = {"fields": [_as_input(f) for f in fields]}
    if p.get("resume"):
        inputs["resume"] = FileInput(Path(p["resume"]))
    label = f"{p['model']} on " + ", ".join(Path(f).name if not isinstance(f, Entry) else f.short for f in fields)
    return run_stage(TRAIN, inputs=inputs, params=p, store=store, force=force, out=out, label=label, report=report)


def _predict(ctx: StageContext) -> dict:
    p = {**PREDICT_DEFAULTS, **ctx.params}
    import torch
    torch.set_num_threads(1)  # many small ops: one thread is fastest (see TrainOptions.threads)
    model = ctx.inputs["model"]
    model_path = model.output(MODEL_FILE) if isinstance(model, Entry) else Path(model)
    ck = load_checkpoint(model_path)
    fields = open_fields(_fields_path(ctx.inputs["fields"]))
    return predict_to_files(ck, fields, ctx.out_dir, start=p["start"], horizon=p["horizon"], times=p["times"],
                            trials=int(p["trials"]), seed=int(p["seed"]), flow=bool(p["flow"]))


PREDICT = Stage(name="predict", version=1, fn=_predict, outputs=(PREDICTION_FILE, TRAJECTORIES_FILE))
PREDICT_FLOW = Stage(name="predict", version=1, fn=_predict, outputs=(PREDICTION_FILE, TRAJECTORIES_FILE, FLOW_FILE))


def check_predict_inputs(model: Path | Entry, fields: Path | Entry, params: dict[str, Any]) -> None:
    """Fail fast (before the cache) on a foreign checkpoint, another grid, a bad horizon or start."""
    from crowdflow.io.fields import grid_of
    from crowdflow.learn.predict import prediction_times, start_index
    from crowdflow.limits import check_count, check_memory, check_seed
    p = {**PREDICT_DEFAULTS, **params}
    check_seed(p["seed"])
    model_path = model.output(MODEL_FILE) if isinstance(model, Entry) else Path(model)
    ds = open_fields(_fields_path(fields))
    load_checkpoint(model_path, grid=grid_of(ds))
    i = start_index(ds, p["start"])
    frame_dt = series_from_fields(ds).frame_dt
    if int(p["trials"]) < 1:
        raise BadInput(f"--trials {p['trials']} must be >= 1")
    if p["times"] is None:  # the horizon's frame count, before prediction_times allocates it
        from crowdflow.durations import parse_duration

        n = parse_duration(p["horizon"] if p["horizon"] is not None else "2s", what="--horizon") / frame_dt
        check_count(f"--horizon {p['horizon']}", n, unit="frames", limit=1e6, hint="predict a shorter horizon")
        cells = ds.sizes[N.DIM_Y] * ds.sizes[N.DIM_X]
        check_memory(f"predict --horizon {p['horizon']}", n * cells * 4 * 4 * (1 + int(p["trials"])),
                     "predict a shorter horizon or fewer --trials")
    prediction_times(horizon=p["horizon"], times=p["times"], frame_dt=frame_dt)
    start = [ds[v].isel({N.DIM_TIME: i}).values for v in (N.VAR_U, N.VAR_V)]
    if not all(np.isfinite(a).all() for a in start):
        raise BadInput(f"the start frame at {float(ds[N.DIM_TIME][i]):g} s has NaN velocities (a frame that "
                       "could not be computed)", "pass another --start")


def run_predict(model: Path | Entry, fields: Path | Entry, params: dict[str, Any], *, store: Store,
                force: bool = False, out: Path | None = None, report=None) -> StageResult:
    """Predict (or find in the cache) from one observed frame of `fields`."""
    p = {**PREDICT_DEFAULTS, **params}
    check_predict_inputs(model, fields, p)
    stage = PREDICT_FLOW if p["flow"] else PREDICT
    return run_stage(stage, inputs={"model": _as_input(model), "fields": _as_input(fields)}, params=p, store=store,
                     force=force, out=out, label=f"start {p['start']}", report=report)
