"""Pipelines: a chain of stages from a TOML file, each fed by the one before, through the cache.

    [[stage]]
    name = "extract"        # the verb
    preset = "medium"       # that stage's parameters, as on its command line

A stage takes its input from the latest earlier stage that produces what it reads (extract reads
synth's video, grid reads extract's flow, ...). Every stage runs through the cache, so a second
run is all cache hits and a changed parameter reruns only that stage and those after it.
"""

from __future__ import annotations

import dataclasses
import time
import tomllib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from crowdflow.cache import StageResult, Store
from crowdflow import resources
from crowdflow.errors import BadInput

PIPELINES = Path(str(resources.builtin_folder(resources.PIPELINES)))  # the built-in pipelines


@dataclass
class RunContext:
    """What a stage adapter gets: the store, the results so far (by stage name), flags."""

    store: Store
    results: dict[str, StageResult]
    force: bool
    report: Callable[[str], None]
    base: Path  # folder of the pipeline file, for relative paths


Adapter = Callable[[dict[str, Any], RunContext], StageResult]


def take_params(cls: type, params: dict[str, Any], stage: str) -> Any:
    """Build a parameter dataclass from a TOML table; unknown keys are a BadInput listing valid ones."""
    valid = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(params) - valid)
    if unknown:
        raise BadInput(f"unknown key(s) {', '.join(unknown)} for stage '{stage}'",
                       f"valid keys: {', '.join(sorted(valid))}")
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in params.items()}
    return cls(**kw)


def _need(ctx: RunContext, stage: str, for_stage: str) -> StageResult:
    if stage not in ctx.results:
        raise BadInput(f"stage '{for_stage}' needs a '{stage}' stage before it in the pipeline",
                       f"add a [[stage]] with name = \"{stage}\" earlier, or give its input path")
    return ctx.results[stage]


def _path(ctx: RunContext, p: str | None) -> Path | None:
    if p is None:
        return None
    q = Path(p)
    return q if q.is_absolute() else ctx.base / q


def _synth(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.synth.stage import run_synth

    params = dict(params)
    source = params.pop("source", "demo")
    path = _path(ctx, source)
    if path is not None and path.exists():
        source = path
    geometry = _path(ctx, params.pop("geometry", None))
    return run_synth(source, store=ctx.store, force=ctx.force, report=ctx.report, geometry=geometry, **params)


def _extract(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.flow.extract import ExtractParams, run_extract

    params = dict(params)
    video = _path(ctx, params.pop("video", None))
    if video is None:
        video = _need(ctx, "synth", "extract").output("video.mp4")
    return run_extract(video, take_params(ExtractParams, params, "extract"), store=ctx.store, force=ctx.force,
                       report=ctx.report)


def _grid(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.flow.gridding import GridParams, run_grid

    params = dict(params)
    png = _path(ctx, params.pop("mask_png", None))
    if png is not None:
        params["mask"] = "png"
    flow = _path(ctx, params.pop("flow", None)) or _need(ctx, "extract", "grid").entry
    return run_grid(flow, take_params(GridParams, params, "grid"), png_mask=png, store=ctx.store, force=ctx.force,
                    report=ctx.report)


def _check_keys(params: dict[str, Any], valid, stage: str) -> None:
    unknown = sorted(set(params) - set(valid))
    if unknown:
        raise BadInput(f"unknown key(s) {', '.join(unknown)} for stage '{stage}'",
                       f"valid keys: {', '.join(sorted(valid))}")


def _train(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.learn.stages import TRAIN_DEFAULTS, run_train

    params = dict(params)
    fields = [_path(ctx, f) for f in params.pop("fields", [])] or [_need(ctx, "grid", "train").entry]
    _check_keys(params, TRAIN_DEFAULTS, "train")
    return run_train(fields, params, store=ctx.store, force=ctx.force, report=ctx.report)


def _predict(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.learn.stages import PREDICT_DEFAULTS, run_predict

    params = dict(params)
    model = _path(ctx, params.pop("model", None)) or _need(ctx, "train", "predict").entry
    fields = _path(ctx, params.pop("fields", None)) or _need(ctx, "grid", "predict").entry
    _check_keys(params, PREDICT_DEFAULTS, "predict")
    return run_predict(model, fields, params, store=ctx.store, force=ctx.force, report=ctx.report)


def _eval(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.evaluate.run import options_from_table, print_report, run_eval

    params = dict(params)
    fields = _path(ctx, params.pop("fields", None)) or _need(ctx, "grid", "eval").entry
    flow = _path(ctx, params.pop("flow", None)) or (ctx.results["extract"].entry if "extract" in ctx.results else None)
    models = [_path(ctx, m) for m in params.pop("models", [])] or (
        [ctx.results["train"].entry] if "train" in ctx.results else [])
    result = run_eval(fields=fields, options=options_from_table(params), store=ctx.store, flow=flow, models=models,
                      force=ctx.force, report=ctx.report)
    print_report(result)
    return result


def _analyze(params: dict[str, Any], ctx: RunContext) -> StageResult:
    from crowdflow.analysis.stage import run_analyze

    params = dict(params)
    source = "predict" if params.pop("prediction", False) else "grid"
    fields = _path(ctx, params.pop("fields", None)) or _need(ctx, source, "analyze").entry
    quantity = params.pop("quantity", "divergence")
    over = _path(ctx, params.pop("over", None))
    _check_keys(params, ("png", "video"), "analyze")
    return run_analyze(fields, quantity=quantity, store=ctx.store, png=bool(params.get("png", False)),
                       video=bool(params.get("video", False)), over=over, force=ctx.force)


ADAPTERS: dict[str, Adapter] = {"synth": _synth, "extract": _extract, "grid": _grid, "train": _train,
                                "predict": _predict, "eval": _eval, "analyze": _analyze}


def dataset_grids(ds, *, store: Store, report: Callable[[str], None] = lambda s: None, force: bool = False,
                  extract=None, grid=None) -> list:
    """The `grid` artifacts of every video of a dataset, found in the cache or computed.

    A video dataset runs extract -> grid on each of its videos; a trajectory scene (demo,
    bottleneck) first renders its video with `synth`, one video per run where it has several.
    Returns the grid cache entries in the order of `ds.sources` (its videos or runs), so that
    entry k is the file `ds.splits.role_of(ds.sources[k])` places.

    Args:
        ds: a `crowdflow.datasets.Dataset` whose files are present (see `require_dataset`).
        extract, grid: ExtractParams / GridParams (defaults: the stages' defaults; grid's dx
            from the dataset's synth settings where it has them).
    """
    from crowdflow.flow.extract import ExtractParams, run_extract
    from crowdflow.flow.gridding import GridParams, run_grid

    extract = extract or ExtractParams()
    if grid is None:
        grid = GridParams(dx=float(ds.synth["dx"])) if "dx" in ds.synth else GridParams()
    if ds.kind == "trajectories":
        from crowdflow.synth.stage import run_synth

        runs = ds.runs if len(ds.runs) > 1 else (None,)
        videos = [run_synth(ds.name, run=r, store=store, force=force, report=report, quiet=True).output("video.mp4")
                  for r in runs]
    else:
        videos = ds.video_paths()
    out = []
    for video in videos:
        e = run_extract(video, extract, store=store, force=force, report=report)
        out.append(run_grid(e.entry, grid, store=store, force=force, report=report).entry)
    return out


def pipeline_path(name_or_path: str | Path) -> Path:
    """A pipeline file, or the name of a built-in or user pipeline (`demo`: pipelines/demo.toml)."""
    path = Path(name_or_path)
    if path.is_file():
        return path
    entry = resources.find(resources.PIPELINES, str(name_or_path)) if path.suffix != ".toml" else None
    if entry is None:
        known = ", ".join(resources.names(resources.PIPELINES))
        raise BadInput(f"pipeline file not found: {path}", f"pass a pipeline .toml or one of: {known}")
    return Path(str(entry.path))


def load_pipeline(path: Path) -> list[tuple[str, dict[str, Any]]]:
    """Read a pipeline TOML (or a named pipeline, see `pipeline_path`): a list of (stage name, parameters)."""
    path = pipeline_path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise BadInput(f"{path} is not valid TOML ({exc})", "fix the file") from exc
    unknown = sorted(set(doc) - {"stage", "description"})
    if unknown:
        raise BadInput(f"{path}: unknown top-level key(s) {', '.join(unknown)}", "valid: description, [[stage]]")
    stages = doc.get("stage", [])
    if not stages:
        raise BadInput(f"{path} has no [[stage]] tables", "add at least one [[stage]] with a name")
    out = []
    for i, table in enumerate(stages):
        table = dict(table)
        name = table.pop("name", None)
        if name not in ADAPTERS:
            raise BadInput(f"{path}: stage {i + 1} has name {name!r}",
                           f"valid stage names: {', '.join(sorted(ADAPTERS))}")
        out.append((name, table))
    return out


def run_pipeline(path: Path, *, store: Store, force: bool = False,
                 report: Callable[[str], None] = lambda s: None) -> dict[str, StageResult]:
    """Run every stage of a pipeline file in order; returns the results by stage name."""
    path = pipeline_path(path)
    stages = load_pipeline(path)
    ctx = RunContext(store=store, results={}, force=force, report=report, base=path.parent)
    t0 = time.perf_counter()
    for name, params in stages:
        ctx.results[name] = ADAPTERS[name](params, ctx)
    n_cached = sum(r.cached for r in ctx.results.values())
    report(f"[bold]pipeline[/] {path.name}: {len(stages)} stage(s), {n_cached} cached, "
           f"{len(stages) - n_cached} computed, {time.perf_counter() - t0:.1f} s")
    return ctx.results
