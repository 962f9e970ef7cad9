"""`analyze`: fields.nc or prediction.nc in, analysis.nc out (+ PNG maps, MP4; crowdflow.analysis).

Quantities: curl, divergence, speed, density, crowd pressure, stress (from a model's rollout
where `model` is given). Every run writes summary.png (the peak map, the peak and the share of
cells above the danger level over time, from every time step) and summary.csv (those series);
the per-frame maps may be thinned to every Nth step. `-o DIR` receives analysis.nc and every map.

The maps are drawn in segments of `segment` seconds (crowdflow.analysis.segments): a killed run
goes on from the last finished one, and on a cluster each segment's maps are a task of their own
(`segments`). The segment length is not in the key: the outputs are the same.
"""

from __future__ import annotations

import math

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from crowdflow.analysis.density import check_body_area
from crowdflow.analysis.outputs import (ANALYSIS_FILE, check_every, open_any_fields, output_bytes, primary_variable,
                                        print_peaks)
from crowdflow.analysis.overview import FIGURE_FILE, SERIES_FILE
from crowdflow.analysis.quantities import AnalysisOptions, analyze_fields, check_quantity
from crowdflow.analysis.segments import (MapSource, analyze_in_segments, draw_segment, join_analysis, open_analysis,
                                         planned_segment)
from crowdflow.cache.stage import FileInput, Segmented, Stage, StageContext, StageResult
from crowdflow.durations import parse_duration
from crowdflow.errors import BadInput, require_file
from crowdflow.io.fields import FieldsPeek, peek_fields
from crowdflow.limits import check_disk
from crowdflow.stages.contract import Prepared, Slot, StageSpec, as_input, as_path, label_of
from crowdflow.ui import say



@dataclass(frozen=True, kw_only=True)
class Params:
    """Parameters of `analyze`.

    Attributes:
        quantity: divergence, curl, speed, density, pressure or stress.
        png, video: a colour map per time step (PNG) / an MP4 of the maps (`over` implies video).
        every: draw the PNGs and the MP4 of every Nth time step only (the summary uses them all).
        segment: seconds of the fields' time per segment of maps (`crowdflow.analysis.segments`): does not
            change the result, bounds what a killed run redraws and is a cluster's task.
        prediction: without a fields input, take the latest `predict` artifact instead of `grid`.
        radius, px_per_m, density_threshold, pressure_threshold, pressure_radius_m, voronoi, body_area: see
            AnalysisOptions.
    """

    quantity: str = "divergence"
    png: bool = False
    video: bool = False
    every: int = 1
    segment: float = 60.0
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
        object.__setattr__(self, "segment", parse_duration(self.segment, what="--segment"))
        check_body_area(self.body_area)
        for option, value in (("--density-threshold", self.density_threshold),
                              ("--pressure-threshold", self.pressure_threshold),
                              ("--pressure-radius", self.pressure_radius_m), ("--radius", self.radius),
                              ("--px-per-m", self.px_per_m)):
            if value is not None and not (math.isfinite(float(value)) and float(value) > 0):
                raise BadInput(f"{option} {value} must be a positive number", f"e.g. {option} {_EXAMPLES[option]}")
        from crowdflow.limits import check_range

        # a body's plan area and the crowd-pressure neighbourhood are a person's sizes: 100 m^2 per person or a
        # radius of 1e9 m is another unit or a typo (each gave a map of nothing, exit 0)
        check_range("--body-area", float(self.body_area), BODY_AREA_RANGE_M2, unit="m^2",
                    hint="give one body's plan area in m^2, e.g. --body-area 0.084")
        check_range("--pressure-radius", float(self.pressure_radius_m), PRESSURE_RADIUS_RANGE_M, unit="m",
                    hint="give the neighbourhood's radius in metres, e.g. --pressure-radius 1")

    def options(self) -> AnalysisOptions:
        return AnalysisOptions(radius=self.radius, px_per_m=self.px_per_m, density_threshold=self.density_threshold,
                               pressure_threshold=self.pressure_threshold, pressure_radius_m=self.pressure_radius_m,
                               voronoi=self.voronoi, body_area=self.body_area)


BODY_AREA_RANGE_M2 = (0.01, 1.0)  # m^2 per person seen from above (0.084 measured)
PRESSURE_RADIUS_RANGE_M = (0.1, 10.0)  # m, Helbing's crowd-pressure neighbourhood (1 m)
_EXAMPLES = {"--density-threshold": 5, "--pressure-threshold": 0.02, "--pressure-radius": 1, "--radius": 8,
             "--px-per-m": 40}


def _analysis_of(ctx: StageContext):
    """The analysis Dataset of the stage's fields (the disk space for every output checked first)."""
    p = ctx.params
    ds = open_any_fields(as_path(ctx.inputs["fields"]))
    if "over" in ctx.inputs and ctx.report is not None:  # its content hash is the cache key's: known only here
        note = over_is_not_the_source(ds.attrs, Path(ctx.inputs["over"]), ctx.keys.get("over"),
                                      name=as_path(ctx.inputs["fields"]).name)
        if note:
            ctx.report(note)
    draw = p["png"] or p["video"]
    nbytes = output_bytes(ds, p["quantity"], png=draw, video=p["video"], every=p["every"])  # maps drawn as PNGs
    check_disk(ctx.work_dir or ctx.out_dir, nbytes,
               what=f"the {p['quantity']} analysis of {ds.sizes['time']} frames" + (" with its maps" if draw else ""),
               hint="free space, pass --cache-dir on a larger disk, or draw fewer maps (--every 10, no --png)")
    stress = None
    if p["quantity"] == "stress" and "model" in ctx.inputs:
        from crowdflow.analysis.stress import stress_of_model_rollout
        stress = stress_of_model_rollout(ds, Path(ctx.inputs["model"]))
    return analyze_fields(ds, p["quantity"], AnalysisOptions(**p["options"]), stress=stress)


def _source(ctx: StageContext) -> MapSource:
    return MapSource(name=primary_variable(ctx.params["quantity"]),
                     over=Path(ctx.inputs["over"]) if "over" in ctx.inputs else None)


def _compute(ctx: StageContext) -> dict[str, Any]:
    p = ctx.params
    return analyze_in_segments(ctx.work_dir, ctx.out_dir, lambda: _analysis_of(ctx), _source(ctx), png=p["png"],
                               video=p["video"], every=p["every"], segment_s=p["segment"], report=ctx.report)


def _open(ctx: StageContext) -> int:
    p = ctx.params
    return open_analysis(ctx.work_dir, lambda: _analysis_of(ctx), every=p["every"], segment_s=p["segment"],
                         draw=p["png"] or p["video"], over=_source(ctx).over).count


def _adopt(ctx: StageContext) -> dict:
    seconds = planned_segment(ctx.work_dir)
    return {} if seconds is None or seconds == ctx.params["segment"] else {"segment": seconds}


def _segment(ctx: StageContext, i: int, last: bool) -> list[str]:
    return draw_segment(ctx.work_dir, i, _source(ctx))


def _join(ctx: StageContext, records: list) -> dict:
    p = ctx.params
    return join_analysis(ctx.work_dir, ctx.out_dir, name=_source(ctx).name, png=p["png"], video=p["video"])


def _prepare(inputs: dict[str, Any], params: Params) -> Prepared:
    over, model = inputs.get("over"), inputs.get("model")
    if over is not None:
        require_file(over, "video", "pass the source video to --over")
    if model is not None:
        if params.quantity != "stress":  # only the stress rolls a model out: any other map ignored it
            raise BadInput(f"--model is for `analyze stress` (a model's rollout), not for {params.quantity}",
                           "drop --model, or analyze stress")
        require_file(model, "model", "pass a model.pt written by `crowdflow train`")
    fields = inputs["fields"]
    check_options_are_used(params, drawn=over is not None)
    if over is not None:
        check_over_video(as_path(fields), Path(over))
    if params.quantity in ("density", "pressure"):
        params = check_density_options(as_path(fields), params)
    if params.px_per_m is not None and check_scale(as_path(fields), float(params.px_per_m)):
        params = replace(params, px_per_m=None)  # the fields' own scale: the same result, the same cache entry
    if over is not None and not (params.png or params.video):
        params = replace(params, video=True)  # --over only makes sense drawn: it implies --video
    cache_inputs: dict[str, Any] = {"fields": as_input(fields)}
    for name in ("over", "model"):
        if inputs.get(name) is not None:
            cache_inputs[name] = FileInput(Path(inputs[name]))
    cache_params = {"quantity": params.quantity, "png": bool(params.png), "video": bool(params.video),
                    "every": int(params.every), "options": params.options().to_params(), "segment": params.segment}
    return Prepared(inputs=cache_inputs, params=cache_params, label=f"{params.quantity} {label_of(fields)}".strip())


# the options each quantity reads (the CLI flag, the Params field); the others keyed a cache entry of their own
# and changed nothing
_OPTIONS = (("--radius", "radius"), ("--px-per-m", "px_per_m"), ("--density-threshold", "density_threshold"),
            ("--pressure-threshold", "pressure_threshold"), ("--pressure-radius", "pressure_radius_m"),
            ("--cells", "voronoi"), ("--body-area", "body_area"))
_DENSITY_OPTIONS = {"radius", "px_per_m", "density_threshold", "voronoi", "body_area"}
USES = {"density": _DENSITY_OPTIONS, "pressure": _DENSITY_OPTIONS | {"pressure_threshold", "pressure_radius_m"}}


def check_options_are_used(params: Params, *, drawn: bool = False) -> None:
    """BadInput for an option the quantity never reads (given, i.e. not its default), and for --every where no
    map is drawn (`drawn`: --over draws them)."""
    defaults = Params(quantity=params.quantity)
    for flag, name in _OPTIONS:
        if getattr(params, name) != getattr(defaults, name) and name not in USES.get(params.quantity, ()):
            users = " and ".join(q for q, names in USES.items() if name in names)
            raise BadInput(f"{flag} is not used for {params.quantity} (it is an option of {users})", f"drop {flag}")
    if params.every != defaults.every and not (params.png or params.video or drawn):
        raise BadInput(f"--every {params.every} thins the drawn maps, and none are drawn",
                       "add --png or --video, or drop --every")


def check_scale(path: Path, px_per_m: float) -> bool:
    """BadInput where --px-per-m would override the fields' own scale: fields in metres need none, and fields in
    px that carry their camera's scale are read at it (another one changed every density and pressure).
    Returns whether it is the fields' own scale (it then changes nothing)."""
    from crowdflow.io import names as N
    from crowdflow.io.geometry import own_px_per_m

    peek = peek_fields(path)
    if peek is None:
        return False
    if str(peek.attrs.get(N.ATTR_SPACE_UNITS, "px")) == "m":
        raise BadInput(f"--px-per-m is for fields in pixels; {path.name} is in metres", "drop --px-per-m")
    own, source = own_px_per_m(peek.attrs)
    if own is not None and not math.isclose(px_per_m, own, rel_tol=1e-6):
        raise BadInput(f"--px-per-m {px_per_m:g} contradicts {source} ({own:g} px/m) of {path.name}",
                       f"drop --px-per-m (the fields' own {own:g} px/m is used)")
    return own is not None


def check_over_video(path: Path, over: Path) -> None:
    """BadInput where the --over video is not the one the fields come from, as far as they say: frames of another
    size (it was drawn into a corner or cropped) or too few frames (it failed halfway through the maps)."""
    from crowdflow.flow.video import probe

    peek = peek_fields(path)
    if peek is None:
        return
    hint = "pass the video the fields were extracted from"
    info = probe(over)
    if "frame_width" in peek.attrs and "frame_height" in peek.attrs:
        want = (round(float(peek.attrs["frame_width"])), round(float(peek.attrs["frame_height"])))
        if (info.width, info.height) != want:
            raise BadInput(f"--over {over.name} has frames of {info.width} x {info.height} px; the fields come from "
                           f"frames of {want[0]} x {want[1]} px", hint)
    last = peek.last_frame
    if last is not None and info.n_frames > 0 and last >= info.n_frames:
        n = info.n_frames
        raise BadInput(f"--over {over.name} has {n} frame{'s' * (n != 1)}; the fields reach frame {last}", hint)


def over_is_not_the_source(attrs: dict, over: Path, digest: str | None, *, name: str) -> str | None:
    """A warning line where the fields name their video's content (`source_sha`, grid's from the flow) and the
    --over video's (`digest`, its cache key) is another: another take of the same camera and length drew other
    people under the maps without a word. Not refused: a re-encoded or remuxed copy of the footage is another
    file of the same frames. None where they agree or the fields do not say."""
    from crowdflow.io import names as N

    sha = attrs.get(N.ATTR_SOURCE_SHA)
    if not (sha and digest and digest != str(sha)):
        return None
    source = str(attrs.get(N.ATTR_SOURCE, "")) or "another video"
    return (f"{'analyze':<9}[yellow]--over {over.name} is not the file {name} was extracted from ({source}): the "
            "maps are drawn over it as given; if it is other footage, pass the video the fields come from[/]")


def check_density_options(path: Path, params: Params) -> Params:
    """BadInput where --radius, --cells or --body-area would be ignored by the density these fields give (each
    silently ignored option keyed a cache entry of its own), and where --radius contradicts a prediction's own
    particle radius (it overrode the model's: 18.9 m-2 for 3.28). Returns the params, --radius dropped where it is
    the prediction's own (the same result, the same cache entry)."""
    peek = peek_fields(path)
    if peek is None:
        return params
    source, reads = _density_source(peek, path.name)
    defaults = Params(quantity=params.quantity)
    for flag, name in (("--radius", "radius"), ("--cells", "voronoi"), ("--body-area", "body_area")):
        if getattr(params, name) != getattr(defaults, name) and name not in reads:
            hint = f"drop {flag}" + (", or set --body-area (m^2)" if "body_area" in reads else "")
            raise BadInput(f"{flag} is not used for {params.quantity}: {source}", hint)
    if params.radius is not None and "radius" in reads:
        return replace(params, radius=None) if _own_radius(peek, float(params.radius), path.name) else params
    return params


def _density_source(peek: FieldsPeek, name: str) -> tuple[str, frozenset[str]]:
    """Words for where the density of a fields file comes from, and which of radius, voronoi and body_area
    (Params' names) it reads: as `compute_density` picks it."""
    from crowdflow.io import names as N

    if N.VAR_DENSITY in peek.variables:
        return f"{name} carries its own density", frozenset()
    if N.VAR_BODY in peek.variables:
        return (f"{name} carries the bodies' silhouettes, and persons are their area over one body's (--body-area)",
                frozenset({"voronoi", "body_area"}))
    if N.ATTR_START_FRAME in peek.attrs and N.ATTR_MODEL in peek.attrs and N.VAR_MASS in peek.variables:
        return (f"{name} is a prediction, whose density is its people's mass over the model's particle radius",
                frozenset({"radius", "voronoi"}))
    return (f"{name} gives persons from its crowd mass or occupancy and a person's radius (no bodies' silhouettes)",
            frozenset({"radius", "voronoi"}))


def _own_radius(peek: FieldsPeek, radius: float, name: str) -> bool:
    """Whether --radius is the particle radius a prediction carries; BadInput where it is another (the density
    of a model's people is theirs, pi r_p^2 each). False where the file carries none (--radius is then needed)."""
    from crowdflow.io import names as N

    own = peek.attrs.get(N.ATTR_PARTICLE_RADIUS)
    if own is None:
        return False
    if not math.isclose(radius, float(own), rel_tol=1e-6):
        raise BadInput(f"--radius {radius:g} contradicts the model's particle radius ({float(own):g}) that {name} "
                       "carries", f"drop --radius (the prediction's own {float(own):g} is used)")
    return True


def show(result: StageResult) -> None:
    """Where and when the analysed quantity peaks, and where its summary figure is (in the -o folder where one was
    given)."""
    print_peaks(result.output(ANALYSIS_FILE), quantity=result.entry.manifest["params"]["quantity"])
    say(f"{'':<9}summary: {result.shown(FIGURE_FILE)} (series: {SERIES_FILE})")


# version 6: a tilted camera's unseen cells are NaN (`crowdflow.flow.view`); the share above a threshold is
#            of the cells with a value
SPEC = StageSpec(stage=Stage(name="analyze", version=6, fn=_compute, outputs=(ANALYSIS_FILE, FIGURE_FILE, SERIES_FILE),
                             ignore=("segment",),
                             segments=Segmented(open=_open, segment=_segment, join=_join, adopt=_adopt)),
                 params=Params,
                 slots=(Slot("fields", upstream=("grid",), hint="run `crowdflow grid` first, or pass FIELDS.nc"),
                        Slot("over", required=False), Slot("model", required=False)),
                 prepare=_prepare, folder_output=True,
                 route=lambda p: {"fields": ("predict",)} if p.prediction else {},
                 route_conflict=("--prediction picks the cache's latest prediction, but a file was given too",
                                 "pass the prediction.nc itself, or drop the file to use the cache's"),
                 show=show)
