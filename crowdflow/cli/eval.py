"""`crowdflow eval`: trained models and baselines side by side on the test split (Errvel, Errflow)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, parse_floats
from crowdflow.ui import say

ORDER = 50


def parse_split(text: str) -> tuple[float, float, float]:
    """`0.6,0.2,0.2` -> fractions (their sum checked by split_frames later); eval needs a test share."""
    from crowdflow.errors import BadInput

    fractions = parse_floats(text, 3, option="--split", meaning="three fractions TRAIN,VAL,TEST",
                             example="0.6,0.2,0.2")
    if not fractions[2] > 0:
        raise BadInput(f"--split {text} leaves no test frames to evaluate on",
                       "give TEST a share, e.g. --split 0.6,0.2,0.2")
    return fractions  # type: ignore


def eval_(
    dataset: Annotated[Optional[str], typer.Option(help="Dataset name: evaluate on its test split.",
                                                   show_default=False)] = None,
    model: Annotated[Optional[list[Path]], typer.Option(
        help="Trained model.pt (repeat for several; default: the latest train artifact, with --dataset its latest "
             "model, with --fields none).",
        show_default=False)] = None,
    fields: Annotated[Optional[Path], typer.Option(help="fields.nc to evaluate on (its test split in time).",
                                                   show_default=False)] = None,
    flow: Annotated[Optional[Path], typer.Option(help="flow.h5 the fields came from, for Errflow.",
                                                 show_default=False)] = None,
    scene: Annotated[Optional[str], typer.Option(
        help="The test fields' own scene for the trained models: a dataset's name, a .wkt file of the scene in "
             "metres, or none (no walls) \\[default: --dataset's, else the scene each model was trained in].",
        show_default=False)] = None,
    train_fields: Annotated[Optional[Path], typer.Option(
        help="Cross-behaviour: fit the baselines on this fields.nc and test on every frame of --fields.",
        show_default=False)] = None,
    horizon: Annotated[Optional[str], typer.Option(
        help="Longest horizon: 2s, 500ms, 1.5 (s); default 4 s or the longest the test split allows.",
        show_default=False)] = None,
    trials: Annotated[int, typer.Option(help="Stochastic trials (mean and best are reported).")] = 10,
    baselines: Annotated[str, typer.Option(
        help="Baselines, comma-separated: persistence, damped, constant-acceleration, mean-field, regression, fluid, "
             "simvp; "
             "'all' or 'none'.")] = "all",
    noise: Annotated[Optional[list[str]], typer.Option(
        help="Also evaluate with noisy observations: gaussian:STD, uniform:P, or 0.3*gaussian:1+0.7*uniform:0.7 "
             "(repeatable).", show_default=False)] = None,
    drop_frames: Annotated[Optional[list[float]], typer.Option(
        help="Also refit the baselines with this fraction of training frames dropped (repeatable).",
        show_default=False)] = None,
    split: Annotated[Optional[str], typer.Option(
        help="TRAIN,VAL,TEST fractions of the frames, in time (default: the model's own split, else the "
             "dataset's, else 0.6,0.2,0.2); test frames a model was trained on are refused.",
        show_default=False)] = None,
    stride: Annotated[int, typer.Option(help="Use every STRIDE-th start frame of the test split.")] = 1,
    boundary_cells: Annotated[int, typer.Option(help="Boundary cells left out of the errors.")] = 3,
    seed: Annotated[int, typer.Option(help="Random seed (trials, noise).")] = 0,
    danger: Annotated[str, typer.Option(
        help="Density thresholds (persons per m^2) of the danger forecast: precision / recall of the cells "
             "predicted above each; 'none' to skip.")] = "5,6",
    danger_pressure: Annotated[float, typer.Option(
        help="Crowd-pressure threshold (s-2, Helbing et al. 2007) of the danger forecast.")] = 0.02,
    json_out: Annotated[Optional[Path], typer.Option("--json", help="Also write metrics.json here.",
                                                     show_default=False)] = None,
    csv_out: Annotated[Optional[Path], typer.Option("--csv", help="Also write metrics.csv here.",
                                                    show_default=False)] = None,
    plot: Annotated[Optional[Path], typer.Option(help="Also write the error-against-horizon PNG here.",
                                                 show_default=False)] = None,
    force: Force = False,
    cache_dir: CacheDir = None,
) -> None:
    """Evaluate trained models and baselines on every start frame of the test split."""
    from crowdflow.cache import default_store
    from crowdflow.cache.stage import check_not_an_input, check_outside_cache, check_writable_output, place_output
    from crowdflow.errors import BadInput
    from crowdflow.stages import NAMES
    from crowdflow.stages import eval as stage
    from crowdflow.stages import run
    from crowdflow.stages.eval_inputs import resolve_eval_inputs

    params = stage.Params(horizon=horizon, trials=trials, seed=seed, baselines=baselines, boundary_cells=boundary_cells,
                          stride=stride, noise=tuple(noise or ()), drop_frames=tuple(drop_frames or ()),
                          split=None if split is None else parse_split(split), danger=danger,
                          danger_pressure=danger_pressure)
    outputs = [(p, option) for p, option in ((json_out, "--json"), (csv_out, "--csv"), (plot, "--plot")) if p]
    for p, option in outputs:
        check_writable_output(p, option)
    for k, (p, option) in enumerate(outputs):  # one file for two of them: the last written would win
        for q, other in outputs[k + 1:]:
            if Path(p).resolve() == Path(q).resolve():
                raise BadInput(f"{option} and {other} name the same file {p}", f"give {other} a file of its own")
    store = default_store(cache_dir)
    for p, option in outputs:
        check_outside_cache(p, store.root, option, stages=NAMES)
    found = resolve_eval_inputs(store, dataset=dataset, models=model or [], fields=fields, flow=flow,
                                train_fields=train_fields, report=say)
    if found.dataset:
        params = replace(params, dataset=found.dataset)
    inputs = {"fields": found.fields, "flow": found.flow, "models": found.models,
              "train_fields": found.train_fields, "val_fields": found.val_fields, "scene": scene}
    for p, option in outputs:
        check_not_an_input(p, inputs.values(), option)
    if plot is not None and plot.suffix.lower() != ".png":  # curves.png copied there under another name
        raise BadInput(f"--plot {plot}: the plot is a PNG image", f"give a file ending in .png, e.g. {plot.stem}.png")
    result = run(stage.SPEC, inputs, params, store=store, force=force, out=json_out, report=say, out_option="--json")
    stage.SPEC.show(result)
    if fields is not None and not model:  # the cache's latest model was trained on other fields, maybe another scene
        say(f"{'eval':<9}[yellow]no --model beside --fields: the baselines alone (--model MODEL.pt scores one)[/]")
    for p, name, option in ((csv_out, "metrics.csv", "--csv"), (plot, "curves.png", "--plot")):
        if p is not None:
            place_output(result.output(name), p, option)
            say(f"{'':<9}-> {p}")
    say(f"{'':<9}report in {result.entry.path}")

def register(app: typer.Typer) -> None:
    app.command("eval")(eval_)
