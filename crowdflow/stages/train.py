"""`train`: fields (one or more files) in, a CrowdMPM checkpoint out (model.pt, train_log.json).

The split (crowdflow.learn.inputs): a dataset's own split of whole files, else each file cut in
time; it is saved in model.pt so `eval` never scores a model on frames it was fitted on.
Same inputs and parameters: a cache hit.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from crowdflow.cache.hashing import hash_text
from crowdflow.cache.stage import FileInput, Stage, StageContext, StageResult
from crowdflow.durations import optional_duration
from crowdflow.errors import BadInput, NumericalError, require_file
from crowdflow.io import names as N
from crowdflow.io.fields import grid_of, open_fields, peek_fields
from crowdflow.io.geometry import own_px_per_m
from crowdflow.limits import check_threads
from crowdflow.learn.checkpoint import load_checkpoint, save_checkpoint
from crowdflow.learn.closure import ClosureConfig
from crowdflow.learn.inputs import (FIELDS_FILE, SPLIT, check_roles_apart, dataset_split, default_radius,
                                    scene_of_dataset, split_record, split_series)
from crowdflow.learn.train import TrainOptions, resolve_device, train
from crowdflow.learn.variants import load_variant
from crowdflow.limits import check_seed, is_whole
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path
from crowdflow.ui import say

MODEL_FILE = "model.pt"
LOG_FILE = "train_log.json"


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `train`.

    Attributes:
        model: the variant (fluid, fluid-learned, crowd, crowd-active, full, or a .toml).
        epochs: number of epochs (>= 1); seed: same seed, same model.
        radius: particle radius in the fields' space units (None: the dataset's, else 0.2 m).
        clip: training clip length (s, or `2s`; None: the variant's).
        drop_frames: share of training frames removed at random, in [0, 1).
        lr: Adam learning rate (None: the variant's); clips_per_epoch: None = the variant's.
        dataset: the dataset the fields come from (its scene and split), "" for plain files.
        split: time fractions (train, val, test); roles: a role per file (a split of whole files);
            None: the dataset's own, else 60/20/20.
        patience: epochs without a better validation loss before a stage ends (the last stage: training
            stops); None: every epoch runs. time_budget: s (or `15min`) of training at most, the output map included
            (None: no bound).
        correction: after training, fit the factors with which forecasts carry the start's innovation
            (`crowdflow.learn.correction`) on the validation fields, up to the dataset's horizon (else 4 s).
        closure: with the correction, also fit the closure network (`crowdflow.learn.closure`) on rollouts
            from the training fields; held-out validation starts decide which of the two the model keeps.
        device, threads: where it runs (not in the key).
    """

    model: str = "full"
    epochs: int = 10
    seed: int = 0
    radius: float | None = None
    clip: float | str | None = None
    drop_frames: float = 0.0
    lr: float | None = None
    clips_per_epoch: int | None = None
    dataset: str = ""
    split: tuple[float, ...] | None = None
    roles: tuple[str, ...] | None = None
    patience: int | None = None
    time_budget: float | str | None = None
    correction: bool = True
    closure: bool = True
    device: str = "cpu"
    threads: int = 1

    def __post_init__(self) -> None:
        object.__setattr__(self, "clip", optional_duration(self.clip, what="--clip"))
        object.__setattr__(self, "time_budget", optional_duration(self.time_budget, what="--time-budget"))
        if self.patience is not None and self.patience < 1:
            raise BadInput(f"--patience {self.patience} must be >= 1", "e.g. --patience 8")
        if not str(self.model).strip():  # '' was read as the default variant
            raise BadInput("--model is empty", "give a variant name, e.g. --model full, or leave --model out")
        load_variant(self.model)  # a bad name lists the variants
        check_seed(self.seed)
        if not (is_whole(self.epochs) and self.epochs >= 1):
            raise BadInput(f"--epochs {self.epochs!r} must be a whole number >= 1", "e.g. --epochs 10")
        if self.radius is not None and not (math.isfinite(self.radius) and self.radius > 0):
            raise BadInput(f"--radius {self.radius} must be a positive number", "e.g. --radius 8 (px)")
        if not 0.0 <= self.drop_frames < 1.0:
            raise BadInput(f"--drop-frames {self.drop_frames} must be in [0, 1)", "e.g. --drop-frames 0.5")
        if self.lr is not None and not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr)
                                        and 0 < self.lr < 1):
            raise BadInput(f"--lr {self.lr!r} must be a learning rate > 0 and < 1", "e.g. --lr 1e-4, or leave it out")
        if self.clips_per_epoch is not None and not (is_whole(self.clips_per_epoch) and self.clips_per_epoch >= 1):
            raise BadInput(f"--clips-per-epoch {self.clips_per_epoch!r} must be a whole number >= 1",
                           "e.g. --clips-per-epoch 16, or leave it out for the variant's")
        check_threads(self.threads)  # 100000 crashed loading the profiler ("failed to map segment")
        resolve_device(self.device)


MIN_PEOPLE_ACROSS = 4  # people side by side across the grid's longer side, at the least
MAX_PEOPLE_PER_CELL = 100  # people sampled per grid cell, a lattice of spacing 2 r: (dx / 2 r)^2, 1.6 on the demo


def _check_radius(radius: float, fields, *, what: str = "--radius") -> None:
    """A particle radius so large that fewer than MIN_PEOPLE_ACROSS people fit across the grid, or so small that
    each cell samples more than MAX_PEOPLE_PER_CELL people, is not a person's (the fields' space units): the first
    sampled nobody (a crash), the second ran out of memory."""
    g = grid_of(fields)
    extent = g.dx * max(g.nx, g.ny)
    if 2.0 * radius * MIN_PEOPLE_ACROSS > extent:  # 100 px on a 140 px grid sampled nobody: a crash in torch
        raise BadInput(f"{what} {radius:g} makes a person {2 * radius:g} across, more than 1/{MIN_PEOPLE_ACROSS} of "
                       f"the fields' grid ({extent:g} across, their units): too few people to sample",
                       "pass a person's radius in the fields' units, e.g. --radius 8 at 40 px per m")
    per_cell = (g.dx / (2.0 * radius)) ** 2
    if per_cell > MAX_PEOPLE_PER_CELL:
        raise BadInput(f"{what} {radius:g} samples about {per_cell:.3g} people in each {g.dx:g}-unit cell of the "
                       f"fields (at most {MAX_PEOPLE_PER_CELL}): no person is that small",
                       f"pass a person's radius in the fields' units, e.g. --radius {g.dx / 2.5:g} (0.2 m in 0.5 m "
                       "cells)")


def _check_resume(path: Path, fields: list, params: Params) -> None:
    """A --resume goes on with the same training: a checkpoint of the variant (`load_checkpoint`), on fields of
    its units and cell size, with its --clip and --radius and epochs left to run; else its best validation
    loss cannot be compared with the new epochs' (BadInput)."""
    ck = load_checkpoint(path, variant=load_variant(params.model).name)
    _check_resume_fields(ck, path, open_fields(as_path(fields[0], FIELDS_FILE)))
    _check_resume_option(path, "--clip", params.clip, ck.train_params.get("clip_s") or ck.variant.train.clip_s, "s")
    _check_resume_option(path, "--radius", params.radius, ck.scales.radius, ck.scales.space_units)
    done = ck.epoch + 1
    if params.epochs <= done:
        raise BadInput(f"{path} already ran {done} epoch{'s' if done != 1 else ''}; --epochs {params.epochs} "
                       "trains none", f"give more --epochs (at least {done + 1})")


def _check_resume_fields(ck, path: Path, ds) -> None:
    """The fields of a resume are in the checkpoint's space units, cell size and image scale."""
    units, dx = str(ds.attrs.get(N.ATTR_SPACE_UNITS, "px")), grid_of(ds).dx
    mine = ck.scales.space_units
    if units != mine or abs(dx / ck.grid.dx - 1.0) > 1e-6:
        raise BadInput(f"{path} was trained on fields in {mine} (dx {ck.grid.dx:g}); the --fields are in {units} "
                       f"(dx {dx:g})", "resume only on fields of the same units and cell size, or train afresh "
                       "without --resume")
    ck.check_units(units, own_px_per_m(ds.attrs)[0], where="the --fields")


def _check_resume_option(path: Path, option: str, given: float | None, trained: float | None, unit: str) -> None:
    if given is not None and trained is not None and abs(given / trained - 1.0) > 1e-6:
        u = f" {unit}" if unit else ""
        raise BadInput(f"{option} {given:g}{u} differs from the {trained:g}{u} {path} was trained with",
                       f"drop {option} to go on with the checkpoint's, or train afresh without --resume")


def _compare_best_on(resume, record) -> None:
    """A checkpoint resumed on other validation frames (other files of the same units and cell size): its best
    loss was scored on other frames, so the new epochs' best is kept, not compared with it."""
    def val(rec) -> set:
        return {(q.sha, q.start, q.stop) for q in rec.parts if q.role == "val"} if rec else set()
    if val(resume.split_record()) != val(record):
        resume.best_val, resume.best_epoch = float("inf"), -1


def _compute(ctx: StageContext) -> dict:
    p = ctx.params
    paths = [as_path(v, FIELDS_FILE) for v in ctx.inputs["fields"]]
    variant = load_variant(p["model"])
    if p["lr"]:
        variant = replace(variant, train=replace(variant.train, lr=float(p["lr"])))
    resume = load_checkpoint(Path(ctx.inputs["resume"]), variant=variant.name) if "resume" in ctx.inputs else None
    radius = float(p["radius"] or (resume.scales.radius if resume else default_radius(paths)))
    record = _record(paths, p)
    tr, va = split_series(paths, drop_frames=float(p["drop_frames"]), seed=int(p["seed"]), record=record)
    given = "--radius" if p["radius"] else ("the resumed model's radius" if resume else "the default radius")
    _check_radius(radius, tr[0].fields, what=given)  # the series' own fields: no second read of the file
    scene = scene_of_dataset(p["dataset"], paths)
    if resume is not None:
        _compare_best_on(resume, record)
    opts = TrainOptions(epochs=int(p["epochs"]), seed=int(p["seed"]), radius=radius,
                        clip_s=p["clip"] or (resume.train_params.get("clip_s") if resume else None),
                        clips_per_epoch=p["clips_per_epoch"], device=p["device"], threads=int(p["threads"]),
                        scene=scene, dataset=p["dataset"] or ",".join(x.name for x in paths),
                        patience=p.get("patience"), time_budget_s=p.get("time_budget"),
                        correction_horizon_s=correction_horizon(p["dataset"]) if p.get("correction", True) else None,
                        closure=ClosureConfig() if p.get("closure", True) else None,
                        one_video=record.kind == "time" and len({part.sha for part in record.parts}) == 1,
                        extra={"drop_frames": p["drop_frames"], "model": variant.name})
    from crowdflow.learn.progress import TrainProgress
    with TrainProgress(opts.epochs, variant_name=variant.name, time_budget_s=opts.time_budget_s) as prog:
        ck = train(variant, tr, va, opts=opts, out_path=ctx.output(MODEL_FILE), resume=resume,
                   on_clip=prog.clip, on_epoch=prog.epoch, on_note=prog.note, on_work=prog.work)
    if va and not math.isfinite(ck.best_val):
        raise NumericalError(f"no epoch of {p['model']} reached a finite validation loss (radius {radius:g} in the "
                             "fields' units)", "check --radius against the grid and the fields for NaN or outliers")
    ck.split = record.to_dict()
    ck.px_per_m = own_px_per_m(open_fields(paths[0]).attrs)[0]  # the scale of world_to_px where grid wrote that
    save_checkpoint(ck, ctx.output(MODEL_FILE))
    ctx.output(LOG_FILE).write_text(json.dumps(ck.history, indent=1))
    best = next((r for r in ck.history if r["epoch"] == ck.best_epoch), {})
    return {"variant": variant.name, "n_params": sum(v.numel() for v in ck.weights.values()),
            "split": record.describe(),
            "best_epoch": ck.best_epoch, "best_val": ck.best_val, "val_errvel": best.get("val_errvel")}


CORRECTION_HORIZON_S = 4.0  # eval's default horizon: where the dataset names none


def correction_horizon(dataset: str) -> float:
    """The horizon (s) the innovation factors are fitted to: the dataset's forecast horizon, else eval's default."""
    if dataset:
        from crowdflow.datasets import load_dataset

        return float(load_dataset(dataset).horizon or CORRECTION_HORIZON_S)
    return CORRECTION_HORIZON_S


def dataset_key(name: str, *, correction: bool = True) -> str:
    """A digest of what train reads of a dataset's config beside its files and split (in the cache key): its
    scene (geometry, body force, goal) and, where the output map is fitted (`correction`), the horizon it is
    fitted to. `datasets add --replace` with another scene retrained nothing before: the key held the dataset's
    name alone; a model trained with --no-correction does not depend on the horizon."""
    from crowdflow.datasets import load_dataset

    ds = load_dataset(name)
    what = {"geometry": ds.geometry_text(), "body_force": ds.body_force, "goal": ds.goal}
    if correction:
        what["horizon"] = correction_horizon(name)
    return hash_text(json.dumps(what, sort_keys=True, default=list))


def _split_params(params: Params, n_fields: int) -> dict[str, Any]:
    """The parameters with the split filled in: the given split or roles, else the dataset's own (in the key)."""
    p = asdict(params)
    if params.roles is None and params.split is None:
        fractions, roles = dataset_split(params.dataset, n_fields)
        p["split"], p["roles"] = list(fractions), roles
    return p


def _record(paths: list[Path], p: dict[str, Any]):
    return split_record(paths, fractions=p["split"] or SPLIT, roles=p["roles"], dataset=p["dataset"])


def planned_split(fields: list, params: Params):
    """The `SplitRecord` a train step of these fields (Paths or entries) and params will save in model.pt,
    before it runs (eval's prefetch fits its baselines on the split it implies)."""
    return _record([as_path(v, FIELDS_FILE) for v in fields], _split_params(params, len(fields)))


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    fields = inputs["fields"]
    if params.clip is not None:
        peek = peek_fields(as_path(fields[0], FIELDS_FILE))  # lazily: training opens and checks the fields itself
        try:
            fps = float(peek.attrs.get(N.ATTR_FPS, 0.0)) if peek is not None else 0.0
        except (TypeError, ValueError):
            fps = 0.0
        dt = 1.0 / fps if math.isfinite(fps) and fps > 0 else 0.0
        if params.clip < dt * (1 - 1e-9):  # a clip of no frame trained on nothing and reported a smaller loss
            raise BadInput(f"--clip {params.clip:g} s is shorter than one frame interval of the fields ({dt:g} s)",
                           f"give a clip of several frames, e.g. --clip {10 * dt:g}s, or leave --clip out")
    p = _split_params(params, len(fields))
    check_roles_apart([as_path(f, FIELDS_FILE) for f in fields], p["roles"])
    scene_of_dataset(params.dataset, [as_path(f, FIELDS_FILE) for f in fields])  # walls that cannot be placed
    if params.dataset:
        p["dataset_scene"] = dataset_key(params.dataset, correction=params.correction)
    cache_inputs: dict[str, Any] = {"fields": [as_input(f) for f in fields]}
    if inputs.get("resume") is not None:
        require_file(inputs["resume"], "model", "pass a model.pt written by `crowdflow train`")
        _check_resume(Path(inputs["resume"]), fields, params)
        cache_inputs["resume"] = FileInput(Path(inputs["resume"]))
    label = f"{params.model} on " + ", ".join(f.short if hasattr(f, "short") else Path(f).name for f in fields)
    return Prepared(inputs=cache_inputs, params=p, label=label)


def show(result: StageResult) -> None:
    """The best epoch and its validation error."""
    meta = result.entry.manifest.get("meta", {})

    def number(key: str) -> float:  # the manifest's JSON keeps inf and nan as strings
        try:
            return float(meta.get(key) or "nan")
        except (TypeError, ValueError):
            return float("nan")
    say(f"train    best epoch {meta.get('best_epoch', -1) + 1}: val loss {number('best_val'):.4g}, "
        f"Errvel {number('val_errvel'):.4g}")


SPEC = StageSpec(stage=Stage(name="train", version=21, fn=_compute, outputs=(MODEL_FILE, LOG_FILE),
                             ignore=("device", "threads")),
                 params=Params,
                 slots=(Slot("fields", upstream=("grid",), many=True,
                             hint="run `crowdflow grid` first, or pass --fields FIELDS.nc or --dataset NAME"),
                        Slot("resume", required=False)),
                 prepare=_prepare, show=show)
