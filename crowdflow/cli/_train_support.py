"""The one library call behind each of `crowdflow train` and `crowdflow predict`: resolve inputs, run the stage."""

from __future__ import annotations

from pathlib import Path

from crowdflow.cache.stage import upstream
from crowdflow.errors import BadInput
from crowdflow.learn.stages import run_predict, run_train
from crowdflow.learn.variants import load_variant
from crowdflow.ui import say


def dataset_fields(name: str, store) -> tuple[list, float | None]:
    """Grid artifacts for every video of a dataset (found in the cache or computed), and its radius."""
    from crowdflow.datasets import require_dataset
    ds = require_dataset(name)
    try:
        from crowdflow.pipeline import dataset_grids  # the lead's chain resolver, where it exists
    except ImportError:
        raise BadInput(f"--dataset {name}: resolving a dataset's extract and grid chain is not available yet",
                       "run `crowdflow extract` and `crowdflow grid` on its videos and pass --fields") from None
    return dataset_grids(ds, store=store, report=say), ds.particle_radius


def train_from_cli(*, fields: list[Path], dataset: str | None, model: str, epochs: int, clip: str | None,
                   radius: float | None, drop_frames: float, lr: float | None, clips_per_epoch: int | None,
                   device: str, seed: int, resume: Path | None, store, force: bool, output: Path | None,
                   select: bool = False, patience: int | None = None, time_budget: str | None = None):
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.durations import optional_duration
    variant = load_variant(model)
    clip_s = optional_duration(clip, what="--clip")
    if epochs < 1:
        raise BadInput(f"--epochs {epochs} must be >= 1")
    if patience is not None and patience < 1:
        raise BadInput(f"--patience {patience} must be >= 1")
    budget_s = optional_duration(time_budget, what="--time-budget")
    from crowdflow.learn.train import resolve_device
    resolve_device(device)
    inputs: list = list(fields)
    if dataset:
        grids, ds_radius = dataset_fields(dataset, store)
        inputs += grids
        radius = radius or ds_radius
    if not inputs:  # a bare `crowdflow train` takes the latest grid artifact and says which
        inputs = [upstream(store, "grid", for_stage="train", report=say,
                           hint="run `crowdflow grid` first, or pass --fields FIELDS.nc or --dataset NAME")]
    n = CrowdMPM(variant, DataScales(radius=1.0, velocity_scale=1.0)).n_params
    say(f"train    {variant.name}: {n:,} parameters (the paper's full model: 3.06 M)")
    params = {"model": model, "epochs": epochs, "seed": seed, "radius": radius, "clip": clip_s,
              "drop_frames": drop_frames, "lr": lr, "clips_per_epoch": clips_per_epoch, "dataset": dataset or "",
              "device": device, "patience": patience, "time_budget": budget_s}
    if resume:
        params["resume"] = str(resume)
    if select:
        return select_from_cli(inputs, params, store=store, force=force, output=output)
    result = run_train(inputs, params, store=store, force=force, out=output, report=say)
    meta = result.entry.manifest.get("meta", {})
    say(f"train    best epoch {meta.get('best_epoch', -1) + 1}: val loss {meta.get('best_val', float('nan')):.4g}, "
        f"Errvel {meta.get('val_errvel') or float('nan'):.4g}")
    return result


def select_from_cli(inputs: list, params: dict, *, store, force: bool, output: Path | None):
    """`train --select`: train every variant of the ladder, keep the simplest within 2 % of the best."""
    from crowdflow.cache.stage import place_output
    from crowdflow.evaluate.select import LADDER, render_selection, select_variant
    from crowdflow.ui import console

    results, errvel, n_params = {}, {}, {}
    for name in LADDER:
        r = run_train(inputs, {**params, "model": name}, store=store, force=force, report=say)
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


def predict_from_cli(*, model: Path | None, fields: Path | None, start: str, horizon: str, times: str | None,
                     trials: int, flow: bool, seed: int, store, force: bool, output: Path | None):
    from crowdflow.durations import parse_duration
    from crowdflow.learn.predict import prediction_times

    parse_duration(start, what="--start", zero=True)  # bad times are reported before inputs are looked for
    prediction_times(horizon=horizon, times=times, frame_dt=1.0)
    model_in = model if model is not None else upstream(store, "train", for_stage="predict", report=say)
    fields_in = fields if fields is not None else upstream(store, "grid", for_stage="predict", report=say)
    params = {"start": start, "horizon": horizon, "times": times, "trials": trials, "seed": seed, "flow": flow}
    return run_predict(model_in, fields_in, params, store=store, force=force, out=output, report=say)
