"""`analyze`: fields.nc or prediction.nc in, analysis.nc out (+ PNG maps, MP4; crowdflow.analysis).

Quantities: curl, divergence, speed, density, crowd pressure, stress (from a model's rollout
where `model` is given). Every run writes summary.png (the peak map, the peak and the share of
cells above the danger level over time, from every time step) and summary.csv (those series);
the per-frame maps may be thinned to every Nth step. `-o DIR` receives analysis.nc and every map.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from crowdflow.analysis.density import check_body_area
from crowdflow.analysis.outputs import (check_every, open_any_fields, output_bytes, primary_variable, print_peaks,
                                        render_maps, write_summary)
from crowdflow.analysis.overview import FIGURE_FILE, SERIES_FILE
from crowdflow.analysis.quantities import AnalysisOptions, analyze_fields, check_quantity
from crowdflow.cache.stage import FileInput, Stage, StageContext, StageResult
from crowdflow.errors import BadInput
from crowdflow.io.fields import write_fields
from crowdflow.limits import check_disk
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path, label_of
from crowdflow.ui import say

ANALYSIS_FILE = "analysis.nc"
VIDEO_FILE = "analysis.mp4"


@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `analyze`.

    Attributes:
        quantity: divergence, curl, speed, density, pressure or stress.
        png, video: a colour map per time step (PNG) / an MP4 of the maps (`over` implies video).
        every: draw the PNGs and the MP4 of every Nth time step only (the summary uses them all).
        prediction: without a fields input, take the latest `predict` artifact instead of `grid`.
        radius, px_per_m, density_threshold, pressure_threshold, pressure_radius_m, voronoi, body_area: see
            AnalysisOptions.
    """

    quantity: str = "divergence"
    png: bool = False
    video: bool = False
    every: int = 1
    prediction: bool = False
    radius: float | None = None
    px_per_m: float | None = None
    density_threshold: float = AnalysisOptions.density_threshold
    pressure_threshold: float = AnalysisOptions.pressure_threshold
    pressure_radius_m: float = AnalysisOptions.pressure_radius_m
    voronoi: bool = AnalysisOptions.voronoi
    body_area: float = AnalysisOptions.body_area

    def __post_init__(self) -> None:
        check_quantity(self.quantity)
        check_every(self.every)
        check_body_area(self.body_area)
        for option, value in (("--density-threshold", self.density_threshold),
                              ("--pressure-threshold", self.pressure_threshold), ("--radius", self.radius),
                              ("--px-per-m", self.px_per_m)):
            if value is not None and not (math.isfinite(float(value)) and float(value) > 0):
                raise BadInput(f"{option} {value} must be a positive number", f"e.g. {option} {_EXAMPLES[option]}")

    def options(self) -> AnalysisOptions:
        return AnalysisOptions(radius=self.radius, px_per_m=self.px_per_m, density_threshold=self.density_threshold,
                               pressure_threshold=self.pressure_threshold, pressure_radius_m=self.pressure_radius_m,
                               voronoi=self.voronoi, body_area=self.body_area)


_EXAMPLES = {"--density-threshold": 5, "--pressure-threshold": 0.02, "--radius": 8, "--px-per-m": 40}


def _compute(ctx: StageContext) -> dict[str, Any]:
    p = ctx.params
    ds = open_any_fields(as_path(ctx.inputs["fields"]))
    video = p["video"] or "over" in ctx.inputs
    check_disk(ctx.out_dir, output_bytes(ds, p["quantity"], png=p["png"], video=video, every=p["every"]),
               what=f"the {p['quantity']} analysis of {ds.sizes['time']} frames"
                    + (" with its maps" if p["png"] or video else ""),
               hint="free space, pass --cache-dir on a larger disk, or draw fewer maps (--every 10, no --png)")
    stress = None
    if p["quantity"] == "stress" and "model" in ctx.inputs:
        from crowdflow.analysis.stress import stress_of_model_rollout
        stress = stress_of_model_rollout(ds, Path(ctx.inputs["model"]))
    analysis = analyze_fields(ds, p["quantity"], AnalysisOptions(**p["options"]), stress=stress)
    write_fields(analysis, ctx.output(ANALYSIS_FILE))
    name = primary_variable(p["quantity"])
    write_summary(analysis, out_dir=ctx.out_dir, name=name)
    pngs: list[str] = []
    if p["png"] or p["video"]:
        pngs = render_maps(analysis, out_dir=ctx.out_dir, png=p["png"], video=p["video"],
                           over=Path(ctx.inputs["over"]) if "over" in ctx.inputs else None,
                           name=name, every=p["every"])
    return {"png": pngs, "video": VIDEO_FILE if p["video"] else None}


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    over, model = inputs.get("over"), inputs.get("model")
    if over is not None and not Path(over).is_file():
        raise BadInput(f"video not found: {over}", "pass the source video to --over")
    if model is not None and not Path(model).is_file():
        raise BadInput(f"model not found: {model}", "pass a model.pt written by `crowdflow train`")
    if over is not None and not (params.png or params.video):
        params = replace(params, video=True)  # --over only makes sense drawn: it implies --video
    fields = inputs["fields"]
    cache_inputs: dict[str, Any] = {"fields": as_input(fields)}
    for name in ("over", "model"):
        if inputs.get(name) is not None:
            cache_inputs[name] = FileInput(Path(inputs[name]))
    cache_params = {"quantity": params.quantity, "png": bool(params.png), "video": bool(params.video),
                    "every": int(params.every), "options": params.options().to_params()}
    return Prepared(inputs=cache_inputs, params=cache_params, label=f"{params.quantity} {label_of(fields)}".strip())


def show(result: StageResult) -> None:
    """Where and when the analysed quantity peaks, and where its summary figure is."""
    print_peaks(result.output(ANALYSIS_FILE), quantity=result.entry.manifest["params"]["quantity"])
    say(f"{'':<9}summary: {result.output(FIGURE_FILE)} (series: {SERIES_FILE})")


SPEC = StageSpec(stage=Stage(name="analyze", version=3, fn=_compute, outputs=(ANALYSIS_FILE, FIGURE_FILE, SERIES_FILE)),
                 params=Params,
                 slots=(Slot("fields", upstream=("grid",), hint="run `crowdflow grid` first, or pass FIELDS.nc"),
                        Slot("over", required=False), Slot("model", required=False)),
                 prepare=_prepare, folder_output=True,
                 route=lambda p: {"fields": ("predict",)} if p.prediction else {},
                 route_conflict=("--prediction picks the cache's latest prediction, but a file was given too",
                                 "pass the prediction.nc itself, or drop the file to use the cache's"),
                 show=show)
