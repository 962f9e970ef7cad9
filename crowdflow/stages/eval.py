"""`eval`: fields (and flow, models) in, Errvel / Errflow of every predictor out.

Outputs: metrics.json (primary), metrics.csv, curves.csv, curves.png (crowdflow.evaluate). Where
the user names little, `crowdflow.stages.eval_inputs` finds what to evaluate (a dataset, the
latest model and the fields it was trained on, or the latest fields).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdflow.analysis.danger import (DEFAULT_DANGER, DangerScorer, check_pressure_threshold, parse_thresholds,
                                       render_danger)
from crowdflow.analysis.pressure import DANGER_PRESSURE
from crowdflow.cache.hashing import hash_file
from crowdflow.cache.stage import Stage, StageContext, StageResult
from crowdflow.cache.store import Entry
from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput
from crowdflow.evaluate import metrics as M
from crowdflow.evaluate.baselines import parse_baselines
from crowdflow.evaluate.report import render_robustness, render_table, write_report
from crowdflow.evaluate.run import EvalData, EvalOptions, run_evaluation
from crowdflow.evaluate.trained import load_model, unique_names
from crowdflow.io import names as N
from crowdflow.io.fields import check_model_grid, check_same_units, open_fields
from crowdflow.io.flowfile import open_flow
from crowdflow.limits import usable_cpus
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, label_of
from crowdflow.stages.prefetch import Job, Lookahead, await_own_job, own_job_running

EVAL_FILES = ("metrics.json", "metrics.csv", "curves.csv", "curves.png")
FIELD_FILES = ("fields.nc", "truth.nc")  # grid's and synth's fields


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `eval`, named as its options.

    Attributes:
        horizon: longest horizon (s, or `2s`; None: 4 s or the longest the test split allows).
        trials: stochastic trials; seed: base seed.
        baselines: `all`, `none` or comma-separated names (or a list of them).
        boundary_cells: cells left out at the boundary; stride: every stride-th start frame.
        noise: noise specs (robustness conditions); drop_frames: fractions of training frames dropped.
        split: (train, val, test) fractions in time (None: the model's own, else the dataset's).
        dataset: the dataset evaluated on ("" for plain files).
        danger: density thresholds (persons m-2, `5,6`, or `none`) of the danger forecast
            (`crowdflow.analysis.danger`); danger_pressure: its crowd-pressure threshold (s-2).
    """

    horizon: float | str | None = None
    trials: int = 10
    seed: int = 0
    baselines: str | tuple[str, ...] = "all"
    boundary_cells: int = M.BOUNDARY_CELLS
    stride: int = 1
    noise: str | tuple[str, ...] = ()
    drop_frames: float | tuple[float, ...] = ()
    split: tuple[float, ...] | None = None
    dataset: str = ""
    danger: str | float | tuple[float, ...] = DEFAULT_DANGER
    danger_pressure: float = DANGER_PRESSURE

    def __post_init__(self) -> None:
        self.options()  # every value checked before anything is hashed
        self.danger_params()

    def danger_params(self) -> dict[str, Any]:
        """The danger forecast's stage parameters (checked: one BadInput line for a bad threshold, or for a pressure
        threshold with the forecast off, which ignored it with exit 0)."""
        thresholds = list(parse_thresholds(self.danger))
        pressure = check_pressure_threshold(self.danger_pressure)
        if not thresholds and pressure != DANGER_PRESSURE:
            raise BadInput(f"--danger-pressure {self.danger_pressure:g} is the danger forecast's threshold, and "
                           "--danger 'none' turns the forecast off: it has no effect",
                           "drop --danger-pressure, or give density thresholds, e.g. --danger 5,6")
        return {"danger": thresholds, "danger_pressure": pressure}

    def options(self) -> EvalOptions:
        base = ",".join(self.baselines) if isinstance(self.baselines, (list, tuple)) else self.baselines
        noise = (self.noise,) if isinstance(self.noise, str) else tuple(self.noise)
        drop = (self.drop_frames,) if isinstance(self.drop_frames, (int, float)) else tuple(self.drop_frames)
        return EvalOptions(horizon_s=None if self.horizon is None else parse_duration(self.horizon, what="--horizon"),
                           trials=int(self.trials), seed=int(self.seed), baselines=tuple(parse_baselines(base)),
                           cut=int(self.boundary_cells), stride=int(self.stride), noise=noise,
                           drop_frames=tuple(float(x) for x in drop),
                           split=None if self.split is None else tuple(float(x) for x in self.split),
                           dataset=self.dataset).check()


def _path(value: Any) -> Path:
    """A stage input as a file: a Path as is, a cache entry's fields (grid, synth) or primary output."""
    if isinstance(value, Path):
        return value
    for name in FIELD_FILES:
        if (value.path / name).is_file():
            return value.path / name
    return value.path / value.manifest["primary"]


def _as_list(value: Any) -> list:
    return [] if value is None else list(value) if isinstance(value, list) else [value]


def _name(path: Path) -> str:
    """A fields file's name for messages: a cache entry's fields.nc as `KEY8/fields.nc`."""
    return f"{path.parent.name[:8]}/{path.name}" if path.name in FIELD_FILES else path.name


def eval_data(inputs: dict[str, Any]) -> EvalData:
    """The fields eval reads from its inputs (fields, train_fields, val_fields: Paths or entries)."""
    tests = [_path(v) for v in _as_list(inputs["fields"])]
    fitted = {k: [_path(v) for v in _as_list(inputs.get(k))] for k in ("train_fields", "val_fields")}
    data = EvalData(tests=[open_fields(p) for p in tests], ids=[hash_file(p) for p in tests],
                    names=[_name(p) for p in tests],
                    train_fields=[open_fields(p) for p in fitted["train_fields"]],
                    val_fields=[open_fields(p) for p in fitted["val_fields"]])
    named = [(_name(p), ds) for ps, dss in ((tests, data.tests), (fitted["train_fields"], data.train_fields),
                                            (fitted["val_fields"], data.val_fields)) for p, ds in zip(ps, dss)]
    check_same_units(named, what="the test, training and validation fields")
    for (name, ds), role in zip(named, ["score"] * len(tests) + ["fit baselines on"] * (len(named) - len(tests))):
        check_model_grid(ds, Path(name), what=role)
    return data


def check_interiors(data: EvalData, cut: int) -> None:
    """BadInput, naming the file, where a test grid keeps no cell once `cut` boundary cells are cut off."""
    for name, ds in zip(data.names, data.tests):
        nx, ny = ds.sizes[N.DIM_X], ds.sizes[N.DIM_Y]
        if min(nx, ny) <= 2 * cut:
            raise BadInput(f"{name}: its grid of {nx} x {ny} cells has no interior once --boundary-cells {cut} "
                           "are cut off each side", f"grid more than {2 * cut} cells each way (a smaller --dx), "
                                                    "or pass a smaller --boundary-cells")


def check_fit_grids(data: EvalData, baselines: tuple[str, ...]) -> None:
    """BadInput where a baseline fitted per cell (mean-field) would score test fields its training grid
    hardly covers (`crowdflow.evaluate.baselines.check_covered`)."""
    from crowdflow.evaluate.baselines import check_covered
    from crowdflow.io.fields import grid_of

    if "mean-field" not in baselines or not data.train_fields:
        return
    for ds in data.tests:
        check_covered(grid_of(data.train_fields[0]), grid_of(ds), what="mean-field")


def _compute(ctx: StageContext) -> dict[str, Any]:
    """Read the inputs, evaluate, write the report files."""
    data = eval_data(ctx.inputs)
    models = unique_names([load_model(_path(m)) for m in ctx.inputs.get("models", [])])
    flow = open_flow(_path(ctx.inputs["flow"])) if "flow" in ctx.inputs else None
    source = {k: (str(_path(v)) if not isinstance(v, list) else [str(_path(x)) for x in v])
              for k, v in ctx.inputs.items()}
    options = EvalOptions.from_params(ctx.params)
    check_interiors(data, options.cut)
    check_fit_grids(data, options.baselines)
    scorer = danger_scorer(ctx.params, options.dataset)
    # The models first, beside the baselines' fits, only where those still run: else one pass scores
    # every predictor against each true frame once, its rollouts on every core.
    before_fits = await_own_job if own_job_running() else None
    try:
        rep = run_evaluation(fields=data, options=options, models=models, flow=flow, source=source,
                             report=ctx.report, store=ctx.store, scorers=[scorer], before_fits=before_fits,
                             workers=usable_cpus(), scene=ctx.inputs.get("scene", ctx.params.get("scene")))
    finally:
        if flow is not None:
            flow.close()
    write_report(rep, ctx.out_dir)
    return {"rows": {r["name"]: (r["errvel"] or {}).get("mean") for r in rep["rows"]},
            "horizon_s": rep["horizon_s"], "n_starts": rep["n_starts"]}


def danger_scorer(params: dict[str, Any], dataset: str) -> DangerScorer:
    """The danger forecast's scorer: the stage's thresholds, the dataset's pixel scale and person radius."""
    ppm, radius = None, None
    if dataset:
        from crowdflow.datasets import load_dataset
        from crowdflow.evaluate.run import dataset_scale

        ppm, radius = dataset_scale(dataset), float(load_dataset(dataset).particle_radius)
    return DangerScorer(thresholds=tuple(params.get("danger", DEFAULT_DANGER)),
                        pressure_threshold=float(params.get("danger_pressure", DANGER_PRESSURE)),
                        px_per_m=ppm, radius_px=radius)


def check_given_scene(inputs: dict[str, Any], params: Params) -> tuple[dict, dict]:
    """Before any fit: the scene given for the test fields (`--scene`: a dataset's name, a .wkt file in metres,
    or none), placed on each of them for each model (with its own body forces) and holding their crowd.
    Returns its cache inputs and key (`crowdflow.stages.predict.scene_keys`; nothing where none is given)."""
    scene = inputs.get("scene")
    if scene is None:
        return {}, {}
    if params.dataset:
        raise BadInput(f"--scene {scene} and --dataset {params.dataset} both give the test fields' scene",
                       "drop --scene (--dataset places its own), or pass the fields with --fields")
    if not inputs.get("models"):
        raise BadInput(f"--scene {scene} is the scene the trained models roll out in, and no model is evaluated",
                       "pass --model MODEL.pt, or drop --scene")
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.scene import GIVEN_HINT
    from crowdflow.stages.predict import check_scene

    checkpoints = [load_checkpoint(_path(m)) for m in inputs["models"]]
    keys = None
    for f in inputs["fields"]:
        fields = open_fields(_path(f))
        for ck in checkpoints:
            found = check_scene(ck, fields, scene, where=f"the test fields {_path(f).name}", hint=GIVEN_HINT)
            keys = found if keys is None else keys  # the first placing keys it, as predict's one does
    return keys


def check_model_scenes(inputs: dict[str, Any], params: Params) -> None:
    """Before any fit: without a dataset a model rolls out in the scene it was trained in, which must
    hold the test fields' crowd (`crowdflow.learn.scene.check_fits`); a dataset's scene is checked in run,
    a given one (`--scene`) by `check_given_scene`."""
    if params.dataset or not inputs.get("models") or inputs.get("scene") is not None:
        return
    from crowdflow.learn.checkpoint import load_checkpoint
    from crowdflow.learn.scene import check_fits

    scenes = [ck.scene for ck in (load_checkpoint(_path(m)) for m in inputs["models"]) if ck.scene is not None]
    for f in inputs["fields"] if scenes else ():
        fields = open_fields(_path(f))
        for scene in scenes:
            check_fits(scene, fields, trained_in=True, where=f"the test fields {_path(f).name}",
                       hint="evaluate on fields of that scene, or give their own: --dataset NAME of a dataset, or "
                            "--scene NAME, FILE.wkt in metres or none beside --fields")


def check_dataset_or_files(inputs: dict[str, Any], params: Params) -> None:
    """BadInput where a dataset is named beside fields files: a dataset evaluates on its own gridded videos (the
    cache entries `--dataset` resolves to), and beside a file it gave that file's evaluation the dataset's pixel
    scale, split and walls (the CLI refuses `--dataset` with `--fields`; a pipeline ran it, exit 0)."""
    files = [v for v in _as_list(inputs.get("fields")) if not isinstance(v, Entry)]
    if params.dataset and files:
        raise BadInput(f'dataset = "{params.dataset}" and fields = "{Path(files[0]).name}" both name what to '
                       "evaluate on", f'drop dataset to evaluate the fields (scene = "{params.dataset}" gives a model '
                       "the dataset's walls), or drop fields to evaluate the dataset's video gridded by the stages "
                       "before")


def check_fits_apart(inputs: dict[str, Any], params: Params) -> None:
    """BadInput where a file the baselines are fitted on (train_fields, val_fields) is a test file, by its content
    or its velocities (a re-saved copy): mean-field fitted on the frames it was scored on came first, exit 0.
    Baselines that fit nothing (persistence) are no reason; each file is hashed once, and velocities are read only
    of files of one shape. A model's own training frames are checked by `crowdflow.evaluate.run.check_unseen`."""
    from crowdflow.evaluate.baselines import UNFITTED

    if all(b in UNFITTED for b in params.options().baselines):
        return
    tests = [_path(v) for v in _as_list(inputs.get("fields"))]
    same = _SameFields()
    for slot, what in (("train_fields", "training"), ("val_fields", "validation")):
        for fit in (_path(v) for v in _as_list(inputs.get(slot))):
            test = next((t for t in tests if same(fit, t)), None)
            if test is not None:
                raise BadInput(f"the {what} fields {_name(fit)} hold the velocities of the test fields {_name(test)}: "
                               "the baselines would be fitted on the frames they are scored on",
                               "fit them on another recording's fields, or leave the training fields out (each test "
                               "file is then split in time)")


class _SameFields:
    """Whether two fields files are one: the same bytes, or the same u and v (`velocity_digest`), each file's hash,
    shape and digest computed once (eval's _prepare runs on every call, cache hits too)."""

    def __init__(self) -> None:
        self.memo: dict[tuple[str, Path], Any] = {}

    def _once(self, what: str, path: Path, fn):
        key = (what, path.resolve())
        if key not in self.memo:
            self.memo[key] = fn(path)
        return self.memo[key]

    def __call__(self, a: Path, b: Path) -> bool:
        from crowdflow.learn.splits import velocity_digest

        if a.resolve() == b.resolve() or self._once("hash", a, hash_file) == self._once("hash", b, hash_file):
            return True
        shapes = self._once("shape", a, _velocity_shape), self._once("shape", b, _velocity_shape)
        if None not in shapes and shapes[0] != shapes[1]:  # None: not crowdflow's u (a foreign CF file), read whole
            return False
        digest = lambda p: velocity_digest(open_fields(p))  # noqa: E731 - read only for files of one shape
        return self._once("digest", a, digest) == self._once("digest", b, digest)


def _velocity_shape(path: Path) -> tuple | None:
    """u's shape, read lazily (None where the file has no `u`, a foreign CF grid `open_fields` renames, or cannot be
    opened: its own check says why)."""
    import xarray as xr

    try:
        with xr.open_dataset(Path(path).absolute(), decode_times=False, decode_timedelta=False) as ds:
            return tuple(ds[N.VAR_U].shape) if N.VAR_U in ds else None
    except (OSError, ValueError):
        return None


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    check_dataset_or_files(inputs, params)
    check_fits_apart(inputs, params)
    check_model_scenes(inputs, params)
    scene_input, scene_key = check_given_scene(inputs, params)
    cache_inputs: dict[str, Any] = {"fields": [as_input(v) for v in inputs["fields"]], **scene_input}
    if len(cache_inputs["fields"]) == 1:
        cache_inputs["fields"] = cache_inputs["fields"][0]
    if inputs.get("flow") is not None:
        cache_inputs["flow"] = as_input(inputs["flow"])
    if inputs.get("models"):
        cache_inputs["models"] = [as_input(m) for m in inputs["models"]]
    if inputs.get("train_fields"):
        tf = [as_input(v) for v in inputs["train_fields"]]
        cache_inputs["train_fields"] = tf[0] if len(tf) == 1 and not inputs.get("val_fields") else tf
    if inputs.get("val_fields"):
        cache_inputs["val_fields"] = [as_input(v) for v in inputs["val_fields"]]
    label = params.dataset or label_of(inputs["fields"][0])
    return Prepared(inputs=cache_inputs, params={**params.options().to_params(), **params.danger_params(), **scene_key},
                    label=label)


FIELD_SLOTS = ("fields", "train_fields", "val_fields")


def _prefetch(look: Lookahead) -> Job | None:
    """Fit the cacheable baselines while the stages before eval run (`crowdflow.stages.prefetch`).

    Needs the fields (all three slots final) and each model's split: a model still to be trained is
    split as its `train` step will split it (`train.planned_split`), a given one as its model.pt says.
    None: not known yet (a later call may know), or nothing to fit.
    """
    from crowdflow.evaluate.baselines import make_baseline
    from crowdflow.evaluate.fitted import cacheable

    if "fields" not in look.inputs or any(s in look.pending for s in FIELD_SLOTS):
        return None
    options = look.params.options()
    names = [n for n in options.baselines if cacheable(make_baseline(n))]
    if not names:
        return None
    splits = [functools.partial(model_split, m) for m in look.inputs.get("models", [])]
    step = look.pending.get("models")
    if step is not None:
        if step.name != "train" or "fields" not in step.inputs:
            return None
        from crowdflow.stages.train import planned_split

        splits.append(functools.partial(planned_split, step.inputs["fields"], step.params))
    inputs = {k: look.inputs[k] for k in FIELD_SLOTS if k in look.inputs}
    return Job(what="fitting " + ", ".join(names), fn=fit_ahead_job, args=(inputs, look.params, tuple(splits)))


def model_split(model: Any):
    """The split a model.pt (a path or a train entry) was trained with (a `SplitRecord` or None)."""
    from crowdflow.learn.checkpoint import load_checkpoint

    return load_checkpoint(_path(model)).split_record()


def fit_ahead_job(store, inputs: dict[str, Any], params: Params, splits: tuple) -> str:
    """The prefetch's work (in its own process): each model's split, then every cacheable fit -> summary."""
    from crowdflow.evaluate.run import fit_ahead

    records = [(f"model {k + 1}", split()) for k, split in enumerate(splits)]
    done = fit_ahead(eval_data(inputs), params.options(), records, store=store)
    fitted = [f"{n} {s:.1f} s" for n, found, s in done if not found]
    found = [n for n, hit, _ in done if hit]
    return ", ".join(filter(None, [f"fitted {', '.join(fitted)}" if fitted else "",
                                   f"found {', '.join(found)} fitted already" if found else ""]))


def show(result: StageResult) -> dict[str, Any]:
    """Print an eval artifact's table (and robustness table); returns the report."""
    from crowdflow.ui import console

    report = json.loads(result.primary.read_text())
    console.print(render_table(report))
    danger = render_danger(report)
    if danger is not None:
        console.print(danger)
    rob = render_robustness(report)
    if rob is not None:
        console.print(rob)
    return report


# version 8: a tilted camera's cells beyond its footprint are out of Errvel's region (`crowdflow.flow.view`)
SPEC = StageSpec(stage=Stage(name="eval", version=8, fn=_compute, outputs=EVAL_FILES), params=Params,
                 slots=(Slot("fields", upstream=("grid", "synth"), many=True,
                             hint="run `crowdflow grid` first, or pass --fields FIELDS.nc or --dataset NAME"),
                        Slot("flow", upstream=("extract",), required=False),
                        Slot("models", upstream=("train",), many=True, required=False),
                        Slot("train_fields", many=True, required=False),
                        Slot("val_fields", many=True, required=False), Slot("scene", required=False)),
                 prepare=_prepare, show=show, prefetch=_prefetch, overlap_prefetch=True)
