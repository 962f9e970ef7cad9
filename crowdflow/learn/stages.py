"""The cached `train` and `predict` stages and the library calls the CLI and the pipeline make.

    run_train(fields=[Entry | Path, ...], params={...}, store=...) -> StageResult (model.pt, train_log.json)
    run_predict(model=Entry | Path, fields=Entry | Path, params={...}, store=...) -> StageResult
        (prediction.nc, trajectories.csv, optionally flow_pred.h5)

Train/validation split (`crowdflow.learn.splits`): a dataset with splits of whole files (the drill
datasets' videos, the runs of `juelich-uo`) trains on its train files and validates on its val
files; otherwise each fields file is split in time by the dataset's fractions (default 60 % / 20 %
/ 20 %: train, validation, test; the test part is left for `eval`). The split is saved in model.pt
(files by content hash, roles, frame ranges) so `eval` never scores a model on frames it was
fitted on. Same inputs and parameters: a cache hit.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import xarray as xr

from crowdflow.cache.stage import Artifact, FileInput, Stage, StageContext, StageResult, run_stage
from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput
from crowdflow.io import names as N
from crowdflow.io.fields import open_fields
from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
from crowdflow.learn.data import series_from_fields
from crowdflow.learn.predict import FLOW_FILE, PREDICTION_FILE, TRAJECTORIES_FILE, predict_to_files
from crowdflow.learn.splits import DEFAULT_FRACTIONS, SplitRecord, files_record, time_record
from crowdflow.learn.train import TrainOptions, train
from crowdflow.learn.variants import load_variant

MODEL_FILE = "model.pt"
LOG_FILE = "train_log.json"
FIELDS_FILE = "fields.nc"
SPLIT = DEFAULT_FRACTIONS

TRAIN_DEFAULTS: dict[str, Any] = {"model": "full", "epochs": 10, "seed": 0, "radius": None, "clip": None,
                                  "drop_frames": 0.0, "lr": None, "clips_per_epoch": None, "dataset": "",
                                  "device": "cpu", "threads": 1, "split": None, "roles": None,
                                  "patience": None, "time_budget": None}
PREDICT_DEFAULTS: dict[str, Any] = {"start": 0.0, "horizon": "2s", "times": None, "trials": 10, "seed": 0,
                                    "flow": False}


def _fields_path(value: Path | Entry) -> Path:
    return value.output(FIELDS_FILE) if isinstance(value, Entry) else Path(value)


def split_record(paths: list[Path], *, fractions=SPLIT, roles: list[str] | None = None,
                 dataset: str = "") -> SplitRecord:
    """The split of these fields files: whole files by `roles` (one per file), else each cut in time."""
    from crowdflow.cache.hashing import hash_file

    files = []
    for p in paths:
        ds = open_fields(p)
        name = f"{p.parent.name[:8]}/{p.name}" if p.name == FIELDS_FILE else p.name  # a cache entry's fields.nc
        files.append((name, hash_file(p), int(ds.sizes[N.DIM_TIME])))
    if roles:
        if "train" not in roles:
            raise BadInput("the split has no training file", "put at least one file in the dataset's train split")
        return files_record(files, list(roles), dataset=dataset)
    return time_record(files, tuple(float(f) for f in fractions), dataset=dataset)


def split_series(paths: list[Path], *, drop_frames: float, seed: int, record: SplitRecord | None = None):
    """(train, val) FieldSeries of the record's train and val parts (default: each file split in time 60/20/20)."""
    from crowdflow.cache.hashing import hash_file

    record = record or split_record(paths)
    by_sha = {hash_file(p): p for p in paths}
    tr, va = [], []
    for k, part in enumerate(record.parts):
        if part.role == "test":
            continue
        p = by_sha[part.sha]
        ds = open_fields(p).isel({N.DIM_TIME: slice(part.start, part.stop)})
        if part.role == "train":
            if part.stop - part.start < 2:
                raise BadInput(f"{p} has {part.stop - part.start} training frames: too few to train on",
                               "grid a longer video (at least 5 frames)")
            tr.append(series_from_fields(ds, label=f"{part.name}[train]", drop_frames=drop_frames, seed=seed + k))
        elif part.stop - part.start >= 2:
            va.append(series_from_fields(ds, label=f"{part.name}[val]"))
    return tr, va


def dataset_split(name: str, n_fields: int) -> tuple[tuple[float, float, float], list[str] | None]:
    """A dataset's own split for its `n_fields` gridded files (in `Dataset.sources` order):
    (time fractions, roles per file or None)."""
    if not name:
        return SPLIT, None
    from crowdflow.datasets import load_dataset
    ds = load_dataset(name)
    if not ds.splits.by_video:
        return ds.splits.fractions(), None
    if n_fields != len(ds.sources):
        raise BadInput(f"dataset '{name}' splits {len(ds.sources)} files into train / val / test, "
                       f"but train was given {n_fields} fields files",
                       f"train with --dataset {name} alone (its files in order), or pass --fields without --dataset")
    return SPLIT, [ds.splits.role_of(s) or "test" for s in ds.sources]


def default_radius(paths: list[Path]) -> float:
    """Without --radius: 0.2 m in metres, else 0.2 m at the fields' px_per_m, else 10 px."""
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
    record = split_record(paths, fractions=p["split"] or SPLIT, roles=p["roles"], dataset=p["dataset"])
    tr, va = split_series(paths, drop_frames=float(p["drop_frames"]), seed=int(p["seed"]), record=record)
    scene = scene_of_dataset(p["dataset"], paths)
    resume = load_checkpoint(Path(p["resume"]), variant=variant.name) if p.get("resume") else None
    opts = TrainOptions(epochs=int(p["epochs"]), seed=int(p["seed"]), radius=radius, clip_s=p["clip"],
                        clips_per_epoch=p["clips_per_epoch"], device=p["device"], threads=int(p["threads"]),
                        scene=scene, patience=p["patience"], time_budget_s=p["time_budget"],
                        dataset=p["dataset"] or ",".join(x.name for x in paths),
                        extra={"drop_frames": p["drop_frames"], "model": variant.name})
    from crowdflow.learn.progress import TrainProgress
    with TrainProgress(opts.epochs, variant_name=variant.name) as prog:
        ck = train(variant, tr, va, opts=opts, out_path=ctx.output(MODEL_FILE), resume=resume,
                   on_clip=prog.clip, on_epoch=prog.epoch)
    ck.split = record.to_dict()
    ppm = open_fields(paths[0]).attrs.get(N.ATTR_PX_PER_M)
    ck.px_per_m = float(ppm) if ppm else None
    save_checkpoint(ck, ctx.output(MODEL_FILE))
    ctx.output(LOG_FILE).write_text(json.dumps(ck.history, indent=1))
    best = next((r for r in ck.history if r["epoch"] == ck.best_epoch), {})
    return {"variant": variant.name, "n_params": sum(v.numel() for v in ck.weights.values()),
            "split": record.describe(),
            "best_epoch": ck.best_epoch, "best_val": ck.best_val, "val_errvel": best.get("val_errvel")}


TRAIN = Stage(name="train", version=3, fn=_train, outputs=(MODEL_FILE, LOG_FILE), ignore=("device", "threads"))


def _as_input(value: Path | Entry):
    return Artifact(value) if isinstance(value, Entry) else FileInput(Path(value))


def run_train(fields: list[Path | Entry], params: dict[str, Any], *, store: Store, force: bool = False,
              out: Path | None = None, report=None) -> StageResult:
    """Train (or find in the cache) a model on fields files / grid artifacts."""
    if not fields:
        raise BadInput("no fields to train on", "pass --fields FIELDS.nc or --dataset NAME")
    p = {**TRAIN_DEFAULTS, **params}
    load_variant(p["model"])  # a bad name fails before anything runs
    if p["roles"] is None and p["split"] is None:  # the dataset's own split, in the key
        fractions, roles = dataset_split(p["dataset"], len(fields))
        p["split"], p["roles"] = list(fractions), roles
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
    """Fail fast (before the cache) on a foreign checkpoint, other units, a bad horizon or start."""
    from crowdflow.learn.predict import prediction_times, start_index
    p = {**PREDICT_DEFAULTS, **params}
    model_path = model.output(MODEL_FILE) if isinstance(model, Entry) else Path(model)
    ds = open_fields(_fields_path(fields))
    load_checkpoint(model_path).check_units(str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px")), ds.attrs.get(N.ATTR_PX_PER_M))
    start_index(ds, p["start"])
    prediction_times(horizon=p["horizon"], times=p["times"], frame_dt=series_from_fields(ds).frame_dt)
    if int(p["trials"]) < 1:
        raise BadInput(f"--trials {p['trials']} must be >= 1")


def run_predict(model: Path | Entry, fields: Path | Entry, params: dict[str, Any], *, store: Store,
                force: bool = False, out: Path | None = None, report=None) -> StageResult:
    """Predict (or find in the cache) from one observed frame of `fields`."""
    p = {**PREDICT_DEFAULTS, **params}
    check_predict_inputs(model, fields, p)
    stage = PREDICT_FLOW if p["flow"] else PREDICT
    return run_stage(stage, inputs={"model": _as_input(model), "fields": _as_input(fields)}, params=p, store=store,
                     force=force, out=out, label=f"start {p['start']}", report=report)
