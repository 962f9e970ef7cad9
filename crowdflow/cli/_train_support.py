"""`crowdflow train` beyond one stage run: a dataset's whole chain first, and `--select` over the ladder."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from crowdflow.ui import say


def distinct_fields(inputs: list) -> list:
    """The fields inputs (paths or grid entries) with each file's content once, the first kept.

    `--fields` of a dataset's own grid beside `--dataset` would otherwise train on it twice, and the
    validation starts of the output map's two-fold cross-validation would then sit in both folds: on
    the demo that chose the 58-weight regression over the single factor, and the test Errvel at 0.5 /
    1 / 2 s rose from 5.71 / 7.63 / 9.34 to 6.85 / 9.06 / 11.3.
    """
    from crowdflow.cache.hashing import hash_file
    from crowdflow.learn.inputs import FIELDS_FILE
    from crowdflow.stages.contract import as_path, label_of

    seen: set[str] = set()
    out = []
    for value in inputs:
        sha = hash_file(as_path(value, FIELDS_FILE))
        if sha in seen:
            say(f"train    {label_of(value)}: the same fields as an earlier input, trained on once")
            continue
        seen.add(sha)
        out.append(value)
    return out


def check_select(select: bool, *, model: str | None, resume: Path | None = None) -> None:
    """`--select` trains every variant of the ladder from scratch and keeps one: a --model beside it would be
    ignored, and a --resume (one model to go on with) cannot be followed."""
    if select and resume is not None:
        from crowdflow.errors import BadInput

        raise BadInput("--select trains every variant from scratch, --resume continues one model",
                       "drop one of them")
    if select and model is not None:
        from crowdflow.errors import BadInput
        from crowdflow.evaluate.select import LADDER

        raise BadInput(f"--select trains every variant ({', '.join(LADDER)}) and keeps the simplest good one, so "
                       f"--model {model} would be ignored", "drop --model to select, or drop --select to train "
                       f"--model {model} alone")


def check_fields_before_the_chain(fields: list[Path], dataset: str = "") -> None:
    """The --fields read and checked as training reads them (BadInput), before a dataset's videos are extracted and
    gridded: a bad file given beside --dataset was named only after that chain, minutes in on a fresh cache; so
    were fields the dataset's walls are placed on otherwise than on its own videos (`check_dataset_scale`)."""
    from crowdflow.io.fields import MODEL_VARIABLES, check_cells_ever_finite, check_model_grid, open_fields
    from crowdflow.learn.inputs import scene_of_dataset

    for f in fields:
        with open_fields(f, require=MODEL_VARIABLES) as opened:
            check_model_grid(opened, f, what="train on")
            check_cells_ever_finite(opened, Path(f).name)
    if fields and dataset and scene_of_dataset(dataset, [Path(f) for f in fields]) is not None:  # placed on them
        for f in fields:
            check_dataset_scale(Path(f), dataset)


def check_dataset_scale(path: Path, dataset: str) -> None:
    """BadInput where fields in px are of another pixel scale than the dataset's videos: its geometry is placed on
    them otherwise than on its own grids, which `crowdflow.learn.inputs.scene_of_dataset` refuses after the chain."""
    from crowdflow.errors import BadInput
    from crowdflow.evaluate.run import dataset_scale
    from crowdflow.io import names as N
    from crowdflow.io.fields import open_fields
    from crowdflow.io.geometry import own_px_per_m

    with open_fields(path) as ds:
        units, mine = ds.attrs.get(N.ATTR_SPACE_UNITS, "px"), own_px_per_m(ds.attrs)[0]
    theirs = dataset_scale(dataset)
    if units == "px" and None not in (mine, theirs) and abs(mine / theirs - 1) > 1e-6:
        raise BadInput(f"{path} ({mine:g} px/m) and the videos of dataset '{dataset}' ({theirs:g} px/m) place its "
                       "geometry differently", "grid every fields file of the dataset on one frame, scale and units, "
                       "or train without --dataset")


def train_from_cli(*, fields: list[Path], dataset: str | None, params, resume: Path | None, store, force: bool,
                   output: Path | None, select: bool = False):
    """Train on --fields and/or a dataset's gridded videos (its chain found in the cache or run)."""
    from crowdflow.learn.variants import load_variant
    from crowdflow.stages import run
    from crowdflow.stages import train as stage

    if not select:
        load_variant(params.model)  # a bad --model is named before a dataset's chain runs
    inputs: list = list(fields)
    if dataset:
        from crowdflow.datasets import require_dataset
        from crowdflow.stages.chain import dataset_grids
        ds = require_dataset(dataset)
        check_fields_before_the_chain(fields, dataset)
        grids = dataset_grids(ds, store=store, report=say)
        inputs = distinct_fields(grids + inputs) if inputs else grids  # hashed only where --fields could repeat one
        if params.radius is None and ds.particle_radius:
            params = replace(params, radius=ds.particle_radius)
    elif len(inputs) > 1 and all(Path(f).is_file() for f in inputs):  # `--fields a --fields a` trained twice
        inputs = distinct_fields(inputs)  # (a missing one is named by the stage)
    given = {"fields": inputs or None, "resume": resume}
    if select:  # each rung says its own size (`select_from_cli`)
        return select_from_cli(given, params, store=store, force=force, output=output)
    say_size(params.model)
    result = run(stage.SPEC, given, params, store=store, force=force, out=output, report=say)
    stage.SPEC.show(result)
    return result


def say_size(model: str) -> None:
    """The status line of a variant's size, before it trains."""
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.variants import load_variant

    variant = load_variant(model)
    n = CrowdMPM(variant, DataScales(radius=1.0, velocity_scale=1.0)).n_params
    say(f"train    {variant.name}: {n:,} parameters (the paper's full model: 3.06 M)")


def select_from_cli(given: dict, params, *, store, force: bool, output: Path | None):
    """`train --select`: train every variant of the ladder, keep the simplest within 2 % of the best."""
    from crowdflow.cache.stage import check_outside_cache, check_writable_output, place_output
    from crowdflow.evaluate.select import LADDER, render_selection, select_variant
    from crowdflow.stages import NAMES, run
    from crowdflow.stages import train as stage
    from crowdflow.stages.contract import check_output_kind
    from crowdflow.ui import console

    if output is not None:  # before the ladder trains, not after (it is placed last)
        output = check_writable_output(output)
        check_outside_cache(output, store.root, stages=NAMES)
        check_output_kind(stage.SPEC, Path(output))
    results, errvel, n_params = {}, {}, {}
    for name in LADDER:
        say_size(name)
        r = run(stage.SPEC, given, replace(params, model=name), store=store, force=force, report=say)
        meta = r.entry.manifest.get("meta", {})
        results[name] = r
        errvel[name] = meta.get("val_errvel") if meta.get("val_errvel") is not None else float("nan")
        n_params[name] = meta.get("n_params")
    sel = select_variant(errvel, n_params=n_params)
    console.print(render_selection(sel))
    say(f"train    --select keeps [bold]{sel.chosen}[/] ({results[sel.chosen].entry.short}): {sel.reason}")
    if output is not None:
        place_output(results[sel.chosen].primary, output)
        say(f"{'':<9}-> {output}")
    return results[sel.chosen]
